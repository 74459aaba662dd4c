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

#[test]
fn a_plan_runs_once_and_resumes_from_its_ledger() {
    let dir = tempfile::tempdir().expect("tempdir");
    let plan = dir.path().join("plan.toml");
    let config = repo_root().join("deploy/configs/pendulum.toml");
    std::fs::write(
        &plan,
        format!(
            "[[setting]]\nname = \"tiny\"\nconfig = \"{}\"\nset = [\"online.episodes=2\", \"offline.critic_steps=10\", \"offline.actor_steps=10\", \"eval.every=1\", \"eval.episodes=2\"]\nseeds = [0, 1]\n",
            config.display()
        ),
    )
    .expect("plan");
    let (ledger, runs) = (dir.path().join("ledger.jsonl"), dir.path().join("runs"));
    let args = [plan.as_os_str(), "--ledger".as_ref(), ledger.as_os_str(), "--runs-dir".as_ref(), runs.as_os_str(), "--jobs".as_ref(), "2".as_ref()];
    let mut with_plan = vec!["--plan".as_ref()];
    with_plan.extend(args);
    let (ok, _, out, err) = experiment(&with_plan);
    assert!(ok, "{out}\n{err}");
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

    // A plan with an unknown field is a usage error naming the file and the field.
    std::fs::write(&plan, "[[setting]]\nname = \"x\"\nconfig = \"c.toml\"\nseeds = [0]\nsead = 1\n").expect("plan");
    let (ok, code, _, err) = experiment(&with_plan);
    assert!(!ok && code == 64, "{code} {err}");
    assert!(err.contains("plan.toml") && err.contains("sead"), "{err}");
}

/// A plan killed whole (SIGKILL to its process group: `awet` and both learners) while its two
/// runs are past their third checkpoint, then run again: every run resumes from its checkpoint
/// and completes, and the ledger has each once.
#[test]
fn a_plan_killed_whole_resumes_every_run_from_its_checkpoint() {
    use std::os::unix::process::CommandExt;
    let dir = tempfile::tempdir().expect("tempdir");
    let plan = dir.path().join("plan.toml");
    let (config, demos) = (repo_root().join("deploy/configs/reacher.toml"), dir.path().join("reacher.npz"));
    // The demonstrations first, so the two runs do not both record them.
    let recorded = Command::new(bin("awet")).current_dir(repo_root()).args(["demos", "record", "--task", "reacher", "--out"]).arg(&demos).output().expect("awet demos");
    assert!(recorded.status.success(), "{}", String::from_utf8_lossy(&recorded.stderr));
    std::fs::write(
        &plan,
        format!(
            "[[setting]]\nname = \"killed\"\nconfig = \"{}\"\nset = [\"online.episodes=20\", \"eval.every=10\", \"eval.episodes=5\", \"checkpoint.every=3\", 'demos.path=\"{}\"']\nseeds = [0, 1]\n",
            config.display(),
            demos.display()
        ),
    )
    .expect("plan");
    let (ledger, runs) = (dir.path().join("ledger.jsonl"), dir.path().join("runs"));
    let args: [&std::ffi::OsStr; 8] = ["--plan".as_ref(), plan.as_os_str(), "--ledger".as_ref(), ledger.as_os_str(), "--runs-dir".as_ref(), runs.as_os_str(), "--jobs".as_ref(), "2".as_ref()];
    let mut first = Command::new(bin("awet")).current_dir(repo_root()).arg("experiment").args(args).process_group(0).stdout(std::process::Stdio::null()).spawn().expect("awet experiment");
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
    let killed = Command::new("kill").args(["-KILL", "--", &format!("-{}", first.id())]).status().expect("kill");
    assert!(killed.success());
    let _ = first.wait();
    assert!(!ledger.exists() || std::fs::read_to_string(&ledger).unwrap_or_default().is_empty(), "a run finished before the kill");

    let (ok, _, out, err) = experiment(&args);
    assert!(ok, "{out}\n{err}");
    assert_eq!(out.matches("resume ").count(), 2, "{out}");
    let records: Vec<Value> = std::fs::read_to_string(&ledger).expect("ledger").lines().map(|l| serde_json::from_str(l).expect("record")).collect();
    assert_eq!(records.len(), 2, "{records:?}");
    for r in &records {
        assert_eq!(r["episodes"], 20, "{r}");
        let run_dir = std::path::Path::new(r["run_dir"].as_str().expect("run_dir"));
        let log = std::fs::read_to_string(run_dir.join("learner.log")).expect("learner.log");
        assert!(log.contains("resumed from"), "{}: not resumed:\n{log}", run_dir.display());
        assert_eq!(awet_tests::procs::read_json(&run_dir.join("report.json"))["status"], "done");
    }
}
