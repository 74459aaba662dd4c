//! A service run's checkpoints: what the trainer loop and the one owner hold, snapshotted
//! between updates (the agent, D_A, D_E, the counters, every actor's record with its
//! duplicate-detection state, the episodes stored but not yet logged, the RNG, the run files'
//! positions), and restored by `learner --resume`.
//!
//! Across a restart the actors keep their processes: they reconnect, re-register (their records
//! are the checkpoint's) and resend what was not acknowledged. Two things are not known to the
//! resumed learner and are handled so:
//! - the policy versions published after the checkpoint: the resumed learner's versions start
//!   past every version it can have published since (one per update at most, and fewer than
//!   `checkpoint.every · T · updates_per_step + 1` updates), so an actor's weights and its
//!   rollouts' versions are never "from the future";
//! - the episodes an actor ran after the checkpoint (stored and acknowledged, or discarded and
//!   reported, before the crash): the resumed learner does not have them. An actor's first
//!   message after the restart may skip past them (no episode-window check for it), and the
//!   skipped indices are counted per actor and in all as `lost_after_checkpoint` (status and
//!   `report.json`).

use std::collections::{BTreeMap, VecDeque};
use std::time::Instant;

use awet_common::mlp::MlpPolicy;
use awet_common::protocol::TransportKind;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::agent::Agent;
use crate::buffer::ExpertBuffer;
use crate::checkpoint::{Checkpoint, Tensors};
use crate::config::Config;
use crate::error::TrainError;
use crate::offline::Offline;
use crate::report::Summary;
use crate::resume::{Core, Parts};
use crate::rundir::RunDir;

use super::state::{ActorRecord, IngestLine, State};

/// An actor's record as a checkpoint holds it.
#[derive(Debug, Clone, Serialize, Deserialize)]
struct SavedActor {
    transport: TransportKind,
    kept: u64,
    discarded: u64,
    rejected: u64,
    late: u64,
    lag: u64,
    received: Vec<u64>,
    next_episode: u64,
    discards_through: Option<u64>,
    /// Its session key (high, low), so the same actor re-registers with a resumed learner
    /// and no one else can take its id meanwhile.
    #[serde(default)]
    session: (u64, u64),
    /// Its replays: matched, differed, and whether it was cut off (it stays cut off).
    #[serde(default)]
    replayed: u64,
    #[serde(default)]
    replay_mismatches: u64,
    #[serde(default)]
    banned: bool,
}

/// What the trainer loop holds between updates besides the agent and the owner's state.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub(super) struct LoopState {
    pub(super) sum: Summary,
    /// The evaluations asked for and not yet logged: (kept episodes, updates); their policies
    /// are tensors `evals/K/LAYER/weight|bias`.
    pub(super) evaluations: Vec<(u64, u64)>,
    pub(super) line_episode: Option<IngestLine>,
    pub(super) next_eval: u64,
    pub(super) weights_since: usize,
}

/// A service checkpoint's state document.
#[derive(Debug, Serialize, Deserialize)]
struct Saved {
    #[serde(flatten)]
    core: Core,
    episodes_kept: u64,
    episodes_discarded: u64,
    steps_kept: u64,
    version: u64,
    rejected: u64,
    abandoned: u64,
    withheld: u64,
    skipped_updates: u64,
    max_lag: u64,
    last_eval: Option<(f64, u64)>,
    lost_after_checkpoint: u64,
    /// Replays over all actors: count, mismatches, total seconds.
    #[serde(default)]
    replays: (u64, u64, f64),
    actors: BTreeMap<u32, SavedActor>,
    pending: VecDeque<IngestLine>,
    looping: LoopState,
}

const KIND: &str = "service";

/// What a resumed run starts from.
#[derive(Debug)]
pub(super) struct Restored {
    pub(super) out: RunDir,
    pub(super) offline: Offline,
    pub(super) looping: LoopState,
    /// The evaluations the checkpoint was waiting for, to ask for again.
    pub(super) evaluations: Vec<(u64, u64, MlpPolicy)>,
    /// The version the resumed learner publishes first.
    pub(super) version: u64,
}

/// The state of a service run between two updates, as a checkpoint, with the evaluations in
/// flight.
#[allow(clippy::too_many_arguments)]
pub(super) fn snapshot(cfg: &Config, out: &mut RunDir, st: &State, agent: &Agent, rng: &ChaCha8Rng, offline: &Offline, looping: &LoopState, evaluations: &[&(u64, u64, MlpPolicy)]) -> Result<Checkpoint, TrainError> {
    let mut tensors = Tensors::default();
    let mut looping = looping.clone();
    looping.evaluations = evaluations.iter().map(|(k, u, _)| (*k, *u)).collect();
    for (i, (_, _, p)) in evaluations.iter().enumerate() {
        for (l, d) in p.layers.iter().enumerate() {
            tensors.put_f32(format!("evals/{i}/{l}/weight"), &[d.input, d.output], &d.weight);
            tensors.put_f32(format!("evals/{i}/{l}/bias"), &[d.output], &d.bias);
        }
    }
    let core = Core::save(KIND, cfg, out, Parts { agent, rng, d_a: &st.d_a, offline }, &mut tensors)?;
    let actors = st
        .actors
        .iter()
        .map(|(&id, r)| {
            let mut received: Vec<u64> = r.received.iter().copied().collect();
            received.sort_unstable();
            (id, SavedActor { transport: r.transport, kept: r.kept, discarded: r.discarded, rejected: r.rejected, late: r.late, lag: r.lag, received, next_episode: r.next_episode, discards_through: r.discards_through, session: r.session.halves(), replayed: r.replayed, replay_mismatches: r.replay_mismatches, banned: r.banned })
        })
        .collect();
    let saved = Saved {
        core,
        episodes_kept: st.episodes_kept,
        episodes_discarded: st.episodes_discarded,
        steps_kept: st.steps_kept,
        version: st.version,
        rejected: st.rejected,
        abandoned: st.abandoned,
        withheld: st.withheld,
        skipped_updates: st.skipped_updates,
        max_lag: st.max_lag,
        last_eval: st.last_eval,
        lost_after_checkpoint: st.lost_after_checkpoint,
        replays: (st.replayed, st.replay_mismatches, st.replay_seconds),
        actors,
        pending: st.pending.clone(),
        looping,
    };
    let state = serde_json::to_value(&saved).map_err(|e| TrainError::Resume(format!("checkpoint state: {e}")))?;
    Ok(Checkpoint { tensors, state })
}

/// Restores checkpoint `c` (read from `path`) into `st`, `agent` and `rng`, and reopens the run
/// directory where it left off.
pub(super) fn restore(cfg: &Config, run_dir: &std::path::Path, path: &std::path::Path, c: &Checkpoint, st: &mut State, agent: &mut Agent, rng: &mut ChaCha8Rng) -> Result<Restored, TrainError> {
    let s: Saved = serde_json::from_value(c.state.clone()).map_err(|e| TrainError::Resume(format!("{}: {e}", path.display())))?;
    let (out, offline) = s.core.restore(KIND, cfg, run_dir, path, &c.tensors, agent, rng, &mut st.d_a)?;
    let now = Instant::now();
    st.actors = s
        .actors
        .into_iter()
        .map(|(id, a)| {
            let rec = ActorRecord {
                transport: a.transport,
                kept: a.kept,
                discarded: a.discarded,
                rejected: a.rejected,
                late: a.late,
                lag: a.lag,
                last_seen: now,
                stopped: false,
                received: a.received.into_iter().collect(),
                next_episode: a.next_episode,
                discards_through: a.discards_through,
                resumed: true,
                session: awet_common::protocol::SessionKey::from_halves(a.session.0, a.session.1),
                replayed: a.replayed,
                replay_mismatches: a.replay_mismatches,
                banned: a.banned,
                // Its next rollout may use any version the crashed learner published.
                version_floor: 0,
            };
            (id, rec)
        })
        .collect();
    (st.episodes_kept, st.episodes_discarded, st.steps_kept) = (s.episodes_kept, s.episodes_discarded, s.steps_kept);
    (st.rejected, st.abandoned, st.withheld, st.skipped_updates, st.max_lag) = (s.rejected, s.abandoned, s.withheld, s.skipped_updates, s.max_lag);
    st.last_eval = s.last_eval;
    st.lost_after_checkpoint = s.lost_after_checkpoint;
    (st.replayed, st.replay_mismatches, st.replay_seconds) = s.replays;
    st.pending = s.pending;
    st.updates = agent.updates();
    st.expert_len = offline.expert.as_ref().map_or(0, ExpertBuffer::len);
    // Past every version published since the checkpoint (see the module's documentation).
    // The crashed run checkpointed at its own interval (`checkpoint.every` may change on resume).
    let every = s.core.written_with(path)?.checkpoint.every.max(cfg.checkpoint.every);
    let per_interval = (every as f64 * cfg.online.episode_steps as f64 * cfg.online.updates_per_step).ceil() as u64;
    let version = s.version + per_interval + 2;
    st.version = version;
    let mut evaluations = Vec::new();
    for (i, &(kept, updates)) in s.looping.evaluations.iter().enumerate() {
        let mut layers = Vec::new();
        while let Ok((shape, w)) = c.tensors.f32(&format!("evals/{i}/{}/weight", layers.len())) {
            let (_, b) = c.tensors.f32(&format!("evals/{i}/{}/bias", layers.len()))?;
            layers.push((shape, w, b));
        }
        let policy = MlpPolicy::from_layers(layers);
        evaluations.push((kept, updates, policy.with_head(crate::agent::policy_head(cfg))));
    }
    Ok(Restored { out, offline, looping: s.looping, evaluations, version })
}
