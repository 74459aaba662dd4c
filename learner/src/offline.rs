//! What both learners do before the online stage: the demonstrations (loaded, or recorded with
//! the scripted expert when missing), D_E, S_th, the input scaling and the offline pre-training
//! (spec §2), and the ET check the actors run.

use std::ops::ControlFlow;
use std::time::Instant;

use awet_common::demos::{self, DemoSet};
use awet_common::dtw::{s_th, Seq};
use awet_common::experts::expert_for;
use awet_common::rollout::EarlyTermination;
use awet_common::shutdown::Shutdown;
use awet_common::tasks::AnyEnv;
use rand_chacha::ChaCha8Rng;
use tracing::{debug, info};

use crate::agent::{Agent, InputScale};
use crate::buffer::ExpertBuffer;
use crate::config::{Config, ObsNorm, Rlfd};
use crate::error::TrainError;

/// Loads the configured demonstrations, recording them with the scripted expert first when the
/// file is missing.
pub fn load_or_record_demos(cfg: &Config) -> Result<DemoSet, TrainError> {
    let path = &cfg.demos.path;
    if !path.exists() {
        info!("{} is missing: recording {} demos with the scripted expert (seed {})", path.display(), cfg.demos.count, demos::DEFAULT_RECORD_SEED);
        let mut env = AnyEnv::new(cfg.task)?;
        let set = demos::record(&mut env, expert_for(cfg.task).as_mut(), cfg.demos.count, demos::DEFAULT_RECORD_SEED, 0.0, demos::Labels::Executed, |_, _| {})?;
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
    /// Stopped on request (SIGINT, SIGTERM) before its budget.
    Stopped,
}

impl Phase {
    pub fn name(self) -> &'static str {
        match self {
            Phase::PretrainCritic => "pretrain-critic",
            Phase::PretrainActor => "pretrain-actor",
            Phase::Online => "online",
            Phase::Done => "done",
            Phase::Stopped => "stopped",
        }
    }
}

/// The offline stage (spec §2) when AWET is on: loads (or records) the demos, builds D_E and
/// S_th, pre-trains the critics and then the actor. `phase` hears each phase as it starts; a
/// requested `shutdown` ends it at the next gradient step with [`TrainError::Stopped`].
pub fn offline_stage(
    cfg: &Config,
    agent: &mut Agent,
    rng: &mut ChaCha8Rng,
    shutdown: &Shutdown,
    phase: &mut dyn FnMut(Phase),
) -> Result<Offline, TrainError> {
    if !cfg.awet.enabled {
        return rlfd_offline_stage(cfg, agent, rng, shutdown, phase);
    }
    let set = load_or_record_demos(cfg)?;
    let half = cfg.online.episode_steps / 2;
    let obs_dim = set.obs_dim;
    let d_e = ExpertBuffer::for_config(cfg, &set, rng);
    scale_inputs(cfg, agent, &d_e);
    let prefixes: Vec<Seq<'_>> = d_e.episodes.iter().map(|e| Seq::new(&e[..half * obs_dim], obs_dim)).collect();
    let s = s_th(&prefixes, cfg.awet.s_th, cfg.dtw_band());
    info!("D_E: {} transitions from {} demos, mean Q_E {:.3}, S_th = {s:.4}", d_e.len(), cfg.demos.count, d_e.mean_q_e());
    let t0 = Instant::now();
    phase(Phase::PretrainCritic);
    let lc = agent.pretrain_critics(&d_e, cfg.offline.critic_steps, rng, progress("pretrain-critic", cfg.offline.critic_steps, shutdown));
    stopped(shutdown)?;
    phase(Phase::PretrainActor);
    let la = agent.pretrain_actor(&d_e, cfg.offline.actor_steps, rng, progress("pretrain-actor", cfg.offline.actor_steps, shutdown));
    stopped(shutdown)?;
    let seconds = t0.elapsed().as_secs_f64();
    info!("offline stage: critic losses {:.4} {:.4}, actor loss {la:.4}, {seconds:.1} s", lc[0], lc[1]);
    Ok(Offline { expert: Some(d_e), threshold: Some(s), seconds })
}

/// A pre-training's progress callback: logs `name k/steps` every 250 steps, and breaks off at
/// the next step once a stop is requested.
fn progress<'a>(name: &'a str, steps: usize, shutdown: &'a Shutdown) -> impl FnMut(usize) -> ControlFlow<()> + 'a {
    move |k| {
        if k % 250 == 0 {
            debug!("{name} {k}/{steps}");
        }
        if shutdown.is_triggered() { ControlFlow::Break(()) } else { ControlFlow::Continue(()) }
    }
}

/// A requested stop, as the error that ends the run before its online stage.
fn stopped(shutdown: &Shutdown) -> Result<(), TrainError> {
    if shutdown.is_triggered() { Err(TrainError::Stopped { kept: 0 }) } else { Ok(()) }
}

/// `network.obs_norm = "demos"`: the networks' inputs scaled by D_E's observation statistics.
fn scale_inputs(cfg: &Config, agent: &mut Agent, d_e: &ExpertBuffer) {
    if cfg.network.obs_norm != ObsNorm::Demos {
        return;
    }
    let dim = d_e.obs_dim();
    let scale = InputScale::fit(d_e.episodes.iter().flat_map(|ep| ep.chunks_exact(dim)), dim);
    info!("network inputs scaled by D_E: std {:?}", scale.scale.iter().map(|s| format!("{s:.3}")).collect::<Vec<_>>());
    agent.set_input_scale(scale);
}

/// The RLfD baselines' D_E (their demonstrations in the replay buffer) and AWAC's offline
/// pre-training on it; nothing for the bases alone.
fn rlfd_offline_stage(
    cfg: &Config,
    agent: &mut Agent,
    rng: &mut ChaCha8Rng,
    shutdown: &Shutdown,
    phase: &mut dyn FnMut(Phase),
) -> Result<Offline, TrainError> {
    if cfg.rlfd.method == Rlfd::None {
        return Ok(Offline::default());
    }
    let set = load_or_record_demos(cfg)?;
    let d_e = ExpertBuffer::for_config(cfg, &set, rng);
    scale_inputs(cfg, agent, &d_e);
    info!("D_E: {} transitions from {} demos in the replay buffer", d_e.len(), cfg.demos.count);
    let t0 = Instant::now();
    if cfg.rlfd.method == Rlfd::Awac {
        phase(Phase::PretrainCritic);
        let steps = cfg.offline.critic_steps;
        let m = agent.pretrain_awac(&d_e, steps, cfg.offline.batch_size, rng, progress("pretrain-awac", steps, shutdown));
        stopped(shutdown)?;
        info!("AWAC offline stage: {steps} updates, critic losses {:.4} {:.4}", m.critic_loss[0], m.critic_loss[1]);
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

#[cfg(test)]
mod tests {
    use super::*;

    /// A missing file is recorded with the same seed whatever the run's: two seeds of a plan
    /// that each find it missing learn from identical demonstrations.
    #[test]
    fn missing_demos_do_not_depend_on_the_runs_seed() {
        let dir = tempfile::tempdir().expect("tempdir");
        let config = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../deploy/configs/pendulum.toml");
        let recorded = |seed: u64| {
            let path = dir.path().join(format!("seed{seed}.npz"));
            let o = [format!("seed={seed}"), "demos.count=3".to_owned(), format!("demos.path={:?}", path.display().to_string())];
            load_or_record_demos(&Config::load(&config, &o).unwrap_or_else(|e| panic!("{e}"))).unwrap_or_else(|e| panic!("{e}"))
        };
        let (a, b) = (recorded(3), recorded(5));
        assert_eq!(a.episodes(), 3);
        assert_eq!(a, b);
    }
}
