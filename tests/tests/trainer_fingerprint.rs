//! The single-process trainer's output, bit for bit: a 20-episode Reacher run and a 20-episode
//! Pendulum run are fingerprinted (`metrics.jsonl` and `eval.jsonl` without their wall times,
//! the arrays of `policy.npz`) and compared with the fingerprints in
//! `tests/golden/trainer-fingerprints.json`, recorded before a refactoring that must preserve
//! behaviour.
//!
//! The floating-point results depend on the matrix kernels the CPU runs (AVX-512 or AVX2 FMA:
//! different accumulation orders), so the file holds one entry per kernel class. For a class or a
//! task with no entry (one whose default config changed since the class's entry was recorded:
//! an entry is recorded only on a machine of its class), the test checks instead that two runs
//! give the same fingerprint, and says how to record one:
//! `AWET_BLESS=1 cargo test -p awet-tests --test trainer_fingerprint`.

use std::path::Path;

use awet_learner::config::Config;
use awet_learner::trainer;
use awet_tests::repo_root;

const GOLDEN: &str = "tests/golden/trainer-fingerprints.json";

/// The kernel class of this CPU, as the matrix products see it.
fn kernel_class() -> String {
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx512f") {
            return "x86_64-avx512".into();
        }
        if std::arch::is_x86_feature_detected!("fma") {
            return "x86_64-avx2-fma".into();
        }
    }
    format!("{}-generic", std::env::consts::ARCH)
}

/// Runs `task` for 20 kept episodes (evaluations every 10, 10 test episodes) and fingerprints
/// its run directory.
fn fingerprint(task: &str, demos: &Path) -> String {
    let dir = tempfile::tempdir().expect("tempdir");
    let overrides: Vec<String> = vec![
        "online.episodes=20".into(),
        "eval.every=10".into(),
        "eval.episodes=10".into(),
        format!("demos.path=\"{}\"", demos.display()),
    ];
    let cfg = Config::load(&repo_root().join(format!("deploy/configs/{task}.toml")), &overrides).expect("config");
    let run = dir.path().join("run");
    trainer::run(&cfg, &run, false, &awet_common::shutdown::Shutdown::new()).expect("training run");
    awet_tests::fingerprint_run(&run)
}

#[test]
fn trainer_output_is_bit_identical_to_the_recorded_fingerprints() {
    let dir = tempfile::tempdir().expect("tempdir");
    let class = kernel_class();
    let path = repo_root().join(GOLDEN);
    let mut golden: serde_json::Value = std::fs::read_to_string(&path).ok().and_then(|s| serde_json::from_str(&s).ok()).unwrap_or_else(|| serde_json::json!({}));
    let mut mine = serde_json::Map::new();
    for task in ["reacher", "pendulum"] {
        let demos = dir.path().join(format!("{task}.npz"));
        mine.insert(task.into(), fingerprint(task, &demos).into());
    }
    if std::env::var_os("AWET_BLESS").is_some() {
        golden[&class] = mine.into();
        std::fs::create_dir_all(path.parent().expect("a parent")).expect("tests/golden");
        std::fs::write(&path, serde_json::to_string_pretty(&golden).expect("json") + "\n").expect("write the fingerprints");
        eprintln!("recorded the fingerprints of {class} in {GOLDEN}");
        return;
    }
    for (task, got) in &mine {
        match golden.get(&class).and_then(|want| want.get(task)) {
            Some(want) => assert_eq!(got, want, "{task}: the trainer's output changed on {class} (fingerprints in {GOLDEN})"),
            // A class, or a task of it, with no entry (a config's default changed since it was
            // recorded there): two runs must agree.
            None => {
                eprintln!("no fingerprint for {task} on {class} in {GOLDEN}: checking that two runs agree; record it with AWET_BLESS=1");
                let demos = dir.path().join(format!("{task}.npz"));
                assert_eq!(got.as_str(), Some(fingerprint(task, &demos).as_str()), "{task}: two runs of the trainer differ on {class}");
            }
        }
    }
}
