//! The service's training state: D_A, the counters, the actors' records and the assignment
//! registration hands out. One thread owns it (the trainer loop, through
//! [`super::owner::Owner`]); nothing here locks. What the transports see of it is the snapshot
//! the owner publishes.

use std::collections::{BTreeMap, HashSet, VecDeque};
use std::time::{Duration, Instant};

use awet_common::protocol::{ActorStatus, Assignment, Registration, SessionKey, Shape, Status, TransportKind, WireError};
use serde::{Deserialize, Serialize};
use tracing::{info, warn};

use crate::agent::UpdateMetrics;
use crate::buffer::AgentBuffer;
use crate::config::Config;
use crate::offline::Phase;
use crate::report::{Means, Summary};

/// Actor ids are below this (they index per-actor records and the seed stride).
pub const MAX_ACTOR_ID: u32 = 1 << 16;

#[derive(Debug, Clone)]
pub(super) struct ActorRecord {
    pub(super) transport: TransportKind,
    pub(super) kept: u64,
    pub(super) discarded: u64,
    pub(super) rejected: u64,
    pub(super) late: u64,
    pub(super) lag: u64,
    pub(super) last_seen: Instant,
    /// Said goodbye (cleared when it registers again).
    pub(super) stopped: bool,
    pub(super) received: HashSet<u64>,
    pub(super) next_episode: u64,
    /// The last episode index a Discarded report covered.
    pub(super) discards_through: Option<u64>,
    /// Restored from a checkpoint and not heard from since: its first message may skip the
    /// episodes it ran after the checkpoint (see `resume`).
    pub(super) resumed: bool,
    /// The secret of its current session, which its messages must carry.
    pub(super) session: SessionKey,
    /// Its rollouts replayed and found as sent, and those whose replay differed.
    pub(super) replayed: u64,
    pub(super) replay_mismatches: u64,
    /// Cut off after `trust.verify_strikes` mismatches, for the rest of the run.
    pub(super) banned: bool,
    /// The oldest policy version it may still claim: the newest at its registration, or its
    /// last stored rollout's (an actor rolls out with the newest weights it holds).
    pub(super) version_floor: u64,
}

/// One ingested episode, waiting for its updates to be logged (the first fields of its
/// `metrics.jsonl` line).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct IngestLine {
    pub kept_index: u64,
    pub actor: u32,
    pub episode: u64,
    pub episode_seed: u64,
    pub policy_version: u64,
    pub lag: u64,
    pub episode_return: f64,
    pub dtw: Option<f64>,
    pub steps: usize,
}

/// One line of `metrics.jsonl` in a service run: the episode and the mean metrics of the
/// updates it paid for.
#[derive(Debug, Serialize)]
pub(super) struct MetricsLine {
    #[serde(flatten)]
    pub(super) episode: IngestLine,
    pub(super) updates: u64,
    #[serde(flatten)]
    pub(super) means: Means,
    pub(super) wall_seconds: f64,
}

pub(super) fn metrics_line(sum: &Summary, episode: IngestLine, updates: u64, wall_seconds: f64) -> MetricsLine {
    MetricsLine { episode, updates, means: sum.means(), wall_seconds }
}

/// Why a registration was refused.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum Refusal {
    #[error("actor_id {0} is not below {MAX_ACTOR_ID}")]
    ActorId(u32),
    #[error("{0}")]
    Wire(#[from] WireError),
    #[error("this learner runs without the shm transport (service.shm = false)")]
    NoShm,
    #[error("the learner is in its offline stage ({0})")]
    Offline(String),
    #[error("lockstep mode takes exactly one actor")]
    Lockstep,
    #[error("the run is finished")]
    Finished,
    #[error("shared memory: {0}")]
    Shm(String),
    #[error("actor_id {0} was cut off for rollouts that were not what their replays give; it is refused for the rest of the run")]
    Banned(u32),
    #[error("actor_id {actor} is held by a live session (heard from {quiet:.1} s ago); a new caller may take it once that session has been silent for trust.session_timeout_s = {timeout} s, or the same actor re-registers with its session key")]
    Taken { actor: u32, quiet: f64, timeout: f64 },
}

/// What the trainer loop does next.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum Work {
    /// One more update is due.
    Update,
    /// Caught up with the data: publish the updates made since the last version.
    Publish,
    /// The budget is kept (or the discard cap reached, or a stop requested).
    Stop,
    /// Nothing to do until a rollout arrives.
    Wait,
}

/// The training state of a service run.
#[derive(Debug)]
pub(super) struct State {
    pub(super) cfg: Config,
    pub(super) shape: Shape,
    pub(super) start: Instant,
    /// What registration returns; `None` during the offline stage (actors wait and retry).
    pub(super) assignment: Option<Assignment>,
    pub(super) phase: Phase,
    pub(super) d_a: AgentBuffer,
    pub(super) expert_len: usize,
    pub(super) episodes_kept: u64,
    pub(super) episodes_discarded: u64,
    pub(super) steps_kept: u64,
    pub(super) updates: u64,
    pub(super) version: u64,
    pub(super) actors: BTreeMap<u32, ActorRecord>,
    pub(super) rejected: u64,
    /// Rollouts dropped from the queue because their sender went away while they waited.
    pub(super) abandoned: u64,
    /// Policies not broadcast because a weight was not finite.
    pub(super) withheld: u64,
    /// Updates skipped for a non-finite loss.
    pub(super) skipped_updates: u64,
    /// Rollouts replayed (matched or not), those that differed, and the seconds all took.
    pub(super) replayed: u64,
    pub(super) replay_mismatches: u64,
    pub(super) replay_seconds: f64,
    pub(super) max_lag: u64,
    pub(super) last_eval: Option<(f64, u64)>,
    pub(super) last: UpdateMetrics,
    pub(super) pending: VecDeque<IngestLine>,
    /// When any actor last sent a message, and whether the learner has warned of the silence.
    pub(super) last_heard: Instant,
    pub(super) idle_warned: bool,
    /// The observations accepted (from D_E, once the offline stage has built it).
    pub(super) envelope: Option<super::ingest::Envelope>,
    /// Episode indices the actors ran after the checkpoint a resumed run started from, which
    /// it does not have (stored or discarded before the crash; see `resume`).
    pub(super) lost_after_checkpoint: u64,
    pub(super) rate: VecDeque<(Instant, u64)>,
    /// When the newest checkpoint was taken.
    pub(super) checkpoint_at: Option<Instant>,
    pub(super) done: bool,
    /// A stop was requested (SIGINT, SIGTERM): the trainer loop ends at its next step.
    pub(super) stop_requested: bool,
}

impl State {
    pub(super) fn new(cfg: &Config, obs_dim: usize, act_dim: usize, start: Instant) -> State {
        State {
            cfg: cfg.clone(),
            shape: Shape { steps: cfg.online.episode_steps, obs_dim, act_dim },
            start,
            assignment: None,
            phase: Phase::PretrainCritic,
            d_a: AgentBuffer::for_config(cfg, obs_dim, act_dim),
            expert_len: 0,
            episodes_kept: 0,
            episodes_discarded: 0,
            steps_kept: 0,
            updates: 0,
            version: 0,
            actors: BTreeMap::new(),
            rejected: 0,
            abandoned: 0,
            withheld: 0,
            skipped_updates: 0,
            replayed: 0,
            replay_mismatches: 0,
            replay_seconds: 0.0,
            max_lag: 0,
            last_eval: None,
            last: UpdateMetrics::default(),
            pending: VecDeque::new(),
            last_heard: Instant::now(),
            idle_warned: false,
            envelope: None,
            lost_after_checkpoint: 0,
            rate: VecDeque::new(),
            checkpoint_at: None,
            done: false,
            stop_requested: false,
        }
    }

    pub(super) fn update_target(&self, steps: u64) -> u64 {
        (steps as f64 * self.cfg.online.updates_per_step).round() as u64
    }

    /// The kept-step count the trainer has consumed (updates / ratio).
    pub(super) fn steps_trained(&self, updates: u64) -> f64 {
        updates as f64 / self.cfg.online.updates_per_step
    }

    /// Registers (or re-registers) an actor, whose transport gives it weights from version
    /// `start` on.
    pub(super) fn register(&mut self, r: Registration, start: u64) -> Result<Assignment, Refusal> {
        let Registration { actor: actor_id, transport, .. } = r;
        if actor_id >= MAX_ACTOR_ID {
            return Err(Refusal::ActorId(actor_id));
        }
        if transport == TransportKind::Shm && !self.cfg.service.shm {
            return Err(Refusal::NoShm);
        }
        let Some(mut reply) = self.assignment.clone() else {
            return Err(Refusal::Offline(self.phase.name().to_owned()));
        };
        if self.cfg.service.lockstep && self.actors.keys().any(|&id| id != actor_id) {
            return Err(Refusal::Lockstep);
        }
        // A live session keeps its id: only the same actor (holding its key) gets it again
        // before the session lapses or says goodbye.
        let timeout = self.cfg.trust.session_timeout_s;
        let same = |rec: &ActorRecord| r.previous.is_some_and(|k| k == rec.session);
        if let Some(rec) = self.actors.get(&actor_id) {
            if rec.banned {
                return Err(Refusal::Banned(actor_id));
            }
            let quiet = rec.last_seen.elapsed().as_secs_f64();
            if !rec.stopped && quiet < timeout && !same(rec) {
                return Err(Refusal::Taken { actor: actor_id, quiet, timeout });
            }
        }
        let rec = self.actors.entry(actor_id).or_insert_with(|| ActorRecord {
            transport,
            kept: 0,
            discarded: 0,
            rejected: 0,
            late: 0,
            lag: 0,
            last_seen: Instant::now(),
            stopped: false,
            received: HashSet::new(),
            next_episode: 0,
            discards_through: None,
            resumed: false,
            session: SessionKey(0),
            replayed: 0,
            replay_mismatches: 0,
            banned: false,
            version_floor: 0,
        });
        // The same session goes on (a lost reply costs nothing, and what it sent before may
        // still arrive); anyone else starts a new one.
        if same(rec) {
            rec.version_floor = rec.version_floor.min(start);
        } else {
            rec.session = SessionKey::random();
            rec.version_floor = start;
        }
        reply.session = rec.session;
        rec.transport = transport;
        rec.last_seen = Instant::now();
        rec.stopped = false;
        reply.next_episode = rec.next_episode;
        reply.policy_version = self.version;
        Ok(reply)
    }

    /// The oldest policy version an actor that has not said goodbye (and is not cut off) may
    /// still claim; the newest when there is none. Silence does not count: an actor held back
    /// by backpressure is silent while its rollout waits. A killed actor holds its floor until
    /// its id is registered again (`trust.verify_history` caps what that keeps).
    pub(super) fn version_floor(&self) -> u64 {
        let live = self.actors.values().filter(|r| !r.stopped && !r.banned);
        live.map(|r| r.version_floor).min().unwrap_or(self.version)
    }

    /// Whether `r`'s episode is already in D_A (a resend).
    pub(super) fn stored(&self, r: &awet_common::protocol::Rollout) -> bool {
        self.actors.get(&r.actor).is_some_and(|rec| rec.received.contains(&r.episode))
    }

    /// What the learner is doing now.
    pub(super) fn status(&self) -> Status {
        let now = Instant::now();
        let ups = match (self.rate.front(), self.rate.back()) {
            (Some(a), Some(b)) if b.0 > a.0 => (b.1 - a.1) as f64 / (b.0 - a.0).as_secs_f64(),
            _ => 0.0,
        };
        Status {
            phase: self.phase.name().to_owned(),
            task: self.cfg.task.to_string(),
            episodes_kept: self.episodes_kept,
            episodes_discarded: self.episodes_discarded,
            steps_kept: self.steps_kept,
            steps_discarded: self.episodes_discarded * (self.cfg.online.episode_steps as u64 / 2),
            updates: self.updates,
            updates_per_second: ups,
            policy_version: self.version,
            actors: self
                .actors
                .iter()
                .map(|(&id, r)| ActorStatus {
                    id,
                    transport: r.transport,
                    kept: r.kept,
                    discarded: r.discarded,
                    rejected: r.rejected,
                    late: r.late,
                    lag: r.lag,
                    last_seen_seconds: now.duration_since(r.last_seen).as_secs_f64(),
                    stopped: r.stopped,
                    replayed: r.replayed,
                    replay_mismatches: r.replay_mismatches,
                    banned: r.banned,
                })
                .collect(),
            last_eval_success: self.last_eval.map(|e| e.0),
            last_eval_episodes: self.last_eval.map_or(0, |e| e.1),
            a_a: self.last.a_a,
            q_agent: self.last.q_agent,
            q_expert: self.last.q_expert,
            agent_buffer: self.d_a.len() as u64,
            expert_buffer: self.expert_len as u64,
            rejected: self.rejected,
            abandoned: self.abandoned,
            withheld_policies: self.withheld,
            skipped_updates: self.skipped_updates,
            lost_after_checkpoint: self.lost_after_checkpoint,
            replayed: self.replayed,
            replay_mismatches: self.replay_mismatches,
            replay_seconds: if self.replayed > 0 { self.replay_seconds / self.replayed as f64 } else { 0.0 },
            idle_seconds: if self.assignment.is_some() && !self.done { now.duration_since(self.last_heard).as_secs_f64() } else { 0.0 },
            episode_budget: self.cfg.online.episodes as u64,
            wall_seconds: self.start.elapsed().as_secs_f64(),
            max_lag: self.max_lag,
        }
    }

    /// What the trainer does next: an update when one is due (the trainer never runs ahead of
    /// its data), a publication when it has caught up with updates not yet published
    /// (`unpublished`), a stop when the run is over, else a wait for data.
    pub(super) fn work(&self, unpublished: bool) -> Work {
        if self.stop_requested {
            info!("stopping: a stop was requested");
            return Work::Stop;
        }
        if self.updates < self.update_target(self.steps_kept) {
            return Work::Update;
        }
        if self.episodes_kept >= self.cfg.online.episodes as u64 {
            return Work::Stop;
        }
        // The single-process trainer's cap on attempts.
        let cap = self.cfg.online.max_attempts() as u64;
        if self.episodes_kept + self.episodes_discarded >= cap {
            warn!("stopping: {} episodes kept and {} discarded by ET, the cap of {cap} attempts", self.episodes_kept, self.episodes_discarded);
            return Work::Stop;
        }
        // Caught up: publish (so actors, the lockstep one in particular, get the newest),
        // then wait for data.
        if unpublished { Work::Publish } else { Work::Wait }
    }

    /// Records a finished update (status, rate) and takes the next ingested episode to log
    /// when none is waiting in `line_episode`.
    pub(super) fn record_update(&mut self, updates: u64, m: UpdateMetrics, line_episode: &mut Option<IngestLine>) {
        self.updates = updates;
        self.skipped_updates += m.skipped as u64;
        self.last = m;
        let now = Instant::now();
        self.rate.push_back((now, updates));
        while self.rate.front().is_some_and(|f| now.duration_since(f.0) > Duration::from_secs(10)) {
            self.rate.pop_front();
        }
        if line_episode.is_none() {
            *line_episode = self.pending.pop_front();
        }
    }

    /// An actor sent a message.
    pub(super) fn heard(&mut self) {
        self.last_heard = Instant::now();
        self.idle_warned = false;
    }

    /// Warns once per silence when no actor has sent anything for `service.idle_warn_s` while
    /// registration is open and the learner waits for data.
    pub(super) fn warn_if_idle(&mut self) {
        let silent = self.last_heard.elapsed();
        if self.assignment.is_some() && !self.done && !self.idle_warned && silent.as_secs() >= self.cfg.service.idle_warn_s {
            self.idle_warned = true;
            warn!("no actor has sent anything for {:.0} s: the learner waits for rollouts ({} of {} episodes kept); start actors with --learner pointing here", silent.as_secs_f64(), self.episodes_kept, self.cfg.online.episodes);
        }
    }

    /// Whether every actor has said goodbye, or is not worth waiting for: one that has sent
    /// nothing for 10 s since the run ended (`done_at`; killed, or cut off). Silence before the
    /// end does not count: an actor held back by the update ratio is silent while its rollout
    /// waits.
    pub(super) fn goodbyes_said(&self, done_at: Instant) -> bool {
        self.actors.values().all(|a| a.stopped || a.last_seen.max(done_at).elapsed() > Duration::from_secs(10))
    }
}
