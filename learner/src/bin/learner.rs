//! `learner --config FILE [--run-dir DIR] [--set key=value]...`: the single-process trainer
//! (config `[actors] local = 1`). Thin: parse, load and validate the config, run, map the error
//! to an exit code (64 for bad usage or config).

use std::path::PathBuf;
use std::process::ExitCode;

use awet_learner::config::Config;
use awet_learner::trainer;
use clap::Parser;

/// Train AWET (or plain TD3) on one task, the environment in process.
#[derive(Debug, Parser)]
#[command(name = "learner", version)]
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
}

fn main() -> ExitCode {
    let cli = match Cli::try_parse() {
        Ok(c) => c,
        Err(e) => {
            let code = if e.use_stderr() { 64 } else { 0 };
            let _ = e.print();
            return ExitCode::from(code);
        }
    };
    let cfg = match Config::load(&cli.config, &cli.overrides) {
        Ok(c) => c,
        Err(e) => {
            eprintln!("learner: {e}");
            return ExitCode::from(64);
        }
    };
    let run_dir = cli.run_dir.unwrap_or_else(|| PathBuf::from(format!("runs/{}-seed{}", cfg.task, cfg.seed)));
    match trainer::run(&cfg, &run_dir, &mut |line| eprintln!("learner: {line}")) {
        Ok(_) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("learner: {e}");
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
}
