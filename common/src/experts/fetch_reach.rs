//! FetchReach expert: a proportional step of the mocap toward the goal.
//!
//! ```text
//! a_xyz = clip(K (goal − grip) / 0.05, −1, 1),   a_gripper = 0
//! ```

use crate::policy::Policy;
use crate::tasks::AnyEnv;

/// Gain on the position error, in units of the action's 0.05 m step.
const K: f64 = 1.0;

/// Proportional mocap control.
#[derive(Debug, Clone, Copy, Default)]
pub struct FetchReachExpert;

impl Policy for FetchReachExpert {
    fn act(&mut self, env: &AnyEnv, out: &mut [f64]) {
        let AnyEnv::FetchReach(env) = env else { return super::wrong_task(out) };
        let (grip, goal) = env.points();
        for i in 0..3 {
            out[i] = (K * (goal[i] - grip[i]) / 0.05).clamp(-1.0, 1.0);
        }
        out[3] = 0.0;
    }
}
