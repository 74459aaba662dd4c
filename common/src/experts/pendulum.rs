//! Pendulum expert: energy-shaping swing-up, then LQR near the top.
//!
//! ```text
//! θ̈ = a sin θ + b u                 (a = 3g/2l, b = 3/ml²)
//! E  = ½ θ̇² + a cos θ,  E* = a      (upright at rest)
//! swing-up:  u = sat(k_E (E* − E) sgn θ̇)           so that dE/dt = b θ̇ u ≥ 0
//! balance:   u = −K [θn, θ̇],  K from the discrete Riccati equation with Q = diag(1, 0.1),
//!            R = 0.001 (the task's own cost) on the semi-implicit Euler linearization
//! ```

use crate::policy::Policy;
use crate::tasks::{AnyEnv, Pendulum};
use crate::tasks::pendulum_angle_normalize as angle_normalize;

const MAX_TORQUE: f64 = 2.0;
/// The LQR takes over within this angle of the top.
const BALANCE_ANGLE: f64 = 0.6;
const K_ENERGY: f64 = 1.0;

/// Swing-up and balance.
#[derive(Debug, Clone)]
pub struct PendulumExpert {
    /// LQR gain on [θn, θ̇].
    k: [f64; 2],
}

impl Default for PendulumExpert {
    fn default() -> Self {
        Self::new()
    }
}

impl PendulumExpert {
    pub fn new() -> Self {
        let (a, b, dt) = Pendulum::dynamics();
        PendulumExpert { k: lqr_gain(a, b, dt, [1.0, 0.1], 0.001) }
    }

    /// The torque, in N·m, for angle θ and velocity θ̇.
    pub fn torque(&self, theta: f64, theta_dot: f64) -> f64 {
        let (a, _, _) = Pendulum::dynamics();
        let th = angle_normalize(theta);
        let u = if th.abs() < BALANCE_ANGLE {
            -(self.k[0] * th + self.k[1] * theta_dot)
        } else {
            let energy = 0.5 * theta_dot * theta_dot + a * theta.cos();
            let dir = if theta_dot >= 0.0 { 1.0 } else { -1.0 };
            K_ENERGY * (a - energy) * dir
        };
        u.clamp(-MAX_TORQUE, MAX_TORQUE)
    }
}

/// Infinite-horizon discrete LQR gain for `x' = A x + B u` with
/// `A = [[1 + a dt², dt], [a dt, 1]]`, `B = [b dt², b dt]` (semi-implicit Euler), by iterating
/// the Riccati equation to convergence.
fn lqr_gain(a: f64, b: f64, dt: f64, q: [f64; 2], r: f64) -> [f64; 2] {
    let am = [[1.0 + a * dt * dt, dt], [a * dt, 1.0]];
    let bm = [b * dt * dt, b * dt];
    let mut p = [[q[0], 0.0], [0.0, q[1]]];
    let mut k = [0.0; 2];
    for _ in 0..10_000 {
        // PB, BᵀPB, BᵀPA
        let pb = [p[0][0] * bm[0] + p[0][1] * bm[1], p[1][0] * bm[0] + p[1][1] * bm[1]];
        let btpb = bm[0] * pb[0] + bm[1] * pb[1];
        let btpa = [pb[0] * am[0][0] + pb[1] * am[1][0], pb[0] * am[0][1] + pb[1] * am[1][1]];
        k = [btpa[0] / (r + btpb), btpa[1] / (r + btpb)];
        // P ← Q + Aᵀ P (A − B K)
        let abk = [
            [am[0][0] - bm[0] * k[0], am[0][1] - bm[0] * k[1]],
            [am[1][0] - bm[1] * k[0], am[1][1] - bm[1] * k[1]],
        ];
        let pabk = [
            [p[0][0] * abk[0][0] + p[0][1] * abk[1][0], p[0][0] * abk[0][1] + p[0][1] * abk[1][1]],
            [p[1][0] * abk[0][0] + p[1][1] * abk[1][0], p[1][0] * abk[0][1] + p[1][1] * abk[1][1]],
        ];
        let mut next = [[0.0; 2]; 2];
        for i in 0..2 {
            for j in 0..2 {
                next[i][j] = am[0][i] * pabk[0][j] + am[1][i] * pabk[1][j];
            }
        }
        next[0][0] += q[0];
        next[1][1] += q[1];
        let delta = (0..2).flat_map(|i| (0..2).map(move |j| (i, j)))
            .map(|(i, j)| (next[i][j] - p[i][j]).abs())
            .fold(0.0, f64::max);
        p = next;
        if delta < 1e-12 {
            break;
        }
    }
    k
}

impl Policy for PendulumExpert {
    fn act(&mut self, env: &AnyEnv, out: &mut [f64]) {
        let AnyEnv::Pendulum(env) = env else { return super::wrong_task(out) };
        let (theta, theta_dot) = env.theta();
        out[0] = self.torque(theta, theta_dot) / MAX_TORQUE;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The LQR gain stabilizes the linearized closed loop (both eigenvalues inside the unit
    /// circle).
    #[test]
    fn lqr_is_stabilizing() {
        let (a, b, dt) = Pendulum::dynamics();
        let k = lqr_gain(a, b, dt, [1.0, 0.1], 0.001);
        let m = [
            [1.0 + a * dt * dt - b * dt * dt * k[0], dt - b * dt * dt * k[1]],
            [a * dt - b * dt * k[0], 1.0 - b * dt * k[1]],
        ];
        let (tr, det) = (m[0][0] + m[1][1], m[0][0] * m[1][1] - m[0][1] * m[1][0]);
        // Jury's conditions for a 2×2 system.
        assert!(det.abs() < 1.0 && (1.0 - tr + det) > 0.0 && (1.0 + tr + det) > 0.0, "{k:?}");
    }
}
