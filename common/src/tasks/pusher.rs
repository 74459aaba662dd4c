//! Pusher: Gymnasium's `Pusher-v5` on `pusher_v5.xml` with the object's mass restored, frame
//! skip 5 (spec §6).
//!
//! The model is `awet/pusher_v5_restored.xml`, which `deploy/setup.sh` derives from the wheel's
//! `pusher_v5.xml` by one change: the object's cylinder geom at `density="12.73"` (0.01 kg
//! instead of 7.85 mg). MuJoCo ≥ 3 softens a contact by the bodies' inverse weight, computed from
//! mass alone, so the shipped 7.85 mg object yields to the claw like foam and cannot be pushed to
//! the goal in 50 steps; at 0.01 kg pushing matches MuJoCo 2.3.7 within 1% (spec §6).
//!
//! ```text
//! obs = [q (7), q̇ (7), tips_arm, object, goal]      (23)
//! r   = −‖object − goal‖
//! ```
//!
//! The reset draws from a fresh copy of the model's `qpos0`: Gymnasium's in-place mutation of
//! `init_qpos` (which makes each reset start from the previous object position) is not copied.

use mujoco_rs::prelude::*;
use rand::Rng;

use super::sim::{dist3, Sim};
use super::{check_action, reset_rng, Env, EnvError, EnvSpec, PhysState, StepOutcome, TaskName};

/// Our Pusher model, under the assets folder.
pub const MODEL_FILE: &str = "awet/pusher_v5_restored.xml";

/// The 7-DoF arm pushing a cylinder to a goal.
#[derive(Debug)]
pub struct Pusher {
    spec: EnvSpec,
    pub(crate) sim: Sim,
    pub(crate) tips_arm: usize,
    pub(crate) object: usize,
    pub(crate) goal: usize,
    obs: [f64; 23],
}

impl Pusher {
    pub fn new() -> Result<Self, EnvError> {
        let sim = Sim::load(MODEL_FILE, 5, |_| {})?;
        let tips_arm = sim.id(MjtObjBase::mjOBJ_BODY, "tips_arm")?;
        let object = sim.id(MjtObjBase::mjOBJ_BODY, "object")?;
        let goal = sim.id(MjtObjBase::mjOBJ_BODY, "goal")?;
        let mut env = Pusher {
            spec: EnvSpec {
                task: TaskName::Pusher,
                obs_dim: 23,
                action_low: vec![-2.0; 7],
                action_high: vec![2.0; 7],
                success_distance: 0.08,
            },
            sim,
            tips_arm,
            object,
            goal,
            obs: [0.0; 23],
        };
        env.sim.data.forward();
        env.update_obs();
        Ok(env)
    }

    /// Positions of the arm's tip, the object and the goal.
    pub fn points(&self) -> [[f64; 3]; 3] {
        [self.tips_arm, self.object, self.goal].map(|b| self.sim.body_pos(b))
    }

    fn update_obs(&mut self) {
        self.obs[..7].copy_from_slice(&self.sim.data.qpos()[..7]);
        self.obs[7..14].copy_from_slice(&self.sim.data.qvel()[..7]);
        for (i, p) in self.points().iter().enumerate() {
            self.obs[14 + 3 * i..17 + 3 * i].copy_from_slice(p);
        }
    }
}

impl Env for Pusher {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn reset(&mut self, seed: u64) -> Result<(), EnvError> {
        let mut rng = reset_rng(seed);
        let mut qpos = self.sim.model().qpos0().to_vec();
        let n = qpos.len();
        let cylinder = loop {
            let c: [f64; 2] = [rng.random_range(-0.3..0.0), rng.random_range(-0.2..0.2)];
            if (c[0] * c[0] + c[1] * c[1]).sqrt() > 0.17 {
                break c;
            }
        };
        qpos[n - 4..n - 2].copy_from_slice(&cylinder);
        qpos[n - 2..].fill(0.0);
        let nv = self.sim.data.qvel().len();
        let mut qvel: Vec<f64> = (0..nv).map(|_| rng.random_range(-0.005..0.005)).collect();
        qvel[nv - 4..].fill(0.0);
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
        let [_, object, goal] = self.points();
        dist3(object, goal)
    }

    fn state(&self) -> PhysState {
        self.sim.plain_state()
    }

    fn set_state(&mut self, state: &PhysState) -> Result<(), EnvError> {
        self.sim.set_plain_state(TaskName::Pusher, state)?;
        self.update_obs();
        Ok(())
    }
}
