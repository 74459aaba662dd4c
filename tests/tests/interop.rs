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

fn minari_peer(request: serde_json::Value) -> serde_json::Value {
    python_json("tests/python/minari_peer.py", &request)
}

/// Our demonstrations as a Minari dataset, read by `minari.load_dataset`: the same episodes,
/// steps, observations (the last next observation closing each episode), actions in the
/// environment's units, rewards; Gymnasium's spaces; the environment recovered from it.
#[test]
fn our_demonstrations_export_to_a_minari_dataset_minari_reads() {
    let dir = tempfile::tempdir().expect("tempdir");
    let s = |p: &Path| p.display().to_string();
    let (demos, root) = (dir.path().join("reacher.npz"), dir.path().join("minari"));
    ok(&["demos", "record", "--task", "reacher", "--episodes", "6", "--out", &s(&demos)]);
    ok(&["demos", "export", "--demos", &s(&demos), "--format", "minari", "--out", &s(&root)]);
    let v = minari_peer(serde_json::json!({"op": "compare", "root": s(&root), "dataset_id": "awet/reacher/expert-v0", "demos": s(&demos), "low": [-1.0, -1.0], "high": [1.0, 1.0]}));
    assert_eq!((v["episodes"].as_u64(), v["steps"].as_u64()), (Some(6), Some(300)), "{v}");
    for (k, tol) in [("observations", 0.0), ("next_observations", 0.0), ("rewards", 0.0), ("actions", 1e-7)] {
        let d = v["diffs"][k].as_f64().expect(k);
        assert!(d <= tol, "{k} differs by {d}: {v}");
    }
    assert_eq!(v["env"], "Reacher-v5", "{v}");
    assert_eq!(v["action_space"], "Box(-1.0, 1.0, (2,), float32)", "{v}");
    assert_eq!(v["truncated_last"], true, "{v}");
    // A second export to the same id is refused, and the first is left as it was.
    let out = awet(&["demos", "export", "--demos", &s(&demos), "--format", "minari", "--out", &s(&root)]);
    assert_eq!(out.status.code(), Some(64), "{}", String::from_utf8_lossy(&out.stderr));

    // FetchReach: Gymnasium's Dict observation (observation, achieved_goal, desired_goal), read
    // by Minari, and imported back to the same file.
    let fetch = dir.path().join("fetch_reach.npz");
    ok(&["demos", "record", "--task", "fetch_reach", "--episodes", "3", "--out", &s(&fetch)]);
    ok(&["demos", "export", "--demos", &s(&fetch), "--format", "minari", "--out", &s(&root)]);
    let v = minari_peer(serde_json::json!({"op": "compare", "root": s(&root), "dataset_id": "awet/fetch_reach/expert-v0", "demos": s(&fetch), "low": [-1.0, -1.0, -1.0, -1.0], "high": [1.0, 1.0, 1.0, 1.0], "recover": false}));
    assert!(v["observation_space"].as_str().is_some_and(|o| o.starts_with("Dict('achieved_goal'")), "{v}");
    for k in ["observations", "next_observations", "rewards", "actions"] {
        let d = v["diffs"][k].as_f64().expect(k);
        assert!(d <= 1e-7, "fetch_reach {k} differs by {d}: {v}");
    }
    let back = dir.path().join("fetch_back.npz");
    ok(&["demos", "import", "--minari", &s(&root.join("awet/fetch_reach/expert-v0")), "--task", "fetch_reach", "--out", &s(&back)]);
    let (a, b) = (awet_common::demos::DemoSet::load(&fetch, None).expect("ours"), awet_common::demos::DemoSet::load(&back, None).expect("back"));
    assert_eq!((a.observations.clone(), a.next_observations.clone(), a.rewards.clone()), (b.observations.clone(), b.next_observations.clone(), b.rewards.clone()));
    assert!(a.actions.iter().zip(&b.actions).all(|(x, y)| (x - y).abs() <= 1e-7), "actions go through float32");
}

/// Datasets made by Minari's own DataCollector (Reacher-v5: float64 observations; Pendulum-v1:
/// float32) import into demonstration files with the same values, and the learner trains on the
/// imported Reacher file.
#[test]
fn minari_datasets_import_and_train() {
    let dir = tempfile::tempdir().expect("tempdir");
    let s = |p: &Path| p.display().to_string();
    let root = dir.path().join("minari");
    for (env, task, id, low, high) in [("Reacher-v5", "reacher", "test/reacher/random-v0", -1.0, 1.0), ("Pendulum-v1", "pendulum", "test/pendulum/random-v0", -2.0, 2.0)] {
        let made = minari_peer(serde_json::json!({"op": "make", "root": s(&root), "env": env, "dataset_id": id, "episodes": 5, "seed": 3}));
        assert_eq!(made["episodes"], 5, "{made}");
        let out = dir.path().join(format!("{task}.npz"));
        ok(&["demos", "import", "--minari", &s(&root.join(id)), "--task", task, "--out", &s(&out)]);
        let act = vec![low; if task == "reacher" { 2 } else { 1 }];
        let hi = vec![high; act.len()];
        let v = minari_peer(serde_json::json!({"op": "compare", "root": s(&root), "dataset_id": id, "demos": s(&out), "low": act, "high": hi}));
        for k in ["observations", "next_observations", "rewards", "actions"] {
            let d = v["diffs"][k].as_f64().expect(k);
            assert!(d <= 1e-6, "{task}: {k} differs by {d}: {v}");
        }
        assert_eq!(v["steps"], 250, "{v}");
    }
    let imported = dir.path().join("reacher.npz");
    let run = short_run(dir.path(), "deploy/configs/reacher.toml", &[&format!("demos.path=\"{}\"", imported.display()), "demos.count=5"]);
    let report = awet_tests::procs::read_json(&run.join("report.json"));
    assert_eq!(report["episodes"], 2, "{report}");
}

/// Broken or hostile datasets are refused with exit 64, naming what is wrong, and write
/// nothing: another task's spaces, action bounds that are not the task's, an hdf5 dataset, a
/// truncated Arrow file, a NaN observation, a positive reward; and an existing --out.
#[test]
fn bad_minari_datasets_are_refused() {
    let dir = tempfile::tempdir().expect("tempdir");
    let s = |p: &Path| p.display().to_string();
    let (demos, root) = (dir.path().join("reacher.npz"), dir.path().join("minari"));
    ok(&["demos", "record", "--task", "reacher", "--episodes", "3", "--out", &s(&demos)]);
    let fresh = |name: &str| -> PathBuf {
        let id = format!("t/{name}-v0");
        ok(&["demos", "export", "--demos", &s(&demos), "--format", "minari", "--out", &s(&root), "--dataset-id", &id]);
        root.join(id)
    };
    let out = dir.path().join("out.npz");
    let refused = |dataset: &Path, task: &str, needle: &str| {
        let o = awet(&["demos", "import", "--minari", &s(dataset), "--task", task, "--out", &s(&out)]);
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(64), "{err}");
        assert!(err.contains(needle), "'{err}' does not say {needle}");
        assert!(!out.exists(), "nothing is written for a refused dataset");
    };
    refused(&fresh("other"), "pendulum", "observation space has 10 dimensions");
    refused(&fresh("dict"), "fetch_reach", "FetchReach's is a Dict");
    let edit = |d: &Path, from: &str, to: &str| {
        let m = d.join("data/metadata.json");
        let text = std::fs::read_to_string(&m).expect("metadata");
        assert!(text.contains(from), "{from} not in {text}");
        std::fs::write(&m, text.replacen(from, to, 1)).expect("write");
    };
    let bounds = fresh("bounds");
    edit(&bounds, r#"\"low\": [-1.0, -1.0]"#, r#"\"low\": [-3.0, -1.0]"#);
    refused(&bounds, "reacher", "action space spans");
    let h5 = fresh("hdf5");
    edit(&h5, r#""data_format": "arrow""#, r#""data_format": "hdf5""#);
    refused(&h5, "reacher", "hdf5");
    let cut = fresh("cut");
    let part = cut.join("data/1/part-0.arrow");
    let bytes = std::fs::read(&part).expect("part");
    std::fs::write(&part, &bytes[..bytes.len() / 2]).expect("cut");
    refused(&cut, "reacher", "episode 1");
    // A NaN and a positive reward, written through pyarrow-compatible files of our own export:
    // the values are patched in the IPC body (little-endian f64 of the first observation's
    // first value, found by its bytes).
    let patch = |name: &str, find: f64, put: f64| -> PathBuf {
        let d = fresh(name);
        let part = d.join("data/0/part-0.arrow");
        let mut bytes = std::fs::read(&part).expect("part");
        let needle = find.to_le_bytes();
        let at = bytes.windows(8).position(|w| w == needle).unwrap_or_else(|| panic!("{find} not in the file"));
        bytes[at..at + 8].copy_from_slice(&put.to_le_bytes());
        std::fs::write(&part, bytes).expect("patch");
        d
    };
    let set = awet_common::demos::DemoSet::load(&demos, None).expect("demos");
    refused(&patch("nan", set.observations[0], f64::NAN), "reacher", "non-finite");
    refused(&patch("reward", set.rewards[0], 0.5), "reacher", "reward 0.5");
    std::fs::write(&out, b"keep me").expect("write");
    let o = awet(&["demos", "import", "--minari", &s(&fresh("exists")), "--task", "reacher", "--out", &s(&out)]);
    assert_eq!(o.status.code(), Some(64));
    assert_eq!(std::fs::read(&out).expect("out"), b"keep me", "an existing --out is left alone");
}

/// README's "Bring your demonstrations" block, line by line as written, from a copy of the
/// repository's layout (the configs, `demos/reacher.npz` recorded first), with the test venv's
/// python and the built `awet` and `learner` first on PATH; the learner line gets a shortened
/// run appended (`--set online.episodes=2 …`).
#[test]
fn the_readme_minari_block_runs_as_written() {
    let readme = std::fs::read_to_string(repo_root().join("README.md")).expect("README.md");
    let section = readme.split("## Bring your demonstrations").nth(1).expect("the README section");
    let block = section.split("```sh\n").nth(1).and_then(|s| s.split("```").next()).expect("its sh block");
    let dir = tempfile::tempdir().expect("tempdir");
    let work = dir.path();
    std::fs::create_dir_all(work.join("deploy")).expect("mkdir");
    let status = Command::new("cp").arg("-r").arg(repo_root().join("deploy/configs")).arg(work.join("deploy/")).status().expect("cp");
    assert!(status.success());
    let demos = work.join("demos/reacher.npz");
    std::fs::create_dir_all(work.join("demos")).expect("mkdir");
    ok(&["demos", "record", "--task", "reacher", "--episodes", "10", "--out", &demos.display().to_string()]);
    let python = awet_tests::test_python();
    let path = format!(
        "{}:{}:{}",
        bin("awet").parent().expect("bin dir").display(),
        python.parent().expect("venv bin").display(),
        std::env::var("PATH").unwrap_or_default()
    );
    for line in block.lines().filter(|l| !l.trim().is_empty()) {
        let line = if line.starts_with("learner ") {
            format!("{line} --set online.episodes=2 --set offline.critic_steps=50 --set offline.actor_steps=50 --set eval.episodes=2 --set eval.every=2 --set demos.count=10")
        } else {
            line.to_owned()
        };
        let out = Command::new("bash").args(["-c", &line]).current_dir(work).env("PATH", &path).output().expect("bash");
        assert!(out.status.success(), "`{line}` failed: {}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
        if line.contains("load_dataset") {
            assert_eq!(String::from_utf8_lossy(&out.stdout).trim(), "10", "the dataset's episodes");
        }
    }
    assert!(work.join("runs/mine/report.json").exists(), "the learner ran on the imported file");
}
