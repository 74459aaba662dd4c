//! FetchReach: Gymnasium-Robotics' `FetchReachDense-v4` on `fetch/reach.xml`, 20 substeps,
//! mocap control (spec §6).
//!
//! ```text
//! a     = clip(a, −1, 1);   mocap ← gripper_link pose + (0.05 a_xyz, [1, 0, 1, 0]);   fingers blocked
//! obs   = [grip_pos, finger qpos (2), grip velocity · dt, finger q̇ · dt (2), goal]      (13)
//! r     = −‖grip_pos − goal‖
//! reset = initial state after the env setup; goal = initial grip_pos + U(−0.15, 0.15)³
//! ```

use mujoco_rs::prelude::*;
use rand::Rng;

use super::sim::{dist3, Sim};
use super::{check_action, reset_rng, Env, EnvError, EnvSpec, PhysState, StepOutcome, TaskName};

const N_SUBSTEPS: usize = 20;
const TARGET_RANGE: f64 = 0.15;
const GRIPPER_EXTRA_HEIGHT: f64 = 0.2;
/// The fixed end-effector rotation added to the mocap quaternion at every step.
const ROT_CTRL: [f64; 4] = [1.0, 0.0, 1.0, 0.0];
const INITIAL_QPOS: [(&str, f64); 3] =
    [("robot0:slide0", 0.4049), ("robot0:slide1", 0.48), ("robot0:slide2", 0.0)];

/// The Fetch arm moving its gripper to a goal in the air.
#[derive(Debug)]
pub struct FetchReach {
    spec: EnvSpec,
    sim: Sim,
    grip_site: usize,
    /// The body welded to the mocap body, and the mocap index.
    weld_body: usize,
    mocap: usize,
    /// qpos addresses and dof addresses of the two finger joints.
    finger_qpos: [usize; 2],
    finger_dof: [usize; 2],
    /// (actuator, qpos address of its joint) for the position actuators of the fingers.
    position_actuators: Vec<(usize, usize)>,
    initial_qpos: Vec<f64>,
    initial_qvel: Vec<f64>,
    initial_time: f64,
    initial_gripper_xpos: [f64; 3],
    goal: [f64; 3],
    obs: [f64; 13],
    ctrl: Vec<f64>,
}

impl FetchReach {
    pub fn new() -> Result<Self, EnvError> {
        // `reset_mocap_welds`: every weld's relative pose is set to the identity.
        let mut sim = Sim::load("fetch/reach.xml", N_SUBSTEPS, |model| {
            let welds: Vec<usize> = (0..model.eq_type().len())
                .filter(|&i| model.eq_type()[i] == MjtEq::mjEQ_WELD)
                .collect();
            // SAFETY: only numeric constraint data is written; no size or index changes.
            let eq_data = unsafe { model.eq_data_mut() };
            for i in welds {
                eq_data[i][..7].copy_from_slice(&[0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]);
            }
        })?;
        let grip_site = sim.id(MjtObjBase::mjOBJ_SITE, "robot0:grip")?;
        let (weld_body, mocap) = weld_of_mocap(sim.model())?;

        // Gymnasium-Robotics' `robot_get_obs` keeps joints named `robot*`, in model order; the
        // last two are the fingers.
        let model = sim.model();
        let robot_joints: Vec<usize> = (0..model.jnt_type().len())
            .filter(|&j| {
                model.id_to_name(MjtObjBase::mjOBJ_JOINT, j).is_some_and(|n| n.starts_with("robot"))
            })
            .collect();
        let [.., l, r] = robot_joints[..] else {
            return Err(EnvError::Model {
                path: "fetch/reach.xml".into(),
                message: "fewer than two robot joints".into(),
            });
        };
        let finger_qpos = [l, r].map(|j| model.jnt_qposadr()[j] as usize);
        let finger_dof = [l, r].map(|j| model.jnt_dofadr()[j] as usize);
        let position_actuators = (0..model.actuator_biastype().len())
            .filter(|&i| model.actuator_biastype()[i] != MjtBias::mjBIAS_NONE)
            .map(|i| (i, model.jnt_qposadr()[model.actuator_trnid()[i][0] as usize] as usize))
            .collect();
        let nu = model.actuator_biastype().len();

        // `_env_setup`: initial joints, then the gripper is driven to its start pose.
        for (name, value) in INITIAL_QPOS {
            let j = sim.id(MjtObjBase::mjOBJ_JOINT, name)?;
            let adr = sim.model().jnt_qposadr()[j] as usize;
            sim.data.qpos_mut()[adr] = value;
        }
        sim.data.forward();
        let grip = sim.data.site_xpos()[grip_site];
        let offset = [-0.498, 0.005, -0.431 + GRIPPER_EXTRA_HEIGHT];
        sim.data.mocap_pos_mut()[mocap] = [0, 1, 2].map(|i| offset[i] + grip[i]);
        sim.data.mocap_quat_mut()[mocap] = ROT_CTRL;
        sim.step_n(10 * N_SUBSTEPS)?;

        let mut env = FetchReach {
            spec: EnvSpec {
                task: TaskName::FetchReach,
                obs_dim: 13,
                action_low: vec![-1.0; 4],
                action_high: vec![1.0; 4],
                success_distance: 0.05,
            },
            initial_qpos: sim.data.qpos().to_vec(),
            initial_qvel: sim.data.qvel().to_vec(),
            initial_time: sim.data.time(),
            initial_gripper_xpos: sim.data.site_xpos()[grip_site],
            sim,
            grip_site,
            weld_body,
            mocap,
            finger_qpos,
            finger_dof,
            position_actuators,
            goal: [0.0; 3],
            obs: [0.0; 13],
            ctrl: vec![0.0; nu],
        };
        env.goal = env.initial_gripper_xpos;
        env.update_obs();
        Ok(env)
    }

    /// The gripper's position (the achieved goal) and the desired goal.
    pub fn points(&self) -> ([f64; 3], [f64; 3]) {
        (self.sim.data.site_xpos()[self.grip_site], self.goal)
    }

    fn update_obs(&mut self) {
        let dt = N_SUBSTEPS as f64 * self.sim.model().opt().timestep;
        let grip = self.sim.data.site_xpos()[self.grip_site];
        let (jacp, _) = self.sim.data.jac_site(true, false, self.grip_site);
        let qvel = self.sim.data.qvel();
        let nv = qvel.len();
        let mut velp = [0.0; 3];
        for (r, v) in velp.iter_mut().enumerate() {
            *v = (0..nv).map(|c| jacp[r * nv + c] * qvel[c]).sum::<f64>() * dt;
        }
        let q = self.sim.data.qpos();
        self.obs[..3].copy_from_slice(&grip);
        self.obs[3] = q[self.finger_qpos[0]];
        self.obs[4] = q[self.finger_qpos[1]];
        self.obs[5..8].copy_from_slice(&velp);
        self.obs[8] = qvel[self.finger_dof[0]] * dt;
        self.obs[9] = qvel[self.finger_dof[1]] * dt;
        self.obs[10..].copy_from_slice(&self.goal);
    }
}

/// The (welded body, mocap index) of the model's mocap weld (`reset_mocap2body_xpos`).
fn weld_of_mocap(model: &MjModel) -> Result<(usize, usize), EnvError> {
    let mocap_id = |b: i32| model.body_mocapid()[b as usize];
    (0..model.eq_type().len())
        .filter(|&i| model.eq_type()[i] == MjtEq::mjEQ_WELD)
        .find_map(|i| {
            let (b1, b2) = (model.eq_obj1id()[i], model.eq_obj2id()[i]);
            if mocap_id(b1) != -1 {
                Some((b2 as usize, mocap_id(b1) as usize))
            } else if mocap_id(b2) != -1 {
                Some((b1 as usize, mocap_id(b2) as usize))
            } else {
                None
            }
        })
        .ok_or_else(|| EnvError::Model {
            path: "fetch/reach.xml".into(),
            message: "no weld between a mocap body and the robot".into(),
        })
}

impl Env for FetchReach {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn reset(&mut self, seed: u64) -> Result<(), EnvError> {
        let mut rng = reset_rng(seed);
        self.sim.reset_to(&self.initial_qpos.clone(), &self.initial_qvel.clone());
        self.sim.data.set_time(self.initial_time);
        self.sim.data.forward();
        let g0 = self.initial_gripper_xpos;
        self.goal = [0, 1, 2].map(|i| g0[i] + rng.random_range(-TARGET_RANGE..TARGET_RANGE));
        self.update_obs();
        Ok(())
    }

    fn step(&mut self, action: &[f64]) -> Result<StepOutcome, EnvError> {
        check_action(&self.spec, action)?;
        let a: [f64; 4] = [0, 1, 2, 3].map(|i| action[i].clamp(-1.0, 1.0));
        // `ctrl_set_action`: the blocked fingers' position actuators hold the current qpos.
        for &(i, adr) in &self.position_actuators {
            self.ctrl[i] = self.sim.data.qpos()[adr];
        }
        self.sim.data.ctrl_mut().copy_from_slice(&self.ctrl);
        // `mocap_set_action`: the mocap starts from the welded body's pose, then moves.
        let (pos, quat) = (self.sim.data.xpos()[self.weld_body], self.sim.data.xquat()[self.weld_body]);
        self.sim.data.mocap_pos_mut()[self.mocap] = [0, 1, 2].map(|i| pos[i] + a[i] * 0.05);
        self.sim.data.mocap_quat_mut()[self.mocap] = [0, 1, 2, 3].map(|i| quat[i] + ROT_CTRL[i]);
        self.sim.step_n(N_SUBSTEPS)?;
        // `_step_callback`: the fingers are blocked at 0.
        for adr in self.finger_qpos {
            self.sim.data.qpos_mut()[adr] = 0.0;
        }
        self.sim.data.forward();
        self.update_obs();
        Ok(StepOutcome::from_distance(self.distance()))
    }

    fn observation(&self) -> &[f64] {
        &self.obs
    }

    fn distance(&self) -> f64 {
        let (grip, goal) = self.points();
        dist3(grip, goal)
    }

    fn state(&self) -> PhysState {
        PhysState::Fetch {
            qpos: self.sim.data.qpos().to_vec(),
            qvel: self.sim.data.qvel().to_vec(),
            goal: self.goal,
            mocap_pos: self.sim.data.mocap_pos()[self.mocap],
            mocap_quat: self.sim.data.mocap_quat()[self.mocap],
        }
    }

    fn set_state(&mut self, state: &PhysState) -> Result<(), EnvError> {
        let PhysState::Fetch { qpos, qvel, goal, mocap_pos, mocap_quat } = state else {
            return Err(EnvError::BadState {
                task: TaskName::FetchReach,
                problem: "expected qpos, qvel, goal, mocap_pos and mocap_quat".into(),
            });
        };
        self.sim.check_state(TaskName::FetchReach, qpos, qvel)?;
        if goal.iter().chain(mocap_pos).chain(mocap_quat).any(|v| !v.is_finite()) {
            return Err(EnvError::BadState {
                task: TaskName::FetchReach,
                problem: "goal, mocap_pos and mocap_quat must be finite".into(),
            });
        }
        self.sim.reset_to(qpos, qvel);
        self.sim.data.mocap_pos_mut()[self.mocap] = *mocap_pos;
        self.sim.data.mocap_quat_mut()[self.mocap] = *mocap_quat;
        self.goal = *goal;
        self.sim.data.forward();
        self.update_obs();
        Ok(())
    }
}
