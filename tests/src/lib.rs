//! Harness for the integration tests: the cached Python venv with Gymnasium (made on first use
//! by `deploy/test-venv.sh`), and a bridge that replays states and actions in Gymnasium's own
//! environments (`tests/python/gym_replay.py`).

use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};

use awet_common::tasks::{PhysState, TaskName};

pub mod inproc;
pub mod procs;
pub mod raw;

/// The repository root.
pub fn repo_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

/// The test venv's python, making the venv first if needed.
pub fn test_python() -> PathBuf {
    let out = Command::new("bash")
        .arg(repo_root().join("deploy/test-venv.sh"))
        .stderr(Stdio::inherit())
        .output()
        .expect("run deploy/test-venv.sh");
    assert!(out.status.success(), "deploy/test-venv.sh failed");
    PathBuf::from(String::from_utf8_lossy(&out.stdout).trim())
}

/// One replay: a state and the actions (task units) to apply from it.
#[derive(Debug, Clone)]
pub struct Case {
    pub state: PhysState,
    pub actions: Vec<Vec<f64>>,
}

/// Gymnasium's observations for every case: the one after the state is set, then one per action.
pub fn gymnasium_replay(task: TaskName, cases: &[Case]) -> Vec<Vec<Vec<f64>>> {
    let mut request = serde_json::json!({
        "task": task.as_str(),
        "cases": cases.iter().map(|c| serde_json::json!({"state": c.state, "actions": c.actions})).collect::<Vec<_>>(),
    });
    // Our Pusher is Gymnasium's on our model file (spec §6): `gym.make("Pusher-v5", xml_file=…)`.
    if task == TaskName::Pusher {
        let xml = awet_common::tasks::assets_dir().join(awet_common::tasks::PUSHER_MODEL_FILE);
        request["xml_file"] = serde_json::Value::String(xml.canonicalize().unwrap_or(xml).display().to_string());
    }
    serde_json::from_value(python_json("tests/python/gym_replay.py", &request)).expect("Gymnasium replay output")
}

/// Runs a test-peer script (path relative to the repository) in the test venv with `request` as
/// JSON on stdin and returns its JSON output.
pub fn python_json(script: &str, request: &serde_json::Value) -> serde_json::Value {
    let mut child = Command::new(test_python())
        .arg(repo_root().join(script))
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .spawn()
        .unwrap_or_else(|e| panic!("start {script}: {e}"));
    child
        .stdin
        .take()
        .expect("stdin")
        .write_all(request.to_string().as_bytes())
        .expect("send the request");
    let out = child.wait_with_output().unwrap_or_else(|e| panic!("{script}: {e}"));
    assert!(out.status.success(), "{script} failed");
    serde_json::from_slice(&out.stdout).unwrap_or_else(|e| panic!("{script} output is not JSON: {e}"))
}

/// A fingerprint of a single-process run's output: `metrics.jsonl` and `eval.jsonl` without
/// their wall times, and the arrays of `policy.npz`. Two runs with the same fingerprint computed
/// the same thing bit for bit.
pub fn fingerprint_run(run: &Path) -> String {
    use sha2::{Digest, Sha256};
    /// Removes the wall-clock fields, the only ones allowed to differ between runs.
    fn strip_times(v: &mut serde_json::Value) {
        if let Some(map) = v.as_object_mut() {
            map.retain(|k, _| !k.contains("seconds"));
            map.values_mut().for_each(strip_times);
        }
    }
    let mut h = Sha256::new();
    for file in ["metrics.jsonl", "eval.jsonl"] {
        let text = std::fs::read_to_string(run.join(file)).unwrap_or_else(|e| panic!("{file}: {e}"));
        for line in text.lines() {
            let mut v: serde_json::Value = serde_json::from_str(line).expect("a JSON line");
            strip_times(&mut v);
            h.update(v.to_string().as_bytes());
            h.update(b"\n");
        }
    }
    let npz = std::fs::File::open(run.join("policy.npz")).expect("policy.npz");
    for (name, array) in awet_common::npy::read_npz(npz, 1 << 30).expect("policy.npz is an npz") {
        h.update(name.as_bytes());
        h.update(array.expect("a readable array").to_npy());
    }
    format!("{:x}", h.finalize())
}
