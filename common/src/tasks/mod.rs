//! The paper's four tasks behind one [`Env`] trait.
//!
//! Every task is seeded and deterministic: [`Env::reset`] with the same seed gives the same
//! episode. Actions passed to [`Env::step`] are in the task's own units (as in Gymnasium);
//! policies work on actions normalized to `[-1, 1]` and scale them with
//! [`EnvSpec::scale_action`]. Observations, physics and resets follow Gymnasium's
//! `Pendulum-v1`, `Reacher-v5`, `Pusher-v5` and `FetchReachDense-v4` (spec §6).

mod assets;
mod fetch_reach;
mod pendulum;
mod pusher;
mod reacher;
mod sim;

use std::fmt;
use std::str::FromStr;

use serde::{Deserialize, Serialize};

pub use assets::{assets_dir, AssetsError};
pub use fetch_reach::FetchReach;
pub use pendulum::{angle_normalize as pendulum_angle_normalize, Pendulum};
pub use pusher::{Pusher, MODEL_FILE as PUSHER_MODEL_FILE};
pub use reacher::Reacher;

/// Length of a training episode and of a demonstration, in steps (spec §1, §6).
pub const TRAIN_EPISODE_STEPS: usize = 50;

/// One of the paper's four tasks, named as on every command line and config.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TaskName {
    Pendulum,
    Reacher,
    Pusher,
    FetchReach,
}

impl TaskName {
    /// All tasks, in the paper's order.
    pub const ALL: [TaskName; 4] =
        [TaskName::Pendulum, TaskName::Reacher, TaskName::Pusher, TaskName::FetchReach];

    /// The name used on command lines, in configs and in demo files.
    pub fn as_str(self) -> &'static str {
        match self {
            TaskName::Pendulum => "pendulum",
            TaskName::Reacher => "reacher",
            TaskName::Pusher => "pusher",
            TaskName::FetchReach => "fetch_reach",
        }
    }

    /// A floor under the task's per-step reward that no legal step goes below: Pendulum's
    /// `−(π² + 0.1·8² + 0.001·2²)` (its largest angle, speed and torque); for the MuJoCo tasks,
    /// whose reward is the negated distance, −100 (a distance of 100 m, beyond any of their
    /// arenas). The learner refuses rollouts with a reward below it.
    pub fn reward_min(self) -> f64 {
        match self {
            TaskName::Pendulum => -(std::f64::consts::PI.powi(2) + 0.1 * 64.0 + 0.001 * 4.0),
            TaskName::Reacher | TaskName::Pusher | TaskName::FetchReach => -100.0,
        }
    }

    /// The Gymnasium environment this task reproduces.
    pub fn gymnasium_id(self) -> &'static str {
        match self {
            TaskName::Pendulum => "Pendulum-v1",
            TaskName::Reacher => "Reacher-v5",
            TaskName::Pusher => "Pusher-v5",
            TaskName::FetchReach => "FetchReachDense-v4",
        }
    }
}

impl fmt::Display for TaskName {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

/// The error for a task name that is not one of the four.
#[derive(Debug, Clone, thiserror::Error)]
#[error("unknown task '{0}': expected one of pendulum, reacher, pusher, fetch_reach")]
pub struct UnknownTask(pub String);

impl FromStr for TaskName {
    type Err = UnknownTask;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        TaskName::ALL
            .into_iter()
            .find(|t| t.as_str() == s)
            .ok_or_else(|| UnknownTask(s.to_owned()))
    }
}

/// Sizes, ranges and the success criterion of a task.
#[derive(Debug, Clone, PartialEq)]
pub struct EnvSpec {
    pub task: TaskName,
    /// Length of the observation vector.
    pub obs_dim: usize,
    /// Lower bound of each action component, in the task's units.
    pub action_low: Vec<f64>,
    /// Upper bound of each action component, in the task's units.
    pub action_high: Vec<f64>,
    /// An episode succeeds when its task distance, averaged over the last 10 steps, is at most
    /// this (spec §6, §7).
    pub success_distance: f64,
}

impl EnvSpec {
    /// Number of action components.
    pub fn act_dim(&self) -> usize {
        self.action_low.len()
    }

    /// Maps a normalized action in `[-1, 1]` (clipped first) to the task's units.
    ///
    /// # Shapes
    /// `normalized`, `out`: `[act_dim]`.
    pub fn scale_action(&self, normalized: &[f64], out: &mut [f64]) {
        for (i, (o, &a)) in out.iter_mut().zip(normalized).enumerate() {
            let (lo, hi) = (self.action_low[i], self.action_high[i]);
            *o = lo + (a.clamp(-1.0, 1.0) + 1.0) * 0.5 * (hi - lo);
        }
    }

    /// Maps an action in the task's units to `[-1, 1]` (clipped).
    pub fn normalize_action(&self, action: &[f64], out: &mut [f64]) {
        for (i, (o, &a)) in out.iter_mut().zip(action).enumerate() {
            let (lo, hi) = (self.action_low[i], self.action_high[i]);
            *o = (2.0 * (a - lo) / (hi - lo) - 1.0).clamp(-1.0, 1.0);
        }
    }
}

/// What one step returns besides the observation (read with [`Env::observation`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepOutcome {
    /// The task's reward for the step (spec §6), always `<= 0`.
    pub reward: f64,
    /// The task's distance after the step.
    pub distance: f64,
}

impl StepOutcome {
    /// The outcome of the MuJoCo tasks, whose reward is the negated distance.
    pub fn from_distance(distance: f64) -> Self {
        StepOutcome { reward: -distance, distance }
    }
}

/// An exact physical state, for checks against Gymnasium and for replays.
///
/// Serialized as `{"theta": t, "theta_dot": w}` for Pendulum and `{"qpos": [...], "qvel": [...]}`
/// for the MuJoCo tasks, with `"goal"`, `"mocap_pos"` and `"mocap_quat"` added for FetchReach.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum PhysState {
    Pendulum {
        theta: f64,
        theta_dot: f64,
    },
    Fetch {
        qpos: Vec<f64>,
        qvel: Vec<f64>,
        goal: [f64; 3],
        mocap_pos: [f64; 3],
        mocap_quat: [f64; 4],
    },
    Mujoco {
        qpos: Vec<f64>,
        qvel: Vec<f64>,
    },
}

/// Why a task could not be made, reset or stepped.
#[derive(Debug, thiserror::Error)]
pub enum EnvError {
    #[error(transparent)]
    Assets(#[from] AssetsError),
    #[error("could not load the MuJoCo model {path}: {message}")]
    Model { path: String, message: String },
    #[error("action has {got} components, {task} expects {expected}")]
    ActionLength { task: TaskName, expected: usize, got: usize },
    #[error("action component {index} is {value}, not a finite number")]
    ActionNotFinite { index: usize, value: f64 },
    #[error("MuJoCo became unstable ({0}); the episode cannot go on")]
    Unstable(String),
    #[error("state does not fit {task}: {problem}")]
    BadState { task: TaskName, problem: String },
}

/// One of the paper's tasks, simulated.
pub trait Env: Send {
    /// Sizes, ranges and success distance.
    fn spec(&self) -> &EnvSpec;

    /// Starts an episode from Gymnasium's reset distribution, drawn with `seed`.
    fn reset(&mut self, seed: u64) -> Result<(), EnvError>;

    /// Applies one action (task units; shape `[act_dim]`) and advances the simulation.
    fn step(&mut self, action: &[f64]) -> Result<StepOutcome, EnvError>;

    /// The current observation, shape `[obs_dim]`.
    fn observation(&self) -> &[f64];

    /// The task's distance in the current state (Pendulum: `|θn|`).
    fn distance(&self) -> f64;

    /// The exact physical state.
    fn state(&self) -> PhysState;

    /// Puts the simulation in an exact state (and recomputes the observation).
    fn set_state(&mut self, state: &PhysState) -> Result<(), EnvError>;
}

/// Checks an action's length and values before it reaches the physics.
pub(crate) fn check_action(spec: &EnvSpec, action: &[f64]) -> Result<(), EnvError> {
    if action.len() != spec.act_dim() {
        return Err(EnvError::ActionLength {
            task: spec.task,
            expected: spec.act_dim(),
            got: action.len(),
        });
    }
    match action.iter().position(|a| !a.is_finite()) {
        Some(index) => Err(EnvError::ActionNotFinite { index, value: action[index] }),
        None => Ok(()),
    }
}

/// Any of the four tasks; experts match on it to reach task-specific state.
#[derive(Debug)]
pub enum AnyEnv {
    Pendulum(Pendulum),
    Reacher(Reacher),
    Pusher(Pusher),
    FetchReach(FetchReach),
}

impl AnyEnv {
    /// Makes the task, loading its MuJoCo model where it has one.
    pub fn new(task: TaskName) -> Result<Self, EnvError> {
        Ok(match task {
            TaskName::Pendulum => AnyEnv::Pendulum(Pendulum::new()),
            TaskName::Reacher => AnyEnv::Reacher(Reacher::new()?),
            TaskName::Pusher => AnyEnv::Pusher(Pusher::new()?),
            TaskName::FetchReach => AnyEnv::FetchReach(FetchReach::new()?),
        })
    }

    fn inner(&self) -> &dyn Env {
        match self {
            AnyEnv::Pendulum(e) => e,
            AnyEnv::Reacher(e) => e,
            AnyEnv::Pusher(e) => e,
            AnyEnv::FetchReach(e) => e,
        }
    }

    fn inner_mut(&mut self) -> &mut dyn Env {
        match self {
            AnyEnv::Pendulum(e) => e,
            AnyEnv::Reacher(e) => e,
            AnyEnv::Pusher(e) => e,
            AnyEnv::FetchReach(e) => e,
        }
    }
}

impl Env for AnyEnv {
    fn spec(&self) -> &EnvSpec {
        self.inner().spec()
    }
    fn reset(&mut self, seed: u64) -> Result<(), EnvError> {
        self.inner_mut().reset(seed)
    }
    fn step(&mut self, action: &[f64]) -> Result<StepOutcome, EnvError> {
        self.inner_mut().step(action)
    }
    fn observation(&self) -> &[f64] {
        self.inner().observation()
    }
    fn distance(&self) -> f64 {
        self.inner().distance()
    }
    fn state(&self) -> PhysState {
        self.inner().state()
    }
    fn set_state(&mut self, state: &PhysState) -> Result<(), EnvError> {
        self.inner_mut().set_state(state)
    }
}

/// The seeded generator every task draws its resets from.
pub(crate) fn reset_rng(seed: u64) -> rand_chacha::ChaCha8Rng {
    use rand::SeedableRng;
    rand_chacha::ChaCha8Rng::seed_from_u64(seed)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Task names round-trip through their command-line spelling and unknown ones are refused.
    #[test]
    fn task_names_parse() {
        for t in TaskName::ALL {
            assert_eq!(t.as_str().parse::<TaskName>().ok(), Some(t));
        }
        let err = "cartpole".parse::<TaskName>().err().map(|e| e.to_string());
        assert_eq!(
            err.as_deref(),
            Some("unknown task 'cartpole': expected one of pendulum, reacher, pusher, fetch_reach")
        );
    }

    /// Scaling a normalized action and normalizing it back is the identity inside the range.
    #[test]
    fn action_scaling_round_trips() {
        let spec = EnvSpec {
            task: TaskName::Pendulum,
            obs_dim: 3,
            action_low: vec![-2.0, 0.0],
            action_high: vec![2.0, 1.0],
            success_distance: 0.15,
        };
        let mut native = [0.0; 2];
        spec.scale_action(&[0.5, -1.0], &mut native);
        assert_eq!(native, [1.0, 0.0]);
        let mut back = [0.0; 2];
        spec.normalize_action(&native, &mut back);
        assert_eq!(back, [0.5, -1.0]);
    }
}

/// `(obs_dim, act_dim)` of a task, without loading its model.
pub fn dims(task: TaskName) -> (usize, usize) {
    match task {
        TaskName::Pendulum => (3, 1),
        TaskName::Reacher => (10, 2),
        TaskName::Pusher => (23, 7),
        TaskName::FetchReach => (13, 4),
    }
}

/// Raw `mj_step` throughput of a task's model under random controls, for benchmarks: returns
/// `(mj_step calls per second, MuJoCo steps per env step)`, or `None` for Pendulum (no model).
pub fn raw_mj_step_rate(task: TaskName, steps: usize, seed: u64) -> Result<Option<(f64, usize)>, EnvError> {
    use rand::Rng;
    let (path, frame_skip) = match task {
        TaskName::Pendulum => return Ok(None),
        TaskName::Reacher => ("gymnasium/reacher.xml", 2),
        TaskName::Pusher => ("gymnasium/pusher_v5.xml", 5),
        TaskName::FetchReach => ("fetch/reach.xml", 20),
    };
    let mut sim = sim::Sim::load(path, frame_skip, |_| {})?;
    let mut rng = reset_rng(seed);
    let nu = sim.data.ctrl().len();
    let start = std::time::Instant::now();
    for i in 0..steps {
        if i % (frame_skip * TRAIN_EPISODE_STEPS) == 0 {
            sim.data.reset();
        }
        if i % frame_skip == 0 {
            for c in sim.data.ctrl_mut().iter_mut().take(nu) {
                *c = rng.random_range(-1.0..1.0);
            }
        }
        sim.data.step();
    }
    Ok(Some((steps as f64 / start.elapsed().as_secs_f64(), frame_skip)))
}
