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
const OMEGA_POS: f64 = 7.0;
const OMEGA_ROT: f64 = 7.0;
const SINGULAR_DAMPING: f64 = 1e-3;
/// Pocket point, in the claw frame, where the object sits while pushed (bar radius 0.02 +
/// object radius 0.05) and where it sits while the claw is lowered around it.
const POCKET_PUSH: f64 = 0.07;
const POCKET_DESCEND: f64 = 0.09;
const HOVER_HEIGHT: f64 = 0.1;
const PUSH_LEAD: f64 = 0.05;
/// Most the claw's yaw may turn away from the radial direction from the arm's base.
const MAX_YAW_OFFSET: f64 = 1.0;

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

        // Desired yaw: the push direction, kept within reach of the radial direction.
        let base = data.xpos()[1];
        let radial = (object[1] - base[1]).atan2(object[0] - base[0]);
        let mut yaw_offset = d[1].atan2(d[0]) - radial;
        yaw_offset = (yaw_offset + std::f64::consts::PI).rem_euclid(2.0 * std::f64::consts::PI)
            - std::f64::consts::PI;
        let yaw = radial + yaw_offset.clamp(-MAX_YAW_OFFSET, MAX_YAW_OFFSET);
        let want = [[yaw.cos(), yaw.sin(), 0.0], [-yaw.sin(), yaw.cos(), 0.0], [0.0, 0.0, 1.0]];

        let pocket_x = if self.phase == Phase::Push { POCKET_PUSH } else { POCKET_DESCEND };
        let pocket = add(tips, scale(ax, pocket_x));
        let planar_err = ((pocket[0] - object[0]).powi(2) + (pocket[1] - object[1]).powi(2)).sqrt();
        let rot_err = 0.5 * norm(add(add(cross(ax, want[0]), cross(ay, want[1])), cross(az, want[2])));

        self.phase = match self.phase {
            Phase::Hover if planar_err < 0.02 && rot_err < 0.15 && pocket[2] > object[2] + 0.07 => {
                Phase::Descend
            }
            Phase::Descend if planar_err > 0.05 => Phase::Hover,
            Phase::Descend if (pocket[2] - object[2]).abs() < 0.015 && caged => Phase::Push,
            Phase::Push if !caged => Phase::Hover,
            p => p,
        };
        let target = match self.phase {
            Phase::Hover => [object[0], object[1], object[2] + HOVER_HEIGHT],
            Phase::Descend => [object[0], object[1], object[2]],
            Phase::Push => add(object, scale(d, PUSH_LEAD.min(gap))),
        };

        // 6-row Jacobian of the pocket point, over the arm's dofs.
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
        let mass: Vec<f64> =
            (0..ARM_DOFS).flat_map(|r| (0..ARM_DOFS).map(move |c| (r, c))).map(|(r, c)| full[r * nv + c]).collect();
        let qd = &data.qvel()[..ARM_DOFS];
        let twist: Vec<f64> = (0..6).map(|r| (0..ARM_DOFS).map(|c| jac[r * ARM_DOFS + c] * qd[c]).sum()).collect();
        let e_rot = scale(add(add(cross(ax, want[0]), cross(ay, want[1])), cross(az, want[2])), 0.5);
        let mut f = [0.0; 6];
        for i in 0..3 {
            f[i] = OMEGA_POS * OMEGA_POS * (target[i] - pocket[i]) - 2.0 * OMEGA_POS * twist[i];
            f[i + 3] = OMEGA_ROT * OMEGA_ROT * e_rot[i] - 2.0 * OMEGA_ROT * twist[i + 3];
        }
        let tau = osc_torque(&jac, 6, &mass, ARM_DOFS, &f, SINGULAR_DAMPING);
        for (o, t) in out.iter_mut().zip(tau) {
            *o = (t / MAX_TORQUE).clamp(-1.0, 1.0);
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
