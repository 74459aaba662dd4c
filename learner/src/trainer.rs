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

use std::path::{Path, PathBuf};
use std::time::Instant;

use awet_common::demos::{self, DemoSet};
use awet_common::dtw::{s_th, Seq};
use awet_common::eval::{evaluate, EvalReport};
use awet_common::experts::expert_for;
use awet_common::policy::{episode_seed, SeedStream};
use awet_common::rollout::{roll_out, EarlyTermination, Episode, RolloutScratch, RolloutSpec};
use awet_common::tasks::{AnyEnv, Env};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

use crate::agent::{Agent, InputScale, UpdateMetrics};
use crate::buffer::{AgentBuffer, Batch, ExpertBuffer};
use crate::config::{Config, ObsNorm, Rlfd, TimeLimit};
use crate::rundir::RunDir;

/// The run's summary, written as `report.json`.
#[derive(Debug, Clone, Serialize)]
pub struct Report {
    pub task: String,
    pub preset: String,
    pub awet: bool,
    pub seed: u64,
    /// Final §7 evaluation.
    pub success_rate: f64,
    pub mean_return: f64,
    pub mean_final_distance: f64,
    pub eval_episodes: usize,
    /// Kept episodes (the budget), discarded ones, and failed ones (simulator errors).
    pub episodes: usize,
    pub discarded: usize,
    pub failed: usize,
    pub updates: u64,
    pub s_th: Option<f64>,
    pub offline_seconds: f64,
    pub wall_seconds: f64,
    /// Kept episodes at the first evaluation that reached the final success rate's level of
    /// 95% (None if none did).
    pub first_episode_at_95: Option<usize>,
    /// The commit the learner was built from ([`crate::BUILD_COMMIT`]).
    pub commit: &'static str,
}

impl Report {
    /// The run's identity and final evaluation; counts and times start at zero.
    pub fn from_eval(cfg: &Config, fin: &EvalReport) -> Self {
        Report {
            task: cfg.task.to_string(),
            preset: format!("{:?}", cfg.preset).to_lowercase(),
            awet: cfg.awet.enabled,
            seed: cfg.seed,
            success_rate: fin.success_rate,
            mean_return: fin.mean_return,
            mean_final_distance: fin.mean_final_distance,
            eval_episodes: fin.episodes,
            episodes: 0,
            discarded: 0,
            failed: 0,
            updates: 0,
            s_th: None,
            offline_seconds: 0.0,
            wall_seconds: 0.0,
            first_episode_at_95: None,
            commit: crate::BUILD_COMMIT,
        }
    }
}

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

/// Why a run could not go on.
#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    #[error("run directory {}: {source}", path.display())]
    RunDir { path: PathBuf, source: std::io::Error },
    #[error(transparent)]
    Demos(#[from] demos::DemoError),
    #[error("recording the missing demonstrations: {0}")]
    Record(#[from] demos::RecordError),
    #[error(transparent)]
    Env(#[from] awet_common::tasks::EnvError),
    #[error("cannot serve on {0}: {1}")]
    Listen(String, String),
    #[error("cannot start a thread: {0}")]
    Thread(std::io::Error),
    #[error("demo file has {have} episodes, demos.count asks for {want}")]
    TooFewDemos { have: usize, want: usize },
}

/// Loads the configured demonstrations, recording them with the scripted expert first when the
/// file is missing.
pub fn load_or_record_demos(cfg: &Config, log: &mut dyn FnMut(&str)) -> Result<DemoSet, TrainError> {
    let path = &cfg.demos.path;
    if !path.exists() {
        log(&format!("{} is missing: recording {} demos with the scripted expert", path.display(), cfg.demos.count));
        let mut env = AnyEnv::new(cfg.task)?;
        let set = demos::record(&mut env, expert_for(cfg.task).as_mut(), cfg.demos.count, cfg.seed, 0.0, demos::Labels::Executed, |_, _| {})?;
        set.save(path)?;
    }
    let set = DemoSet::load(path, Some(cfg.task))?;
    if set.episodes() < cfg.demos.count {
        return Err(TrainError::TooFewDemos { have: set.episodes(), want: cfg.demos.count });
    }
    Ok(set)
}

/// What the offline stage leaves: D_E, S_th, and its duration.
#[derive(Debug, Default)]
pub struct Offline {
    pub expert: Option<ExpertBuffer>,
    pub threshold: Option<f64>,
    pub seconds: f64,
}

/// The phases of a run, as status queries report them.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Phase {
    PretrainCritic,
    PretrainActor,
    Online,
    Done,
}

impl Phase {
    pub fn name(self) -> &'static str {
        match self {
            Phase::PretrainCritic => "pretrain-critic",
            Phase::PretrainActor => "pretrain-actor",
            Phase::Online => "online",
            Phase::Done => "done",
        }
    }
}

/// The offline stage (spec §2) when AWET is on: loads (or records) the demos, builds D_E and
/// S_th, pre-trains the critics and then the actor. `phase` hears each phase as it starts.
pub fn offline_stage(
    cfg: &Config,
    agent: &mut Agent,
    rng: &mut ChaCha8Rng,
    log: &mut dyn FnMut(&str),
    phase: &mut dyn FnMut(Phase),
) -> Result<Offline, TrainError> {
    if !cfg.awet.enabled {
        return rlfd_offline_stage(cfg, agent, rng, log, phase);
    }
    let set = load_or_record_demos(cfg, log)?;
    let half = cfg.online.episode_steps / 2;
    let obs_dim = set.obs_dim;
    let d_e = ExpertBuffer::new(&set, cfg.demos.count, cfg.online.gamma, cfg.online.q_e_tail, rng);
    scale_inputs(cfg, agent, &d_e, log);
    let prefixes: Vec<Seq<'_>> = d_e.episodes.iter().map(|e| Seq::new(&e[..half * obs_dim], obs_dim)).collect();
    let s = s_th(&prefixes, cfg.awet.s_th, cfg.dtw_band());
    log(&format!("D_E: {} transitions from {} demos, mean Q_E {:.3}, S_th = {s:.4}", d_e.len(), cfg.demos.count, d_e.mean_q_e()));
    let t0 = Instant::now();
    phase(Phase::PretrainCritic);
    let lc = agent.pretrain_critics(&d_e, cfg.offline.critic_steps, rng, |k| {
        if k % 250 == 0 {
            log(&format!("pretrain-critic {k}/{}", cfg.offline.critic_steps));
        }
    });
    phase(Phase::PretrainActor);
    let la = agent.pretrain_actor(&d_e, cfg.offline.actor_steps, rng, |k| {
        if k % 250 == 0 {
            log(&format!("pretrain-actor {k}/{}", cfg.offline.actor_steps));
        }
    });
    let seconds = t0.elapsed().as_secs_f64();
    log(&format!("offline stage: critic losses {:.4} {:.4}, actor loss {la:.4}, {seconds:.1} s", lc[0], lc[1]));
    Ok(Offline { expert: Some(d_e), threshold: Some(s), seconds })
}

/// `network.obs_norm = "demos"`: the networks' inputs scaled by D_E's observation statistics.
fn scale_inputs(cfg: &Config, agent: &mut Agent, d_e: &ExpertBuffer, log: &mut dyn FnMut(&str)) {
    if cfg.network.obs_norm != ObsNorm::Demos {
        return;
    }
    let dim = d_e.obs_dim();
    let scale = InputScale::fit(d_e.episodes.iter().flat_map(|ep| ep.chunks_exact(dim)), dim);
    log(&format!("network inputs scaled by D_E: std {:?}", scale.scale.iter().map(|s| format!("{s:.3}")).collect::<Vec<_>>()));
    agent.set_input_scale(scale);
}

/// The RLfD baselines' D_E (their demonstrations in the replay buffer) and AWAC's offline
/// pre-training on it; nothing for the bases alone.
fn rlfd_offline_stage(cfg: &Config, agent: &mut Agent, rng: &mut ChaCha8Rng, log: &mut dyn FnMut(&str), phase: &mut dyn FnMut(Phase)) -> Result<Offline, TrainError> {
    if cfg.rlfd.method == Rlfd::None {
        return Ok(Offline::default());
    }
    let set = load_or_record_demos(cfg, log)?;
    let d_e = ExpertBuffer::new(&set, cfg.demos.count, cfg.online.gamma, cfg.online.q_e_tail, rng);
    scale_inputs(cfg, agent, &d_e, log);
    log(&format!("D_E: {} transitions from {} demos in the replay buffer", d_e.len(), cfg.demos.count));
    let t0 = Instant::now();
    if cfg.rlfd.method == Rlfd::Awac {
        phase(Phase::PretrainCritic);
        let steps = cfg.offline.critic_steps;
        let m = agent.pretrain_awac(&d_e, steps, cfg.offline.batch_size, rng, |k| {
            if k % 250 == 0 {
                log(&format!("pretrain-awac {k}/{steps}"));
            }
        });
        log(&format!("AWAC offline stage: {steps} updates, critic losses {:.4} {:.4}", m.critic_loss[0], m.critic_loss[1]));
    }
    Ok(Offline { expert: Some(d_e), threshold: None, seconds: t0.elapsed().as_secs_f64() })
}

/// The ET check of the config, when AWET and ET are on: S_th and the expert prefixes (the first
/// T/2 observations of every demonstration in D_E).
pub fn early_termination(cfg: &Config, expert: Option<&ExpertBuffer>, s_th: Option<f64>, obs_dim: usize) -> Option<EarlyTermination> {
    let (expert, s_th) = (expert?, s_th?);
    (cfg.awet.enabled && cfg.awet.early_termination).then(|| EarlyTermination {
        s_th,
        band: cfg.dtw_band(),
        prefixes: expert.episodes.iter().map(|ep| ep[..cfg.online.episode_steps / 2 * obs_dim].to_vec()).collect(),
    })
}

/// Runs one training run into `run_dir`. `log` receives progress lines.
pub fn run(cfg: &Config, run_dir: &Path, log: &mut dyn FnMut(&str)) -> Result<Report, TrainError> {
    let mut out = RunDir::create(cfg, run_dir, Instant::now())?;
    let mut env = AnyEnv::new(cfg.task)?;
    let mut eval_env = AnyEnv::new(cfg.task)?;
    let spec = env.spec().clone();
    let (obs_dim, act_dim) = (spec.obs_dim, spec.act_dim());
    let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed);
    let mut agent = Agent::new(cfg, obs_dim, act_dim);
    let t = cfg.online.episode_steps;

    let Offline { expert, threshold, seconds: offline_seconds } = offline_stage(cfg, &mut agent, &mut rng, log, &mut |_| {})?;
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
        log(&format!("after the offline stage: eval success {:.0}%, return {:.2}", 100.0 * report.success_rate, report.mean_return));
    }
    let max_attempts = cfg.online.max_attempts();
    let mut attempt = 0;
    while kept < cfg.online.episodes && attempt < max_attempts {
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
            log(&format!(
                "episode {kept}/{} ({discarded} discarded): eval success {:.0}%, return {:.2}, {:.0} s",
                cfg.online.episodes,
                100.0 * report.success_rate,
                report.mean_return,
                out.elapsed()
            ));
        }
    }

    let mut policy = agent.policy();
    out.save_policy(&policy)?;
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
    log(&format!(
        "done: {kept} episodes kept, {discarded} discarded; success {:.0}%, return {:.2}; {:.0} s; run directory {}",
        100.0 * report.success_rate,
        report.mean_return,
        report.wall_seconds,
        run_dir.display()
    ));
    Ok(report)
}

/// Means of one episode's update metrics.
#[derive(Debug, Default)]
pub(crate) struct Summary {
    n: usize,
    n_actor: usize,
    a_a: f64,
    out_of_range: usize,
    critic: [f64; 2],
    actor: f64,
    q_agent: f64,
    q_expert: f64,
    alpha: Option<f64>,
}

/// The means a [`Summary`] gives (`None` for an episode without updates).
#[derive(Debug, Default, Serialize)]
pub(crate) struct Means {
    pub a_a: Option<f64>,
    pub a_a_out_of_range: usize,
    pub critic_loss: Option<[f64; 2]>,
    pub actor_loss: Option<f64>,
    pub q_agent: Option<f64>,
    pub q_expert: Option<f64>,
    /// SAC's entropy temperature after the episode's last update.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub alpha: Option<f64>,
}

impl Summary {
    pub(crate) fn add(&mut self, m: &UpdateMetrics) {
        self.n += 1;
        self.a_a += m.a_a;
        self.out_of_range += m.a_a_out_of_range as usize;
        self.critic[0] += m.critic_loss[0];
        self.critic[1] += m.critic_loss[1];
        self.q_agent += m.q_agent;
        self.q_expert += m.q_expert;
        if let Some(a) = m.actor_loss {
            self.n_actor += 1;
            self.actor += a;
        }
        self.alpha = m.alpha.or(self.alpha);
    }

    pub(crate) fn means(&self) -> Means {
        if self.n == 0 {
            return Means::default();
        }
        let n = self.n as f64;
        Means {
            a_a: Some(self.a_a / n),
            a_a_out_of_range: self.out_of_range,
            critic_loss: Some([self.critic[0] / n, self.critic[1] / n]),
            actor_loss: (self.n_actor > 0).then(|| self.actor / self.n_actor as f64),
            q_agent: Some(self.q_agent / n),
            q_expert: Some(self.q_expert / n),
            alpha: self.alpha,
        }
    }
}
