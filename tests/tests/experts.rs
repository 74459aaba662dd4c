//! The scripted experts meet their success floors under the paper's protocol (§7, 100 test
//! episodes), and the simulator turns instability into an error.

use awet_common::eval::evaluate;
use awet_common::experts::expert_for;
use awet_common::tasks::{AnyEnv, Env, EnvError, PhysState, TaskName};

fn success(task: TaskName) -> f64 {
    let mut env = AnyEnv::new(task).expect("make the task");
    let report = evaluate(&mut env, expert_for(task).as_mut(), 100, 0);
    assert_eq!(report.failed_episodes, 0);
    report.success_rate
}

/// Pendulum expert: at least 95% over 100 episodes.
#[test]
fn pendulum_expert_floor() {
    let s = success(TaskName::Pendulum);
    assert!(s >= 0.95, "{s}");
}

/// Reacher expert: at least 95% over 100 episodes.
#[test]
fn reacher_expert_floor() {
    let s = success(TaskName::Reacher);
    assert!(s >= 0.95, "{s}");
}

/// FetchReach expert: at least 99% over 100 episodes.
#[test]
fn fetch_reach_expert_floor() {
    let s = success(TaskName::FetchReach);
    assert!(s >= 0.99, "{s}");
}

/// Pusher expert, on the restored model (spec §6): at least 85% over 100 episodes.
#[test]
fn pusher_expert_floor() {
    let s = success(TaskName::Pusher);
    assert!(s >= 0.85, "{s}");
}

/// A blown-up state is an error for the episode, never a NaN observation or a crash.
#[test]
fn instability_is_an_error() {
    let mut env = AnyEnv::new(TaskName::Pusher).expect("make the task");
    env.reset(0).expect("reset");
    let PhysState::Mujoco { qpos, mut qvel } = env.state() else { unreachable!() };
    qvel[0] = 1e30;
    env.set_state(&PhysState::Mujoco { qpos, qvel }).expect("finite state is accepted");
    let err = (0..10).find_map(|_| env.step(&[0.0; 7]).err());
    assert!(matches!(err, Some(EnvError::Unstable(_))), "{err:?}");
    assert!(matches!(env.step(&[f64::INFINITY; 7]), Err(EnvError::ActionNotFinite { index: 0, .. })));
}
