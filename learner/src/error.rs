//! Why a run (of either learner) could not go on.

use std::path::PathBuf;

use awet_common::demos;

/// Why a run could not go on.
#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    #[error("run directory {}: {source}", path.display())]
    RunDir { path: PathBuf, source: std::io::Error },
    #[error("run directory {} holds a run already ({file} is there): it is not overwritten; continue it with --resume, give another --run-dir, or remove it to start over", path.display())]
    RunDirTaken { path: PathBuf, file: &'static str },
    #[error(transparent)]
    Demos(#[from] demos::DemoError),
    #[error("recording the missing demonstrations: {0}")]
    Record(#[from] demos::RecordError),
    #[error(transparent)]
    Env(#[from] awet_common::tasks::EnvError),
    #[error("cannot serve on {0}: {1}")]
    Listen(String, String),
    #[error("cannot start a thread: {0}")]
    Thread(std::io::Error),
    #[error("demo file has {have} episodes, demos.count asks for {want}")]
    TooFewDemos { have: usize, want: usize },
    #[error("run directory {} is in use by another learner (process {pid}, by its lock file)", path.display())]
    RunDirBusy { path: PathBuf, pid: String },
    #[error("cannot resume: {0}")]
    Resume(String),
    #[error("cannot resume: the config differs from the checkpoint's in {}; only {} may change", .0.join(", "), crate::config::RESUME_SAFE_FIELDS.join(", "))]
    ConfigChanged(Vec<String>),
    #[error(transparent)]
    Checkpoint(#[from] crate::checkpoint::CheckpointError),
    /// A requested stop (SIGINT, SIGTERM): what the run had is written, without the final
    /// evaluation. Not a failure: the binary exits 0.
    #[error("stopped on request after {kept} kept episodes (policy written, no final evaluation)")]
    Stopped { kept: u64 },
}
