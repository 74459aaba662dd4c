//! Demonstration files: recording them with a scripted expert, writing and loading them.
//!
//! # Format (version 1)
//!
//! An uncompressed `.npz` (what `numpy.savez` writes), readable with numpy alone. `N` is the total
//! number of steps over all episodes, stored episode after episode.
//!
//! | array | dtype | shape | meaning |
//! |---|---|---|---|
//! | `format_version` | `<i8` | `()` | `1` |
//! | `task` | `<U` | `()` | `pendulum`, `reacher`, `pusher` or `fetch_reach` |
//! | `observations` | `<f8` | `[N, obs_dim]` | `s_t` |
//! | `next_observations` | `<f8` | `[N, obs_dim]` | `s_{t+1}` (the true next state) |
//! | `actions` | `<f8` | `[N, act_dim]` | `a_t`, normalized to `[-1, 1]` |
//! | `rewards` | `<f8` | `[N]` | `r_t` (`<= 0`) |
//! | `terminations` | `\|b1` | `[N]` | `d_t`: the MDP ended (never, in these tasks) |
//! | `truncations` | `\|b1` | `[N]` | the time limit ended the episode (its last step) |
//! | `episode_lengths` | `<i8` | `[M]` | steps of each episode, summing to `N` |
//! | `episode_seeds` | `<i8` | `[M]` | the reset seed of each episode (bit pattern of a `u64`) |
//!
//! ```python
//! d = numpy.load("reacher.npz"); str(d["task"]), d["observations"].shape
//! ```

use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};

use crate::eval::judge;
use crate::npy::{read_npz, write_npz, Array, Data};
use crate::policy::{episode_seed, Policy, SeedStream};
use crate::tasks::{AnyEnv, Env, EnvError, TaskName, TRAIN_EPISODE_STEPS};

pub const FORMAT_VERSION: i64 = 1;
/// No member of a demo file may be larger than this (1 GiB).
const MAX_MEMBER_BYTES: u64 = 1 << 30;

/// A set of demonstrations: the expert buffer's raw material.
#[derive(Debug, Clone, PartialEq)]
pub struct DemoSet {
    pub task: TaskName,
    pub obs_dim: usize,
    pub act_dim: usize,
    /// `[N, obs_dim]`
    pub observations: Vec<f64>,
    /// `[N, obs_dim]`
    pub next_observations: Vec<f64>,
    /// `[N, act_dim]`, normalized.
    pub actions: Vec<f64>,
    /// `[N]`
    pub rewards: Vec<f64>,
    /// `[N]`
    pub terminations: Vec<bool>,
    /// `[N]`
    pub truncations: Vec<bool>,
    /// `[M]`
    pub episode_lengths: Vec<usize>,
    /// `[M]`
    pub episode_seeds: Vec<u64>,
}

/// A demo file that cannot be read or written, with the file and the problem named.
#[derive(Debug, thiserror::Error)]
#[error("demo file {}: {problem}", path.display())]
pub struct DemoError {
    pub path: PathBuf,
    pub problem: String,
}

/// Recording failed.
#[derive(Debug, thiserror::Error)]
pub enum RecordError {
    #[error(transparent)]
    Env(#[from] EnvError),
    #[error("only {kept} of {wanted} episodes succeeded in {attempts} attempts; the expert is not good enough to record {wanted}")]
    TooFewSuccesses { kept: usize, wanted: usize, attempts: usize },
    #[error("action noise for recording: {0}")]
    Noise(String),
}

impl DemoSet {
    fn empty(env: &AnyEnv) -> Self {
        let spec = env.spec();
        DemoSet {
            task: spec.task,
            obs_dim: spec.obs_dim,
            act_dim: spec.act_dim(),
            observations: vec![],
            next_observations: vec![],
            actions: vec![],
            rewards: vec![],
            terminations: vec![],
            truncations: vec![],
            episode_lengths: vec![],
            episode_seeds: vec![],
        }
    }

    /// Number of episodes.
    pub fn episodes(&self) -> usize {
        self.episode_lengths.len()
    }

    /// Number of transitions.
    pub fn steps(&self) -> usize {
        self.rewards.len()
    }

    /// Writes the file (atomically: a temporary file renamed into place).
    pub fn save(&self, path: &Path) -> Result<(), DemoError> {
        let err = |problem: String| DemoError { path: path.to_owned(), problem };
        let (n, m) = (self.steps(), self.episodes());
        let as_i64 = |v: &[usize]| v.iter().map(|&x| x as i64).collect();
        let arrays = [
            ("format_version", Array::i64(vec![], vec![FORMAT_VERSION])),
            ("task", Array::str(self.task.as_str())),
            ("observations", Array::f64(vec![n, self.obs_dim], self.observations.clone())),
            ("next_observations", Array::f64(vec![n, self.obs_dim], self.next_observations.clone())),
            ("actions", Array::f64(vec![n, self.act_dim], self.actions.clone())),
            ("rewards", Array::f64(vec![n], self.rewards.clone())),
            ("terminations", Array::bool(vec![n], self.terminations.clone())),
            ("truncations", Array::bool(vec![n], self.truncations.clone())),
            ("episode_lengths", Array::i64(vec![m], as_i64(&self.episode_lengths))),
            ("episode_seeds", Array::i64(vec![m], self.episode_seeds.iter().map(|&s| s as i64).collect())),
        ];
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir).map_err(|e| err(format!("cannot create its folder: {e}")))?;
        }
        // A temp file of this writer's own, renamed into place: writers that race (two runs
        // recording the same missing file) each put a whole file there, and readers never see
        // a partial one.
        static WRITERS: AtomicU64 = AtomicU64::new(0);
        let tmp = path.with_extension(format!("npz.{}-{}.partial", std::process::id(), WRITERS.fetch_add(1, Ordering::Relaxed)));
        let written = File::create(&tmp)
            .map_err(|e| err(format!("cannot create {}: {e}", tmp.display())))
            .and_then(|file| write_npz(BufWriter::new(file), &arrays).map_err(|e| err(format!("cannot write: {e}"))))
            .and_then(|()| std::fs::rename(&tmp, path).map_err(|e| err(format!("cannot rename into place: {e}"))));
        if written.is_err() {
            let _ = std::fs::remove_file(&tmp);
        }
        written
    }

    /// Loads and validates a demo file; with `task`, the file must be for that task.
    pub fn load(path: &Path, task: Option<TaskName>) -> Result<Self, DemoError> {
        let err = |problem: String| DemoError { path: path.to_owned(), problem };
        let file = File::open(path).map_err(|e| err(format!("cannot open: {e}")))?;
        let len = file.metadata().map(|m| m.len()).unwrap_or(0);
        if len == 0 {
            return Err(err("the file is empty".into()));
        }
        let members = read_npz(std::io::BufReader::new(file), MAX_MEMBER_BYTES)
            .map_err(|e| err(format!("not a readable .npz archive (truncated or corrupt?): {e}")))?;
        let get = |name: &str| -> Result<&Array, DemoError> {
            match members.iter().find(|(n, _)| n == name) {
                None => Err(err(format!("array '{name}' is missing"))),
                Some((_, Err(e))) => Err(err(format!("array '{name}': {e}"))),
                Some((_, Ok(a))) => Ok(a),
            }
        };
        let wrong = |name: &str, want: &str| err(format!("array '{name}' must be {want}"));

        let Data::I64(v) = &get("format_version")?.data else { return Err(wrong("format_version", "<i8")) };
        if v.as_slice() != [FORMAT_VERSION] {
            return Err(err(format!("format_version is {v:?}, this build reads version {FORMAT_VERSION}")));
        }
        let Data::Str(name) = &get("task")?.data else { return Err(wrong("task", "a string")) };
        let file_task: TaskName = name.parse().map_err(|e| err(format!("{e}")))?;
        if let Some(t) = task.filter(|&t| t != file_task) {
            return Err(err(format!("it holds demonstrations for '{file_task}', not '{t}'")));
        }
        let env_dims = crate::tasks::dims(file_task);
        let (obs_dim, act_dim) = env_dims;

        let f64s = |name: &str, shape: &[usize]| -> Result<Vec<f64>, DemoError> {
            let a = get(name)?;
            let Data::F64(v) = &a.data else { return Err(wrong(name, "float64 (<f8)")) };
            if a.shape != shape {
                return Err(err(format!("array '{name}' has shape {:?}, expected {shape:?}", a.shape)));
            }
            if let Some(i) = v.iter().position(|x| !x.is_finite()) {
                return Err(err(format!("array '{name}' has a non-finite value at flat index {i}")));
            }
            Ok(v.clone())
        };
        let bools = |name: &str, n: usize| -> Result<Vec<bool>, DemoError> {
            let a = get(name)?;
            let Data::Bool(v) = &a.data else { return Err(wrong(name, "bool (|b1)")) };
            if a.shape != [n] {
                return Err(err(format!("array '{name}' has shape {:?}, expected [{n}]", a.shape)));
            }
            Ok(v.clone())
        };
        let ints = |name: &str| -> Result<Vec<i64>, DemoError> {
            let a = get(name)?;
            let Data::I64(v) = &a.data else { return Err(wrong(name, "int64 (<i8)")) };
            if a.shape.len() != 1 {
                return Err(err(format!("array '{name}' must be 1-d, has shape {:?}", a.shape)));
            }
            Ok(v.clone())
        };

        let rewards_arr = get("rewards")?;
        let n = match rewards_arr.shape.as_slice() {
            [n] => *n,
            s => return Err(err(format!("array 'rewards' must be 1-d, has shape {s:?}"))),
        };
        if n == 0 {
            return Err(err("it holds no transitions".into()));
        }
        let observations = f64s("observations", &[n, obs_dim])?;
        let next_observations = f64s("next_observations", &[n, obs_dim])?;
        let actions = f64s("actions", &[n, act_dim])?;
        if let Some(i) = actions.iter().position(|a| a.abs() > 1.0) {
            return Err(err(format!("actions must be normalized to [-1, 1]; flat index {i} is {}", actions[i])));
        }
        let rewards = f64s("rewards", &[n])?;
        if let Some(i) = rewards.iter().position(|&r| r > 0.0) {
            return Err(err(format!("rewards must be <= 0 for every task; step {i} has {}", rewards[i])));
        }
        let terminations = bools("terminations", n)?;
        let truncations = bools("truncations", n)?;
        let lengths = ints("episode_lengths")?;
        if let Some(l) = lengths.iter().find(|&&l| l <= 0) {
            return Err(err(format!("episode_lengths has a length of {l}")));
        }
        let total: i64 = lengths.iter().sum();
        if total != n as i64 {
            return Err(err(format!("episode_lengths sum to {total}, but there are {n} transitions")));
        }
        let seeds = ints("episode_seeds")?;
        if seeds.len() != lengths.len() {
            return Err(err(format!(
                "episode_seeds has {} entries for {} episodes",
                seeds.len(),
                lengths.len()
            )));
        }
        Ok(DemoSet {
            task: file_task,
            obs_dim,
            act_dim,
            observations,
            next_observations,
            actions,
            rewards,
            terminations,
            truncations,
            episode_lengths: lengths.into_iter().map(|l| l as usize).collect(),
            episode_seeds: seeds.into_iter().map(|s| s as u64).collect(),
        })
    }
}

/// The recording noise σ must be finite and ≥ 0.
pub fn check_noise(noise: f64) -> Result<(), String> {
    if noise.is_finite() && noise >= 0.0 { Ok(()) } else { Err(format!("{noise} is not a finite number ≥ 0")) }
}

/// The action a recording with noise stores for each step.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, clap::ValueEnum)]
pub enum Labels {
    /// The executed (noisy) action: each stored transition is what happened.
    #[default]
    Executed,
    /// The expert's own action on the visited state (DART's labels, Laskey et al. 2017); the
    /// stored next state and reward are still those the executed action produced.
    Clean,
}

/// The base seed of recorded demonstrations unless one is asked for (`awet demos record --seed`),
/// and always that of a file a learner records because it is missing: not the run's seed, so
/// every seed of a plan learns from the same demonstrations, whichever run made the file.
pub const DEFAULT_RECORD_SEED: u64 = 0;

/// Records `episodes` successful demonstrations of [`TRAIN_EPISODE_STEPS`] steps with `expert`,
/// trying episode seeds from `seed`'s demo stream in order and keeping only the episodes that
/// meet the §7 success rule. `progress(kept, attempts)` is called after every attempt.
///
/// `noise` > 0 perturbs the executed actions by `N(0, noise)` on the normalized scale (seeded by
/// the episode seed), so the demonstrations also show the expert correcting small deviations
/// (DART, Laskey et al. 2017), and stores the action `labels` names; 0 records the expert as it
/// is.
pub fn record(
    env: &mut AnyEnv,
    expert: &mut dyn Policy,
    episodes: usize,
    seed: u64,
    noise: f64,
    labels: Labels,
    mut progress: impl FnMut(usize, usize),
) -> Result<DemoSet, RecordError> {
    use rand::SeedableRng;
    check_noise(noise).map_err(RecordError::Noise)?;
    let gauss = rand_distr::Normal::new(0.0, noise).map_err(|e| RecordError::Noise(e.to_string()))?;
    let max_attempts = 50 * episodes.max(1);
    let mut set = DemoSet::empty(env);
    let spec = env.spec().clone();
    let (mut normalized, mut action) = (vec![0.0; spec.act_dim()], vec![0.0; spec.act_dim()]);
    let mut label = vec![0.0; spec.act_dim()];
    let mut ep = DemoSet::empty(env);
    let mut attempts = 0;
    while set.episodes() < episodes {
        if attempts == max_attempts {
            return Err(RecordError::TooFewSuccesses { kept: set.episodes(), wanted: episodes, attempts });
        }
        let s = episode_seed(seed, SeedStream::Demos, attempts as u64);
        attempts += 1;
        ep.observations.clear();
        ep.next_observations.clear();
        ep.actions.clear();
        ep.rewards.clear();
        let mut distances = Vec::with_capacity(TRAIN_EPISODE_STEPS);
        env.reset(s)?;
        expert.reset(s);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(s ^ 0xda27_0015e);
        let mut ok = true;
        for _ in 0..TRAIN_EPISODE_STEPS {
            ep.observations.extend_from_slice(env.observation());
            expert.act(env, &mut normalized);
            label.copy_from_slice(&normalized);
            if noise > 0.0 {
                normalized.iter_mut().for_each(|a| *a = a.clamp(-1.0, 1.0));
                crate::rollout::add_noise(&mut normalized, Some(&gauss), &mut rng);
            }
            spec.scale_action(&normalized, &mut action);
            let Ok(out) = env.step(&action) else {
                ok = false;
                break;
            };
            // Store the action the env received, normalized (the expert's may exceed [-1, 1]), or
            // the expert's own.
            let stored = if labels == Labels::Clean { &label } else { &normalized };
            ep.actions.extend(stored.iter().map(|a| a.clamp(-1.0, 1.0)));
            ep.rewards.push(out.reward);
            ep.next_observations.extend_from_slice(env.observation());
            distances.push(out.distance);
        }
        let ret: f64 = ep.rewards.iter().sum();
        if ok && judge(s, ret, &distances, spec.success_distance).success {
            set.observations.extend_from_slice(&ep.observations);
            set.next_observations.extend_from_slice(&ep.next_observations);
            set.actions.extend_from_slice(&ep.actions);
            set.rewards.extend_from_slice(&ep.rewards);
            set.terminations.extend(std::iter::repeat_n(false, TRAIN_EPISODE_STEPS));
            set.truncations.extend((0..TRAIN_EPISODE_STEPS).map(|t| t + 1 == TRAIN_EPISODE_STEPS));
            set.episode_lengths.push(TRAIN_EPISODE_STEPS);
            set.episode_seeds.push(s);
        }
        progress(set.episodes(), attempts);
    }
    Ok(set)
}
