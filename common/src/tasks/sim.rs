//! The MuJoCo part the three MuJoCo tasks share: loading a Gymnasium model, putting it in an
//! exact state the way Gymnasium's `set_state` does, stepping with a frame skip, and turning
//! MuJoCo's warnings and non-finite states into errors instead of silent NaNs.

use mujoco_rs::prelude::*;

use super::{assets::model_path, EnvError, PhysState, TaskName};

/// A MuJoCo model and its simulation data.
pub(crate) struct Sim {
    pub data: MjData<Box<MjModel>>,
    /// MuJoCo steps per environment step.
    pub frame_skip: usize,
}

impl std::fmt::Debug for Sim {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Sim")
            .field("nq", &self.data.qpos().len())
            .field("nv", &self.data.qvel().len())
            .field("frame_skip", &self.frame_skip)
            .finish()
    }
}

impl Sim {
    /// Loads `relative` (under the assets folder) and makes its data, with `edit` applied to the
    /// model first.
    pub fn load(
        relative: &str,
        frame_skip: usize,
        edit: impl FnOnce(&mut MjModel),
    ) -> Result<Self, EnvError> {
        let path = model_path(relative)?;
        let mut model = MjModel::from_xml(&path).map_err(|e| EnvError::Model {
            path: path.display().to_string(),
            message: e.to_string(),
        })?;
        edit(&mut model);
        let data = MjData::new(Box::new(model));
        Ok(Sim { data, frame_skip })
    }

    pub fn model(&self) -> &MjModel {
        self.data.model()
    }

    /// Id of a named object, or a model error naming it.
    pub fn id(&self, kind: MjtObjBase, name: &str) -> Result<usize, EnvError> {
        self.model().name_to_id(kind, name).ok_or_else(|| EnvError::Model {
            path: name.to_owned(),
            message: format!("the model has no {kind:?} named '{name}'"),
        })
    }

    /// Gymnasium's `mj_resetData` followed by `set_state(qpos, qvel)`: every other part of the
    /// state (warm start, controls, time) starts from the model's defaults.
    pub fn reset_to(&mut self, qpos: &[f64], qvel: &[f64]) {
        self.data.reset();
        self.data.qpos_mut().copy_from_slice(qpos);
        self.data.qvel_mut().copy_from_slice(qvel);
    }

    /// `{qpos, qvel}` of the tasks whose state is only that.
    pub fn plain_state(&self) -> PhysState {
        PhysState::Mujoco { qpos: self.data.qpos().to_vec(), qvel: self.data.qvel().to_vec() }
    }

    /// Gymnasium's `set_state(qpos, qvel)` from a checked `{qpos, qvel}` state.
    pub fn set_plain_state(&mut self, task: TaskName, state: &PhysState) -> Result<(), EnvError> {
        let PhysState::Mujoco { qpos, qvel } = state else {
            return Err(EnvError::BadState {
                task,
                problem: "expected {\"qpos\": [...], \"qvel\": [...]}".into(),
            });
        };
        self.check_state(task, qpos, qvel)?;
        self.reset_to(qpos, qvel);
        self.data.forward();
        Ok(())
    }

    /// Checks a state's sizes and values against the model.
    pub fn check_state(
        &self,
        task: TaskName,
        qpos: &[f64],
        qvel: &[f64],
    ) -> Result<(), EnvError> {
        let (nq, nv) = (self.data.qpos().len(), self.data.qvel().len());
        let bad = |problem: String| Err(EnvError::BadState { task, problem });
        if qpos.len() != nq {
            return bad(format!("qpos has {} values, the model has nq = {nq}", qpos.len()));
        }
        if qvel.len() != nv {
            return bad(format!("qvel has {} values, the model has nv = {nv}", qvel.len()));
        }
        if qpos.iter().chain(qvel).any(|v| !v.is_finite()) {
            return bad("qpos and qvel must be finite".into());
        }
        Ok(())
    }

    /// `ctrl ← action`, then `frame_skip` MuJoCo steps (Gymnasium's `do_simulation`).
    pub fn step_with_ctrl(&mut self, ctrl: &[f64]) -> Result<(), EnvError> {
        self.data.ctrl_mut().copy_from_slice(ctrl);
        self.step_n(self.frame_skip)
    }

    /// `n` MuJoCo steps, failing on any MuJoCo warning or non-finite state.
    pub fn step_n(&mut self, n: usize) -> Result<(), EnvError> {
        for _ in 0..n {
            self.data.step();
            self.check_stable()?;
        }
        Ok(())
    }

    /// MuJoCo resets the data itself on a bad acceleration and only counts a warning; this
    /// turns that (and any other warning or NaN) into an error.
    pub fn check_stable(&self) -> Result<(), EnvError> {
        const NAMES: [&str; 8] = [
            "inertia", "contact buffer full", "constraint buffer full", "visual geom buffer full",
            "bad qpos", "bad qvel", "bad qacc", "bad ctrl",
        ];
        for (i, w) in self.data.warning().iter().enumerate() {
            if w.number > 0 {
                let name = NAMES.get(i).copied().unwrap_or("unknown warning");
                return Err(EnvError::Unstable(format!("{name}, at index {}", w.lastinfo)));
            }
        }
        if self.data.qpos().iter().chain(self.data.qvel()).any(|v| !v.is_finite()) {
            return Err(EnvError::Unstable("non-finite qpos or qvel".into()));
        }
        Ok(())
    }

    /// Cartesian position of a body frame (Gymnasium's `get_body_com`).
    pub fn body_pos(&self, body: usize) -> [f64; 3] {
        self.data.xpos()[body]
    }
}

/// Euclidean distance between two points.
pub(crate) fn dist3(a: [f64; 3], b: [f64; 3]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
}
