//! `actor --id N --learner URL [--transport shm|grpc] [--episodes N]`: joins a learner, rolls
//! out its policy, ships kept episodes; prints a JSON summary on stdout when the learner
//! finishes. Exit 64 for bad usage, 1 when the learner cannot be reached or rejects it.

use std::process::ExitCode;
use std::time::Duration;

use awet_actor::grpc::{register, spawn_weights, GrpcTransport};
use awet_actor::run::run;
use awet_actor::shm::ShmTransport;
use awet_actor::transport::Transport;
use clap::{Parser, ValueEnum};

#[derive(Debug, Clone, Copy, ValueEnum)]
enum Kind {
    Grpc,
    Shm,
}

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
    /// How rollouts and weights travel: shm (same host, iceoryx2) or grpc.
    #[arg(long, value_enum, default_value = "grpc")]
    transport: Kind,
    /// Stop after this many episodes (kept, discarded or failed); default: until the learner ends.
    #[arg(long)]
    episodes: Option<u64>,
    /// How long to keep retrying an unreachable learner, seconds.
    #[arg(long, default_value_t = 300)]
    patience: u64,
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
    match main_with(&cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("actor {}: {e}", cli.id);
            ExitCode::from(1)
        }
    }
}

fn main_with(cli: &Cli) -> Result<(), String> {
    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(1).enable_all().build().map_err(|e| e.to_string())?;
    let patience = Duration::from_secs(cli.patience);
    let name = match cli.transport {
        Kind::Grpc => "grpc",
        Kind::Shm => "shm",
    };
    let (_, reply) = rt.block_on(register(&cli.learner, cli.id, name, patience))?;
    eprintln!("actor {}: registered with {} ({}, {} transport, policy v{})", cli.id, cli.learner, reply.task, name, reply.policy_version);
    let mut transport: Box<dyn Transport> = match cli.transport {
        Kind::Grpc => {
            let feed = spawn_weights(rt.handle(), cli.learner.clone(), cli.id, reply.obs_dim as usize, reply.act_dim as usize, patience);
            Box::new(GrpcTransport::new(rt.handle().clone(), &cli.learner, cli.id, feed, patience))
        }
        Kind::Shm => Box::new(ShmTransport::open(&reply)?),
    };
    let id = cli.id;
    let summary = run(cli.id, name, &reply, transport.as_mut(), cli.episodes, &mut |line| eprintln!("actor {id}: {line}"))?;
    println!("{}", serde_json::to_string(&summary).unwrap_or_default());
    Ok(())
}
