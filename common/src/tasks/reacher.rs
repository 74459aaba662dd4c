//! Reacher: Gymnasium's `Reacher-v5` on `reacher.xml`, frame skip 2 (spec §6).
//!
//! ```text
//! obs = [cos q0, cos q1, sin q0, sin q1, target x, target y, q̇0, q̇1, (fingertip − target)_xy]
//! r   = −‖fingertip − target‖
//! ```

use mujoco_rs::prelude::*;
use rand::Rng;

use super::sim::{dist3, Sim};
use super::{check_action, reset_rng, Env, EnvError, EnvSpec, PhysState, StepOutcome, TaskName};

/// The two-link planar arm reaching for a target.
#[derive(Debug)]
pub struct Reacher {
    spec: EnvSpec,
    pub(crate) sim: Sim,
    pub(crate) fingertip: usize,
    target: usize,
    obs: [f64; 10],
}

impl Reacher {
    pub fn new() -> Result<Self, EnvError> {
        let sim = Sim::load("gymnasium/reacher.xml", 2, |_| {})?;
        let fingertip = sim.id(MjtObjBase::mjOBJ_BODY, "fingertip")?;
        let target = sim.id(MjtObjBase::mjOBJ_BODY, "target")?;
        let mut env = Reacher {
            spec: EnvSpec {
                task: TaskName::Reacher,
                obs_dim: 10,
                action_low: vec![-1.0; 2],
                action_high: vec![1.0; 2],
                success_distance: 0.02,
            },
            sim,
            fingertip,
            target,
            obs: [0.0; 10],
        };
        env.sim.data.forward();
        env.update_obs();
        Ok(env)
    }

    /// Fingertip and target positions.
    pub fn points(&self) -> ([f64; 3], [f64; 3]) {
        (self.sim.body_pos(self.fingertip), self.sim.body_pos(self.target))
    }

    fn update_obs(&mut self) {
        let (q, qd) = (self.sim.data.qpos(), self.sim.data.qvel());
        let (tip, target) = self.points();
        self.obs = [
            q[0].cos(),
            q[1].cos(),
            q[0].sin(),
            q[1].sin(),
            q[2],
            q[3],
            qd[0],
            qd[1],
            tip[0] - target[0],
            tip[1] - target[1],
        ];
    }
}

impl Env for Reacher {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn reset(&mut self, seed: u64) -> Result<(), EnvError> {
        let mut rng = reset_rng(seed);
        let qpos0 = self.sim.model().qpos0().to_vec();
        let mut qpos: Vec<f64> = qpos0.iter().map(|q| q + rng.random_range(-0.1..0.1)).collect();
        let goal = loop {
            let g: [f64; 2] = [rng.random_range(-0.2..0.2), rng.random_range(-0.2..0.2)];
            if (g[0] * g[0] + g[1] * g[1]).sqrt() < 0.2 {
                break g;
            }
        };
        qpos[2..4].copy_from_slice(&goal);
        let mut qvel: Vec<f64> = (0..4).map(|_| rng.random_range(-0.005..0.005)).collect();
        qvel[2..4].fill(0.0);
        self.set_state(&PhysState::Mujoco { qpos, qvel })
    }

    fn step(&mut self, action: &[f64]) -> Result<StepOutcome, EnvError> {
        check_action(&self.spec, action)?;
        self.sim.step_with_ctrl(action)?;
        self.update_obs();
        Ok(StepOutcome::from_distance(self.distance()))
    }

    fn observation(&self) -> &[f64] {
        &self.obs
    }

    fn distance(&self) -> f64 {
        let (tip, target) = self.points();
        dist3(tip, target)
    }

    fn state(&self) -> PhysState {
        self.sim.plain_state()
    }

    fn set_state(&mut self, state: &PhysState) -> Result<(), EnvError> {
        self.sim.set_plain_state(TaskName::Reacher, state)?;
        self.update_obs();
        Ok(())
    }
}
