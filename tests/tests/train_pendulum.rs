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
    for f in ["config.toml", "metrics.jsonl", "eval.jsonl", "policy.npz", "policy.onnx", "report.json", "curves.svg"] {
        assert!(run.join(f).exists(), "{f} missing");
    }
    // The run's curves: success and return, one line each, a point per evaluation (after the
    // offline stage, at 25, at 50).
    let svg = std::fs::read_to_string(run.join("curves.svg")).expect("curves.svg");
    let lines: Vec<&str> = svg.lines().filter(|l| l.starts_with("<polyline")).collect();
    assert_eq!(lines.len(), 2, "{svg}");
    for l in lines {
        assert_eq!(l.split("points=\"").nth(1).and_then(|p| p.split('"').next()).map(|p| p.split(' ').count()), Some(3), "{l}");
    }
    assert_eq!(report.episodes, 50);
    assert!(report.success_rate >= 0.8, "success {} after 50 episodes", report.success_rate);
    // The best of the run's evaluations (after the offline stage, at 25, at 50) and where it
    // came, beside the final one.
    let curve: Vec<(usize, f64)> = std::fs::read_to_string(run.join("eval.jsonl"))
        .expect("eval.jsonl")
        .lines()
        .map(|l| serde_json::from_str::<serde_json::Value>(l).expect("a line"))
        .map(|v| (v["episodes_kept"].as_u64().expect("episodes") as usize, v["success_rate"].as_f64().expect("success")))
        .collect();
    let top = curve.iter().map(|p| p.1).fold(f64::MIN, f64::max);
    let first = curve.iter().find(|p| p.1 == top).map(|p| p.0);
    assert_eq!((report.best_success_rate, report.best_at_episode), (Some(top), first), "{curve:?}");
    assert!(top >= report.success_rate);
}
