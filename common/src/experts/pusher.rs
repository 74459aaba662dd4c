//! Pusher expert: inverse kinematics for the claw's pose, tracked by joint-space computed-torque
//! control.
//!
//! The arm's only parts that touch the object are the three capsules of its U-shaped claw (the
//! `tips_arm` body: a bar at local x = 0 and two prongs along +x at y = ±0.1). Contacts with the
//! very light object (7.9 mg) are soft — MuJoCo regularizes them by the object's inverse
//! weight — so it can be pushed at about 5 cm/s at most (`tests/python/pusher_push_speed.py`
//! measures it). The expert presses with two contacts at once, holding the object in a corner of
//! the U (bar and one prong), and wastes no time on the way there:
//!
//! ```text
//! hover:   U horizontal, turned for the push, pocket point 8 cm over the object
//! descend: lower the claw around the object
//! push:    corner point ← object + lead · d̂,   d̂ = (goal − object) / ‖goal − object‖
//! ```
//! and back to hover whenever the object leaves the claw. Each step the target pose is solved
//! by damped least squares on the 6-row Jacobian with the joints clamped to their ranges, and
//! tracked with `τ = M (ω² (q* − q) − 2ω q̇) + D q̇` (`D q̇` cancels the joints' damping).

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
/// Least component of the push direction along the claw's x axis (toward its bar) to start.
const MIN_BAR_COMPONENT: f64 = 0.15;
/// How far ahead of the object the corner is driven: the depth the contacts are pressed.
const PUSH_LEAD: f64 = 0.07;
const IK_ITERATIONS: usize = 40;
const IK_RESTART_ITERATIONS: usize = 150;
const IK_DAMPING: f64 = 1e-2;
/// Metres of position error worth one radian of tilt in the IK.
const IK_TILT_WEIGHT: f64 = 0.1;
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
        let d = if gap > 1e-9 { scale(to_goal, 1.0 / gap) } else { [ax[0], ax[1], 0.0] };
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
            Phase::Hover if planar < 0.02 && d_lx > MIN_BAR_COMPONENT && centre[2] > object[2] + 0.06 => {
                self.side = if d_ly >= 0.0 { 1.0 } else { -1.0 };
                Phase::Descend
            }
            Phase::Descend if planar > 0.05 => Phase::Hover,
            Phase::Descend if (centre[2] - object[2]).abs() < 0.015 && caged => Phase::Push,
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
                point: add(object, scale(d, PUSH_LEAD.min(gap))),
                x_axis,
            },
        };

        let q: Vec<f64> = data.qpos()[..ARM_DOFS].to_vec();
        let scratch = self.scratch.get_or_insert_with(|| MjData::new(Box::new(data.model().clone())));
        scratch.qpos_mut().copy_from_slice(data.qpos());
        // Warm start from the last solution; when that is stuck against a joint limit, restart
        // from a few postures that reach the table and keep the best.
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
        let (target, _, _) = best;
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
        let e = [e_pos[0], e_pos[1], e_pos[2], tilt[0] * IK_TILT_WEIGHT, tilt[1] * IK_TILT_WEIGHT];
        let (jacp, jacr) = data.jac(true, true, &point, body);
        // Primary rows: position, then tilt (world x, y angular velocity); secondary: yaw.
        let mut j1 = [0.0; P * ARM_DOFS];
        for c in 0..ARM_DOFS {
            for r in 0..3 {
                j1[r * ARM_DOFS + c] = jacp[r * nv + c];
            }
            for r in 0..2 {
                j1[(3 + r) * ARM_DOFS + c] = jacr[r * nv + c] * IK_TILT_WEIGHT;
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
