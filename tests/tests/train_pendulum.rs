//! A shortened, seeded AWET run on Pendulum through the single-process trainer: 50 online
//! episodes after the full offline stage, then the §7 evaluation (50 test episodes here).

use awet_learner::config::Config;
use awet_learner::trainer;
use awet_tests::repo_root;

/// AWET (TD3, paper preset) learns Pendulum within 50 kept episodes, and the run directory has
/// what it should.
#[test]
fn awet_learns_pendulum_in_50_episodes() {
    let dir = tempfile::tempdir().expect("tempdir");
    let demos = dir.path().join("pendulum.npz");
    let overrides: Vec<String> = [
        "online.episodes=50".to_owned(),
        "eval.every=25".to_owned(),
        "eval.episodes=50".to_owned(),
        format!("demos.path=\"{}\"", demos.display()),
    ]
    .into();
    let cfg = Config::load(&repo_root().join("deploy/configs/pendulum.toml"), &overrides).expect("config");
    let run = dir.path().join("run");
    let report = trainer::run(&cfg, &run, false, &awet_common::shutdown::Shutdown::new()).expect("training run");
    assert!(demos.exists(), "the missing demos were recorded");
    for f in ["config.toml", "metrics.jsonl", "eval.jsonl", "policy.npz", "report.json"] {
        assert!(run.join(f).exists(), "{f} missing");
    }
    assert_eq!(report.episodes, 50);
    assert!(report.success_rate >= 0.8, "success {} after 50 episodes", report.success_rate);
}
