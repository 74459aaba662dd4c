//! One training episode of the paper's loop (spec §3, steps 1–2): roll out μθ + N(0, σ) clipped
//! to [−1, 1] (a Gaussian SAC policy samples itself instead), and at T/2 steps run the early-termination check against the expert prefixes.
//! The single-process trainer and the actors both call [`roll_out`], so the two runtimes share
//! one definition of an episode.

use rand::Rng;
use rand_distr::{Distribution, Normal};

use crate::dtw::{min_dtw, DtwScratch, Seq};
use crate::mlp::MlpPolicy;
use crate::tasks::{AnyEnv, Env};

/// What an episode needs besides the policy: T, σ and the ET check.
#[derive(Debug, Clone)]
pub struct RolloutSpec {
    /// T, steps per episode (the check runs after T/2).
    pub episode_steps: usize,
    /// σ of the exploration noise on normalized actions.
    pub exploration_sigma: f64,
    /// The ET check: S_th and the expert prefixes (T/2 observations each, row-major). `None`:
    /// keep every episode.
    pub early_termination: Option<EarlyTermination>,
}

/// The half-episode DTW check.
#[derive(Debug, Clone, PartialEq)]
pub struct EarlyTermination {
    pub s_th: f64,
    pub band: Option<usize>,
    pub prefixes: Vec<Vec<f64>>,
}

/// One rolled-out episode. Transitions are row-major; actions are the normalized ones taken.
#[derive(Debug, Clone, Default)]
pub struct Episode {
    pub steps: usize,
    pub obs: Vec<f64>,
    pub act: Vec<f64>,
    pub rew: Vec<f64>,
    pub next_obs: Vec<f64>,
    pub episode_return: f64,
    /// S at T/2 (None when the check did not run).
    pub dtw: Option<f64>,
    /// Passed the check (or had none) and ran to T steps.
    pub kept: bool,
    /// The simulator failed (NaN, instability): the episode is dropped.
    pub failed: bool,
}

impl Episode {
    fn clear(&mut self) {
        self.steps = 0;
        self.obs.clear();
        self.act.clear();
        self.rew.clear();
        self.next_obs.clear();
        self.episode_return = 0.0;
        self.dtw = None;
        self.kept = false;
        self.failed = false;
    }
}

/// Reusable buffers of [`roll_out`].
#[derive(Debug, Default)]
pub struct RolloutScratch {
    seen: Vec<f64>,
    normalized: Vec<f64>,
    action: Vec<f64>,
    dtw: DtwScratch,
    /// Seconds spent in the half-episode checks, summed over the rollouts with this scratch.
    pub dtw_seconds: f64,
}

/// Exploration on the normalized scale: `a ← clip(a + ε, −1, 1)`, `ε ~ noise` per dimension
/// (none: clipping only).
pub fn add_noise(action: &mut [f64], noise: Option<&Normal<f64>>, rng: &mut impl Rng) {
    for a in action.iter_mut() {
        let eps = noise.map_or(0.0, |n| n.sample(rng));
        *a = (*a + eps).clamp(-1.0, 1.0);
    }
}

/// Rolls out one episode from `seed` into `out`.
pub fn roll_out(
    env: &mut AnyEnv,
    policy: &mut MlpPolicy,
    spec: &RolloutSpec,
    seed: u64,
    rng: &mut impl Rng,
    scratch: &mut RolloutScratch,
    out: &mut Episode,
) -> Result<(), crate::tasks::EnvError> {
    let env_spec = env.spec().clone();
    let (obs_dim, act_dim) = (env_spec.obs_dim, env_spec.act_dim());
    let half = spec.episode_steps / 2;
    // exploration_sigma is validated finite and >= 0 at the boundary; a bad one adds no noise.
    let noise = Normal::new(0.0, spec.exploration_sigma).ok();
    out.clear();
    env.reset(seed)?;
    scratch.seen.clear();
    scratch.seen.extend_from_slice(env.observation());
    scratch.normalized.resize(act_dim, 0.0);
    scratch.action.resize(act_dim, 0.0);
    for step in 0..spec.episode_steps {
        let start = out.obs.len();
        out.obs.extend_from_slice(env.observation());
        if policy.head.is_stochastic() {
            // A Gaussian policy explores by sampling itself; σ is not added.
            policy.sample(&out.obs[start..start + obs_dim], rng, &mut scratch.normalized);
        } else {
            policy.forward(&out.obs[start..start + obs_dim], &mut scratch.normalized);
            add_noise(&mut scratch.normalized, noise.as_ref(), rng);
        }
        env_spec.scale_action(&scratch.normalized, &mut scratch.action);
        let Ok(o) = env.step(&scratch.action) else {
            out.failed = true;
            return Ok(());
        };
        out.steps += 1;
        out.episode_return += o.reward;
        out.act.extend_from_slice(&scratch.normalized);
        out.rew.push(o.reward);
        out.next_obs.extend_from_slice(env.observation());
        if step < half {
            scratch.seen.extend_from_slice(env.observation());
        }
        if step + 1 == half
            && let Some(et) = &spec.early_termination
        {
            let start = std::time::Instant::now();
            let experts: Vec<Seq<'_>> = et.prefixes.iter().map(|p| Seq::new(p, obs_dim)).collect();
            let s = min_dtw(Seq::new(&scratch.seen, obs_dim), &experts, et.band, Some(et.s_th), &mut scratch.dtw);
            scratch.dtw_seconds += start.elapsed().as_secs_f64();
            out.dtw = Some(s);
            if s > et.s_th {
                return Ok(());
            }
        }
    }
    out.kept = true;
    Ok(())
}
