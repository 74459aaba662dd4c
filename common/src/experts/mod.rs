//! Scripted experts, one per task, with no learning: they record the demonstrations AWET learns
//! from.
//!
//! - Pendulum: energy-shaping swing-up, then LQR (discrete Riccati on the linearized dynamics
//!   with the task's own cost weights) near the top.
//! - Reacher: operational-space control of the fingertip through MuJoCo's Jacobian and mass
//!   matrix.
//! - Pusher: operational-space control of the claw's position and orientation: hover over the
//!   object, lower the claw around it, push it to the goal caged in a corner of the claw.
//! - FetchReach: proportional control of the mocap target.
//!
//! Every expert outputs normalized actions in `[-1, 1]`.

mod fetch_reach;
pub(crate) mod linalg;
mod pendulum;
mod pusher;
mod reacher;

pub use fetch_reach::FetchReachExpert;
pub use pendulum::PendulumExpert;
pub use pusher::PusherExpert;
pub use reacher::ReacherExpert;

use crate::policy::Policy;
use crate::tasks::TaskName;

/// The scripted expert for `task`.
pub fn expert_for(task: TaskName) -> Box<dyn Policy + Send> {
    match task {
        TaskName::Pendulum => Box::new(PendulumExpert::new()),
        TaskName::Reacher => Box::new(ReacherExpert),
        TaskName::Pusher => Box::new(PusherExpert::default()),
        TaskName::FetchReach => Box::new(FetchReachExpert),
    }
}

/// Fills `out` with zeros when an expert is handed another task's env (a programming error, but
/// never a panic on the hot path).
fn wrong_task(out: &mut [f64]) {
    debug_assert!(false, "expert used on another task");
    out.fill(0.0);
}
