//! The run directory both learners write: `config.toml`, `metrics.jsonl`, `eval.jsonl`,
//! `policy.npz` (with `policy.onnx` beside it), `report.json` and `curves.svg`.

use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};
use std::time::Instant;

use awet_common::eval::EvalReport;
use awet_common::mlp::MlpPolicy;
use awet_common::tasks::EnvSpec;
use serde::Serialize;

use crate::config::Config;
use crate::error::TrainError;
use crate::report::Report;

/// The files a run writes into its directory; one of them there means the directory holds a run.
pub const RUN_FILES: [&str; 8] =
    ["config.toml", "metrics.jsonl", "eval.jsonl", "policy.npz", "policy.onnx", "report.json", "curves.svg", "status.json"];

/// One line of `eval.jsonl`.
#[derive(Debug, Serialize)]
struct EvalLine<'a> {
    episodes_kept: usize,
    updates: u64,
    wall_seconds: f64,
    #[serde(flatten)]
    report: &'a EvalReport,
}

/// Where a run stands in its files, for a checkpoint.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, serde::Deserialize)]
pub struct Position {
    pub metrics_bytes: u64,
    pub eval_bytes: u64,
    pub wall_seconds: f64,
    pub first_at_95: Option<usize>,
    /// The best evaluation so far: success rate and kept episodes (the first, on ties).
    #[serde(default)]
    pub best: Option<(f64, usize)>,
}

/// An open run directory; `start` is when the run began (its wall clock).
#[derive(Debug)]
pub struct RunDir {
    path: PathBuf,
    start: Instant,
    metrics: BufWriter<File>,
    evals: BufWriter<File>,
    /// Kept episodes at the first evaluation with at least 95% success.
    first_at_95: Option<usize>,
    /// The best evaluation: success rate and kept episodes (the first, on ties).
    best: Option<(f64, usize)>,
}

/// Holds `RUN_DIR/lock` for as long as it lives: one learner per run directory.
#[derive(Debug)]
pub struct Lock(#[allow(dead_code)] File);

/// Takes the run directory's lock (making the directory), or says which learner holds it.
pub fn lock(path: &Path) -> Result<Lock, TrainError> {
    let io = io_error(path);
    std::fs::create_dir_all(path).map_err(&io)?;
    let f = std::fs::OpenOptions::new().create(true).truncate(false).write(true).open(path.join("lock")).map_err(&io)?;
    match f.try_lock() {
        Ok(()) => {
            let _ = f.set_len(0);
            let _ = writeln!(&f, "{}", std::process::id());
            Ok(Lock(f))
        }
        Err(std::fs::TryLockError::WouldBlock) => {
            let pid = std::fs::read_to_string(path.join("lock")).unwrap_or_default();
            Err(TrainError::RunDirBusy { path: path.to_owned(), pid: pid.trim().to_owned() })
        }
        Err(std::fs::TryLockError::Error(e)) => Err(io(e)),
    }
}

/// The newest valid checkpoint of the run in `path`, to resume it (a torn or invalid newer one
/// is logged and skipped). A run there that stopped before its first checkpoint is removed, to
/// start over; a finished run is refused.
pub fn to_resume(path: &Path) -> Result<Option<(PathBuf, crate::checkpoint::Checkpoint)>, TrainError> {
    let report = std::fs::read_to_string(path.join("report.json")).ok().and_then(|t| serde_json::from_str::<serde_json::Value>(&t).ok());
    if report.is_some_and(|r| r["status"] == "done") {
        return Err(TrainError::Resume(format!("{} holds a finished run (report.json)", path.display())));
    }
    let (found, skipped) = crate::checkpoint::newest(&crate::checkpoint::folder(path));
    for e in &skipped {
        tracing::warn!("skipped: {e}");
    }
    if found.is_none() && (!skipped.is_empty() || RunDir::holds_run(path).is_some()) {
        tracing::warn!("{}: no valid checkpoint, the run starts over", path.display());
        RunDir::clear(path)?;
    }
    Ok(found)
}

impl RunDir {
    /// Creates the directory, writes the config used and opens the two JSON-lines files. A
    /// directory that already holds a run (any of [`RUN_FILES`]) is refused, never overwritten.
    pub fn create(cfg: &Config, path: &Path, start: Instant) -> Result<RunDir, TrainError> {
        let io = io_error(path);
        if let Some(file) = RunDir::holds_run(path) {
            return Err(TrainError::RunDirTaken { path: path.to_owned(), file });
        }
        std::fs::create_dir_all(path).map_err(&io)?;
        std::fs::write(path.join("config.toml"), toml::to_string_pretty(cfg).unwrap_or_default()).map_err(&io)?;
        let metrics = BufWriter::new(File::create(path.join("metrics.jsonl")).map_err(&io)?);
        let evals = BufWriter::new(File::create(path.join("eval.jsonl")).map_err(&io)?);
        Ok(RunDir { path: path.to_owned(), start, metrics, evals, first_at_95: None, best: None })
    }

    /// The first of [`RUN_FILES`] (or the checkpoints) that `path` holds: it holds a run.
    pub fn holds_run(path: &Path) -> Option<&'static str> {
        RUN_FILES.into_iter().chain(["checkpoints"]).find(|f| path.join(f).exists())
    }

    /// Removes what a run wrote into `path` (to start it over).
    pub fn clear(path: &Path) -> Result<(), TrainError> {
        for f in RUN_FILES {
            match std::fs::remove_file(path.join(f)) {
                Err(e) if e.kind() != std::io::ErrorKind::NotFound => return Err(io_error(path)(e)),
                _ => {}
            }
        }
        match std::fs::remove_dir_all(crate::checkpoint::folder(path)) {
            Err(e) if e.kind() != std::io::ErrorKind::NotFound => Err(io_error(path)(e)),
            _ => Ok(()),
        }
    }

    /// Reopens the run in `path` where a checkpoint left it: `metrics.jsonl` and `eval.jsonl`
    /// cut back to what they held then (the lines written after it are written again), the
    /// wall clock going on from `at.wall_seconds`, `config.toml` rewritten with `cfg` (which may
    /// differ from the run's in [`crate::config::RESUME_SAFE_FIELDS`]).
    pub fn reopen(cfg: &Config, path: &Path, at: &Position) -> Result<RunDir, TrainError> {
        let io = io_error(path);
        std::fs::write(path.join("config.toml"), toml::to_string_pretty(cfg).unwrap_or_default()).map_err(&io)?;
        let open = |name: &str, len: u64| -> Result<BufWriter<File>, TrainError> {
            let f = std::fs::OpenOptions::new().write(true).open(path.join(name)).map_err(&io)?;
            let have = f.metadata().map_err(&io)?.len();
            if have < len {
                return Err(TrainError::Resume(format!("{} holds {have} bytes, the checkpoint expects at least {len}", path.join(name).display())));
            }
            f.set_len(len).map_err(&io)?;
            let mut f = f;
            std::io::Seek::seek(&mut f, std::io::SeekFrom::End(0)).map_err(&io)?;
            Ok(BufWriter::new(f))
        };
        let metrics = open("metrics.jsonl", at.metrics_bytes)?;
        let evals = open("eval.jsonl", at.eval_bytes)?;
        let _ = std::fs::remove_file(path.join("report.json"));
        let start = Instant::now().checked_sub(std::time::Duration::from_secs_f64(at.wall_seconds)).unwrap_or_else(Instant::now);
        Ok(RunDir { path: path.to_owned(), start, metrics, evals, first_at_95: at.first_at_95, best: at.best })
    }

    /// Flushes both files and says where the run stands in them, for a checkpoint.
    pub fn position(&mut self) -> Result<Position, TrainError> {
        self.flush()?;
        let len = |name: &str| std::fs::metadata(self.path.join(name)).map(|m| m.len()).map_err(io_error(&self.path));
        Ok(Position { metrics_bytes: len("metrics.jsonl")?, eval_bytes: len("eval.jsonl")?, wall_seconds: self.elapsed(), first_at_95: self.first_at_95, best: self.best })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Seconds since the run began.
    pub fn elapsed(&self) -> f64 {
        self.start.elapsed().as_secs_f64()
    }

    /// Appends one line to `metrics.jsonl` (buffered; flushed with each evaluation).
    pub fn metric(&mut self, line: &impl Serialize) -> Result<(), TrainError> {
        let text = serde_json::to_string(line).unwrap_or_default();
        writeln!(self.metrics, "{text}").map_err(io_error(&self.path))
    }

    /// Appends an evaluation to `eval.jsonl` and flushes both files.
    pub fn eval_line(&mut self, episodes_kept: usize, updates: u64, report: &EvalReport) -> Result<(), TrainError> {
        if self.best.is_none_or(|(s, _)| report.success_rate > s) {
            self.best = Some((report.success_rate, episodes_kept));
        }
        let line = EvalLine { episodes_kept, updates, wall_seconds: self.elapsed(), report };
        let text = serde_json::to_string(&line).unwrap_or_default();
        let io = io_error(&self.path);
        writeln!(self.evals, "{text}").map_err(&io)?;
        self.evals.flush().map_err(&io)?;
        self.metrics.flush().map_err(&io)
    }

    /// An evaluation of the learning curve: written, and counted for `first_episode_at_95`.
    pub fn eval(&mut self, episodes_kept: usize, updates: u64, report: &EvalReport) -> Result<(), TrainError> {
        if self.first_at_95.is_none() && report.success_rate >= 0.95 {
            self.first_at_95 = Some(episodes_kept);
        }
        self.eval_line(episodes_kept, updates, report)
    }

    /// Flushes `metrics.jsonl` and `eval.jsonl` (a run stopped on request ends with this).
    pub fn flush(&mut self) -> Result<(), TrainError> {
        let io = io_error(&self.path);
        self.evals.flush().map_err(&io)?;
        self.metrics.flush().map_err(&io)
    }

    /// Saves the final policy as `policy.npz`, and as `policy.onnx` (observation → action in
    /// the task's units, [`awet_common::export`]).
    pub fn save_policy(&self, policy: &MlpPolicy, spec: &EnvSpec) -> Result<(), TrainError> {
        policy.save(&self.path.join("policy.npz")).map_err(io_error(&self.path))?;
        let onnx = awet_common::export::onnx(policy, spec).map_err(|e| io_error(&self.path)(std::io::Error::other(e)))?;
        std::fs::write(self.path.join("policy.onnx"), onnx).map_err(io_error(&self.path))
    }

    /// Draws `curves.svg` (success and return against kept episodes) from `eval.jsonl`.
    fn write_curves(&mut self, report: &Report) -> Result<(), TrainError> {
        self.evals.flush().map_err(io_error(&self.path))?;
        let evals = std::fs::read_to_string(self.path.join("eval.jsonl")).map_err(io_error(&self.path))?;
        let title = format!("{} seed {} ({})", report.task, report.seed, if report.awet { "AWET" } else { "base" });
        match awet_common::plot::run_curves(&evals, &title) {
            Some(svg) => std::fs::write(self.path.join("curves.svg"), svg).map_err(io_error(&self.path)),
            None => Ok(()),
        }
    }

    /// Completes `report` with the wall time and the first episode at 95%, and writes it as
    /// `report.json`.
    pub fn finish(&mut self, report: Report) -> Result<Report, TrainError> {
        self.metrics.flush().map_err(io_error(&self.path))?;
        let (best_success_rate, best_at_episode) = self.best.map_or((None, None), |(s, e)| (Some(s), Some(e)));
        let report = Report { wall_seconds: self.elapsed(), first_episode_at_95: self.first_at_95, best_success_rate, best_at_episode, ..report };
        std::fs::write(self.path.join("report.json"), serde_json::to_string_pretty(&report).unwrap_or_default()).map_err(io_error(&self.path))?;
        self.write_curves(&report)?;
        Ok(report)
    }
}

/// An I/O error in the run directory at `path`.
pub fn io_error(path: &Path) -> impl Fn(std::io::Error) -> TrainError + '_ {
    move |source| TrainError::RunDir { path: path.to_owned(), source }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A directory that holds a run is refused and left as it was; an empty one is used.
    #[test]
    fn a_run_directory_that_holds_a_run_is_not_overwritten() {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../deploy/configs/pendulum.toml");
        let cfg = Config::load(&path, &[]).expect("config");
        let dir = tempfile::tempdir().expect("tempdir");
        let run = dir.path().join("run");
        std::fs::create_dir_all(&run).expect("mkdir");
        assert!(RunDir::create(&cfg, &run, Instant::now()).is_ok(), "an empty directory is used");
        std::fs::write(run.join("metrics.jsonl"), "{\"episode\": 1}\n").expect("write");
        let e = RunDir::create(&cfg, &run, Instant::now()).expect_err("a run is there").to_string();
        assert!(e.contains("holds a run already") && e.contains("--run-dir") && e.contains(&run.display().to_string()), "{e}");
        assert_eq!(std::fs::read_to_string(run.join("metrics.jsonl")).expect("read"), "{\"episode\": 1}\n", "the old run was touched");
    }
}
