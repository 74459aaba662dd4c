//! `awet experiment`'s progress: on a terminal, one bar per run in flight (phase, kept
//! episodes, the last evaluation's success, ETA) under the plan's lines; elsewhere plain lines,
//! one per evaluation of each run. Both read what the learner writes into the run directory
//! (`config.toml`, `metrics.jsonl`, `eval.jsonl`), so they work for any learner.

use std::io::{BufRead, Seek};
use std::path::{Path, PathBuf};
use std::time::Instant;

use indicatif::{MultiProgress, ProgressBar, ProgressStyle};

/// Where the plan's lines and the runs' progress go.
#[derive(Debug)]
pub enum Progress {
    Terminal(MultiProgress),
    Plain,
}

impl Progress {
    /// Bars when stdout is a terminal, plain lines otherwise.
    pub fn new() -> Progress {
        use std::io::IsTerminal;
        if std::io::stdout().is_terminal() { Progress::Terminal(MultiProgress::new()) } else { Progress::Plain }
    }

    /// One line of the plan's log (above the bars on a terminal).
    pub fn say(&self, line: &str) {
        match self {
            Progress::Terminal(m) => {
                if m.println(line).is_err() {
                    println!("{line}");
                }
            }
            Progress::Plain => println!("{line}"),
        }
    }

    /// Starts following the run writing into `run_dir`.
    pub fn watch(&self, name: &str, run_dir: &Path) -> Watch {
        let bar = match self {
            Progress::Terminal(m) => {
                let style = ProgressStyle::with_template("{prefix} {msg} [{bar:25}] {pos}/{len} kept, ETA {eta}").unwrap_or_else(|_| ProgressStyle::default_bar());
                let bar = m.add(ProgressBar::new(0).with_style(style).with_prefix(name.to_owned()));
                bar.set_message("starting");
                bar.enable_steady_tick(std::time::Duration::from_secs(1));
                Some(bar)
            }
            Progress::Plain => None,
        };
        Watch { name: name.to_owned(), dir: run_dir.to_owned(), bar, budget: None, kept: 0, metrics_at: 0, evals_seen: 0, start: Instant::now(), kept_at_start: None }
    }
}

/// One run's progress, read from its directory.
#[derive(Debug)]
pub struct Watch {
    name: String,
    dir: PathBuf,
    bar: Option<ProgressBar>,
    budget: Option<u64>,
    kept: u64,
    /// How far `metrics.jsonl` has been read.
    metrics_at: u64,
    evals_seen: usize,
    start: Instant,
    /// Kept episodes when this watch first saw the run online (a resumed run starts there).
    kept_at_start: Option<u64>,
}

impl Watch {
    /// Reads what is new in the run directory; prints a plain line for each new evaluation.
    pub fn poll(&mut self, progress: &Progress) {
        if self.budget.is_none() {
            self.budget = std::fs::read_to_string(self.dir.join("config.toml"))
                .ok()
                .and_then(|t| t.parse::<toml::Table>().ok())
                .and_then(|t| t.get("online")?.get("episodes")?.as_integer())
                .map(|n| n as u64);
            if let (Some(b), Some(bar)) = (self.budget, &self.bar) {
                bar.set_length(b);
            }
        }
        self.read_metrics();
        let online = self.metrics_at > 0;
        if online && self.kept_at_start.is_none() {
            self.kept_at_start = Some(self.kept);
            self.start = Instant::now();
            if let Some(bar) = &self.bar {
                bar.set_position(self.kept);
                bar.reset_eta();
            }
        }
        let evals: Vec<serde_json::Value> = std::fs::read_to_string(self.dir.join("eval.jsonl"))
            .unwrap_or_default()
            .lines()
            .filter_map(|l| serde_json::from_str(l).ok())
            .collect();
        // Fewer lines than seen: the learner started the run over (no checkpoint) or went back
        // to its checkpoint, and rewrote the file; the evaluations from here on are new.
        self.evals_seen = self.evals_seen.min(evals.len());
        let last = evals.last().and_then(|e| e["success_rate"].as_f64());
        let phase = if online { "online" } else { "offline" };
        let eval = last.map_or(String::new(), |r| format!(", last eval {:.0}%", 100.0 * r));
        if let Some(bar) = &self.bar {
            bar.set_position(self.kept);
            bar.set_message(format!("{phase}{eval}"));
        }
        if evals.len() > self.evals_seen {
            self.evals_seen = evals.len();
            if self.bar.is_none() {
                progress.say(&format!("  {}: {phase}, {}/{} kept{eval}{}", self.name, self.kept, self.budget.map_or("?".into(), |b| b.to_string()), self.eta()));
            }
        }
    }

    /// ", ETA …" from the kept episodes' rate since the run was first seen online.
    fn eta(&self) -> String {
        let (Some(budget), Some(k0)) = (self.budget, self.kept_at_start) else { return String::new() };
        let done = self.kept.saturating_sub(k0);
        if done == 0 {
            return String::new();
        }
        let secs = self.start.elapsed().as_secs_f64() / done as f64 * budget.saturating_sub(self.kept) as f64;
        if secs < 120.0 { format!(", ETA {secs:.0} s") } else { format!(", ETA {:.0} min", secs / 60.0) }
    }

    /// The kept episodes so far: the largest `kept_index` in the new lines of `metrics.jsonl`.
    fn read_metrics(&mut self) {
        let Ok(mut f) = std::fs::File::open(self.dir.join("metrics.jsonl")) else { return };
        // Shorter than what was read: the learner rewrote it (a run started over, or resumed
        // at a checkpoint older than the lines read), so it is read again from its start.
        if f.metadata().is_ok_and(|m| m.len() < self.metrics_at) {
            self.metrics_at = 0;
            self.kept = 0;
        }
        if f.seek(std::io::SeekFrom::Start(self.metrics_at)).is_err() {
            return;
        }
        let mut reader = std::io::BufReader::new(f);
        let mut line = String::new();
        while reader.read_line(&mut line).is_ok_and(|n| n > 0) {
            if !line.ends_with('\n') {
                break; // a line being written: read it next time
            }
            self.metrics_at += line.len() as u64;
            if let Some(k) = serde_json::from_str::<serde_json::Value>(&line).ok().and_then(|v| v["kept_index"].as_u64()) {
                self.kept = self.kept.max(k);
            }
            line.clear();
        }
    }

    /// The run is over: its bar goes.
    pub fn finish(self) {
        if let Some(bar) = self.bar {
            bar.finish_and_clear();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn write(path: &Path, lines: &[String]) {
        std::fs::write(path, lines.iter().map(|l| format!("{l}\n")).collect::<String>()).expect("write");
    }

    /// A run directory rewritten under the watch (the learner started the run over, as it does
    /// where an unfinished try has no checkpoint) is followed from its new content: the kept
    /// count is the new file's, and its evaluations count as new.
    #[test]
    fn a_run_started_over_is_followed_from_its_new_files() {
        let dir = tempfile::tempdir().expect("tempdir");
        let (metrics, evals) = (dir.path().join("metrics.jsonl"), dir.path().join("eval.jsonl"));
        let metric = |k: u64| format!("{{\"kept_index\":{k},\"critic_loss\":0.5}}");
        let eval = |k: u64| format!("{{\"episodes_kept\":{k},\"success_rate\":0.6}}");
        write(&metrics, &(1..=120).map(metric).collect::<Vec<_>>());
        write(&evals, &[eval(50), eval(100)]);
        let progress = Progress::Plain;
        let mut watch = progress.watch("run", dir.path());
        watch.poll(&progress);
        assert_eq!((watch.kept, watch.evals_seen), (120, 2));
        write(&metrics, &(1..=7).map(metric).collect::<Vec<_>>());
        write(&evals, &[]);
        watch.poll(&progress);
        assert_eq!((watch.kept, watch.evals_seen), (7, 0));
        write(&metrics, &(1..=60).map(metric).collect::<Vec<_>>());
        write(&evals, &[eval(50)]);
        watch.poll(&progress);
        assert_eq!((watch.kept, watch.evals_seen), (60, 1));
    }
}
