//! What both learners' checkpoints hold besides their own counters: the config the run was
//! started with, the run files' positions, the sampling RNG, the agent, D_A and D_E, S_th and the
//! offline stage's duration; and how a resumed run gets them back.

use std::path::Path;

use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::agent::{Agent, AgentState, RngState};
use crate::buffer::{AgentBuffer, ExpertBuffer, NStep, RingState};
use crate::checkpoint::Tensors;
use crate::config::Config;
use crate::error::TrainError;
use crate::offline::Offline;
use crate::rundir::{Position, RunDir};

/// The part of a checkpoint's state both learners write.
#[derive(Debug, Serialize, Deserialize)]
pub struct Core {
    /// Which learner wrote it: `trainer` or `service`.
    kind: String,
    /// The config the run was started (or last resumed) with, as TOML.
    config: String,
    position: Position,
    rng: RngState,
    agent: AgentState,
    d_a: RingState,
    expert: bool,
    s_th: Option<f64>,
    offline_seconds: f64,
}

/// What a learner's loop holds that goes into [`Core`].
#[derive(Debug, Clone, Copy)]
pub struct Parts<'a> {
    pub agent: &'a Agent,
    pub rng: &'a ChaCha8Rng,
    pub d_a: &'a AgentBuffer,
    pub offline: &'a Offline,
}

impl Core {
    /// `parts` of a run of `cfg` by learner `kind`, its tensors added to `tensors`.
    pub fn save(kind: &str, cfg: &Config, out: &mut RunDir, parts: Parts<'_>, tensors: &mut Tensors) -> Result<Core, TrainError> {
        let agent = parts.agent.save_state(tensors)?;
        let d_a = parts.d_a.save(tensors);
        if let Some(d_e) = &parts.offline.expert {
            d_e.save(tensors);
        }
        Ok(Core {
            kind: kind.to_owned(),
            config: toml::to_string_pretty(cfg).unwrap_or_default(),
            position: out.position()?,
            rng: RngState::of(parts.rng),
            agent,
            d_a,
            expert: parts.offline.expert.is_some(),
            s_th: parts.offline.threshold,
            offline_seconds: parts.offline.seconds,
        })
    }

    /// The config of the run that wrote this checkpoint (read from `path`).
    pub fn written_with(&self, path: &Path) -> Result<Config, TrainError> {
        toml::from_str(&self.config).map_err(|e| TrainError::Resume(format!("{}: its config: {e}", path.display())))
    }

    /// Restores this core (of the checkpoint at `path`, written by learner `kind` for a config
    /// that may differ from `cfg` only in the safe fields) into `agent`, `rng` and `d_a`, and
    /// reopens the run directory where it left off; returns it and what the offline stage left.
    #[allow(clippy::too_many_arguments)]
    pub fn restore(&self, kind: &str, cfg: &Config, run_dir: &Path, path: &Path, tensors: &Tensors, agent: &mut Agent, rng: &mut ChaCha8Rng, d_a: &mut AgentBuffer) -> Result<(RunDir, Offline), TrainError> {
        if self.kind != kind {
            return Err(TrainError::Resume(format!("{} is a checkpoint of the {} learner, not the {kind} this config runs (actors.local)", path.display(), self.kind)));
        }
        let old = self.written_with(path)?;
        let changed = cfg.unsafe_changes(&old);
        if !changed.is_empty() {
            return Err(TrainError::ConfigChanged(changed));
        }
        agent.load_state(tensors, &self.agent)?;
        *rng = self.rng.restore("rng")?;
        d_a.load(tensors, self.d_a)?;
        let expert = self.expert.then(|| ExpertBuffer::load(tensors, d_a.obs_dim(), d_a.act_dim(), NStep::of(cfg).is_some())).transpose()?;
        let out = RunDir::reopen(cfg, run_dir, &self.position)?;
        Ok((out, Offline { expert, threshold: self.s_th, seconds: self.offline_seconds }))
    }
}
