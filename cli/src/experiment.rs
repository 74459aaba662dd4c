//! `awet experiment --plan FILE [--jobs N]`: runs every setting of a plan with the `learner`
//! binary and appends one record per finished run to a ledger. Rerunning a plan skips the runs
//! the ledger already holds, so a plan can be stopped and resumed at any time; at most the runs
//! in flight are lost.
//!
//! A plan is TOML; each `[[setting]]` expands to the product of its `grid` values and `seeds`:
//!
//! ```toml
//! [[setting]]
//! name = "pendulum"                          # a label for the ledger
//! config = "deploy/configs/pendulum.toml"
//! set = ["online.episodes=300"]              # overrides every run of it takes
//! seeds = [0, 1, 2]
//! grid = { "awet.enabled" = [true, false] }  # optional: dotted key → values
//! ```
//!
//! A run is identified by the SHA-256 of its resolved config (`learner --print-config`): the
//! same setting from another plan is the same run. Its run directory is `RUNS/<hash>`.
//!
//! SIGINT or SIGTERM stops the plan: each learner in flight is sent SIGTERM (it writes a
//! checkpoint and exits), no further run starts, and running the plan again resumes them. The
//! learners run in process groups of their own, so a terminal's Ctrl-C reaches them once,
//! through `awet`, and the kernel sends each SIGUSR1 (the same clean stop, never escalated to an
//! immediate exit) should `awet` die without stopping it.

use std::collections::{BTreeMap, HashSet, VecDeque};
use std::io::Write;
use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::Mutex;
use std::time::SystemTime;

use anyhow::{anyhow, Context};
use awet_common::shutdown::Shutdown;
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use crate::args::ExperimentArgs;
use crate::progress::Progress;
use crate::{usage, Failure};

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct Plan {
    setting: Vec<Setting>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct Setting {
    name: String,
    config: PathBuf,
    #[serde(default)]
    set: Vec<String>,
    seeds: Vec<u64>,
    #[serde(default)]
    grid: BTreeMap<String, Vec<toml::Value>>,
}

/// One run of a plan.
#[derive(Debug, Clone, PartialEq)]
struct Run {
    name: String,
    config: PathBuf,
    overrides: Vec<String>,
    seed: u64,
}

/// One ledger line: a finished run and its final §7 evaluation.
#[derive(Debug, Serialize, Deserialize)]
pub struct Record {
    pub hash: String,
    pub name: String,
    pub config: String,
    pub overrides: Vec<String>,
    pub seed: u64,
    pub task: String,
    pub preset: String,
    pub awet: bool,
    /// Kept episodes: the budget, or fewer when ET discarded so many that the run used up its
    /// attempts (20 × the budget); `awet report` takes the budget from the run's config.
    pub episodes: u64,
    pub success_rate: f64,
    pub mean_return: f64,
    pub eval_episodes: u64,
    pub wall_seconds: f64,
    pub run_dir: String,
    /// Seconds since the Unix epoch when the run finished.
    pub finished_at: u64,
    pub machine: String,
    /// The commit the learner was built from (its `report.json`); empty in records written
    /// before the learner reported it.
    #[serde(default)]
    pub commit: String,
    /// The run's best evaluation and the kept episodes it came at (from its `eval.jsonl`);
    /// absent in records written before the ledger had them (`awet report` reads the file).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub best_success_rate: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub best_at_episode: Option<u64>,
}

/// The runs of a plan, in order: settings, then grid points, then seeds.
fn expand(plan: &Plan) -> Vec<Run> {
    let mut runs = Vec::new();
    for s in &plan.setting {
        let mut points: Vec<Vec<String>> = vec![Vec::new()];
        for (key, values) in &s.grid {
            points = points.iter().flat_map(|p| values.iter().map(move |v| [p.clone(), vec![format!("{key}={v}")]].concat())).collect();
        }
        for point in &points {
            for &seed in &s.seeds {
                let label = if point.is_empty() { String::new() } else { format!("/{}", point.join(",")) };
                let mut overrides = s.set.clone();
                overrides.extend(point.iter().cloned());
                overrides.push(format!("seed={seed}"));
                runs.push(Run { name: format!("{}{label}/seed{seed}", s.name), config: s.config.clone(), overrides, seed });
            }
        }
    }
    runs
}

/// Whether a run's name holds `pattern` as whole parts between slashes: `seed1` names
/// `s/seed1`, not `s/seed12`; `s/seed1` names that run alone.
fn names(name: &str, pattern: &str) -> bool {
    let parts: Vec<&str> = name.split('/').collect();
    let want: Vec<&str> = pattern.split('/').collect();
    parts.windows(want.len()).any(|w| w == want.as_slice())
}

/// The runs named by `--only`: those whose name holds one of the patterns (all runs when
/// there are none). A pattern that names no run of the plan is refused, since a typo would
/// otherwise run nothing, or quietly less than was meant.
fn select(plan: &Plan, runs: Vec<Run>, only: &[String]) -> Result<Vec<Run>, String> {
    if let Some(p) = only.iter().find(|p| !runs.iter().any(|r| names(&r.name, p))) {
        let settings: Vec<&str> = plan.setting.iter().map(|s| s.name.as_str()).collect();
        return Err(format!("--only {p:?} is in no run's name (SETTING[/GRID POINT]/seedS; its settings: {})", settings.join(", ")));
    }
    Ok(runs.into_iter().filter(|r| only.is_empty() || only.iter().any(|p| names(&r.name, p))).collect())
}

fn load_plan(path: &Path) -> Result<Plan, Failure> {
    let text = std::fs::read_to_string(path).with_context(|| format!("plan {}", path.display())).map_err(usage)?;
    let plan: Plan = toml::from_str(&text).map_err(|e| usage(anyhow!("plan {}: {}", path.display(), e.to_string().trim())))?;
    if let Some(s) = plan.setting.iter().find(|s| s.seeds.is_empty()) {
        return Err(usage(anyhow!("plan {}: setting '{}' has no seeds", path.display(), s.name)));
    }
    if let Some((s, k)) = plan.setting.iter().find_map(|s| s.grid.iter().find(|(_, v)| v.is_empty()).map(|(k, _)| (s, k))) {
        return Err(usage(anyhow!("plan {}: setting '{}': grid key {k} has no values", path.display(), s.name)));
    }
    Ok(plan)
}

/// A plan's runs as `awet report` matches ledger records against them: each run's config path
/// and its overrides (the seed's included), sorted.
pub fn plan_runs(path: &Path) -> Result<Vec<(String, Vec<String>)>, Failure> {
    Ok(expand(&load_plan(path)?).into_iter().map(|r| (r.config.display().to_string(), sorted(&r.overrides))).collect())
}

/// `overrides` in sorted order: the same set written in another order is the same run.
pub fn sorted(overrides: &[String]) -> Vec<String> {
    let mut o = overrides.to_vec();
    o.sort();
    o
}

fn learner_bin() -> PathBuf {
    let exe = std::env::current_exe().unwrap_or_default();
    exe.parent().map(|d| d.join("learner")).unwrap_or_else(|| PathBuf::from("learner"))
}

fn learner_cmd(run: &Run) -> Command {
    let mut cmd = Command::new(learner_bin());
    cmd.arg("--config").arg(&run.config);
    for o in &run.overrides {
        cmd.arg("--set").arg(o);
    }
    cmd
}

/// The commit the learner binary was built from, by its `--version` (`learner 0.1.0 (commit
/// C)`), and a warning when that is not the checkout's clean `HEAD`: a stale build would put
/// another code's results in the ledger.
fn learner_commit() -> Result<(String, Option<String>), Failure> {
    let out = Command::new(learner_bin()).arg("--version").output().with_context(|| format!("starting {}", learner_bin().display()))?;
    let text = String::from_utf8_lossy(&out.stdout);
    let commit = text.split("(commit ").nth(1).and_then(|t| t.split(')').next()).unwrap_or("unknown").to_owned();
    let head = Command::new("git").args(["rev-parse", "--short=12", "HEAD"]).output().ok().filter(|o| o.status.success()).map(|o| String::from_utf8_lossy(&o.stdout).trim().to_owned());
    let warning = match head {
        Some(head) if head != commit => Some(format!("the learner was built from commit {commit}, the checkout is at {head}: rebuild it (cargo build --release) unless that is meant")),
        _ => None,
    };
    Ok((commit, warning))
}

/// The run's identity: SHA-256 (first 16 hex digits) of its resolved config.
fn run_hash(run: &Run) -> Result<String, Failure> {
    let out = learner_cmd(run).arg("--print-config").stderr(Stdio::piped()).output().with_context(|| format!("starting {}", learner_bin().display()))?;
    if !out.status.success() {
        return Err(usage(anyhow!("{}: {}", run.name, String::from_utf8_lossy(&out.stderr).trim())));
    }
    Ok(hash_of(&out.stdout))
}

/// The first 16 hex digits of the SHA-256 of a resolved config's text.
fn hash_of(config: &[u8]) -> String {
    Sha256::digest(config).iter().take(8).map(|b| format!("{b:02x}")).collect()
}

/// The ledger's records (a missing ledger holds none; a line that does not parse, such as a
/// torn last line left by a crash mid-write, is skipped).
pub fn read_ledger(ledger: &Path) -> Result<Vec<Record>, Failure> {
    let text = match std::fs::read_to_string(ledger) {
        Ok(t) => t,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Vec::new()),
        Err(e) => return Err(anyhow!("ledger {}: {e}", ledger.display()).into()),
    };
    Ok(text.lines().filter_map(|l| serde_json::from_str::<Record>(l).ok()).collect())
}

/// The hashes the ledger already holds.
fn finished(ledger: &Path) -> Result<HashSet<String>, Failure> {
    Ok(read_ledger(ledger)?.into_iter().map(|r| r.hash).collect())
}

fn machine() -> String {
    let cpu = std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|t| t.lines().find(|l| l.starts_with("model name")).and_then(|l| l.split(':').nth(1)).map(|s| s.trim().to_owned()))
        .unwrap_or_else(|| "unknown CPU".into());
    let cores = std::thread::available_parallelism().map_or(0, |n| n.get());
    format!("{cpu}, {cores} cores")
}

/// Runs one learner into `run_dir`; its log goes to `run_dir/learner.log`.
fn execute(run: &Run, hash: &str, run_dir: &Path, update_threads: usize, progress: &Progress, shutdown: &Shutdown) -> anyhow::Result<Record> {
    // Not in the ledger, so what its directory holds is an unfinished try of this same run (the
    // plan was stopped): the learner resumes it from its newest checkpoint (or starts it over
    // where it has none). A try that finished but missed its ledger line is read as it is.
    // (A report without a status is an older learner's, written only when a run was done.)
    let status = |d: &Path| std::fs::read_to_string(d.join("report.json")).ok().and_then(|t| serde_json::from_str::<serde_json::Value>(&t).ok()).map(|r| r["status"].as_str().unwrap_or("done").to_owned());
    let resume = run_dir.exists();
    if status(run_dir).as_deref() != Some("done") {
        // The config files are read again when the learner starts: one edited since the plan
        // began would train another config under this run's hash.
        if !resume && run_hash(run).map_err(|e| match e {
            Failure::Usage(e) | Failure::Other(e) => e,
        })? != hash {
            return Err(anyhow!("its config resolves differently than when the plan started (a config file was edited meanwhile); run the plan again"));
        }
        if resume {
            progress.say(&format!("resume {hash} {}: its directory holds an unfinished try", run.name));
        }
        std::fs::create_dir_all(run_dir).with_context(|| format!("run directory {}", run_dir.display()))?;
        let log = std::fs::OpenOptions::new().create(true).append(true).open(run_dir.join("learner.log")).context("learner.log")?;
        let mut cmd = learner_cmd(run);
        cmd.arg("--run-dir").arg(run_dir).arg("--update-threads").arg(update_threads.to_string());
        if resume {
            cmd.arg("--resume");
        }
        orphan_stops(cmd.process_group(0));
        let mut child = cmd.stdout(Stdio::null()).stderr(log).spawn().context("starting the learner")?;
        let mut watch = progress.watch(&run.name, run_dir);
        let mut stopping = false;
        let exit = loop {
            if let Some(exit) = child.try_wait().context("waiting for the learner")? {
                break exit;
            }
            if shutdown.is_triggered() && !stopping {
                terminate(&child);
                stopping = true;
            }
            watch.poll(progress);
            std::thread::sleep(std::time::Duration::from_secs(1));
        };
        watch.poll(progress);
        watch.finish();
        if !exit.success() {
            return Err(anyhow!("the learner failed ({exit}); see {}", run_dir.join("learner.log").display()));
        }
        if status(run_dir).as_deref() == Some("interrupted") {
            return Err(anyhow!("the learner was stopped; run the plan again to resume it"));
        }
    }
    // The config the learner ran, as it wrote it, must be this run's.
    let ran = std::fs::read(run_dir.join("config.toml")).context("config.toml")?;
    if hash_of(&ran) != hash {
        let aside = run_dir.with_extension(format!("other-config-{}", hash_of(&ran)));
        std::fs::rename(run_dir, &aside).with_context(|| format!("moving {} aside", run_dir.display()))?;
        return Err(anyhow!("the learner ran another config than the plan's (a config file was edited while it ran): moved to {}; run the plan again", aside.display()));
    }
    let text = std::fs::read_to_string(run_dir.join("report.json")).context("report.json")?;
    let r: serde_json::Value = serde_json::from_str(&text).context("report.json")?;
    let f = |k: &str| r[k].as_f64().ok_or_else(|| anyhow!("report.json has no {k}"));
    let best = crate::report::best(&run_dir.display().to_string());
    Ok(Record {
        hash: hash.to_owned(),
        name: run.name.clone(),
        config: run.config.display().to_string(),
        overrides: run.overrides.clone(),
        seed: run.seed,
        task: r["task"].as_str().unwrap_or_default().to_owned(),
        preset: r["preset"].as_str().unwrap_or_default().to_owned(),
        awet: r["awet"].as_bool().unwrap_or_default(),
        episodes: f("episodes")? as u64,
        success_rate: f("success_rate")?,
        mean_return: f("mean_return")?,
        eval_episodes: f("eval_episodes")? as u64,
        wall_seconds: f("wall_seconds")?,
        run_dir: run_dir.display().to_string(),
        finished_at: SystemTime::now().duration_since(SystemTime::UNIX_EPOCH).map_or(0, |d| d.as_secs()),
        machine: machine(),
        commit: r["commit"].as_str().unwrap_or_default().to_owned(),
        best_success_rate: best.map(|b| b.1 / 100.0),
        best_at_episode: best.map(|b| b.0),
    })
}

/// Has the kernel send the learner SIGUSR1 should the thread that starts it (and so `awet`) die
/// first, by SIGKILL or a crash: it then stops as on a requested stop. (The kernel sends it once
/// per thread of `awet` that the learner is handed on to as it dies, so not SIGTERM: a second
/// SIGTERM would end the learner without its checkpoint.)
fn orphan_stops(cmd: &mut Command) {
    let parent = std::process::id();
    // SAFETY: between fork and exec the closure calls only async-signal-safe functions (prctl,
    // getppid, raise) and allocates nothing.
    unsafe {
        cmd.pre_exec(move || {
            if libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGUSR1) != 0 {
                return Err(std::io::Error::last_os_error());
            }
            // `awet` died before the prctl: no signal will come.
            if libc::getppid() as u32 != parent {
                libc::raise(libc::SIGUSR1);
            }
            Ok(())
        });
    }
}

/// Sends the learner SIGTERM: it writes a checkpoint and `report.json` (`"interrupted"`) and exits.
fn terminate(child: &Child) {
    // SAFETY: kill(2) on our own child's pid, which it keeps until we reap it.
    unsafe {
        libc::kill(child.id() as libc::pid_t, libc::SIGTERM);
    }
}

/// Appends one line and syncs it, so a finished run survives a crash right after. The line goes
/// out in one `write` on an append-mode file, so plans run at once never interleave their lines.
fn append(ledger: &Path, rec: &Record) -> anyhow::Result<()> {
    if let Some(dir) = ledger.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir)?;
    }
    let mut f = std::fs::OpenOptions::new().create(true).append(true).open(ledger).with_context(|| format!("ledger {}", ledger.display()))?;
    f.write_all(format!("{}\n", serde_json::to_string(rec)?).as_bytes())?;
    f.sync_data()?;
    Ok(())
}

pub fn run(a: ExperimentArgs) -> Result<(), Failure> {
    if a.jobs == 0 {
        return Err(usage(anyhow!("--jobs must be at least 1")));
    }
    let plan = load_plan(&a.plan)?;
    let runs = select(&plan, expand(&plan), &a.only).map_err(|e| usage(anyhow!("plan {}: {e}", a.plan.display())))?;
    let (commit, warning) = learner_commit()?;
    println!("learner {}: commit {commit}", learner_bin().display());
    if let Some(w) = warning {
        eprintln!("warning: {w}");
    }
    let done = finished(&a.ledger)?;
    let mut todo = VecDeque::new();
    for run in runs.iter() {
        let hash = run_hash(run)?;
        if !done.contains(&hash) && !todo.iter().any(|(_, h): &(Run, String)| *h == hash) {
            todo.push_back((run.clone(), hash));
        }
    }
    let part = if a.only.is_empty() { String::new() } else { format!(" (those named by --only {})", a.only.join(", ")) };
    println!("plan {}: {} runs{part}, {} in the ledger {} already, {} to run, {} at a time", a.plan.display(), runs.len(), runs.len() - todo.len(), a.ledger.display(), todo.len(), a.jobs);
    if a.dry_run {
        for (run, hash) in &todo {
            println!("would run {hash} {}", run.name);
        }
        return Ok(());
    }
    let total = todo.len();
    let shutdown = Shutdown::on_signals(|signal| eprintln!("awet experiment: {signal}: stopping the runs in flight (each writes a checkpoint); run the plan again to resume them"))
        .context("installing the signal handlers")?;
    let shutdown = &shutdown;
    let stopped = Mutex::new(Vec::new());
    // The cores shared out among the runs at once: a second update thread only where a run
    // has a core of its own to spare.
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    let update_threads = (cores / a.jobs.min(total.max(1))).clamp(1, 2);
    let progress = Progress::new();
    let progress = &progress;
    let queue = Mutex::new(todo);
    let failures = Mutex::new(Vec::new());
    let finished_count = Mutex::new(0usize);
    std::thread::scope(|scope| {
        for _ in 0..a.jobs.min(total.max(1)) {
            scope.spawn(|| {
                loop {
                    if shutdown.is_triggered() {
                        return;
                    }
                    let Some((run, hash)) = queue.lock().unwrap_or_else(|p| p.into_inner()).pop_front() else { return };
                    let run_dir = a.runs_dir.join(&hash);
                    // Another plan run at the same time (one sharing this run) may have
                    // finished it since this one started: its ledger line is already there.
                    if finished(&a.ledger).is_ok_and(|done| done.contains(&hash)) {
                        let mut n = finished_count.lock().unwrap_or_else(|p| p.into_inner());
                        *n += 1;
                        progress.say(&format!("[{n}/{total}] skip {hash} {}: in the ledger since the plan started", run.name));
                        continue;
                    }
                    progress.say(&format!("start {hash} {}", run.name));
                    let result = execute(&run, &hash, &run_dir, update_threads, progress, shutdown).and_then(|rec| append(&a.ledger, &rec).map(|()| rec));
                    let mut n = finished_count.lock().unwrap_or_else(|p| p.into_inner());
                    *n += 1;
                    match result {
                        Ok(rec) => progress.say(&format!(
                            "[{n}/{total}] done {hash} {}: success {:.0}%, return {:.2}, {} episodes, {:.0} s",
                            rec.name,
                            100.0 * rec.success_rate,
                            rec.mean_return,
                            rec.episodes,
                            rec.wall_seconds
                        )),
                        Err(e) if shutdown.is_triggered() => {
                            progress.say(&format!("[{n}/{total}] stopped {hash} {}: {e:#}", run.name));
                            stopped.lock().unwrap_or_else(|p| p.into_inner()).push(run.name.clone());
                        }
                        Err(e) => {
                            progress.say(&format!("[{n}/{total}] FAILED {hash} {}: {e:#}", run.name));
                            failures.lock().unwrap_or_else(|p| p.into_inner()).push(run.name.clone());
                        }
                    }
                }
            });
        }
    });
    let failures = failures.into_inner().unwrap_or_default();
    if shutdown.is_triggered() {
        let stopped = stopped.into_inner().unwrap_or_default();
        let ended = *finished_count.lock().unwrap_or_else(|p| p.into_inner());
        let mut what = format!("stopped on request with {} of {total} runs finished", ended - stopped.len() - failures.len());
        if !stopped.is_empty() {
            what.push_str(&format!("; these resume from their checkpoints when the plan runs again: {}", stopped.join(", ")));
        }
        if !failures.is_empty() {
            what.push_str(&format!("; {} failed: {}", failures.len(), failures.join(", ")));
        }
        return Err(anyhow!(what).into());
    }
    if failures.is_empty() {
        Ok(())
    } else {
        Err(anyhow!("{} of {total} runs failed: {}", failures.len(), failures.join(", ")).into())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Grid points times seeds, in order, with the overrides each run takes.
    #[test]
    fn plans_expand_to_the_product_of_grid_and_seeds() {
        let plan: Plan = toml::from_str(
            r#"
            [[setting]]
            name = "p"
            config = "c.toml"
            set = ["online.episodes=3"]
            seeds = [0, 1]
            grid = { "awet.enabled" = [true, false], preset = ["paper"] }
            "#,
        )
        .expect("plan");
        let runs = expand(&plan);
        let names: Vec<&str> = runs.iter().map(|r| r.name.as_str()).collect();
        assert_eq!(
            names,
            [
                "p/awet.enabled=true,preset=\"paper\"/seed0",
                "p/awet.enabled=true,preset=\"paper\"/seed1",
                "p/awet.enabled=false,preset=\"paper\"/seed0",
                "p/awet.enabled=false,preset=\"paper\"/seed1",
            ]
        );
        assert_eq!(runs[3].overrides, ["online.episodes=3", "awet.enabled=false", "preset=\"paper\"", "seed=1"]);
    }

    /// `--only` keeps the runs whose name holds a pattern in whole parts, and refuses a
    /// pattern that holds for none, naming the plan's settings.
    #[test]
    fn only_selects_runs_by_name_and_refuses_a_pattern_that_names_none() {
        let plan: Plan = toml::from_str(
            r#"
            [[setting]]
            name = "reacher-500"
            config = "r.toml"
            seeds = [0, 1, 12]
            [[setting]]
            name = "pendulum-300"
            config = "p.toml"
            seeds = [0, 1]
            "#,
        )
        .expect("plan");
        let picked = |only: &[&str]| {
            let only: Vec<String> = only.iter().map(|s| s.to_string()).collect();
            select(&plan, expand(&plan), &only).map(|runs| runs.into_iter().map(|r| r.name).collect::<Vec<_>>())
        };
        assert_eq!(picked(&[]).expect("all").len(), 5);
        assert_eq!(picked(&["pendulum-300"]).expect("one setting"), ["pendulum-300/seed0", "pendulum-300/seed1"]);
        assert_eq!(picked(&["reacher-500/seed1", "pendulum-300/seed0"]).expect("two runs"), ["reacher-500/seed1", "pendulum-300/seed0"]);
        assert_eq!(picked(&["seed1"]).expect("a seed of each"), ["reacher-500/seed1", "pendulum-300/seed1"]);
        for part in ["pendulum", "seed", "500/seed0"] {
            let e = picked(&["pendulum-300", part]).expect_err("only part of a name's part");
            assert!(e.contains(&format!("{part:?}")) && e.contains("reacher-500, pendulum-300"), "{e}");
        }
    }

    /// Unknown fields are refused, naming the field.
    #[test]
    fn unknown_plan_fields_are_refused() {
        let e = toml::from_str::<Plan>("[[setting]]\nname = \"p\"\nconfig = \"c\"\nseeds = [0]\nsead = 1\n").err().map(|e| e.to_string()).unwrap_or_default();
        assert!(e.contains("sead"), "{e}");
    }
}
