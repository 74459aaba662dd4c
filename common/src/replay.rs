//! Replays an exact state and a list of actions: what `awet env replay` prints, one JSON line
//! per step, `{"obs": [...], "reward": r, "distance": d}`. Users compare it with Gymnasium.

use serde::Serialize;

use crate::tasks::{AnyEnv, Env, EnvError, PhysState};

/// One replayed step.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct ReplayStep {
    pub obs: Vec<f64>,
    pub reward: f64,
    pub distance: f64,
}

/// Puts `env` in `state`, returns the initial observation, then applies every action.
pub fn replay(
    env: &mut AnyEnv,
    state: &PhysState,
    actions: &[Vec<f64>],
) -> Result<(Vec<f64>, Vec<ReplayStep>), EnvError> {
    env.set_state(state)?;
    let initial = env.observation().to_vec();
    let mut steps = Vec::with_capacity(actions.len());
    for a in actions {
        let out = env.step(a)?;
        steps.push(ReplayStep { obs: env.observation().to_vec(), reward: out.reward, distance: out.distance });
    }
    Ok((initial, steps))
}
