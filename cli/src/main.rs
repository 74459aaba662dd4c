//! `awet`: demonstrations, evaluation, environment replay and benchmarks.
//!
//! - `awet env replay`: replays an exact state and actions, one JSON line per step.
//! - `awet eval`: the paper's evaluation protocol for a policy.
//! - `awet demos record | check | export | import`: records demonstration files with the
//!   scripted expert, validates one, or converts one to and from a Minari dataset.
//! - `awet status`: a running learner's status over gRPC.
//! - `awet experiment`, `awet report`: resumable plans of training runs into a ledger, and the
//!   ledger as tables and plots.
//! - `awet export`, `awet act`: a trained policy as ONNX or safetensors, and the actions it
//!   takes for given observations (what the exported files are checked against).
//! - `awet bench env`: environment steps per second beside raw `mj_step`.
//!
//! The binary is thin: parse, run, print `{:#}` of any error and exit 64 for bad usage or
//! input, 1 for anything else.

mod args;
mod bench;
mod commands;
mod experiment;
mod export;
mod minari;
mod progress;
mod report;
mod status;

use std::process::ExitCode;

use awet_common::cli::parse_args;

use args::{Cli, Command, DemosCommand, EnvCommand, BenchCommand};

fn main() -> ExitCode {
    let cli: Cli = match parse_args() {
        Ok(cli) => cli,
        Err(code) => return code,
    };
    let result = match cli.command {
        Command::Env { command: EnvCommand::Replay(a) } => commands::replay(a),
        Command::Eval(a) => commands::eval(a),
        Command::Experiment(a) => experiment::run(a),
        Command::Report(a) => report::run(a),
        Command::Demos { command: DemosCommand::Record(a) } => commands::record(a),
        Command::Demos { command: DemosCommand::Check(a) } => commands::check(a),
        Command::Demos { command: DemosCommand::Export(a) } => minari::export_cmd(a),
        Command::Demos { command: DemosCommand::Import(a) } => minari::import_cmd(a),
        Command::Status(a) => status::status(a),
        Command::Export(a) => export::export(a),
        Command::Act(a) => export::act(a),
        Command::Bench { command: BenchCommand::Env(a) } => bench::env(a),
        Command::Bench { command: BenchCommand::Dtw(a) } => bench::dtw(a),
        Command::Bench { command: BenchCommand::Train(a) } => bench::train(a),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(Failure::Usage(e)) => {
            eprintln!("awet: {e:#}");
            ExitCode::from(64)
        }
        Err(Failure::Other(e)) => {
            eprintln!("awet: {e:#}");
            ExitCode::from(1)
        }
    }
}

/// How a command failed: the user's input (64) or something else (1).
#[derive(Debug)]
pub enum Failure {
    Usage(anyhow::Error),
    Other(anyhow::Error),
}

impl<E: Into<anyhow::Error>> From<E> for Failure {
    fn from(e: E) -> Self {
        Failure::Other(e.into())
    }
}

/// Marks an error as the user's input.
pub fn usage(e: impl Into<anyhow::Error>) -> Failure {
    Failure::Usage(e.into())
}
