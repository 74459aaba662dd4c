//! Using a trained policy elsewhere: `policy.onnx` (written by the learner) and `awet export`'s
//! ONNX and safetensors files, read by onnxruntime and safetensors + numpy in the test venv
//! (`tests/python/export_check.py`), give the actions `awet act` gives (what `awet eval` sends
//! the task) on 1 000 random observations.

use std::path::{Path, PathBuf};
use std::process::Command;

use awet_common::npy::Array;
use awet_learner::config::Config;
use awet_learner::trainer;
use awet_tests::procs::bin;
use awet_tests::{python_json, repo_root};
use rand::{Rng, SeedableRng};

/// A short real run of `config` (its offline stage cut short, 2 online episodes).
fn short_run(dir: &Path, config: &str, extra: &[&str]) -> PathBuf {
    let root = repo_root();
    let probe = Config::load(&root.join(config), &[]).expect("config");
    let mut overrides: Vec<String> = [
        "offline.critic_steps=50",
        "offline.actor_steps=50",
        "online.episodes=2",
        "eval.every=2",
        "eval.episodes=2",
    ]
    .iter()
    .map(|s| s.to_string())
    .collect();
    overrides.push(format!("demos.path=\"{}\"", root.join(&probe.demos.path).display()));
    overrides.extend(extra.iter().map(|s| s.to_string()));
    let cfg = Config::load(&root.join(config), &overrides).expect("config with overrides");
    let run = dir.join(format!("run-{}-{}", cfg.task, extra.len()));
    trainer::run(&cfg, &run, false, &awet_common::shutdown::Shutdown::new()).expect("training run");
    run
}

fn awet(args: &[&str]) -> std::process::Output {
    Command::new(bin("awet")).args(args).output().expect("run awet")
}

fn ok(args: &[&str]) {
    let out = awet(args);
    assert!(out.status.success(), "awet {args:?} failed: {}", String::from_utf8_lossy(&out.stderr));
}

/// Exports `run`'s policy both ways and checks both files in Python against `awet act`.
fn round_trip(run: &Path, obs_dim: usize, scale: f64) -> serde_json::Value {
    let policy = run.join("policy.npz");
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
    let obs: Vec<f64> = (0..1000 * obs_dim).map(|_| scale * rng.random_range(-1.0..1.0)).collect();
    let obs_path = run.join("obs.npy");
    std::fs::write(&obs_path, Array::f64(vec![1000, obs_dim], obs).to_npy()).expect("write obs");
    let (acts, onnx, st) = (run.join("act.npy"), run.join("export.onnx"), run.join("export.safetensors"));
    let s = |p: &Path| p.display().to_string();
    ok(&["act", "--policy", &s(&policy), "--obs", &s(&obs_path), "--out", &s(&acts)]);
    ok(&["export", "--policy", &s(&policy), "--format", "onnx", "--out", &s(&onnx)]);
    ok(&["export", "--policy", &s(&policy), "--format", "safetensors", "--out", &s(&st)]);
    assert_eq!(
        std::fs::read(&onnx).expect("export.onnx"),
        std::fs::read(run.join("policy.onnx")).expect("the learner's policy.onnx"),
        "the learner's policy.onnx is the one `awet export` writes"
    );
    python_json(
        "tests/python/export_check.py",
        &serde_json::json!({"onnx": s(&run.join("policy.onnx")), "safetensors": s(&st), "obs": s(&obs_path), "actions": s(&acts)}),
    )
}

fn assert_close(v: &serde_json::Value) {
    eprintln!("onnxruntime {} and numpy {} from awet act at most", v["onnx_max_abs_diff"], v["safetensors_max_abs_diff"]);
    for key in ["onnx_max_abs_diff", "safetensors_max_abs_diff"] {
        let d = v[key].as_f64().expect(key);
        assert!(d <= 1e-5, "{key} = {d}: {v}");
    }
    // Not a constant policy: the comparison means something.
    assert!(v["actions_spread"].as_f64().expect("spread") > 1e-3, "{v}");
    assert_eq!(v["onnx"]["inputs"], serde_json::json!(["observation"]));
    assert_eq!(v["onnx"]["outputs"], serde_json::json!(["action"]));
}

/// A Reacher AWET-TD3 run's policy (input scaling folded in) and a Pendulum SAC run's
/// (Gaussian head, torque in ±2 N·m) round-trip through ONNX and safetensors.
#[test]
fn exported_policies_give_our_actions_in_onnxruntime_and_numpy() {
    let dir = tempfile::tempdir().expect("tempdir");
    let reacher = short_run(dir.path(), "deploy/configs/reacher.toml", &[]);
    let v = round_trip(&reacher, 10, 1.0);
    assert_close(&v);
    assert_eq!(v["onnx"]["metadata"]["task"], "reacher");
    let names = v["safetensors"]["names"].as_array().expect("names");
    assert!(names.contains(&serde_json::json!("actor.mu.0.weight")) && names.contains(&serde_json::json!("actor.mu.4.bias")), "{names:?}");

    let sac = short_run(dir.path(), "deploy/configs/pendulum.toml", &["algo=\"sac\""]);
    let v = round_trip(&sac, 3, 8.0);
    assert_close(&v);
    assert!(v["actions_max_abs"].as_f64().expect("max") <= 2.0 + 1e-6, "{v}");
    assert_eq!(v["safetensors"]["metadata"]["policy"], "sac");
    let names = v["safetensors"]["names"].as_array().expect("names");
    assert!(names.contains(&serde_json::json!("actor.log_std.weight")) && names.contains(&serde_json::json!("actor.latent_pi.2.bias")), "{names:?}");
}

/// Bad input is refused with exit 64 and a message naming the file, and writes nothing: a
/// policy for another task, a truncated policy file, observations of the wrong width or with a
/// NaN, a run directory without its config and no --task.
#[test]
fn export_and_act_refuse_bad_input() {
    let dir = tempfile::tempdir().expect("tempdir");
    let p = dir.path();
    let s = |p: &Path| p.display().to_string();
    let policy = p.join("policy.npz");
    awet_common::mlp::MlpPolicy::from_layers(vec![(vec![3, 1], vec![0.5, -0.5, 0.1], vec![0.0])]).save(&policy).expect("save");
    let refused = |args: &[&str], needle: &str| {
        let out = awet(args);
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(64), "awet {args:?}: {err}");
        assert!(err.contains(needle), "awet {args:?}: '{err}' does not name {needle}");
    };
    let out = p.join("out.onnx");
    refused(&["export", "--policy", &s(&policy), "--format", "onnx", "--out", &s(&out)], "config.toml");
    refused(&["export", "--policy", &s(&policy), "--task", "reacher", "--format", "onnx", "--out", &s(&out)], "reacher has 10");
    let bytes = std::fs::read(&policy).expect("read");
    let cut = p.join("cut.npz");
    std::fs::write(&cut, &bytes[..bytes.len() / 2]).expect("write");
    refused(&["export", "--policy", &s(&cut), "--task", "pendulum", "--format", "safetensors", "--out", &s(&out)], "cut.npz");
    assert!(!out.exists(), "nothing is written for refused input");
    let wide = p.join("wide.npy");
    std::fs::write(&wide, Array::f64(vec![2, 4], vec![0.0; 8]).to_npy()).expect("write");
    refused(&["act", "--policy", &s(&policy), "--task", "pendulum", "--obs", &s(&wide), "--out", &s(&p.join("a.npy"))], "wide.npy");
    let nan = p.join("nan.npy");
    std::fs::write(&nan, Array::f64(vec![1, 3], vec![0.0, f64::NAN, 0.0]).to_npy()).expect("write");
    refused(&["act", "--policy", &s(&policy), "--task", "pendulum", "--obs", &s(&nan), "--out", &s(&p.join("a.npy"))], "nan.npy");
    assert!(!p.join("a.npy").exists());
}

/// The Python block of README's "Use the policy elsewhere", run as written (in a directory
/// whose `runs/reacher-seed0` holds a real Reacher run), prints one action of 2 finite values.
#[test]
fn the_readme_onnx_snippet_runs_as_written() {
    let readme = std::fs::read_to_string(repo_root().join("README.md")).expect("README.md");
    let section = readme.split("## Use the policy elsewhere").nth(1).expect("the README section");
    let snippet = section.split("```python\n").nth(1).and_then(|s| s.split("```").next()).expect("its python block");
    let dir = tempfile::tempdir().expect("tempdir");
    let run = short_run(dir.path(), "deploy/configs/reacher.toml", &[]);
    std::fs::create_dir_all(dir.path().join("runs")).expect("mkdir");
    std::fs::rename(&run, dir.path().join("runs/reacher-seed0")).expect("move the run");
    let out = Command::new(awet_tests::test_python()).arg("-c").arg(snippet).current_dir(dir.path()).output().expect("python");
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "the README snippet failed: {}", String::from_utf8_lossy(&out.stderr));
    let values: Vec<f64> =
        text.replace(['[', ']'], " ").split_whitespace().map(|v| v.parse().expect("a number")).collect();
    assert!(values.len() == 2 && values.iter().all(|v| v.is_finite() && v.abs() <= 1.0), "printed {text}");
}
