//! The service's shared state: D_A, the counters, the actors' records and the registration
//! reply, behind one lock, and what the trainer loop asks of it (work, updates, goodbyes) and
//! status queries read.

use std::collections::{BTreeMap, HashSet, VecDeque};
use std::sync::{Arc, Condvar, Mutex, MutexGuard};
use std::time::{Duration, Instant};

use awet_common::protocol::{ActorStatus, Assignment, Registration, Status, TransportKind, Weights};
use serde::Serialize;
use tokio::sync::watch;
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
}

/// One ingested episode, waiting for its updates to be logged.
#[derive(Debug, Clone, Serialize)]
pub(super) struct IngestLine {
    pub(super) kept_index: u64,
    pub(super) actor: u32,
    pub(super) episode: u64,
    pub(super) episode_seed: u64,
    pub(super) policy_version: u64,
    pub(super) lag: u64,
    pub(super) episode_return: f64,
    pub(super) dtw: Option<f64>,
    pub(super) steps: usize,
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

#[derive(Debug)]
pub(super) struct State {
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
    pub(super) max_lag: u64,
    pub(super) last_eval: Option<(f64, u64)>,
    pub(super) last: UpdateMetrics,
    pub(super) pending: VecDeque<IngestLine>,
    pub(super) rate: VecDeque<(Instant, u64)>,
    pub(super) done: bool,
    /// A stop was requested (SIGINT, SIGTERM): the trainer loop ends at its next step.
    pub(super) stop_requested: bool,
    /// Tickets of the rollouts waiting in ingest, oldest first; only the oldest may be stored,
    /// so held actors are admitted in arrival order.
    pub(super) waiting: VecDeque<u64>,
    pub(super) next_ticket: u64,
}

/// Why a registration was refused.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum Refusal {
    #[error("actor_id {0} is not below {MAX_ACTOR_ID}")]
    ActorId(u32),
    #[error("{0}")]
    Wire(#[from] awet_common::protocol::WireError),
    #[error("this learner runs without the shm transport (service.shm = false)")]
    NoShm,
    #[error("the learner is in its offline stage ({0})")]
    Offline(&'static str),
    #[error("lockstep mode takes exactly one actor")]
    Lockstep,
}

/// What every request handler and the trainer thread share.
#[derive(Debug)]
pub struct Shared {
    pub(super) cfg: Config,
    pub(super) obs_dim: usize,
    pub(super) act_dim: usize,
    /// What registration returns; `None` during the offline stage (actors wait and retry).
    pub(super) register: Mutex<Option<Assignment>>,
    pub(super) state: Mutex<State>,
    pub(super) changed: Condvar,
    pub(super) weights: watch::Sender<Arc<Weights>>,
    pub(super) start: Instant,
}

impl Shared {
    pub(super) fn lock(&self) -> MutexGuard<'_, State> {
        // A panic while holding the lock is a bug; the data behind it stays consistent enough
        // to report status and stop.
        self.state.lock().unwrap_or_else(|p| p.into_inner())
    }

    pub(super) fn update_target(&self, steps: u64) -> u64 {
        (steps as f64 * self.cfg.online.updates_per_step).round() as u64
    }

    /// The kept-step count the trainer has consumed (updates / ratio).
    pub(super) fn steps_trained(&self, updates: u64) -> f64 {
        updates as f64 / self.cfg.online.updates_per_step
    }

    /// Registers (or re-registers) an actor.
    pub fn register(&self, r: Registration) -> Result<Assignment, Refusal> {
        let Registration { actor: actor_id, transport } = r;
        if actor_id >= MAX_ACTOR_ID {
            return Err(Refusal::ActorId(actor_id));
        }
        if transport == TransportKind::Shm && !self.cfg.service.shm {
            return Err(Refusal::NoShm);
        }
        let Some(mut reply) = self.register.lock().unwrap_or_else(|p| p.into_inner()).clone() else {
            return Err(Refusal::Offline(self.lock().phase.name()));
        };
        let mut st = self.lock();
        if self.cfg.service.lockstep && st.actors.keys().any(|&id| id != actor_id) {
            return Err(Refusal::Lockstep);
        }
        let rec = st.actors.entry(actor_id).or_insert_with(|| ActorRecord {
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
        });
        rec.transport = transport;
        rec.last_seen = Instant::now();
        rec.stopped = false;
        reply.next_episode = rec.next_episode;
        reply.policy_version = st.version;
        Ok(reply)
    }

    /// What the learner is doing now.
    pub fn status(&self) -> Status {
        let st = self.lock();
        let now = Instant::now();
        let ups = match (st.rate.front(), st.rate.back()) {
            (Some(a), Some(b)) if b.0 > a.0 => (b.1 - a.1) as f64 / (b.0 - a.0).as_secs_f64(),
            _ => 0.0,
        };
        Status {
            phase: st.phase.name().to_owned(),
            task: self.cfg.task.to_string(),
            episodes_kept: st.episodes_kept,
            episodes_discarded: st.episodes_discarded,
            steps_kept: st.steps_kept,
            steps_discarded: st.episodes_discarded * (self.cfg.online.episode_steps as u64 / 2),
            updates: st.updates,
            updates_per_second: ups,
            policy_version: st.version,
            actors: st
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
                })
                .collect(),
            last_eval_success: st.last_eval.map(|e| e.0),
            last_eval_episodes: st.last_eval.map_or(0, |e| e.1),
            a_a: st.last.a_a,
            q_agent: st.last.q_agent,
            q_expert: st.last.q_expert,
            agent_buffer: st.d_a.len() as u64,
            expert_buffer: st.expert_len as u64,
            rejected: st.rejected,
            episode_budget: self.cfg.online.episodes as u64,
            wall_seconds: self.start.elapsed().as_secs_f64(),
            max_lag: st.max_lag,
        }
    }

    /// Waits until at least `n` episodes are in D_A (or `timeout` passes); returns how many are.
    pub fn wait_until_kept(&self, n: u64, timeout: Duration) -> u64 {
        let deadline = Instant::now() + timeout;
        let mut st = self.lock();
        while st.episodes_kept < n {
            let left = deadline.saturating_duration_since(Instant::now());
            if left.is_zero() {
                break;
            }
            st = self.changed.wait_timeout(st, left).map(|(g, _)| g).unwrap_or_else(|p| p.into_inner().0);
        }
        st.episodes_kept
    }

    /// Whether the run has finished.
    pub fn is_done(&self) -> bool {
        self.lock().done
    }

    /// The newest weights.
    pub fn weights(&self) -> watch::Receiver<Arc<Weights>> {
        self.weights.subscribe()
    }
}

/// What the trainer thread does next.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum Work {
    /// One more update is due.
    Update,
    /// Caught up with the data: publish the updates made since the last version.
    Publish,
    /// The budget is kept (or the discard cap reached, or a stop requested).
    Stop,
}

impl Shared {
    pub(super) fn new(cfg: &Config, obs_dim: usize, act_dim: usize, start: Instant) -> Shared {
        let (weights, _) = watch::channel(Arc::new(Weights { version: 0, updates: 0, done: false, policy: awet_common::mlp::MlpPolicy::from_dense(Vec::new()) }));
        Shared {
            cfg: cfg.clone(),
            obs_dim,
            act_dim,
            register: Mutex::new(None),
            state: Mutex::new(State {
                phase: Phase::PretrainCritic,
                d_a: AgentBuffer::new(obs_dim, act_dim, cfg.online.buffer_size),
                expert_len: 0,
                episodes_kept: 0,
                episodes_discarded: 0,
                steps_kept: 0,
                updates: 0,
                version: 0,
                actors: BTreeMap::new(),
                rejected: 0,
                max_lag: 0,
                last_eval: None,
                last: UpdateMetrics::default(),
                pending: VecDeque::new(),
                rate: VecDeque::new(),
                done: false,
                stop_requested: false,
                waiting: VecDeque::new(),
                next_ticket: 0,
            }),
            changed: Condvar::new(),
            weights,
            start,
        }
    }

    /// Waits until an update is due (the trainer never runs ahead of its data), the trainer has
    /// caught up with updates not yet published (`unpublished`), or the run is over.
    pub(super) fn wait_for_work(&self, unpublished: bool) -> Work {
        let budget = self.cfg.online.episodes as u64;
        let mut st = self.lock();
        loop {
            if st.stop_requested {
                info!("stopping: a stop was requested");
                return Work::Stop;
            }
            if st.updates < self.update_target(st.steps_kept) {
                return Work::Update;
            }
            if st.episodes_kept >= budget {
                return Work::Stop;
            }
            // The single-process trainer's cap on attempts.
            if st.episodes_kept + st.episodes_discarded >= self.cfg.online.max_attempts() as u64 {
                warn!("stopping: {} episodes kept and {} discarded by ET, the cap of {} attempts", st.episodes_kept, st.episodes_discarded, self.cfg.online.max_attempts());
                return Work::Stop;
            }
            // Caught up: publish (so actors, the lockstep one in particular, get the newest),
            // then wait for data.
            if unpublished {
                return Work::Publish;
            }
            st = self.changed.wait_timeout(st, Duration::from_millis(100)).map(|(g, _)| g).unwrap_or_else(|p| p.into_inner().0);
        }
    }

    /// Records a finished update (status, rate), takes the next ingested episode to log when
    /// none is waiting in `line_episode`, and wakes ingest.
    pub(super) fn record_update(&self, updates: u64, m: UpdateMetrics, line_episode: &mut Option<IngestLine>) {
        {
            let mut st = self.lock();
            st.updates = updates;
            st.last = m;
            let now = Instant::now();
            st.rate.push_back((now, updates));
            while st.rate.front().is_some_and(|f| now.duration_since(f.0) > Duration::from_secs(10)) {
                st.rate.pop_front();
            }
            if line_episode.is_none() {
                *line_episode = st.pending.pop_front();
            }
        }
        self.changed.notify_all();
    }

    /// Asks the trainer loop to stop (a requested shutdown).
    pub(super) fn request_stop(&self) {
        self.lock().stop_requested = true;
        self.changed.notify_all();
    }

    /// Waits for every actor's goodbye, so the counts written next include all it shipped. An
    /// actor that has sent nothing for 10 s since the run ended (killed, or cut off) is not
    /// waited for; nor is anyone past `limit`. Silence before the end does not count: an actor held
    /// back by the update ratio is silent while its rollout waits.
    pub(super) fn wait_for_goodbyes(&self, limit: Duration) {
        let done_at = Instant::now();
        while done_at.elapsed() < limit {
            let st = self.lock();
            if st.actors.values().all(|a| a.stopped || a.last_seen.max(done_at).elapsed() > Duration::from_secs(10)) {
                break;
            }
            drop(st);
            std::thread::sleep(Duration::from_millis(20));
        }
    }
}
