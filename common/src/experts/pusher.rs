//! Pusher expert: operational-space control of the claw (position and orientation).
//!
//! The arm's only parts that touch the object are the three capsules of its U-shaped claw (the
//! `tips_arm` body: a bar at local x = 0 and two prongs along +x at y = ±0.1). The expert keeps
//! the U horizontal and turned toward the push direction, and goes through three phases:
//!
//! ```text
//! hover:   pocket point over the object, 0.1 m above it
//! descend: lower the claw around the object
//! push:    pocket point ← object + lead · d̂,  d̂ = (goal − object) / ‖goal − object‖
//! ```
//! and back to hover whenever the object leaves the claw. Control, with the 6-row Jacobian J of
//! the pocket point:
//! ```text
//! τ = Jᵀ Λ [ω_p² e_p − 2ω_p v;  ω_r² e_r − 2ω_r w],   Λ = (J M⁻¹ Jᵀ + λI)⁻¹,
//! e_r = ½ Σ_j r_j × r_j*   (orientation error between the claw's axes r_j and the desired ones)
//! ```

use crate::experts::linalg::osc_torque;
use crate::policy::Policy;
use crate::tasks::AnyEnv;

const ARM_DOFS: usize = 7;
const MAX_TORQUE: f64 = 2.0;
const OMEGA_POS: f64 = 10.0;
const OMEGA_TILT: f64 = 10.0;
const OMEGA_YAW: f64 = 2.0;
const YAW_CONTROL: bool = false;
const MIN_BAR_COMPONENT: f64 = -0.1;
const MAX_TILT: f64 = 0.25;
const SINGULAR_DAMPING: f64 = 1e-3;
/// Pocket point, in the claw frame, where the object sits while pushed (bar radius 0.02 +
/// object radius 0.05) and where it sits while the claw is lowered around it.
const POCKET_PUSH: f64 = 0.07;
const POCKET_DESCEND: f64 = 0.09;
/// Sideways offset of the object in the claw when it is pushed against a prong (prong inner
/// face at 0.08, object radius 0.05).
const POCKET_SIDE: f64 = 0.03;
const HOVER_HEIGHT: f64 = 0.08;
const PUSH_LEAD: f64 = 0.05;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
enum Phase {
    #[default]
    Hover,
    Descend,
    Push,
}

/// Claw operational-space control with a hover / descend / push plan.
#[derive(Debug, Clone, Default)]
pub struct PusherExpert {
    phase: Phase,
}

impl Policy for PusherExpert {
    fn reset(&mut self, _seed: u64) {
        self.phase = Phase::Hover;
    }

    fn act(&mut self, env: &AnyEnv, out: &mut [f64]) {
        let AnyEnv::Pusher(env) = env else { return super::wrong_task(out) };
        let data = &env.sim.data;
        let [tips, object, goal] = env.points();
        let xm = data.xmat()[env.tips_arm];
        let axis = |j: usize| [xm[j], xm[3 + j], xm[6 + j]];
        let (ax, ay, az) = (axis(0), axis(1), axis(2));
        // Object in the claw frame.
        let rel = sub(object, tips);
        let local = [dot(rel, ax), dot(rel, ay), dot(rel, az)];
        let caged = (0.0..0.13).contains(&local[0]) && local[1].abs() < 0.075 && local[2].abs() < 0.04;

        let to_goal = [goal[0] - object[0], goal[1] - object[1], 0.0];
        let gap = norm(to_goal);
        let d = if gap > 1e-9 { scale(to_goal, 1.0 / gap) } else { [ax[0], ax[1], 0.0] };
        // Push direction in the claw frame: where the object must sit (against the bar, and
        // against the prong opposite its sideways component) for the claw to cage it.
        let (d_lx, d_ly) = (dot(d, ax), dot(d, ay));
        let pocket_local = match self.phase {
            Phase::Push => [POCKET_PUSH, -d_ly.signum() * POCKET_SIDE * (d_ly.abs() > 0.3) as u8 as f64],
            _ => [POCKET_DESCEND, 0.0],
        };
        let pocket = add(add(tips, scale(ax, pocket_local[0])), scale(ay, pocket_local[1]));
        let planar_err = ((pocket[0] - object[0]).powi(2) + (pocket[1] - object[1]).powi(2)).sqrt();
        let tilt = cross(az, [0.0, 0.0, 1.0]);
        // Yaw error: turn the claw's x axis toward the push direction.
        let ax_h = [ax[0], ax[1], 0.0];
        let yaw_err = cross(scale(ax_h, 1.0 / norm(ax_h).max(1e-9)), d)[2];

        self.phase = match self.phase {
            Phase::Hover
                if planar_err < 0.03 && norm(tilt) < MAX_TILT && d_lx > MIN_BAR_COMPONENT && pocket[2] > object[2] + 0.07 =>
            {
                Phase::Descend
            }
            Phase::Descend if planar_err > 0.05 => Phase::Hover,
            Phase::Descend if (pocket[2] - object[2]).abs() < 0.015 && caged => Phase::Push,
            Phase::Push if !caged || d_lx < -0.2 => Phase::Hover,
            p => p,
        };
        let target = match self.phase {
            Phase::Hover => [object[0], object[1], object[2] + HOVER_HEIGHT],
            Phase::Descend => [object[0], object[1], object[2]],
            Phase::Push => add(object, scale(d, PUSH_LEAD.min(gap))),
        };

        // Jacobian of the pocket point over the arm's dofs: 3 position rows, then the angular
        // rows about world x, y (tilt) and z (yaw).
        let nv = data.qvel().len();
        let (jacp, jacr) = data.jac(true, true, &pocket, env.tips_arm);
        let mut jac = [0.0; 6 * ARM_DOFS];
        for c in 0..ARM_DOFS {
            for r in 0..3 {
                jac[r * ARM_DOFS + c] = jacp[r * nv + c];
                jac[(r + 3) * ARM_DOFS + c] = jacr[r * nv + c];
            }
        }
        let mut full = vec![0.0; nv * nv];
        if data.full_m(&mut full).is_err() {
            return out.fill(0.0);
        }
        let mass: Vec<f64> = (0..ARM_DOFS * ARM_DOFS).map(|i| full[(i / ARM_DOFS) * nv + i % ARM_DOFS]).collect();
        let qd = &data.qvel()[..ARM_DOFS];
        let twist: Vec<f64> =
            (0..6).map(|r| (0..ARM_DOFS).map(|c| jac[r * ARM_DOFS + c] * qd[c]).sum()).collect();
        let mut f = [0.0; 6];
        for i in 0..3 {
            f[i] = OMEGA_POS * OMEGA_POS * (target[i] - pocket[i]) - 2.0 * OMEGA_POS * twist[i];
        }
        for i in 0..2 {
            f[3 + i] = OMEGA_TILT * OMEGA_TILT * tilt[i] - 2.0 * OMEGA_TILT * twist[3 + i];
        }
        f[5] = OMEGA_YAW * OMEGA_YAW * yaw_err - 2.0 * OMEGA_YAW * twist[5];
        let rows = if YAW_CONTROL { 6 } else { 5 };
        let tau = osc_torque(&jac[..rows * ARM_DOFS], rows, &mass, ARM_DOFS, &f[..rows], SINGULAR_DAMPING);
        // Cancel the joints' viscous damping, which would otherwise stall the push.
        let damping = &data.model().dof_damping()[..ARM_DOFS];
        for ((o, t), (d, v)) in out.iter_mut().zip(tau).zip(damping.iter().zip(qd)) {
            *o = ((t + d * v) / MAX_TORQUE).clamp(-1.0, 1.0);
        }
    }
}

fn add(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[0] + b[0], a[1] + b[1], a[2] + b[2]]
}
fn sub(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}
fn scale(a: [f64; 3], s: f64) -> [f64; 3] {
    [a[0] * s, a[1] * s, a[2] * s]
}
fn dot(a: [f64; 3], b: [f64; 3]) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}
fn norm(a: [f64; 3]) -> f64 {
    dot(a, a).sqrt()
}
fn cross(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
}

