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
