//! The single-process trainer: the paper's loop exactly (spec §3), the reference the distributed
//! runtime is checked against.
//!
//! ```text
//! offline: pre-train critics (eq. 2), then the actor (eq. 5)
//! repeat until `online.episodes` episodes are kept:
//!     roll out μθ + N(0, σ) (clipped to [−1, 1]);  at T/2 steps: S = min DTW to the expert
//!     prefixes; S > S_th → discard the episode whole (it does not count toward the budget)
//!     kept → store it in D_A, then one update per kept step
//!     every `eval.every` kept episodes: the §7 evaluation
//! ```
//!
//! The run directory holds `config.toml` (the config used), `metrics.jsonl` (one line per
//! episode), `eval.jsonl` (one line per evaluation), `policy.npz` (the final policy, readable by
//! `awet eval --policy`) and `report.json`.

use std::path::Path;
use std::time::Instant;

use awet_common::eval::evaluate;
use awet_common::policy::{episode_seed, SeedStream};
use awet_common::rollout::{roll_out, Episode, RolloutScratch, RolloutSpec};
use awet_common::shutdown::Shutdown;
use awet_common::tasks::{AnyEnv, Env};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::Serialize;
use tracing::{info, info_span};

use crate::agent::Agent;
use crate::buffer::{AgentBuffer, Batch};
use crate::config::{Config, TimeLimit};
use crate::error::TrainError;
use crate::offline::{early_termination, offline_stage, Offline};
use crate::report::{Means, Report, Summary};
use crate::rundir::RunDir;

/// One line of `metrics.jsonl`.
#[derive(Debug, Serialize)]
struct EpisodeLine {
    attempt: usize,
    kept_index: Option<usize>,
    kept: bool,
    failed: bool,
    episode_return: f64,
    /// The half-episode check's `S` when the episode was discarded; when kept, the distance to
    /// the first expert within `S_th` (the check stops there), an upper bound on `S`.
    dtw: Option<f64>,
    steps: usize,
    updates: u64,
    #[serde(flatten)]
    means: Means,
    wall_seconds: f64,
}

/// Runs one training run into `run_dir`, logging its progress (`tracing`). A requested
/// `shutdown` stops it between episodes (or at the next gradient step of the offline stage):
/// the episodes so far stay in `metrics.jsonl`, the policy is written, and the run ends with
/// [`TrainError::Stopped`], without the final evaluation.
pub fn run(cfg: &Config, run_dir: &Path, shutdown: &Shutdown) -> Result<Report, TrainError> {
    let mut out = RunDir::create(cfg, run_dir, Instant::now())?;
    let mut env = AnyEnv::new(cfg.task)?;
    let mut eval_env = AnyEnv::new(cfg.task)?;
    let spec = env.spec().clone();
    let (obs_dim, act_dim) = (spec.obs_dim, spec.act_dim());
    let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed);
    let mut agent = Agent::new(cfg, obs_dim, act_dim);
    let t = cfg.online.episode_steps;

    let Offline { expert, threshold, seconds: offline_seconds } = info_span!("offline").in_scope(|| offline_stage(cfg, &mut agent, &mut rng, shutdown, &mut |_| {}))?;
    let _online = info_span!("online").entered();
    let spec = RolloutSpec {
        episode_steps: t,
        exploration_sigma: cfg.online.exploration_sigma,
        early_termination: early_termination(cfg, expert.as_ref(), threshold, obs_dim),
    };

    // Online stage.
    let mut d_a = AgentBuffer::new(obs_dim, act_dim, cfg.online.buffer_size);
    let (mut batch_a, mut batch_e) = (Batch::default(), Batch::default());
    let mut scratch = RolloutScratch::default();
    let mut episode = Episode::default();
    let (mut kept, mut discarded, mut failed) = (0usize, 0usize, 0usize);
    if expert.is_some() {
        // Where the offline stage leaves the policy: the learning curve's first point.
        let report = evaluate(&mut eval_env, &mut agent.policy(), cfg.eval.episodes, cfg.seed);
        out.eval_line(0, agent.updates(), &report)?;
        info!("after the offline stage: eval success {:.0}%, return {:.2}", 100.0 * report.success_rate, report.mean_return);
    }
    let max_attempts = cfg.online.max_attempts();
    let mut attempt = 0;
    while kept < cfg.online.episodes && attempt < max_attempts && !shutdown.is_triggered() {
        let seed = episode_seed(cfg.seed, SeedStream::Train, attempt as u64);
        attempt += 1;
        roll_out(&mut env, &mut agent.policy(), &spec, seed, &mut rng, &mut scratch, &mut episode)?;
        let (keep, error) = (episode.kept, episode.failed);
        let mut line = EpisodeLine {
            attempt,
            kept_index: None,
            kept: keep && !error,
            failed: error,
            episode_return: episode.episode_return,
            dtw: episode.dtw,
            steps: episode.steps,
            updates: agent.updates(),
            means: Means::default(),
            wall_seconds: 0.0,
        };
        if error {
            failed += 1;
        } else if !keep {
            discarded += 1;
        } else {
            d_a.push_episode(&episode, cfg.online.time_limit == TimeLimit::Terminal);
            kept += 1;
            line.kept_index = Some(kept);
            let n_updates = (episode.steps as f64 * cfg.online.updates_per_step).round() as usize;
            let mut sum = Summary::default();
            for _ in 0..n_updates {
                agent.sample(&mut rng, &d_a, expert.as_ref(), &mut batch_a, &mut batch_e);
                sum.add(&agent.update(&batch_a, &batch_e));
            }
            line.means = sum.means();
            line.updates = agent.updates();
        }
        line.wall_seconds = out.elapsed();
        out.metric(&line)?;

        if line.kept && (kept % cfg.eval.every == 0) && kept < cfg.online.episodes {
            let report = evaluate(&mut eval_env, &mut agent.policy(), cfg.eval.episodes, cfg.seed);
            out.eval(kept, agent.updates(), &report)?;
            info!(
                "episode {kept}/{} ({discarded} discarded): eval success {:.0}%, return {:.2}, {:.0} s",
                cfg.online.episodes,
                100.0 * report.success_rate,
                report.mean_return,
                out.elapsed()
            );
        }
    }

    let mut policy = agent.policy();
    out.save_policy(&policy)?;
    if shutdown.is_triggered() {
        out.flush()?;
        info!("stopped on request: {kept} episodes kept, {discarded} discarded; policy written, no final evaluation; run directory {}", run_dir.display());
        return Err(TrainError::Stopped { kept: kept as u64 });
    }
    let fin = evaluate(&mut eval_env, &mut policy, cfg.eval.episodes, cfg.seed);
    out.eval(kept, agent.updates(), &fin)?;
    let report = out.finish(Report {
        episodes: kept,
        discarded,
        failed,
        updates: agent.updates(),
        s_th: threshold,
        offline_seconds,
        ..Report::from_eval(cfg, &fin)
    })?;
    info!(
        "done: {kept} episodes kept, {discarded} discarded; success {:.0}%, return {:.2}; {:.0} s; run directory {}",
        100.0 * report.success_rate,
        report.mean_return,
        report.wall_seconds,
        run_dir.display()
    );
    Ok(report)
}
