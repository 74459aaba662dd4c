//! Smoke tests of the `awet` binary: replay output, eval JSON, demo recording, and exit code 64
//! with a clear message for bad input.

use std::process::{Command, Output};

fn awet(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_awet")).args(args).output().expect("run awet")
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

/// `awet env replay` prints one {"obs", "reward", "distance"} line per action.
#[test]
fn replay_prints_one_line_per_step() {
    let dir = tempfile::tempdir().expect("tempdir");
    let state = dir.path().join("state.json");
    let actions = dir.path().join("actions.json");
    std::fs::write(&state, r#"{"theta": 0.5, "theta_dot": -1.0}"#).expect("write");
    std::fs::write(&actions, "[[3.0], [0.0], [-1.0]]").expect("write");
    let out = awet(&["env", "replay", "--task", "pendulum", "--state"]
        .iter()
        .copied()
        .chain([state.to_str().expect("utf-8"), "--actions", actions.to_str().expect("utf-8")])
        .collect::<Vec<_>>());
    assert!(out.status.success(), "{}", stderr(&out));
    let lines: Vec<serde_json::Value> = String::from_utf8_lossy(&out.stdout)
        .lines()
        .map(|l| serde_json::from_str(l).expect("JSON line"))
        .collect();
    assert_eq!(lines.len(), 3);
    let thdot = -1.0 + (15.0 * 0.5f64.sin() + 6.0) * 0.05;
    assert_eq!(lines[0]["obs"][2].as_f64(), Some(thdot));
    assert_eq!(lines[0]["reward"].as_f64(), Some(-(0.25 + 0.1 + 0.004)));
    assert!(lines[2]["distance"].as_f64().is_some());
}

/// Bad input exits 64 and names the problem: unknown task, wrong action length, bad state file.
#[test]
fn bad_input_exits_64_with_a_message() {
    let out = awet(&["eval", "--task", "cartpole"]);
    assert_eq!(out.status.code(), Some(64));
    assert!(stderr(&out).contains("unknown task 'cartpole'"), "{}", stderr(&out));

    let dir = tempfile::tempdir().expect("tempdir");
    let state = dir.path().join("state.json");
    let actions = dir.path().join("actions.json");
    std::fs::write(&state, r#"{"theta": 0.5, "theta_dot": 0.0}"#).expect("write");
    std::fs::write(&actions, "[[1.0, 2.0]]").expect("write");
    let (s, a) = (state.to_str().expect("utf-8"), actions.to_str().expect("utf-8"));
    let out = awet(&["env", "replay", "--task", "pendulum", "--state", s, "--actions", a]);
    assert_eq!(out.status.code(), Some(64));
    assert!(stderr(&out).contains("action has 2 components, pendulum expects 1"), "{}", stderr(&out));

    std::fs::write(&state, r#"{"qpos": [0.0]}"#).expect("write");
    let out = awet(&["env", "replay", "--task", "pendulum", "--state", s, "--actions", a]);
    assert_eq!(out.status.code(), Some(64));
    assert!(stderr(&out).contains(&format!("the state file {s} is not valid")), "{}", stderr(&out));

    let out = awet(&["eval", "--task", "pendulum", "--policy", "genius"]);
    assert_eq!(out.status.code(), Some(64));
    assert!(stderr(&out).contains("unknown --policy 'genius'"), "{}", stderr(&out));
}

/// `awet eval --json` prints the documented keys; `awet demos record` writes a file that
/// `awet demos check` accepts.
#[test]
fn eval_json_and_demo_recording() {
    let out = awet(&["eval", "--task", "pendulum", "--episodes", "5", "--seed", "1", "--json"]);
    assert!(out.status.success(), "{}", stderr(&out));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).expect("JSON");
    for key in ["success_rate", "mean_return", "mean_final_distance", "episodes"] {
        assert!(v.get(key).is_some(), "missing {key}: {v}");
    }
    assert_eq!(v["episodes"].as_u64(), Some(5));

    let dir = tempfile::tempdir().expect("tempdir");
    let file = dir.path().join("demos/pendulum.npz");
    let f = file.to_str().expect("utf-8");
    let out = awet(&["demos", "record", "--task", "pendulum", "--episodes", "4", "--out", f]);
    assert!(out.status.success(), "{}", stderr(&out));
    let out = awet(&["demos", "check", f, "--task", "pendulum"]);
    assert!(out.status.success(), "{}", stderr(&out));
    assert!(String::from_utf8_lossy(&out.stdout).contains("4 demos of pendulum, 200 steps"));
    let out = awet(&["demos", "check", f, "--task", "reacher"]);
    assert_eq!(out.status.code(), Some(64));
}
