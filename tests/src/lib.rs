//! Harness for the integration tests: the cached Python venv with Gymnasium (made on first use
//! by `deploy/test-venv.sh`), and a bridge that replays states and actions in Gymnasium's own
//! environments (`tests/python/gym_replay.py`).

use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};

use awet_common::tasks::{PhysState, TaskName};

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
    let request = serde_json::json!({
        "task": task.as_str(),
        "cases": cases.iter().map(|c| serde_json::json!({"state": c.state, "actions": c.actions})).collect::<Vec<_>>(),
    });
    let mut child = Command::new(test_python())
        .arg(repo_root().join("tests/python/gym_replay.py"))
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .spawn()
        .expect("start the Gymnasium replay");
    child
        .stdin
        .take()
        .expect("stdin")
        .write_all(request.to_string().as_bytes())
        .expect("send the cases");
    let out = child.wait_with_output().expect("Gymnasium replay");
    assert!(out.status.success(), "the Gymnasium replay failed");
    serde_json::from_slice(&out.stdout).expect("Gymnasium replay output is JSON")
}
