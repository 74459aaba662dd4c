//! `learner --config FILE [--run-dir DIR] [--resume] [--listen ADDR] [--set key=value]...
//! [--update-threads N] [--metrics ADDR] [--print-config]`: the single-process trainer (config `[actors] local = 1`) or the
//! distributed service that actor processes join (`local = 0`). Thin: parse, load and validate
//! the config, run, map the error to an exit code (64 for bad usage or config).

use std::path::PathBuf;
use std::process::ExitCode;

use awet_learner::config::{Config, LearnerMode};
use awet_learner::error::TrainError;
use awet_learner::{service, trainer};
use awet_common::cli::{init_logs, parse_args, LogFormat};
use awet_common::shutdown::Shutdown;
use clap::Parser;

/// Train AWET (or plain TD3) on one task: the environment in process, or served to actors.
#[derive(Debug, Parser)]
#[command(name = "learner", version = concat!(env!("CARGO_PKG_VERSION"), " (commit ", env!("AWET_BUILD_COMMIT"), ")"))]
struct Cli {
    /// The TOML config (see deploy/configs/).
    #[arg(long)]
    config: PathBuf,
    /// Where to write the run (default: runs/TASK-seedSEED).
    #[arg(long)]
    run_dir: Option<PathBuf>,
    /// Override a config field by its dotted path, e.g. --set online.episodes=300 (repeatable).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    overrides: Vec<String>,
    /// The service's listen address (overrides service.listen).
    #[arg(long)]
    listen: Option<String>,
    /// Threads per update, 1 or 2 (default: 2 where the machine has 2 cores or more): on two,
    /// the twin critics, and the halves of each batch in the actor's passes, train side by
    /// side. The results are the same either way.
    #[arg(long, value_parser = clap::value_parser!(u8).range(1..=2))]
    update_threads: Option<u8>,
    /// Continue the run in --run-dir from its newest valid checkpoint (a torn or invalid one is
    /// reported and skipped); without it, a run directory that holds a run is refused.
    #[arg(long)]
    resume: bool,
    /// A file whose first line is the bearer token every actor and `awet status` call must
    /// carry (default: the AWET_TOKEN variable). Required to listen on a non-loopback address.
    #[arg(long)]
    token_file: Option<PathBuf>,
    /// Serve a non-loopback address without a token (anyone who reaches it can join the run).
    #[arg(long)]
    insecure: bool,
    /// Serve gRPC over TLS with this certificate (PEM; with --tls-key). Actors then connect to
    /// an https:// URL and trust the CA that signed it (--tls-ca).
    #[arg(long, requires = "tls_key")]
    tls_cert: Option<PathBuf>,
    /// The TLS certificate's private key (PEM).
    #[arg(long, requires = "tls_cert")]
    tls_key: Option<PathBuf>,
    /// Require client certificates signed by this CA (mTLS; PEM).
    #[arg(long, requires = "tls_cert")]
    tls_client_ca: Option<PathBuf>,
    /// Serve Prometheus metrics (text format, GET /metrics) on this address, e.g.
    /// 127.0.0.1:9100 (port 0: a free one, logged). Anyone who reaches it can read them.
    #[arg(long, value_name = "ADDR")]
    metrics: Option<std::net::SocketAddr>,
    /// Print the config as resolved (file, overrides, defaults) and exit, without running.
    #[arg(long)]
    print_config: bool,
    /// The log's format on stderr: human (one line per event) or json (one object per event).
    #[arg(long, value_enum, default_value = "human")]
    log_format: LogFormat,
}

fn main() -> ExitCode {
    let cli: Cli = match parse_args() {
        Ok(cli) => cli,
        Err(code) => return code,
    };
    init_logs(cli.log_format);
    let mut overrides = cli.overrides.clone();
    if let Some(addr) = &cli.listen {
        overrides.push(format!("service.listen=\"{addr}\""));
    }
    let cfg = match Config::load(&cli.config, &overrides) {
        Ok(c) => c,
        Err(e) => {
            eprintln!("learner: {e}");
            return ExitCode::from(64);
        }
    };
    if cli.print_config {
        print!("{}", toml::to_string_pretty(&cfg).unwrap_or_default());
        return ExitCode::SUCCESS;
    }
    let mut cfg = cfg;
    match awet_proto::auth::read_token(cli.token_file.as_deref()) {
        Ok(token) => cfg.service.token = awet_learner::config::Secret(token),
        Err(e) => {
            eprintln!("learner: {e}");
            return ExitCode::from(64);
        }
    }
    if cfg.mode() == LearnerMode::Service && !cfg.service.listen.ip().is_loopback() && cfg.service.token.0.is_none() && !cli.insecure {
        eprintln!("learner: service.listen {} is not a loopback address: give a token (--token-file or AWET_TOKEN), or --insecure to serve it without one", cfg.service.listen);
        return ExitCode::from(64);
    }
    if let (Some(cert), Some(key)) = (&cli.tls_cert, &cli.tls_key) {
        let files = awet_proto::tls::ServerFiles { cert: cert.clone(), key: key.clone(), client_ca: cli.tls_client_ca.clone() };
        // Checked here, so a bad file is a usage error before the offline stage runs.
        if let Err(e) = files.config() {
            eprintln!("learner: {e}");
            return ExitCode::from(64);
        }
        cfg.service.tls = Some(files);
    } else if cfg.mode() == LearnerMode::Service && !cfg.service.listen.ip().is_loopback() && cfg.service.token.0.is_some() {
        tracing::warn!("service.listen {} is not a loopback address and there is no TLS (--tls-cert, --tls-key): the token and the rollouts travel in clear text", cfg.service.listen);
    }
    cfg.service.metrics = cli.metrics;
    if let Some(n) = cli.update_threads {
        awet_learner::agent::set_update_threads(n.into());
    }
    let run_dir = cli.run_dir.unwrap_or_else(|| service::default_run_dir(&cfg));
    // SIGINT or SIGTERM: a clean stop (the metrics so far and the policy are written); a second
    // one ends the process at once.
    let shutdown = match Shutdown::on_signals(|signal| tracing::warn!("{signal}: stopping")) {
        Ok(s) => s,
        Err(e) => {
            tracing::error!("cannot install the signal handlers: {e}");
            return ExitCode::from(1);
        }
    };
    let _run = tracing::info_span!("run", task = %cfg.task, seed = cfg.seed).entered();
    let result = match cfg.mode() {
        LearnerMode::InProcess => trainer::run(&cfg, &run_dir, cli.resume, &shutdown),
        LearnerMode::Service => service::run(&cfg, &run_dir, cli.resume, &shutdown),
    };
    match result {
        Ok(_) | Err(TrainError::Stopped { .. }) => ExitCode::SUCCESS,
        Err(e @ (TrainError::RunDirTaken { .. } | TrainError::RunDirBusy { .. } | TrainError::ConfigChanged(_))) => {
            tracing::error!("{e}");
            ExitCode::from(64)
        }
        Err(e) => {
            tracing::error!("{e}");
            ExitCode::from(1)
        }
    }
}

#[cfg(test)]
mod tests {
    /// The clap definition is consistent.
    #[test]
    fn cli_definition_is_valid() {
        use clap::CommandFactory;
        super::Cli::command().debug_assert();
    }

    /// `--update-threads` takes 1 or 2 and names itself otherwise.
    #[test]
    fn update_threads_is_one_or_two() {
        use clap::Parser;
        let parse = |n: &str| super::Cli::try_parse_from(["learner", "--config", "c.toml", "--update-threads", n]);
        assert_eq!(parse("2").map(|c| c.update_threads).ok(), Some(Some(2)));
        for bad in ["0", "3", "two"] {
            let e = parse(bad).expect_err(bad).to_string();
            assert!(e.contains("--update-threads"), "{e}");
        }
    }
}
