//! `actor --id N --learner URL [--token-file F] [--tls-ca CA] [--transport shm|grpc] [--episodes N]`: joins a learner, rolls
//! out its policy, ships kept episodes; prints a JSON summary on stdout when the learner
//! finishes (or SIGINT/SIGTERM stops it). Exit 64 for bad usage, 1 when the learner cannot be
//! reached or rejects it.

use std::process::ExitCode;
use std::time::Duration;

use awet_actor::run::{join, Kind};
use awet_common::cli::{init_logs, parse_args, LogFormat};
use awet_common::shutdown::Shutdown;
use clap::Parser;

/// An AWET actor process.
#[derive(Debug, Parser)]
#[command(name = "actor", version)]
struct Cli {
    /// This actor's id, unique within the run.
    #[arg(long)]
    id: u32,
    /// The learner's gRPC URL, e.g. http://127.0.0.1:50051.
    #[arg(long)]
    learner: String,
    /// A file whose first line is the learner's bearer token (default: the AWET_TOKEN
    /// variable; neither: no token).
    #[arg(long)]
    token_file: Option<std::path::PathBuf>,
    /// The CA (PEM) that signed an https:// learner's certificate.
    #[arg(long)]
    tls_ca: Option<std::path::PathBuf>,
    /// This actor's certificate (PEM), for a learner that requires one (mTLS; with --tls-key).
    #[arg(long, requires = "tls_key")]
    tls_cert: Option<std::path::PathBuf>,
    /// The private key of --tls-cert (PEM).
    #[arg(long, requires = "tls_cert")]
    tls_key: Option<std::path::PathBuf>,
    /// How rollouts and weights travel: shm (same host, iceoryx2) or grpc.
    #[arg(long, value_enum, default_value = "grpc")]
    transport: Kind,
    /// Stop after this many episodes (kept, discarded or failed); default: until the learner ends.
    #[arg(long)]
    episodes: Option<u64>,
    /// How long to keep retrying an unreachable learner, seconds.
    #[arg(long, default_value_t = 300)]
    patience: u64,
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
    let id = cli.id;
    // SIGINT or SIGTERM: stop after the current episode, say goodbye, print the summary, exit 0;
    // a second one ends the process at once.
    let shutdown = match Shutdown::on_signals(|signal| tracing::warn!("{signal}: stopping")) {
        Ok(s) => s,
        Err(e) => {
            tracing::error!("cannot install the signal handlers: {e}");
            return ExitCode::from(1);
        }
    };
    let tls = awet_proto::tls::ClientFiles { ca: cli.tls_ca.clone(), cert: cli.tls_cert.clone(), key: cli.tls_key.clone() };
    let learner = match awet_actor::grpc::LearnerAddr::from_flags(&cli.learner, cli.token_file.as_deref(), &tls) {
        Ok(a) => a,
        Err(e) => {
            eprintln!("actor: {e}");
            return ExitCode::from(64);
        }
    };
    let result = join(&learner, id, cli.transport, cli.episodes, Duration::from_secs(cli.patience), &shutdown);
    match result {
        Ok(summary) => {
            println!("{}", serde_json::to_string(&summary).unwrap_or_default());
            ExitCode::SUCCESS
        }
        Err(e) => {
            tracing::error!("{e}");
            ExitCode::from(1)
        }
    }
}

