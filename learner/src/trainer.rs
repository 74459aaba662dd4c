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
//! `awet eval --policy`), `report.json`, and `checkpoints/`: one after the offline stage, one
//! every `checkpoint.every` kept episodes and one on a requested stop, each the whole state of
//! the loop below (see [`Resumable`]). A run resumed from one goes on bit for bit as if it had
//! not stopped.

use std::path::Path;
use std::time::Instant;

use awet_common::eval::{evaluate, EvalReport};
use awet_common::policy::{episode_seed, SeedStream};
use awet_common::rollout::{roll_out, Episode, RolloutScratch, RolloutSpec};
use awet_common::shutdown::Shutdown;
use awet_common::tasks::{AnyEnv, Env};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use tracing::{info, info_span};

use crate::agent::{Agent, UpdateMetrics};
use crate::buffer::{AgentBuffer, Batch};
use crate::checkpoint::{self, Checkpoint, Tensors};
use crate::config::{Config, TimeLimit};
use crate::error::TrainError;
use crate::offline::{early_termination, offline_stage, Offline};
use crate::report::{Means, Report, Status, Summary, Timing};
use crate::resume::{Core, Parts};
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

/// The loop's counters.
#[derive(Debug, Clone, Copy, Default, Serialize, Deserialize)]
struct Progress {
    kept: usize,
    discarded: usize,
    failed: usize,
    attempt: usize,
}

/// What a trainer checkpoint holds besides its tensors (the agent's, `d_a/*`, `d_e/*`).
#[derive(Debug, Serialize, Deserialize)]
struct Resumable {
    #[serde(flatten)]
    core: Core,
    progress: Progress,
}

/// Where a run starts: a fresh run directory, or the newest valid checkpoint in it.
fn start(cfg: &Config, run_dir: &Path, resume: bool, agent: &mut Agent, rng: &mut ChaCha8Rng, d_a: &mut AgentBuffer, shutdown: &Shutdown) -> Result<(RunDir, Offline, Progress), TrainError> {
    if resume && let Some((path, c)) = crate::rundir::to_resume(run_dir)? {
        let r: Resumable = serde_json::from_value(c.state).map_err(|e| TrainError::Resume(format!("{}: {e}", path.display())))?;
        let (out, offline) = r.core.restore(KIND, cfg, run_dir, &path, &c.tensors, agent, rng, d_a)?;
        info!("resumed from {}: {} episodes kept, {} updates", path.display(), r.progress.kept, agent.updates());
        return Ok((out, offline, r.progress));
    }
    let mut out = RunDir::create(cfg, run_dir, Instant::now())?;
    let offline = info_span!("offline").in_scope(|| offline_stage(cfg, agent, rng, shutdown, &mut |_| {}))?;
    if offline.expert.is_some() {
        // Where the offline stage leaves the policy: the learning curve's first point.
        let report = evaluate(&mut AnyEnv::new(cfg.task)?, &mut agent.policy(), cfg.eval.episodes, cfg.seed);
        out.eval_line(0, agent.updates(), &report)?;
        info!("after the offline stage: eval success {:.0}%, return {:.2}", 100.0 * report.success_rate, report.mean_return);
    }
    Ok((out, offline, Progress::default()))
}

/// The loop's whole state, as a checkpoint.
fn snapshot(cfg: &Config, out: &mut RunDir, offline: &Offline, progress: Progress, rng: &ChaCha8Rng, agent: &Agent, d_a: &AgentBuffer) -> Result<Checkpoint, TrainError> {
    let mut tensors = Tensors::default();
    let core = Core::save(KIND, cfg, out, Parts { agent, rng, d_a, offline }, &mut tensors)?;
    let state = serde_json::to_value(Resumable { core, progress }).map_err(|e| TrainError::Resume(format!("checkpoint state: {e}")))?;
    Ok(Checkpoint { tensors, state })
}

/// This learner, as its checkpoints name it.
const KIND: &str = "trainer";

/// Runs one training run into `run_dir` (continuing it from its newest checkpoint if `resume`),
/// logging its progress (`tracing`). A requested `shutdown` stops it between episodes (or at
/// the next gradient step of the offline stage): a checkpoint and the policy so far are
/// written, `report.json` says `"status": "interrupted"`, and the run ends with
/// [`TrainError::Stopped`], without the final evaluation.
pub fn run(cfg: &Config, run_dir: &Path, resume: bool, shutdown: &Shutdown) -> Result<Report, TrainError> {
    let _lock = crate::rundir::lock(run_dir)?;
    let mut env = AnyEnv::new(cfg.task)?;
    let mut eval_env = AnyEnv::new(cfg.task)?;
    let spec = env.spec().clone();
    let (obs_dim, act_dim) = (spec.obs_dim, spec.act_dim());
    let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed);
    let mut agent = Agent::new(cfg, obs_dim, act_dim);
    let mut d_a = AgentBuffer::for_config(cfg, obs_dim, act_dim);
    let t = cfg.online.episode_steps;
    // On a terminal: a progress bar (the log prints above it); elsewhere the log's lines.
    let bar = awet_common::cli::progress_bar(cfg.online.episodes as u64, "{msg} [{bar:30}] {pos}/{len} kept, {elapsed}, ETA {eta}");
    if let Some(b) = &bar {
        b.0.set_message(format!("{} seed {}: offline stage", cfg.task, cfg.seed));
    }
    let started = Instant::now();
    let (mut out, offline, mut p) = start(cfg, run_dir, resume, &mut agent, &mut rng, &mut d_a, shutdown)?;
    // The offline stage's own time, and the evaluation after it (the rest of `start`).
    let mut timing = Timing { offline_s: offline.seconds, ..Timing::default() };
    timing.eval_s = (started.elapsed().as_secs_f64() - offline.seconds).max(0.0);
    let mut last_eval: Option<f64> = None;
    if let Some(b) = &bar {
        // A resumed run starts where it was; the ETA counts from here.
        b.0.set_position(p.kept as u64);
        b.0.reset_eta();
    }
    let mut metrics = cfg.service.metrics.map(crate::metrics::Served::start).transpose()?;
    let writer = checkpoint::Writer::new(checkpoint::folder(run_dir));
    if p.attempt == 0 {
        let t0 = Instant::now();
        writer.submit(snapshot(cfg, &mut out, &offline, p, &rng, &agent, &d_a)?, 0);
        timing.checkpoint_s += t0.elapsed().as_secs_f64();
    }
    let expert = offline.expert.as_ref();
    let mut last = UpdateMetrics::default();
    let sample = |phase: &str, p: &Progress, agent: &Agent, d_a: &AgentBuffer, last: &UpdateMetrics, wall_seconds: f64| crate::metrics::Sample {
        phase: phase.to_owned(),
        updates: agent.updates(),
        episodes_kept: p.kept as u64,
        episodes_discarded: p.discarded as u64,
        agent_buffer: d_a.len() as u64,
        expert_buffer: expert.map_or(0, |e| e.len()) as u64,
        last: *last,
        wall_seconds,
        ..Default::default()
    };
    let threshold = offline.threshold;
    let _online = info_span!("online").entered();
    let spec = RolloutSpec {
        episode_steps: t,
        exploration_sigma: cfg.online.exploration_sigma,
        early_termination: early_termination(cfg, expert, threshold, obs_dim),
    };

    // Online stage.
    let (mut batch_a, mut batch_e) = (Batch::default(), Batch::default());
    let mut scratch = RolloutScratch::default();
    let mut episode = Episode::default();
    let max_attempts = cfg.online.max_attempts();
    while p.kept < cfg.online.episodes && p.attempt < max_attempts && !shutdown.is_triggered() {
        let seed = episode_seed(cfg.seed, SeedStream::Train, p.attempt as u64);
        p.attempt += 1;
        let (t0, dtw0) = (Instant::now(), scratch.dtw_seconds);
        roll_out(&mut env, &mut agent.policy(), &spec, seed, &mut rng, &mut scratch, &mut episode)?;
        timing.dtw_s += scratch.dtw_seconds - dtw0;
        timing.rollout_s += t0.elapsed().as_secs_f64() - (scratch.dtw_seconds - dtw0);
        timing.env_steps += episode.steps as u64;
        let (keep, error) = (episode.kept, episode.failed);
        let mut line = EpisodeLine {
            attempt: p.attempt,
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
            p.failed += 1;
        } else if !keep {
            p.discarded += 1;
        } else {
            d_a.push_episode(&episode, cfg.online.time_limit == TimeLimit::Terminal);
            p.kept += 1;
            line.kept_index = Some(p.kept);
            let n_updates = (episode.steps as f64 * cfg.online.updates_per_step).round() as usize;
            let mut sum = Summary::default();
            let t0 = Instant::now();
            for _ in 0..n_updates {
                agent.sample(&mut rng, &d_a, expert, &mut batch_a, &mut batch_e);
                last = agent.update(&batch_a, &batch_e);
                sum.add(&last);
            }
            timing.update_s += t0.elapsed().as_secs_f64();
            line.means = sum.means();
            line.updates = agent.updates();
        }
        line.wall_seconds = out.elapsed();
        out.metric(&line)?;

        let kept = p.kept;
        if line.kept && (kept % cfg.eval.every == 0) && kept < cfg.online.episodes {
            let t0 = Instant::now();
            let report = evaluate(&mut eval_env, &mut agent.policy(), cfg.eval.episodes, cfg.seed);
            timing.eval_s += t0.elapsed().as_secs_f64();
            out.eval(kept, agent.updates(), &report)?;
            if let Some(m) = &mut metrics {
                m.eval = Some((report.success_rate, kept as u64));
            }
            last_eval = Some(report.success_rate);
            info!(
                "episode {kept}/{} ({} discarded): eval success {:.0}%, return {:.2}, {:.0} s",
                cfg.online.episodes,
                p.discarded,
                100.0 * report.success_rate,
                report.mean_return,
                out.elapsed()
            );
        }
        if line.kept && kept % cfg.checkpoint.every == 0 && kept < cfg.online.episodes {
            let t0 = Instant::now();
            writer.submit(snapshot(cfg, &mut out, &offline, p, &rng, &agent, &d_a)?, kept as u64);
            timing.checkpoint_s += t0.elapsed().as_secs_f64();
            if let Some(m) = &mut metrics {
                m.checkpoint_at = Some(std::time::Instant::now());
            }
        }
        if let Some(m) = &mut metrics {
            m.record(sample("online", &p, &agent, &d_a, &last, out.elapsed()));
        }
        if let Some(b) = &bar {
            let eval = last_eval.map_or(String::new(), |r| format!(", last eval {:.0}%", 100.0 * r));
            b.0.set_message(format!("{} seed {}: online, {} discarded{eval}", cfg.task, cfg.seed, p.discarded));
            b.0.set_position(p.kept as u64);
        }
    }
    drop(bar);

    let mut policy = agent.policy();
    out.save_policy(&policy, eval_env.spec())?;
    let Progress { kept, discarded, failed, .. } = p;
    let counts = |r: Report| Report { episodes: kept, discarded, failed, updates: agent.updates(), s_th: threshold, offline_seconds: offline.seconds, ..r };
    if shutdown.is_triggered() {
        writer.submit(snapshot(cfg, &mut out, &offline, p, &rng, &agent, &d_a)?, kept as u64);
        writer.finish();
        out.finish(counts(Report { status: Status::Interrupted, ..Report::from_eval(cfg, &EvalReport::default()) }))?;
        info!("stopped on request: {kept} episodes kept, {discarded} discarded; checkpoint and policy written, no final evaluation; run directory {}", run_dir.display());
        return Err(TrainError::Stopped { kept: kept as u64 });
    }
    writer.finish();
    let t0 = Instant::now();
    let fin = evaluate(&mut eval_env, &mut policy, cfg.eval.episodes, cfg.seed);
    timing.eval_s += t0.elapsed().as_secs_f64();
    timing.updates = agent.updates();
    out.eval(kept, agent.updates(), &fin)?;
    if let Some(m) = &mut metrics {
        m.eval = Some((fin.success_rate, kept as u64));
        m.record(sample("done", &p, &agent, &d_a, &last, out.elapsed()));
    }
    let report = out.finish(counts(Report { timing: Some(timing), ..Report::from_eval(cfg, &fin) }))?;
    info!(
        "done: {kept} episodes kept, {discarded} discarded; success {:.0}%, return {:.2}; {:.0} s; run directory {}",
        100.0 * report.success_rate,
        report.mean_return,
        report.wall_seconds,
        run_dir.display()
    );
    Ok(report)
}
