//! `awet experiment`: a plan runs once through the real `learner` binary, each finished run is a
//! ledger line with its §7 result, and running the plan again runs nothing.

use std::process::Command;

use awet_tests::procs::bin;
use awet_tests::repo_root;
use serde_json::Value;

fn experiment(args: &[&std::ffi::OsStr]) -> (bool, i32, String, String) {
    let out = Command::new(bin("awet")).current_dir(repo_root()).arg("experiment").args(args).output().expect("awet");
    let text = |b: &[u8]| String::from_utf8_lossy(b).into_owned();
    (out.status.success(), out.status.code().unwrap_or(-1), text(&out.stdout), text(&out.stderr))
}

/// A plan file in `dir`: one Pendulum setting `name` with a 10-step offline stage, 2-episode
/// evaluations, the overrides `set` (TOML strings, comma-separated) and `seeds`.
fn pendulum_plan(dir: &std::path::Path, name: &str, set: &str, seeds: &str) -> std::path::PathBuf {
    let plan = dir.join("plan.toml");
    let config = repo_root().join("deploy/configs/pendulum.toml");
    let text = format!(
        "[[setting]]\nname = \"{name}\"\nconfig = \"{}\"\nset = [{set}, \"offline.critic_steps=10\", \"offline.actor_steps=10\", \"eval.episodes=2\"]\nseeds = [{seeds}]\n",
        config.display()
    );
    std::fs::write(&plan, text).expect("plan");
    plan
}

#[test]
fn a_plan_runs_once_and_resumes_from_its_ledger() {
    let dir = tempfile::tempdir().expect("tempdir");
    let plan = pendulum_plan(dir.path(), "tiny", "\"online.episodes=2\", \"eval.every=1\"", "0, 1");
    let (ledger, runs) = (dir.path().join("ledger.jsonl"), dir.path().join("runs"));
    let args = [plan.as_os_str(), "--ledger".as_ref(), ledger.as_os_str(), "--runs-dir".as_ref(), runs.as_os_str(), "--jobs".as_ref(), "2".as_ref()];
    let mut with_plan = vec!["--plan".as_ref()];
    with_plan.extend(args);
    // One run of it first, picked by name: the same run (same hash) as the whole plan's.
    let (ok, _, first, err) = experiment(&[with_plan.as_slice(), &["--only".as_ref(), "tiny/seed1".as_ref()]].concat());
    assert!(ok, "{first}\n{err}");
    assert!(first.contains("1 runs (those named by --only tiny/seed1), 0 in the ledger"), "{first}");
    let (ok, _, out, err) = experiment(&with_plan);
    assert!(ok, "{out}\n{err}");
    assert!(out.contains("2 runs, 1 in the ledger") && out.contains("1 to run"), "{out}");
    let records: Vec<Value> = std::fs::read_to_string(&ledger).expect("ledger").lines().map(|l| serde_json::from_str(l).expect("record")).collect();
    assert_eq!(records.len(), 2, "{records:?}");
    let mut seeds: Vec<u64> = records.iter().map(|r| r["seed"].as_u64().expect("seed")).collect();
    seeds.sort_unstable();
    assert_eq!(seeds, [0, 1]);
    assert_ne!(records[0]["hash"], records[1]["hash"]);
    // Each record names the commit the learner was built from, as `learner --version` does.
    let version = Command::new(bin("learner")).arg("--version").output().expect("learner --version");
    let version = String::from_utf8_lossy(&version.stdout).into_owned();
    let commit = version.split("(commit ").nth(1).and_then(|t| t.strip_suffix(")\n")).unwrap_or_else(|| panic!("no commit in {version:?}"));
    let rev = commit.strip_suffix("+dirty").unwrap_or(commit);
    assert!(commit == "unknown" || (rev.len() == 12 && rev.chars().all(|c| c.is_ascii_hexdigit())), "{version:?}");
    assert!(out.contains(&format!("commit {commit}")), "{out}");
    // Not on a terminal: a plain progress line per evaluation, the final one at the budget.
    for (seed, out) in [(0, &out), (1, &first)] {
        assert!(out.contains(&format!("  tiny/seed{seed}: online, 2/2 kept, last eval ")), "{out}");
    }
    for r in &records {
        assert_eq!(r["commit"], commit, "{r}");
        assert_eq!(r["episodes"], 2, "{r}");
        let s = r["success_rate"].as_f64().expect("success_rate");
        assert!((0.0..=1.0).contains(&s), "{r}");
        assert!(std::path::Path::new(r["run_dir"].as_str().expect("run_dir")).join("report.json").exists(), "{r}");
    }

    // Again: everything is in the ledger, nothing runs, nothing is appended.
    let (ok, _, out, err) = experiment(&with_plan);
    assert!(ok, "{out}\n{err}");
    assert!(out.contains("2 runs, 2 in the ledger"), "{out}");
    assert!(out.contains("0 to run"), "{out}");
    assert_eq!(std::fs::read_to_string(&ledger).expect("ledger").lines().count(), 2);

    // A pattern in no run's name is a usage error naming it and the plan's settings.
    let (ok, code, _, err) = experiment(&[with_plan.as_slice(), &["--only".as_ref(), "tiny/seed2".as_ref()]].concat());
    assert!(!ok && code == 64, "{code} {err}");
    assert!(err.contains("plan.toml") && err.contains("\"tiny/seed2\"") && err.contains("settings: tiny"), "{err}");

    // A plan with an unknown field is a usage error naming the file and the field.
    std::fs::write(&plan, "[[setting]]\nname = \"x\"\nconfig = \"c.toml\"\nseeds = [0]\nsead = 1\n").expect("plan");
    let (ok, code, _, err) = experiment(&with_plan);
    assert!(!ok && code == 64, "{code} {err}");
    assert!(err.contains("plan.toml") && err.contains("sead"), "{err}");
}

/// A plan file in `dir`: Reacher setting `name`, seeds 0 and 1, `episodes` kept episodes with
/// 5-episode evaluations every `eval_every` and a checkpoint every `checkpoint_every`, on
/// demonstrations recorded into `dir` first (so the two runs do not both record them). Returns
/// the ledger and runs folder in `dir` and `awet experiment`'s arguments for them, two jobs.
fn reacher_plan(dir: &std::path::Path, name: &str, episodes: u64, eval_every: u64, checkpoint_every: u64) -> (std::path::PathBuf, std::path::PathBuf, Vec<std::ffi::OsString>) {
    let (plan, config, demos) = (dir.join("plan.toml"), repo_root().join("deploy/configs/reacher.toml"), dir.join("reacher.npz"));
    let recorded = Command::new(bin("awet")).current_dir(repo_root()).args(["demos", "record", "--task", "reacher", "--out"]).arg(&demos).output().expect("awet demos");
    assert!(recorded.status.success(), "{}", String::from_utf8_lossy(&recorded.stderr));
    let set = format!("\"online.episodes={episodes}\", \"eval.every={eval_every}\", \"eval.episodes=5\", \"checkpoint.every={checkpoint_every}\", 'demos.path=\"{}\"'", demos.display());
    std::fs::write(&plan, format!("[[setting]]\nname = \"{name}\"\nconfig = \"{}\"\nset = [{set}]\nseeds = [0, 1]\n", config.display())).expect("plan");
    let (ledger, runs) = (dir.join("ledger.jsonl"), dir.join("runs"));
    let args = ["--plan".into(), plan.into(), "--ledger".into(), ledger.clone().into(), "--runs-dir".into(), runs.clone().into(), "--jobs".into(), "2".into()].into();
    (ledger, runs, args)
}

/// A plan killed whole (SIGKILL to both learners, then to `awet`) while its two runs are past
/// their third checkpoint, then run again: every run resumes from its checkpoint and completes,
/// and the ledger has each once.
#[test]
fn a_plan_killed_whole_resumes_every_run_from_its_checkpoint() {
    use std::os::unix::process::CommandExt;
    let dir = tempfile::tempdir().expect("tempdir");
    let (ledger, runs, args) = reacher_plan(dir.path(), "killed", 20, 10, 3);
    let args: Vec<&std::ffi::OsStr> = args.iter().map(|a| a.as_os_str()).collect();
    let mut first = Command::new(bin("awet")).current_dir(repo_root()).arg("experiment").args(&args).process_group(0).stdout(std::process::Stdio::null()).spawn().expect("awet experiment");
    let past_third = |d: &std::path::Path| awet_learner::checkpoint::list(&awet_learner::checkpoint::folder(d)).last().is_some_and(|(k, _)| *k >= 3);
    let t0 = std::time::Instant::now();
    loop {
        let dirs: Vec<_> = std::fs::read_dir(&runs).into_iter().flatten().flatten().map(|e| e.path()).collect();
        if dirs.len() == 2 && dirs.iter().all(|d| past_third(d)) {
            break;
        }
        assert!(first.try_wait().expect("wait").is_none(), "the plan ended before the kill");
        assert!(t0.elapsed() < std::time::Duration::from_secs(300), "no third checkpoints within 300 s");
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
    for d in std::fs::read_dir(&runs).expect("runs").flatten() {
        kill("-KILL", &learner_pid(&d.path()));
    }
    kill("-KILL", &first.id().to_string());
    let _ = first.wait();
    assert!(!ledger.exists() || std::fs::read_to_string(&ledger).unwrap_or_default().is_empty(), "a run finished before the kill");

    for log in resume_to_the_end(&args, &ledger, 20) {
        assert!(log.contains("resumed from"), "not resumed:\n{log}");
    }
}

/// Runs the plan of `args` again: both its runs resume and finish, each once in `ledger` with
/// `episodes` kept and a done report. Returns their learner logs.
fn resume_to_the_end(args: &[&std::ffi::OsStr], ledger: &std::path::Path, episodes: u64) -> Vec<String> {
    let (ok, _, out, err) = experiment(args);
    assert!(ok, "{out}\n{err}");
    assert_eq!(out.matches("resume ").count(), 2, "{out}");
    let records: Vec<Value> = std::fs::read_to_string(ledger).expect("ledger").lines().map(|l| serde_json::from_str(l).expect("record")).collect();
    assert_eq!(records.len(), 2, "{records:?}");
    let mut logs = Vec::new();
    for r in &records {
        assert_eq!(r["episodes"], episodes, "{r}");
        let run_dir = std::path::Path::new(r["run_dir"].as_str().expect("run_dir"));
        assert_eq!(awet_tests::procs::read_json(&run_dir.join("report.json"))["status"], "done");
        logs.push(std::fs::read_to_string(run_dir.join("learner.log")).expect("learner.log"));
    }
    logs
}

/// The pid in a run directory's `lock`: the learner that holds it.
fn learner_pid(run_dir: &std::path::Path) -> String {
    std::fs::read_to_string(run_dir.join("lock")).unwrap_or_else(|e| panic!("{}/lock: {e}", run_dir.display())).trim().to_owned()
}

fn kill(signal: &str, pid: &str) {
    assert!(Command::new("kill").args([signal, pid]).status().expect("kill").success(), "kill {signal} {pid}");
}

/// Whether `pid` is gone (or a zombie nobody reaped yet).
fn ended(pid: &str) -> bool {
    std::fs::read_to_string(format!("/proc/{pid}/stat")).map_or(true, |s| s.rsplit(')').next().is_some_and(|t| t.trim_start().starts_with('Z')))
}

/// Stopping a plan stops its learners. SIGTERM to `awet` alone (not its process group): both
/// learners write a checkpoint and `report.json` ("interrupted") before `awet` exits, which names
/// the runs to resume and exits 1 with no ledger line. SIGKILL to the resumed plan's `awet` alone:
/// the kernel sends its learners SIGUSR1 and they stop the same way. Run once more, both runs
/// resume and finish.
#[test]
fn a_stopped_plan_stops_its_learners_and_resumes_them() {
    use std::os::unix::process::CommandExt;
    let dir = tempfile::tempdir().expect("tempdir");
    let (ledger, runs, args) = reacher_plan(dir.path(), "stopped", 40, 20, 2);
    let args: Vec<&std::ffi::OsStr> = args.iter().map(|a| a.as_os_str()).collect();
    let start = || Command::new(bin("awet")).current_dir(repo_root()).arg("experiment").args(&args).process_group(0).stdout(std::process::Stdio::piped()).stderr(std::process::Stdio::piped()).spawn().expect("awet experiment");
    let newest = |d: &std::path::Path| awet_learner::checkpoint::list(&awet_learner::checkpoint::folder(d)).last().map_or(0, |(k, _)| *k);
    let dirs = || -> Vec<std::path::PathBuf> { std::fs::read_dir(&runs).into_iter().flatten().flatten().map(|e| e.path()).filter(|p| p.is_dir()).collect() };
    // Both runs past checkpoint `k` (and holding their locks).
    let wait_past = |plan: &mut std::process::Child, k: u64| {
        let t0 = std::time::Instant::now();
        loop {
            let ds = dirs();
            if ds.len() == 2 && ds.iter().all(|d| newest(d) > k && d.join("lock").exists()) {
                return ds;
            }
            assert!(plan.try_wait().expect("wait").is_none(), "the plan ended before the stop");
            assert!(t0.elapsed() < std::time::Duration::from_secs(300), "no checkpoints past {k} within 300 s");
            std::thread::sleep(std::time::Duration::from_millis(20));
        }
    };
    let interrupted = |d: &std::path::Path| std::fs::read_to_string(d.join("report.json")).ok().and_then(|t| serde_json::from_str::<Value>(&t).ok()).is_some_and(|r| r["status"] == "interrupted");

    let mut first = start();
    let ds = wait_past(&mut first, 1);
    let pids: Vec<String> = ds.iter().map(|d| learner_pid(d)).collect();
    kill("-TERM", &first.id().to_string());
    let out = first.wait_with_output().expect("awet experiment");
    let err = String::from_utf8_lossy(&out.stderr).into_owned();
    assert_eq!(out.status.code(), Some(1), "{err}");
    assert!(err.contains("SIGTERM: stopping the runs in flight") && err.contains("resume from their checkpoints when the plan runs again: stopped/seed"), "{err}");
    for (d, pid) in ds.iter().zip(&pids) {
        assert!(ended(pid), "learner {pid} outlived its plan");
        assert!(interrupted(d), "{}: no interrupted report", d.display());
    }
    assert!(std::fs::read_to_string(&ledger).unwrap_or_default().is_empty(), "a stopped run has no ledger line");

    let mut second = start();
    let before: Vec<u64> = ds.iter().map(|d| newest(d)).collect();
    let ds = wait_past(&mut second, before.iter().copied().max().unwrap_or(0));
    let pids: Vec<String> = ds.iter().map(|d| learner_pid(d)).collect();
    // A resumed learner takes its interrupted report away; the next one is this stop's.
    assert!(!ds.iter().any(|d| interrupted(d)), "the first stop's reports are still there");
    kill("-KILL", &second.id().to_string());
    let _ = second.wait();
    let t0 = std::time::Instant::now();
    while !(pids.iter().all(|p| ended(p)) && ds.iter().all(|d| interrupted(d))) {
        assert!(t0.elapsed() < std::time::Duration::from_secs(60), "the orphaned learners did not stop within 60 s");
        std::thread::sleep(std::time::Duration::from_millis(20));
    }

    for log in resume_to_the_end(&args, &ledger, 40) {
        assert_eq!(log.matches("resumed from").count(), 2, "{log}");
    }
}

/// Two plans at once that share a run: the one that reaches it second, after the first has
/// finished it, skips it instead of writing its ledger line again. Plan B's `awet` is stopped
/// (SIGSTOP) during its first run while plan A runs the shared one, then goes on.
#[test]
fn a_run_that_another_plan_finished_meanwhile_is_skipped() {
    use std::os::unix::process::CommandExt;
    let dir = tempfile::tempdir().expect("tempdir");
    let (config, demos) = (repo_root().join("deploy/configs/pendulum.toml"), dir.path().join("pendulum.npz"));
    let recorded = Command::new(bin("awet")).current_dir(repo_root()).args(["demos", "record", "--task", "pendulum", "--out"]).arg(&demos).output().expect("awet demos");
    assert!(recorded.status.success(), "{}", String::from_utf8_lossy(&recorded.stderr));
    let setting = |name: &str, critic_steps: usize, seed: u64| {
        format!(
            "[[setting]]\nname = \"{name}\"\nconfig = \"{}\"\nset = [\"online.episodes=2\", \"offline.critic_steps={critic_steps}\", \"offline.actor_steps=10\", \"eval.every=1\", \"eval.episodes=2\", 'demos.path=\"{}\"']\nseeds = [{seed}]\n",
            config.display(),
            demos.display()
        )
    };
    let (plan_a, plan_b) = (dir.path().join("a.toml"), dir.path().join("b.toml"));
    std::fs::write(&plan_a, setting("shared", 10, 0)).expect("plan a");
    std::fs::write(&plan_b, setting("first", 1000, 1) + &setting("shared", 10, 0)).expect("plan b");
    let (ledger, runs) = (dir.path().join("ledger.jsonl"), dir.path().join("runs"));
    let args = |plan: &std::path::Path| -> Vec<std::ffi::OsString> {
        ["--plan".into(), plan.into(), "--ledger".into(), ledger.clone().into(), "--runs-dir".into(), runs.clone().into()].into()
    };
    let mut b = Command::new(bin("awet")).current_dir(repo_root()).arg("experiment").args(args(&plan_b)).process_group(0).stdout(std::process::Stdio::piped()).spawn().expect("plan b");
    let t0 = std::time::Instant::now();
    while std::fs::read_dir(&runs).into_iter().flatten().count() == 0 {
        assert!(b.try_wait().expect("wait").is_none(), "plan b ended before its first run started");
        assert!(t0.elapsed() < std::time::Duration::from_secs(120), "plan b's first run did not start");
        std::thread::sleep(std::time::Duration::from_millis(5));
    }
    let signal = |s: &str| assert!(Command::new("kill").args([s, "--", &format!("-{}", b.id())]).status().expect("kill").success());
    signal("-STOP");
    let a: Vec<std::ffi::OsString> = args(&plan_a);
    let (ok, _, out, err) = experiment(&a.iter().map(|s| s.as_os_str()).collect::<Vec<_>>());
    signal("-CONT");
    assert!(ok, "{out}\n{err}");
    let b = b.wait_with_output().expect("plan b");
    let out_b = String::from_utf8_lossy(&b.stdout).into_owned();
    assert!(b.status.success(), "{out_b}");
    assert!(out_b.contains("skip ") && out_b.contains("shared/seed0: in the ledger since the plan started"), "{out_b}");
    let names: Vec<String> = std::fs::read_to_string(&ledger).expect("ledger").lines().map(|l| serde_json::from_str::<Value>(l).expect("record")["name"].as_str().unwrap_or_default().to_owned()).collect();
    assert_eq!(names, ["shared/seed0", "first/seed1"], "each run once in the ledger");
}

/// A config file edited while its plan runs: the runs not yet started fail, naming why, instead
/// of training the edited config under the hash of the old one, and every ledger line's run
/// directory holds the config its hash names.
#[test]
fn a_config_edited_while_its_plan_runs_is_not_run_under_the_old_hash() {
    let dir = tempfile::tempdir().expect("tempdir");
    let (config, demos) = (dir.path().join("pendulum.toml"), dir.path().join("pendulum.npz"));
    std::fs::copy(repo_root().join("deploy/configs/pendulum.toml"), &config).expect("config");
    let plan = dir.path().join("plan.toml");
    std::fs::write(
        &plan,
        format!(
            "[[setting]]\nname = \"edited\"\nconfig = \"{}\"\nset = [\"online.episodes=2\", \"offline.critic_steps=10\", \"offline.actor_steps=10\", \"eval.every=1\", \"eval.episodes=2\", 'demos.path=\"{}\"']\nseeds = [0, 1]\n",
            config.display(),
            demos.display()
        ),
    )
    .expect("plan");
    let (ledger, runs) = (dir.path().join("ledger.jsonl"), dir.path().join("runs"));
    let args: [&std::ffi::OsStr; 6] = ["--plan".as_ref(), plan.as_os_str(), "--ledger".as_ref(), ledger.as_os_str(), "--runs-dir".as_ref(), runs.as_os_str()];
    let child = Command::new(bin("awet")).current_dir(repo_root()).arg("experiment").args(args).stdout(std::process::Stdio::piped()).spawn().expect("awet experiment");
    let t0 = std::time::Instant::now();
    while std::fs::read_dir(&runs).into_iter().flatten().count() == 0 {
        assert!(t0.elapsed() < std::time::Duration::from_secs(120), "the plan's first run did not start");
        std::thread::sleep(std::time::Duration::from_millis(5));
    }
    let text = std::fs::read_to_string(&config).expect("config");
    std::fs::write(&config, text.replace("gamma = 0.98", "gamma = 0.97")).expect("edit");
    let out = child.wait_with_output().expect("awet experiment");
    let stdout = String::from_utf8_lossy(&out.stdout).into_owned();
    assert!(!out.status.success(), "{stdout}");
    assert!(stdout.contains("edited/seed1: its config resolves differently than when the plan started"), "{stdout}");
    for line in std::fs::read_to_string(&ledger).unwrap_or_default().lines() {
        let r: Value = serde_json::from_str(line).expect("record");
        let ran = std::fs::read(std::path::Path::new(r["run_dir"].as_str().expect("run_dir")).join("config.toml")).expect("config.toml");
        use sha2::Digest;
        let hash: String = sha2::Sha256::digest(&ran).iter().take(8).map(|b| format!("{b:02x}")).collect();
        assert_eq!(r["hash"].as_str(), Some(hash.as_str()), "{r}");
    }
}

/// On a terminal (a pseudo-terminal from util-linux's `script`), `awet experiment` draws a bar
/// per run in flight (name, phase, kept episodes of the budget, ETA) and still prints the plan's
/// lines.
#[test]
fn a_plan_on_a_terminal_draws_a_bar_per_run() {
    let dir = tempfile::tempdir().expect("tempdir");
    let plan = pendulum_plan(dir.path(), "bar", "\"online.episodes=6\", \"eval.every=2\"", "0");
    let awet = bin("awet");
    let cmd = format!(
        "{} experiment --plan {} --ledger {} --runs-dir {}",
        awet.display(),
        plan.display(),
        dir.path().join("ledger.jsonl").display(),
        dir.path().join("runs").display()
    );
    let out = Command::new("script").args(["-qec", &cmd, "/dev/null"]).current_dir(repo_root()).output().expect("util-linux script");
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{text}");
    assert!(text.contains("bar/seed0 online") && text.contains("/6 kept, ETA"), "no progress bar in {text:?}");
    assert!(text.contains("[1/1] done"), "{text:?}");
}

/// The single-process learner on a terminal: a bar with the phase, the kept episodes, the last
/// evaluation and an ETA, the log's lines above it.
#[test]
fn the_trainer_on_a_terminal_draws_a_progress_bar() {
    let dir = tempfile::tempdir().expect("tempdir");
    let cmd = format!(
        "{} --config deploy/configs/pendulum.toml --run-dir {} --set online.episodes=6 --set offline.critic_steps=10 --set offline.actor_steps=10 --set eval.every=2 --set eval.episodes=2",
        bin("learner").display(),
        dir.path().join("run").display()
    );
    let out = Command::new("script").args(["-qec", &cmd, "/dev/null"]).current_dir(repo_root()).output().expect("util-linux script");
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{text}");
    assert!(text.contains("pendulum seed 0: online, 0 discarded, last eval ") && text.contains("/6 kept, "), "no progress bar in {text:?}");
    assert!(text.contains("done: 6 episodes kept"), "the log's last line: {text:?}");
}
