//! Pendulum: Gymnasium's `Pendulum-v1` classic dynamics in plain Rust (spec §6).
//!
//! ```text
//! θ̇' = clip(θ̇ + (3g/(2l) sin θ + 3/(m l²) u) dt, −8, 8),   θ' = θ + θ̇' dt
//! r  = −(θn² + 0.1 θ̇² + 0.001 u²)    from the state before the step, θn = θ wrapped to [−π, π)
//! ```

use rand::Rng;

use super::{check_action, reset_rng, Env, EnvError, EnvSpec, PhysState, StepOutcome, TaskName};

const G: f64 = 10.0;
const M: f64 = 1.0;
const L: f64 = 1.0;
const DT: f64 = 0.05;
const MAX_SPEED: f64 = 8.0;
const MAX_TORQUE: f64 = 2.0;

/// θ wrapped to `[−π, π)`, as Gymnasium's `angle_normalize` (Python's floored modulo).
pub fn angle_normalize(theta: f64) -> f64 {
    (theta + std::f64::consts::PI).rem_euclid(2.0 * std::f64::consts::PI) - std::f64::consts::PI
}

/// The inverted pendulum swing-up task.
#[derive(Debug, Clone)]
pub struct Pendulum {
    spec: EnvSpec,
    theta: f64,
    theta_dot: f64,
    obs: [f64; 3],
}

impl Default for Pendulum {
    fn default() -> Self {
        Self::new()
    }
}

impl Pendulum {
    pub fn new() -> Self {
        let mut env = Pendulum {
            spec: EnvSpec {
                task: TaskName::Pendulum,
                obs_dim: 3,
                action_low: vec![-MAX_TORQUE],
                action_high: vec![MAX_TORQUE],
                success_distance: 0.15,
            },
            theta: std::f64::consts::PI,
            theta_dot: 0.0,
            obs: [0.0; 3],
        };
        env.update_obs();
        env
    }

    /// The angle θ (0 is upright) and angular velocity θ̇.
    pub fn theta(&self) -> (f64, f64) {
        (self.theta, self.theta_dot)
    }

    /// Gravity, length and the torque gain of the dynamics, for the expert's model:
    /// `θ̈ = a sin θ + b u` with `a = 3g/(2l)`, `b = 3/(m l²)`, over steps of `dt`.
    pub fn dynamics() -> (f64, f64, f64) {
        (3.0 * G / (2.0 * L), 3.0 / (M * L * L), DT)
    }

    fn update_obs(&mut self) {
        self.obs = [self.theta.cos(), self.theta.sin(), self.theta_dot];
    }
}

impl Env for Pendulum {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn reset(&mut self, seed: u64) -> Result<(), EnvError> {
        let mut rng = reset_rng(seed);
        self.theta = rng.random_range(-std::f64::consts::PI..std::f64::consts::PI);
        self.theta_dot = rng.random_range(-1.0..1.0);
        self.update_obs();
        Ok(())
    }

    fn step(&mut self, action: &[f64]) -> Result<StepOutcome, EnvError> {
        check_action(&self.spec, action)?;
        let u = action[0].clamp(-MAX_TORQUE, MAX_TORQUE);
        let (th, thdot) = (self.theta, self.theta_dot);
        let cost = angle_normalize(th).powi(2) + 0.1 * thdot * thdot + 0.001 * u * u;
        let (a, b, dt) = Self::dynamics();
        let new_thdot = (thdot + (a * th.sin() + b * u) * dt).clamp(-MAX_SPEED, MAX_SPEED);
        self.theta = th + new_thdot * dt;
        self.theta_dot = new_thdot;
        self.update_obs();
        Ok(StepOutcome { reward: -cost, distance: self.distance() })
    }

    fn observation(&self) -> &[f64] {
        &self.obs
    }

    fn distance(&self) -> f64 {
        angle_normalize(self.theta).abs()
    }

    fn state(&self) -> PhysState {
        PhysState::Pendulum { theta: self.theta, theta_dot: self.theta_dot }
    }

    fn set_state(&mut self, state: &PhysState) -> Result<(), EnvError> {
        let &PhysState::Pendulum { theta, theta_dot } = state else {
            return Err(EnvError::BadState {
                task: TaskName::Pendulum,
                problem: "expected {\"theta\": t, \"theta_dot\": w}".into(),
            });
        };
        if !theta.is_finite() || !theta_dot.is_finite() {
            return Err(EnvError::BadState {
                task: TaskName::Pendulum,
                problem: "theta and theta_dot must be finite".into(),
            });
        }
        self.theta = theta;
        self.theta_dot = theta_dot;
        self.update_obs();
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `angle_normalize` matches Python's `((x + π) % 2π) − π` at the edges.
    #[test]
    fn angle_wraps_like_python() {
        let pi = std::f64::consts::PI;
        assert!((angle_normalize(pi) + pi).abs() < 1e-12);
        assert!((angle_normalize(-pi) + pi).abs() < 1e-12);
        assert!((angle_normalize(3.0 * pi / 2.0) + pi / 2.0).abs() < 1e-12);
        assert!((angle_normalize(0.1) - 0.1).abs() < 1e-15);
    }

    /// One step from rest at the bottom with full torque follows the closed-form update.
    #[test]
    fn one_step_by_hand() {
        let mut env = Pendulum::new();
        env.set_state(&PhysState::Pendulum { theta: 0.5, theta_dot: -1.0 }).ok();
        let out = env.step(&[3.0]).ok();
        // u is clipped to 2: θ̇' = −1 + (15 sin 0.5 + 3·2)·0.05
        let thdot = -1.0 + (15.0 * 0.5f64.sin() + 6.0) * 0.05;
        assert_eq!(env.theta(), (0.5 + thdot * 0.05, thdot));
        let reward = -(0.25 + 0.1 + 0.001 * 4.0);
        assert_eq!(out.map(|o| o.reward), Some(reward));
    }

    /// Bad actions are refused before they reach the dynamics.
    #[test]
    fn bad_actions_are_errors() {
        let mut env = Pendulum::new();
        assert!(matches!(env.step(&[f64::NAN]), Err(EnvError::ActionNotFinite { index: 0, .. })));
        assert!(matches!(env.step(&[0.0, 1.0]), Err(EnvError::ActionLength { .. })));
        assert_eq!(env.theta(), (std::f64::consts::PI, 0.0));
    }
}
