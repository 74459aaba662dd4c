//! Pusher expert: inverse kinematics for the claw's pose, tracked by joint-space computed-torque
//! control.
//!
//! The arm's only parts that touch the object are the three capsules of its U-shaped claw (the
//! `tips_arm` body: a bar at local x = 0 and two prongs along +x at y = ±0.1); the other links
//! pass through it. The object (0.01 kg on the restored model, spec §6) slides on two damped
//! joints and cannot tip. The expert cages it in the U and pushes it with a corner (bar and one
//! prong):
//!
//! ```text
//! hover:   U level, turned for the push, pocket point 8 cm over the object
//! descend: lower the claw around the object (from up to 10 cm off: near the arm's base the
//!          point over the object is out of reach)
//! push:    corner point ← object + lead · d̂,   d̂ = (goal − object) / ‖goal − object‖
//! hold:    within 3 cm of the goal the claw stops where it is, until the object is 5 cm away
//! ```
//! and back to hover whenever the object leaves the claw. Each step the target pose is solved
//! by damped least squares (position and tilt primary, the claw's pitch about its bar weighted
//! less than its roll; the yaw pursued in their null space) with the joints clamped to their
//! ranges, and tracked with `τ = M (ω² (q* − q) − 2ω q̇) + D q̇` (`D q̇` cancels the joints'
//! damping).

use mujoco_rs::prelude::*;
use mujoco_rs::wrappers::mj_model::traits::ModelType;

use crate::experts::linalg::solve;
use crate::policy::Policy;
use crate::tasks::AnyEnv;

const ARM_DOFS: usize = 7;
const MAX_TORQUE: f64 = 2.0;
const OMEGA: f64 = 12.0;
/// Pocket points in the claw frame: the U's centre while lowering it around the object, and the
/// corner where the object sits while pushed (bar radius 0.02 + object radius 0.05 from the
/// bar, prong inner face at 0.08 − 0.05 from the centre line).
const POCKET_CENTRE: [f64; 2] = [0.09, 0.0];
const POCKET_CORNER: [f64; 2] = [0.07, 0.03];
const HOVER_HEIGHT: f64 = 0.08;
/// Planar distance (m) of the pocket from the point over the object at which the claw descends.
const HOVER_REACHED: f64 = 0.10;
/// Height (m) of the pocket over the object's centre at which the push starts: the claw's bar
/// (radius 0.02) still meets the 0.1 m tall cylinder, which slides and cannot tip.
const DESCENDED: f64 = 0.03;
/// Least component of the push direction along the claw's x axis (toward its bar) to descend:
/// 0 admits every push that does not point out of the U's open end (a prong pushes the rest).
const MIN_BAR_COMPONENT: f64 = 0.0;
/// How far ahead of the object the corner is driven: the depth the contacts are pressed.
const PUSH_LEAD: f64 = 0.07;
/// Planar distance to the goal (m) within which the push direction is no longer re-aimed.
const FREEZE_GAP: f64 = 0.05;
/// Planar distance to the goal (m) within which the claw stops pushing and holds back, until the
/// object is FREEZE_GAP away again.
const HOLD_GAP: f64 = 0.03;
/// How far (m) the holding claw's corner backs off the object's centre.
const HOLD_BACK: f64 = 0.02;
const IK_ITERATIONS: usize = 40;
const IK_RESTART_ITERATIONS: usize = 150;
const IK_DAMPING: f64 = 1e-2;
/// Metres of position error worth one radian of tilt in the IK.
const IK_TILT_WEIGHT: f64 = 0.1;
/// The weight of the claw's pitch (about its bar) relative to its roll: the bar pushes and the
/// prongs cage the object over a range of pitch, so reach is worth more than a level U.
const IK_PITCH_FACTOR: f64 = 0.3;
/// Step size of the yaw pursuit in the IK's null space.
const IK_YAW_GAIN: f64 = 0.5;
/// An IK residual below this (m) is taken as reached.
const IK_GOOD_ENOUGH: f64 = 0.01;
/// Restart postures for the IK: elbow bent down to the table, upper arm rolled either way.
const IK_SEEDS: [[f64; ARM_DOFS]; 8] = [
    [0.0, 0.5, 1.4, -1.6, 0.0, -0.5, 0.0],
    [0.0, 0.5, -1.4, -1.6, 0.0, -0.5, 0.0],
    [0.0, 0.8, 0.0, -1.6, 0.0, -0.8, 0.0],
    [0.5, 0.6, 1.4, -1.6, 1.4, -0.5, -1.4],
    [-0.13, 0.53, -1.5, -1.79, -0.62, -0.21, 1.5],
    [-0.24, 0.46, -1.5, -1.17, -0.33, -0.46, 1.37],
    [-0.04, 0.65, -1.45, -1.23, -0.03, -0.18, 0.95],
    [0.3, 0.9, -1.0, -2.0, 0.5, -0.3, 0.5],
];

#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
enum Phase {
    #[default]
    Hover,
    Descend,
    Push,
}

/// Claw pose control with a hover / descend / push plan.
#[derive(Default)]
pub struct PusherExpert {
    phase: Phase,
    /// The prong the object is pressed against: +1 for the −y prong (push toward +y), −1 else.
    side: f64,
    /// The push direction d̂ of the last step.
    push_dir: Option<[f64; 3]>,
    /// The object is at the goal: the claw holds back.
    holding: bool,
    /// The last inverse-kinematics solution, the next one's warm start.
    last_target: Vec<f64>,
    /// A private copy of the model for the inverse kinematics.
    scratch: Option<MjData<Box<MjModel>>>,
}

impl std::fmt::Debug for PusherExpert {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("PusherExpert").field("phase", &self.phase).field("side", &self.side).finish()
    }
}

/// A desired claw pose: a point fixed in the claw frame, where it should be, and the claw's
/// desired x axis (its z axis is always up: the U horizontal).
struct Pose {
    point_local: [f64; 2],
    point: [f64; 3],
    x_axis: [f64; 3],
}

impl Policy for PusherExpert {
    fn reset(&mut self, _seed: u64) {
        self.phase = Phase::Hover;
        self.side = 0.0;
        self.push_dir = None;
        self.holding = false;
        self.last_target.clear();
    }

    fn act(&mut self, env: &AnyEnv, out: &mut [f64]) {
        let AnyEnv::Pusher(env) = env else { return super::wrong_task(out) };
        let data = &env.sim.data;
        let [tips, object, goal] = env.points();
        let (ax, ay, _) = frame(data, env.tips_arm);
        let rel = sub(object, tips);
        let local = [dot(rel, ax), dot(rel, ay), rel[2]];
        let caged = (-0.01..0.15).contains(&local[0]) && local[1].abs() < 0.1 && local[2].abs() < 0.04;

        let to_goal = [goal[0] - object[0], goal[1] - object[1], 0.0];
        let gap = norm(to_goal);
        // Hold (hysteresis: from HOLD_GAP in, until the object is FREEZE_GAP away again).
        let was_holding = self.holding;
        self.holding = if self.holding { gap < FREEZE_GAP } else { gap < HOLD_GAP };
        // Near the goal d̂ turns with every millimetre the object moves: keep the last one there.
        let d = match self.push_dir {
            Some(d) if gap < FREEZE_GAP => d,
            _ if gap > 1e-9 => scale(to_goal, 1.0 / gap),
            _ => [ax[0], ax[1], 0.0],
        };
        self.push_dir = Some(d);
        // The claw's x axis that puts d̂ on the diagonal of the corner on `side`.
        let x_for = |side: f64| rotate_z(d, -side * std::f64::consts::FRAC_PI_4);
        let yaw_to = |x: [f64; 3]| cross(horizontal(ax), x)[2].atan2(dot(horizontal(ax), x));
        if self.phase == Phase::Hover || self.side == 0.0 {
            self.side = if yaw_to(x_for(1.0)).abs() <= yaw_to(x_for(-1.0)).abs() { 1.0 } else { -1.0 };
        }
        let x_axis = x_for(self.side);

        let centre = add(add(tips, scale(ax, POCKET_CENTRE[0])), scale(ay, POCKET_CENTRE[1]));
        let planar = ((centre[0] - object[0]).powi(2) + (centre[1] - object[1]).powi(2)).sqrt();
        // The push direction in the claw's actual frame: the claw can push it only with a
        // component toward its bar.
        let (d_lx, d_ly) = (dot(d, ax), dot(d, ay));
        self.phase = match self.phase {
            Phase::Hover if planar < HOVER_REACHED && d_lx > MIN_BAR_COMPONENT && centre[2] > object[2] + HOVER_HEIGHT - 0.02 => {
                self.side = if d_ly >= 0.0 { 1.0 } else { -1.0 };
                Phase::Descend
            }
            Phase::Descend if planar > HOVER_REACHED + 0.02 => Phase::Hover,
            Phase::Descend if (centre[2] - object[2]).abs() < DESCENDED && caged => Phase::Push,
            Phase::Push if !caged => Phase::Hover,
            p => p,
        };
        let pose = match self.phase {
            Phase::Hover => Pose {
                point_local: POCKET_CENTRE,
                point: [object[0], object[1], object[2] + HOVER_HEIGHT],
                x_axis,
            },
            Phase::Descend => Pose { point_local: POCKET_CENTRE, point: object, x_axis },
            Phase::Push => Pose {
                point_local: [POCKET_CORNER[0], -self.side * POCKET_CORNER[1]],
                // Holding, the claw backs off the object instead of pressing it on past the goal.
                point: add(object, scale(d, if self.holding { -HOLD_BACK } else { PUSH_LEAD.min(gap) })),
                x_axis,
            },
        };

        let q: Vec<f64> = data.qpos()[..ARM_DOFS].to_vec();
        let scratch = self.scratch.get_or_insert_with(|| MjData::new(Box::new(data.model().clone())));
        scratch.qpos_mut().copy_from_slice(data.qpos());
        let target = if was_holding && self.holding && self.phase == Phase::Push && !self.last_target.is_empty() {
            // Holding: the claw stays where it came to rest (a target that follows the object
            // would keep pressing it on past the goal).
            self.last_target.clone()
        } else {
            // Warm start from the last solution; when that is stuck against a joint limit,
            // restart from a few postures that reach the table and keep the best.
            let warm = if self.last_target.is_empty() { q.clone() } else { self.last_target.clone() };
            let mut best = solve_ik(scratch, env.tips_arm, &pose, &warm, IK_ITERATIONS);
            if best.1 > IK_GOOD_ENOUGH {
                for seed in IK_SEEDS {
                    let cand = solve_ik(scratch, env.tips_arm, &pose, &seed, IK_RESTART_ITERATIONS);
                    if cand.1 + 0.05 * cand.2 < best.1 + 0.05 * best.2 - 0.005 {
                        best = cand;
                    }
                }
            }
            best.0
        };
        self.last_target = target.clone();

        // Computed torque toward the IK solution, plus the joints' damping cancelled.
        let nv = data.qvel().len();
        let mut full = vec![0.0; nv * nv];
        if data.full_m(&mut full).is_err() {
            return out.fill(0.0);
        }
        let qd = &data.qvel()[..ARM_DOFS];
        let acc: Vec<f64> =
            (0..ARM_DOFS).map(|i| OMEGA * OMEGA * (target[i] - q[i]) - 2.0 * OMEGA * qd[i]).collect();
        let damping = &data.model().dof_damping()[..ARM_DOFS];
        for i in 0..ARM_DOFS {
            let tau: f64 = (0..ARM_DOFS).map(|j| full[i * nv + j] * acc[j]).sum::<f64>() + damping[i] * qd[i];
            out[i] = (tau / MAX_TORQUE).clamp(-1.0, 1.0);
        }
    }
}

/// Joint angles that put the claw in `pose`, by damped least squares from `q0` with every step
/// clamped to the joints' ranges. The point and (weighted less) the U's tilt are the primary
/// task; the yaw is pursued in the primary task's null space, so a yaw the arm cannot reach
/// there never costs position. Returns the angles and the remaining position (m) and yaw (rad)
/// errors.
fn solve_ik(
    data: &mut MjData<Box<MjModel>>,
    body: usize,
    pose: &Pose,
    q0: &[f64],
    iterations: usize,
) -> (Vec<f64>, f64, f64) {
    const P: usize = 5;
    let mut q = q0.to_vec();
    let ranges: Vec<[f64; 2]> = data.model().jnt_range()[..ARM_DOFS].to_vec();
    let nv = data.qvel().len();
    let (mut pos_err, mut yaw_err) = (f64::INFINITY, f64::INFINITY);
    for _ in 0..iterations {
        data.qpos_mut()[..ARM_DOFS].copy_from_slice(&q);
        data.forward_kinematics();
        let (ax, ay, az) = frame(data, body);
        let tips = data.xpos()[body];
        let point = add(add(tips, scale(ax, pose.point_local[0])), scale(ay, pose.point_local[1]));
        let e_pos = sub(pose.point, point);
        let tilt = cross(az, [0.0, 0.0, 1.0]);
        let yaw = cross(horizontal(ax), pose.x_axis)[2].atan2(dot(horizontal(ax), pose.x_axis));
        (pos_err, yaw_err) = (norm(e_pos), yaw.abs());
        // The tilt split into roll (about the claw's horizontal x: tips the bar) and pitch (about
        // the bar: lifts or lowers the prongs), the pitch weighted less.
        let u_roll = horizontal(ax);
        let u_pitch = [-u_roll[1], u_roll[0], 0.0];
        let w = [IK_TILT_WEIGHT, IK_TILT_WEIGHT * IK_PITCH_FACTOR];
        let e = [e_pos[0], e_pos[1], e_pos[2], dot(tilt, u_roll) * w[0], dot(tilt, u_pitch) * w[1]];
        let (jacp, jacr) = data.jac(true, true, &point, body);
        // Primary rows: position, then tilt (world x, y angular velocity); secondary: yaw.
        let mut j1 = [0.0; P * ARM_DOFS];
        for c in 0..ARM_DOFS {
            for r in 0..3 {
                j1[r * ARM_DOFS + c] = jacp[r * nv + c];
            }
            for (r, u) in [u_roll, u_pitch].iter().enumerate() {
                j1[(3 + r) * ARM_DOFS + c] = (u[0] * jacr[c] + u[1] * jacr[nv + c]) * w[r];
            }
        }
        let e_rot = [0.0, 0.0, yaw * IK_YAW_GAIN];
        // J₁⁺ = J₁ᵀ (J₁ J₁ᵀ + λ² I)⁻¹, applied to e and to J₁ (for the null-space projector).
        let mut a = [0.0; P * P];
        for r in 0..P {
            for c in 0..P {
                a[r * P + c] = (0..ARM_DOFS).map(|i| j1[r * ARM_DOFS + i] * j1[c * ARM_DOFS + i]).sum();
            }
            a[r * P + r] += IK_DAMPING * IK_DAMPING;
        }
        // Secondary step before projection: a gradient step on the orientation error.
        let g: Vec<f64> =
            (0..ARM_DOFS).map(|i| (0..3).map(|r| jacr[r * nv + i] * e_rot[r]).sum()).collect();
        // rhs = [e, J₁ g]
        let mut rhs = vec![0.0; P * 2];
        for r in 0..P {
            rhs[r * 2] = e[r];
            rhs[r * 2 + 1] = (0..ARM_DOFS).map(|i| j1[r * ARM_DOFS + i] * g[i]).sum();
        }
        if !solve(&mut a, P, &mut rhs, 2) {
            break;
        }
        for (i, qi) in q.iter_mut().enumerate() {
            let primary: f64 = (0..P).map(|r| j1[r * ARM_DOFS + i] * rhs[r * 2]).sum();
            let projected = g[i] - (0..P).map(|r| j1[r * ARM_DOFS + i] * rhs[r * 2 + 1]).sum::<f64>();
            *qi = (*qi + primary + projected).clamp(ranges[i][0], ranges[i][1]);
        }
    }
    (q, pos_err, yaw_err)
}

/// The body's axes in world coordinates (the columns of its rotation).
fn frame<M: ModelType>(data: &MjData<M>, body: usize) -> ([f64; 3], [f64; 3], [f64; 3]) {
    let m = data.xmat()[body];
    ([m[0], m[3], m[6]], [m[1], m[4], m[7]], [m[2], m[5], m[8]])
}

fn horizontal(a: [f64; 3]) -> [f64; 3] {
    let h = [a[0], a[1], 0.0];
    scale(h, 1.0 / norm(h).max(1e-9))
}
fn rotate_z(a: [f64; 3], angle: f64) -> [f64; 3] {
    let (s, c) = angle.sin_cos();
    [c * a[0] - s * a[1], s * a[0] + c * a[1], a[2]]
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
