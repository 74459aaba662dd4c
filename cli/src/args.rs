//! The command line, with clap's derive API.

use std::path::PathBuf;

use awet_common::tasks::TaskName;
use clap::{Args, Parser, Subcommand};

#[derive(Debug, Parser)]
#[command(name = "awet", version, about = "AWET: demonstrations, evaluation, replay and benchmarks")]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Debug, Subcommand)]
pub enum Command {
    /// Work with a task's simulation directly.
    Env {
        #[command(subcommand)]
        command: EnvCommand,
    },
    /// Evaluate a policy with the paper's protocol (deterministic, 100-step episodes, success =
    /// mean distance over the last 10 steps within the task's threshold).
    Eval(EvalArgs),
    /// Record or check demonstration files.
    Demos {
        #[command(subcommand)]
        command: DemosCommand,
    },
    /// What a running learner is doing (phase, episodes, updates, actors, lag).
    Status(StatusArgs),
    /// Run a plan of training runs (resumable: finished runs are in the ledger and skipped).
    Experiment(ExperimentArgs),
    /// The ledger as tables (success per setting beside the paper's, Wilcoxon tests, training
    /// time) and learning-curve plots, written into the results page between its markers.
    Report(ReportArgs),
    /// Write a trained policy for use elsewhere: ONNX (onnxruntime) or safetensors (named as
    /// a Stable-Baselines3 actor's state dict). Both give the action in the task's units.
    Export(ExportArgs),
    /// The actions a policy takes, in the task's units, for given observations: what `awet
    /// eval` would send the task (reads a float64 .npy [n, obs_dim], writes one [n, act_dim]).
    Act(ActArgs),
    /// Benchmarks (figures for the docs; nothing here is a test).
    Bench {
        #[command(subcommand)]
        command: BenchCommand,
    },
}

#[derive(Debug, Subcommand)]
pub enum EnvCommand {
    /// Put the task in an exact state, apply actions, print one JSON line per step:
    /// {"obs": [...], "reward": r, "distance": d}.
    Replay(ReplayArgs),
}

#[derive(Debug, Args)]
pub struct ReplayArgs {
    /// Task: pendulum, reacher, pusher or fetch_reach.
    #[arg(long)]
    pub task: TaskName,
    /// JSON state: {"theta", "theta_dot"} for pendulum; {"qpos", "qvel"} for MuJoCo tasks, plus
    /// "goal", "mocap_pos", "mocap_quat" for fetch_reach.
    #[arg(long)]
    pub state: PathBuf,
    /// JSON array of actions, each an array in the task's own units (as Gymnasium takes them).
    #[arg(long)]
    pub actions: PathBuf,
}

#[derive(Debug, Args)]
pub struct EvalArgs {
    /// Task: pendulum, reacher, pusher or fetch_reach.
    #[arg(long)]
    pub task: TaskName,
    /// Policy: `expert` (the scripted expert), `random` (uniform random actions) or a policy
    /// file written by the learner (`RUN_DIR/policy.npz`).
    #[arg(long, default_value = "expert")]
    pub policy: String,
    /// Number of test episodes.
    #[arg(long, default_value_t = 100, value_parser = clap::value_parser!(u64).range(1..))]
    pub episodes: u64,
    /// Base seed of the evaluation episodes.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Print one JSON object instead of a table.
    #[arg(long)]
    pub json: bool,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum ExportFormat {
    Onnx,
    Safetensors,
}

#[derive(Debug, Args)]
pub struct ExportArgs {
    /// The policy file the learner wrote (`RUN_DIR/policy.npz`).
    #[arg(long)]
    pub policy: PathBuf,
    /// onnx or safetensors.
    #[arg(long, value_enum)]
    pub format: ExportFormat,
    /// The file to write.
    #[arg(long)]
    pub out: PathBuf,
    /// The task (its action bounds are built in); default: `task` of the run's `config.toml`
    /// beside the policy file.
    #[arg(long)]
    pub task: Option<TaskName>,
}

#[derive(Debug, Args)]
pub struct ActArgs {
    /// The policy file the learner wrote (`RUN_DIR/policy.npz`).
    #[arg(long)]
    pub policy: PathBuf,
    /// The task; default: `task` of the run's `config.toml` beside the policy file.
    #[arg(long)]
    pub task: Option<TaskName>,
    /// Observations: a float64 .npy of shape [n, obs_dim].
    #[arg(long)]
    pub obs: PathBuf,
    /// Where the actions go: a float64 .npy of shape [n, act_dim].
    #[arg(long)]
    pub out: PathBuf,
}

#[derive(Debug, Subcommand)]
pub enum DemosCommand {
    /// Record successful 50-step demonstrations with the scripted expert.
    Record(RecordArgs),
    /// Validate a demonstration file and print what it holds.
    Check(CheckArgs),
    /// Write a demonstration file as a Minari dataset (Minari 0.5's arrow storage, which
    /// `minari.load_dataset` reads with MINARI_DATASETS_PATH=OUT).
    Export(DemosExportArgs),
    /// Read a Minari dataset (arrow storage, float32 or float64) into a demonstration file,
    /// checking it against the task's spaces.
    Import(DemosImportArgs),
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum DemosFormat {
    Minari,
}

#[derive(Debug, Args)]
pub struct DemosExportArgs {
    /// The demonstration file (.npz, as `awet demos record` writes).
    #[arg(long)]
    pub demos: PathBuf,
    /// minari (the only one for now).
    #[arg(long, value_enum)]
    pub format: DemosFormat,
    /// The datasets root (what MINARI_DATASETS_PATH names); the dataset goes under it.
    #[arg(long)]
    pub out: PathBuf,
    /// The dataset's id (NAMESPACE/NAME-vN); default awet/TASK/expert-v0.
    #[arg(long)]
    pub dataset_id: Option<String>,
}

#[derive(Debug, Args)]
pub struct DemosImportArgs {
    /// The dataset's folder (holding data/) or its data/ folder.
    #[arg(long)]
    pub minari: PathBuf,
    /// Task: pendulum, reacher, pusher or fetch_reach.
    #[arg(long)]
    pub task: TaskName,
    /// The demonstration file to write (.npz); an existing file is not overwritten.
    #[arg(long)]
    pub out: PathBuf,
}

#[derive(Debug, Args)]
pub struct RecordArgs {
    /// Task: pendulum, reacher, pusher or fetch_reach.
    #[arg(long)]
    pub task: TaskName,
    /// Number of successful episodes to keep.
    #[arg(long, default_value_t = 100, value_parser = clap::value_parser!(u64).range(1..=100_000))]
    pub episodes: u64,
    /// Output file (.npz).
    #[arg(long)]
    pub out: PathBuf,
    /// Base seed of the attempted episodes.
    #[arg(long, default_value_t = awet_common::demos::DEFAULT_RECORD_SEED)]
    pub seed: u64,
    /// Standard deviation of Gaussian noise added to the expert's executed actions (normalized
    /// scale, ≥ 0); --labels says which action is stored. 0 records the expert unperturbed.
    #[arg(long, default_value_t = 0.0, value_parser = noise_sigma)]
    pub noise: f64,
    /// With --noise, the action stored for each step: executed (the noisy one the task received)
    /// or clean (the expert's own on that state, DART's labels).
    #[arg(long, value_enum, default_value_t = awet_common::demos::Labels::Executed)]
    pub labels: awet_common::demos::Labels,
}

fn noise_sigma(s: &str) -> Result<f64, String> {
    let v = s.parse::<f64>().map_err(|e| format!("`{s}`: {e}"))?;
    awet_common::demos::check_noise(v).map(|()| v)
}

#[derive(Debug, Args)]
pub struct CheckArgs {
    /// The demonstration file.
    pub file: PathBuf,
    /// Fail unless the file is for this task.
    #[arg(long)]
    pub task: Option<TaskName>,
}

#[derive(Debug, Subcommand)]
pub enum BenchCommand {
    /// Environment steps per second per task under random actions, beside raw mj_step.
    Env(BenchEnvArgs),
    /// Time of one half-episode ET check: a 26-observation rollout against 100 expert prefixes
    /// of 25 observations, per task, from its demo file (demos/TASK.npz).
    Dtw(BenchDtwArgs),
    /// One real single-process run (the learner beside this binary, the task's default config)
    /// and where its time went, beside Stable-Baselines3's TD3 `learn()` on Gymnasium's
    /// environment with the same networks, batch and updates per step.
    Train(BenchTrainArgs),
}

#[derive(Debug, Args)]
pub struct BenchTrainArgs {
    #[arg(long, default_value = "reacher")]
    pub task: TaskName,
    /// Kept episodes of our run.
    #[arg(long, default_value_t = 500)]
    pub episodes: usize,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Threads of our update and of PyTorch.
    #[arg(long, default_value_t = 2)]
    pub threads: usize,
    /// The config (default: deploy/configs/TASK.toml).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Config overrides for our run, as the learner's `--set` takes them (repeatable), e.g.
    /// `--set network.update='"burn"'`.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub overrides: Vec<String>,
    /// Environment steps of the Stable-Baselines3 run (default: as many as ours took).
    #[arg(long)]
    pub sb3_steps: Option<usize>,
    /// The Python with Stable-Baselines3 and MuJoCo (default: .venv-bench/bin/python, made by
    /// deploy/bench-venv.sh).
    #[arg(long)]
    pub sb3_python: Option<PathBuf>,
    /// Our run only.
    #[arg(long)]
    pub no_sb3: bool,
    /// Print one JSON object instead of tables.
    #[arg(long)]
    pub json: bool,
}

#[derive(Debug, Args)]
pub struct BenchDtwArgs {
    /// Checks to time per task.
    #[arg(long, default_value_t = 200)]
    pub checks: usize,
}

#[derive(Debug, Args)]
pub struct BenchEnvArgs {
    /// Environment steps per task.
    #[arg(long, default_value_t = 20_000)]
    pub steps: usize,
    /// Print JSON lines instead of a table.
    #[arg(long)]
    pub json: bool,
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The clap definition is consistent (no conflicting flags or names).
    #[test]
    fn cli_definition_is_valid() {
        use clap::CommandFactory;
        Cli::command().debug_assert();
    }
}

#[derive(Debug, Args)]
pub struct StatusArgs {
    /// The learner's gRPC URL.
    #[arg(long, default_value = "http://127.0.0.1:50051")]
    pub learner: String,
    /// A file whose first line is the learner's bearer token (default: the AWET_TOKEN variable).
    #[arg(long)]
    pub token_file: Option<std::path::PathBuf>,
    /// The CA (PEM) that signed an https:// learner's certificate.
    #[arg(long)]
    pub tls_ca: Option<std::path::PathBuf>,
    /// A client certificate (PEM), for a learner that requires one (mTLS; with --tls-key).
    #[arg(long, requires = "tls_key")]
    pub tls_cert: Option<std::path::PathBuf>,
    /// The private key of --tls-cert (PEM).
    #[arg(long, requires = "tls_cert")]
    pub tls_key: Option<std::path::PathBuf>,
    /// Print one JSON object instead of a table.
    #[arg(long)]
    pub json: bool,
}

#[derive(Debug, Args)]
pub struct ReportArgs {
    /// The ledger written by `awet experiment`.
    #[arg(long, default_value = "results/ledger.jsonl")]
    pub ledger: PathBuf,
    /// The results page whose generated block is replaced (appended if it has none).
    #[arg(long, default_value = "docs/RESULTS.md")]
    pub results: PathBuf,
    /// Where the learning-curve SVGs go (one per task).
    #[arg(long, default_value = "docs/plots")]
    pub plots: PathBuf,
    /// The plan whose settings fill Table I's cells with their tuning overrides (DDPGfD's and
    /// AWAC's in their reference form); where the default file is missing, only settings
    /// without other overrides do.
    #[arg(long, default_value = crate::report::TABLE_PLAN)]
    pub table_plan: PathBuf,
    /// Print the Markdown instead of writing the page and the plots.
    #[arg(long)]
    pub print: bool,
}

#[derive(Debug, Args)]
pub struct ExperimentArgs {
    /// The plan (TOML: [[setting]] tables with name, config, set, seeds, grid).
    #[arg(long)]
    pub plan: PathBuf,
    /// Runs at a time.
    #[arg(long, default_value_t = 1)]
    pub jobs: usize,
    /// The ledger: one JSON line per finished run.
    #[arg(long, default_value = "results/ledger.jsonl")]
    pub ledger: PathBuf,
    /// Where run directories go (one per run, named by its config hash).
    #[arg(long, default_value = "results/runs")]
    pub runs_dir: PathBuf,
    /// List what would run, run nothing.
    #[arg(long)]
    pub dry_run: bool,
    /// Only the runs whose name (SETTING[/GRID POINT]/seedS) holds this as whole parts between
    /// slashes: a setting, a grid point, a seed (seed3) or a full name; repeat for more.
    #[arg(long, value_name = "PATTERN")]
    pub only: Vec<String>,
}
