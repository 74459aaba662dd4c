//! The paper's evaluation protocol (spec §7).
//!
//! Deterministic policy, no exploration noise and no early termination, `episodes` test episodes
//! of 100 steps from fresh seeds (the evaluation seed stream). An episode succeeds when the mean
//! of the task's distance over its last 10 steps is at most the task's success distance.

use serde::Serialize;

use crate::policy::{episode_seed, Policy, SeedStream};
use crate::tasks::{AnyEnv, Env, EnvError};

/// Steps per test episode.
pub const EVAL_EPISODE_STEPS: usize = 100;
/// Steps at the end of an episode whose mean distance decides success.
pub const SUCCESS_WINDOW: usize = 10;

/// One finished episode.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EpisodeOutcome {
    pub seed: u64,
    /// Sum of the rewards.
    pub episode_return: f64,
    /// Mean task distance over the last [`SUCCESS_WINDOW`] steps.
    pub final_distance: f64,
    pub success: bool,
}

/// Runs one episode of `steps` steps with `policy` and judges it.
pub fn run_episode(
    env: &mut AnyEnv,
    policy: &mut dyn Policy,
    seed: u64,
    steps: usize,
) -> Result<EpisodeOutcome, EnvError> {
    env.reset(seed)?;
    policy.reset(seed);
    let spec = env.spec().clone();
    let (mut normalized, mut action) = (vec![0.0; spec.act_dim()], vec![0.0; spec.act_dim()]);
    let mut distances = Vec::with_capacity(steps);
    let mut episode_return = 0.0;
    for _ in 0..steps {
        policy.act(env, &mut normalized);
        spec.scale_action(&normalized, &mut action);
        let out = env.step(&action)?;
        episode_return += out.reward;
        distances.push(out.distance);
    }
    Ok(judge(seed, episode_return, &distances, spec.success_distance))
}

/// The success rule of §7 applied to an episode's distances.
pub fn judge(seed: u64, episode_return: f64, distances: &[f64], success_distance: f64) -> EpisodeOutcome {
    let window = &distances[distances.len().saturating_sub(SUCCESS_WINDOW)..];
    let final_distance = window.iter().sum::<f64>() / window.len().max(1) as f64;
    EpisodeOutcome { seed, episode_return, final_distance, success: final_distance <= success_distance }
}

/// The result of an evaluation.
#[derive(Debug, Clone, Default, Serialize, PartialEq)]
pub struct EvalReport {
    pub success_rate: f64,
    pub mean_return: f64,
    pub mean_final_distance: f64,
    pub episodes: usize,
    /// Episodes that ended in a simulator error (counted as failures, with distance and return
    /// left out of the means).
    pub failed_episodes: usize,
}

/// Evaluates `policy` on `episodes` test episodes drawn from `seed` (§7 protocol).
pub fn evaluate(
    env: &mut AnyEnv,
    policy: &mut dyn Policy,
    episodes: usize,
    seed: u64,
) -> EvalReport {
    let mut outcomes = Vec::with_capacity(episodes);
    let mut failed = 0;
    for i in 0..episodes {
        let s = episode_seed(seed, SeedStream::Eval, i as u64);
        match run_episode(env, policy, s, EVAL_EPISODE_STEPS) {
            Ok(o) => outcomes.push(o),
            Err(_) => failed += 1,
        }
    }
    summarize(&outcomes, failed)
}

/// Success rate over all episodes (failed ones count as failures); means over finished ones.
pub fn summarize(outcomes: &[EpisodeOutcome], failed: usize) -> EvalReport {
    let episodes = outcomes.len() + failed;
    let n = outcomes.len().max(1) as f64;
    EvalReport {
        success_rate: outcomes.iter().filter(|o| o.success).count() as f64 / episodes.max(1) as f64,
        mean_return: outcomes.iter().map(|o| o.episode_return).sum::<f64>() / n,
        mean_final_distance: outcomes.iter().map(|o| o.final_distance).sum::<f64>() / n,
        episodes,
        failed_episodes: failed,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Success is decided by the mean of the last 10 distances, not the last one.
    #[test]
    fn success_uses_last_ten_mean() {
        let mut d = vec![1.0; 90];
        d.extend([0.0; 9]);
        d.push(0.5);
        let o = judge(0, -1.0, &d, 0.05);
        assert!((o.final_distance - 0.05).abs() < 1e-12);
        assert!(o.success);
        d[90] = 0.01;
        assert!(!judge(0, -1.0, &d, 0.05).success);
    }

    /// Failed episodes count against the success rate but not in the means.
    #[test]
    fn failures_count_as_unsuccessful() {
        let ok = EpisodeOutcome { seed: 0, episode_return: -2.0, final_distance: 0.0, success: true };
        let r = summarize(&[ok], 1);
        assert_eq!((r.success_rate, r.mean_return, r.episodes, r.failed_episodes), (0.5, -2.0, 2, 1));
    }
}
