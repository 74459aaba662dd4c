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

/// One GET of `path` from `addr` over HTTP/1.1: the status line and the body.
fn http_get(addr: &str, path: &str) -> (String, String) {
    use std::io::{Read, Write};
    let mut s = std::net::TcpStream::connect(addr).unwrap_or_else(|e| panic!("connect {addr}: {e}"));
    s.set_read_timeout(Some(std::time::Duration::from_secs(10))).expect("timeout");
    write!(s, "GET {path} HTTP/1.1\r\nHost: {addr}\r\nConnection: close\r\n\r\n").expect("send");
    let mut raw = Vec::new();
    s.read_to_end(&mut raw).expect("read");
    let text = String::from_utf8(raw).expect("utf-8");
    let (head, body) = text.split_once("\r\n\r\n").expect("an HTTP response");
    let body = if head.to_ascii_lowercase().contains("transfer-encoding: chunked") { unchunk(body) } else { body.to_owned() };
    (head.lines().next().unwrap_or_default().to_owned(), body)
}

fn unchunk(mut body: &str) -> String {
    let mut out = String::new();
    while let Some((size, rest)) = body.split_once("\r\n") {
        let n = usize::from_str_radix(size.trim(), 16).expect("a chunk size");
        if n == 0 {
            break;
        }
        out.push_str(&rest[..n]);
        body = &rest[n + 2..];
    }
    out
}

/// The samples of each text, parsed by prometheus_client: `(name, labels, value)`.
fn parse_exposition(texts: &[String]) -> Vec<Vec<(String, serde_json::Value, f64)>> {
    let v = python_json("tests/python/prom_parse.py", &serde_json::json!({ "texts": texts }));
    v.as_array()
        .expect("a list")
        .iter()
        .map(|t| {
            t.as_array()
                .expect("samples")
                .iter()
                .map(|s| (s["name"].as_str().expect("name").to_owned(), s["labels"].clone(), s["value"].as_f64().expect("value")))
                .collect()
        })
        .collect()
}

fn value(samples: &[(String, serde_json::Value, f64)], name: &str, labels: serde_json::Value) -> Option<f64> {
    samples.iter().find(|(n, l, _)| n == name && *l == labels).map(|s| s.2)
}

/// Scrapes `addr` until `ready` holds of the parsed samples (at most 300 s), then once more
/// 2 s later; returns both.
fn two_scrapes(addr: &str, ready: impl Fn(&[(String, serde_json::Value, f64)]) -> bool) -> [Vec<(String, serde_json::Value, f64)>; 2] {
    let start = std::time::Instant::now();
    let first = loop {
        if let Ok(s) = std::panic::catch_unwind(|| http_get(addr, "/metrics")) {
            assert!(s.0.contains("200"), "{}", s.0);
            let parsed = parse_exposition(&[s.1]).remove(0);
            if ready(&parsed) {
                break parsed;
            }
        }
        assert!(start.elapsed().as_secs() < 300, "the metrics never showed an online run");
        std::thread::sleep(std::time::Duration::from_millis(500));
    };
    std::thread::sleep(std::time::Duration::from_secs(2));
    let second = parse_exposition(&[http_get(addr, "/metrics").1]).remove(0);
    [first, second]
}

/// Counters never go down between two scrapes, and every sample is a finite number.
fn check_counters(a: &[(String, serde_json::Value, f64)], b: &[(String, serde_json::Value, f64)]) {
    for (name, labels, v) in a.iter().chain(b) {
        assert!(v.is_finite(), "{name} {labels} = {v}");
    }
    for (name, labels, v) in a.iter().filter(|s| s.0.ends_with("_total")) {
        let later = value(b, name, labels.clone()).unwrap_or_else(|| panic!("{name} {labels} went missing"));
        assert!(later >= *v, "counter {name} {labels} went down: {v} → {later}");
    }
}

/// `learner --metrics` in service mode, with a gRPC actor: scraped twice while it trains and
/// parsed by prometheus_client, the endpoint shows the online phase, updates, the actor's kept
/// rollouts, D_A and D_E, the critics' losses, mean Qs, the checkpoint's age and an evaluation;
/// a second learner asked for the same metrics address fails naming it. SIGTERM ends the run.
#[test]
fn the_service_serves_prometheus_metrics_while_it_trains() {
    use awet_tests::procs::{actor, free_port, learner};
    let dir = tempfile::tempdir().expect("tempdir");
    let metrics = format!("127.0.0.1:{}", free_port());
    let run_dir = dir.path().join("run");
    let root = repo_root();
    let mut cmd = Command::new(bin("learner"));
    cmd.current_dir(&root)
        .args(["--config", "deploy/configs/pendulum.toml", "--listen", "127.0.0.1:0", "--metrics", &metrics, "--run-dir"])
        .arg(&run_dir)
        .args(["--set", "actors.local=0", "--set", "online.episodes=2000", "--set", "eval.every=2", "--set", "eval.episodes=2"])
        .args(["--set", "offline.critic_steps=100", "--set", "offline.actor_steps=100", "--set", "checkpoint.every=2"]);
    let l = awet_tests::procs::Proc::spawn("learner", cmd);
    let url = format!("http://{}", awet_tests::procs::wait_for_address(&run_dir, &l, std::time::Duration::from_secs(120)));
    let a = actor(0, &url, "grpc");
    let [first, second] = two_scrapes(&metrics, |s| {
        value(s, "awet_phase", serde_json::json!({"phase": "online"})) == Some(1.0)
            && value(s, "awet_eval_episodes_kept", serde_json::json!({})).is_some_and(|v| v >= 2.0)
            && value(s, "awet_checkpoint_age_seconds", serde_json::json!({})).is_some()
    });
    check_counters(&first, &second);
    let one = |name: &str, labels: serde_json::Value| value(&second, name, labels.clone()).unwrap_or_else(|| panic!("no {name} {labels}"));
    let kept = one("awet_episodes_total", serde_json::json!({"outcome": "kept"}));
    assert!(kept >= 2.0);
    assert!(one("awet_rollouts_total", serde_json::json!({"actor": "0", "outcome": "kept"})) >= 2.0);
    assert!(one("awet_updates_total", serde_json::json!({})) >= 100.0, "one update per kept step");
    assert!(one("awet_policy_version", serde_json::json!({})) >= 1.0);
    assert_eq!(one("awet_agent_buffer_transitions", serde_json::json!({})) % 50.0, 0.0, "whole episodes of 50 steps");
    assert!(one("awet_expert_buffer_transitions", serde_json::json!({})) > 0.0);
    assert!(one("awet_critic_loss", serde_json::json!({"critic": "2"})) > 0.0);
    one("awet_q_mean", serde_json::json!({"batch": "expert"}));
    one("awet_advantage_weight", serde_json::json!({}));
    one("awet_eval_success_rate", serde_json::json!({}));
    assert_eq!(one("awet_phase", serde_json::json!({"phase": "pretrain-critic"})), 0.0);

    // The address is taken: a second learner says which one and exits.
    let out = Command::new(bin("learner"))
        .current_dir(&root)
        .args(["--config", "deploy/configs/pendulum.toml", "--listen", "127.0.0.1:0", "--metrics", &metrics, "--run-dir"])
        .arg(dir.path().join("run2"))
        .args(["--set", "actors.local=0"])
        .output()
        .expect("second learner");
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && err.contains(&metrics), "a taken metrics address: {err}");
    let bad = Command::new(bin("learner")).args(["--config", "deploy/configs/pendulum.toml", "--metrics", "localhost"]).output().expect("bad address");
    assert_eq!(bad.status.code(), Some(64), "{}", String::from_utf8_lossy(&bad.stderr));

    l.signal("TERM");
    let (ok, log) = l.finish(std::time::Duration::from_secs(60));
    assert!(ok, "the learner did not stop cleanly: {log}");
    a.kill();
}

/// The single-process trainer serves the same endpoint: its online phase, kept episodes and
/// updates, an evaluation; a requested stop ends the run.
#[test]
fn the_trainer_serves_prometheus_metrics_while_it_trains() {
    let dir = tempfile::tempdir().expect("tempdir");
    let root = repo_root();
    let probe = Config::load(&root.join("deploy/configs/pendulum.toml"), &[]).expect("config");
    let overrides: Vec<String> = ["online.episodes=2000", "eval.every=2", "eval.episodes=2", "offline.critic_steps=100", "offline.actor_steps=100"]
        .iter()
        .map(|s| s.to_string())
        .chain([format!("demos.path=\"{}\"", root.join(&probe.demos.path).display())])
        .collect();
    let mut cfg = Config::load(&root.join("deploy/configs/pendulum.toml"), &overrides).expect("config");
    let port = awet_tests::procs::free_port();
    let metrics = format!("127.0.0.1:{port}");
    cfg.service.metrics = Some(metrics.parse().expect("addr"));
    let stop = awet_common::shutdown::Shutdown::new();
    let (run, stop2) = (dir.path().join("run"), stop.clone());
    let thread = std::thread::spawn(move || trainer::run(&cfg, &run, false, &stop2).map(|_| ()).map_err(|e| e.to_string()));
    let [first, second] = two_scrapes(&metrics, |s| {
        value(s, "awet_phase", serde_json::json!({"phase": "online"})) == Some(1.0)
            && value(s, "awet_eval_episodes_kept", serde_json::json!({})).is_some_and(|v| v >= 2.0)
    });
    check_counters(&first, &second);
    assert!(value(&second, "awet_episodes_total", serde_json::json!({"outcome": "kept"})).is_some_and(|v| v >= 2.0));
    assert!(value(&second, "awet_updates_total", serde_json::json!({})).is_some_and(|v| v >= 100.0));
    assert!(value(&second, "awet_updates_per_second", serde_json::json!({})).is_some_and(|v| v > 0.0));
    stop.trigger();
    let result = thread.join().expect("the trainer thread");
    assert!(result.as_ref().is_err_and(|e| e.contains("stopped")), "{result:?}");
}
