//! The distributed learner (`actors.local = 0`): D_E and D_A, the offline stage, the AWET
//! updates on their own thread, and a gRPC service (plus an iceoryx2 shared-memory transport)
//! that actors register with, ship kept rollouts to and take weights from.
//!
//! ```text
//! actors ──Rollout──▶ ingest (validate, dedup, backpressure) ──▶ D_A
//!                                                                 │ one update per kept step
//! actors ◀──PolicyWeights── publish every K updates ◀── trainer thread (Agent::update)
//! ```
//!
//! Pacing: the trainer never runs ahead of its data (updates ≤ ratio × kept steps), and ingest
//! holds a rollout back while kept steps exceed updates / ratio by more than
//! `service.max_ahead_steps`, which in turn stalls the actor that sent it; so policy lag stays
//! bounded. Held rollouts are stored in arrival order, so no actor starves another. The
//! periodic evaluations run on their own thread, beside the updates. In lockstep mode the single actor also waits for the weights that follow its last
//! kept episode, which is the paper's loop.

use std::collections::{BTreeMap, HashSet, VecDeque};
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::pin::Pin;
use std::sync::{Arc, Condvar, Mutex, MutexGuard};
use std::time::{Duration, Instant};

use awet_common::eval::{evaluate, EvalReport};
use awet_common::mlp::MlpPolicy;
use awet_common::tasks::{AnyEnv, Env};
use awet_proto::v1 as pb;
use awet_proto::v1::learner_server::{Learner, LearnerServer};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::Serialize;
use tokio::sync::{mpsc, watch};
use tokio_stream::wrappers::{ReceiverStream, WatchStream};
use tokio_stream::{Stream, StreamExt};
use tonic::transport::server::TcpIncoming;
use tonic::{Request, Response, Status, Streaming};

use crate::agent::{Agent, UpdateMetrics};
use crate::buffer::{AgentBuffer, Batch, Rows};
use crate::config::{Config, TimeLimit};
use crate::rundir::{io_error, RunDir};
use crate::trainer::{early_termination, offline_stage, Means, Offline, Phase, Report, Summary, TrainError};

/// Actor ids are below this (they index per-actor records and the seed stride).
pub const MAX_ACTOR_ID: u32 = 1 << 16;

/// A kept episode as it arrives, before it is checked.
#[derive(Debug, Clone)]
pub struct Incoming {
    pub actor_id: u32,
    pub episode: u64,
    pub episode_seed: u64,
    pub policy_version: u64,
    pub kept: bool,
    pub dtw: f64,
    pub episode_return: f64,
    pub steps: usize,
    pub obs: Vec<f32>,
    pub act: Vec<f32>,
    pub rew: Vec<f32>,
    pub next_obs: Vec<f32>,
    pub discarded_since_last: u64,
}

impl From<pb::Rollout> for Incoming {
    fn from(r: pb::Rollout) -> Self {
        Incoming {
            actor_id: r.actor_id,
            episode: r.episode,
            episode_seed: r.episode_seed,
            policy_version: r.policy_version,
            kept: r.kept,
            dtw: r.dtw,
            episode_return: r.episode_return,
            steps: r.rewards.len(),
            obs: r.observations,
            act: r.actions,
            rew: r.rewards,
            next_obs: r.next_observations,
            discarded_since_last: r.discarded_since_last,
        }
    }
}

/// Why a rollout was not taken.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum Reject {
    #[error("actor {0} is not registered")]
    UnknownActor(u32),
    #[error("rollout of actor {actor} episode {episode}: {problem}")]
    Malformed { actor: u32, episode: u64, problem: String },
    #[error("rollout of actor {actor} episode {episode} claims policy version {claimed}, but the newest is {current}")]
    FutureVersion { actor: u32, episode: u64, claimed: u64, current: u64 },
    #[error("the run is finished")]
    Done,
}

impl Reject {
    fn status(&self) -> Status {
        match self {
            Reject::UnknownActor(_) => Status::failed_precondition(self.to_string()),
            Reject::Malformed { .. } | Reject::FutureVersion { .. } => Status::invalid_argument(self.to_string()),
            Reject::Done => Status::cancelled(self.to_string()),
        }
    }
}

#[derive(Debug, Clone)]
struct ActorRecord {
    transport: String,
    kept: u64,
    discarded: u64,
    rejected: u64,
    late: u64,
    lag: u64,
    last_seen: Instant,
    /// Said goodbye (cleared when it registers again).
    stopped: bool,
    received: HashSet<u64>,
    next_episode: u64,
    /// The last episode index a Discarded report covered.
    discards_through: Option<u64>,
}

/// One ingested episode, waiting for its updates to be logged.
#[derive(Debug, Clone, Serialize)]
struct IngestLine {
    kept_index: u64,
    actor: u32,
    episode: u64,
    episode_seed: u64,
    policy_version: u64,
    lag: u64,
    episode_return: f64,
    dtw: Option<f64>,
    steps: usize,
}

/// One line of `metrics.jsonl` in a service run: the episode and the mean metrics of the
/// updates it paid for.
#[derive(Debug, Serialize)]
struct MetricsLine {
    #[serde(flatten)]
    episode: IngestLine,
    updates: u64,
    #[serde(flatten)]
    means: Means,
    wall_seconds: f64,
}

fn metrics_line(sum: &Summary, episode: IngestLine, updates: u64, wall_seconds: f64) -> MetricsLine {
    MetricsLine { episode, updates, means: sum.means(), wall_seconds }
}

#[derive(Debug)]
struct State {
    phase: Phase,
    d_a: AgentBuffer,
    expert_len: usize,
    episodes_kept: u64,
    episodes_discarded: u64,
    steps_kept: u64,
    updates: u64,
    version: u64,
    actors: BTreeMap<u32, ActorRecord>,
    rejected: u64,
    max_lag: u64,
    last_eval: Option<(f64, u64)>,
    last: UpdateMetrics,
    pending: VecDeque<IngestLine>,
    rate: VecDeque<(Instant, u64)>,
    done: bool,
    /// Tickets of the rollouts waiting in ingest, oldest first; only the oldest may be stored,
    /// so held actors are admitted in arrival order.
    waiting: VecDeque<u64>,
    next_ticket: u64,
}

/// What every request handler and the trainer thread share.
#[derive(Debug)]
pub struct Shared {
    cfg: Config,
    obs_dim: usize,
    act_dim: usize,
    /// What registration returns; `None` during the offline stage (actors wait and retry).
    register: Mutex<Option<pb::RegisterReply>>,
    state: Mutex<State>,
    changed: Condvar,
    weights: watch::Sender<Arc<pb::PolicyWeights>>,
    start: Instant,
}

impl Shared {
    fn lock(&self) -> MutexGuard<'_, State> {
        // A panic while holding the lock is a bug; the data behind it stays consistent enough
        // to report status and stop.
        self.state.lock().unwrap_or_else(|p| p.into_inner())
    }

    fn update_target(&self, steps: u64) -> u64 {
        (steps as f64 * self.cfg.online.updates_per_step).round() as u64
    }

    /// The kept-step count the trainer has consumed (updates / ratio).
    fn steps_trained(&self, updates: u64) -> f64 {
        updates as f64 / self.cfg.online.updates_per_step
    }

    /// Registers (or re-registers) an actor.
    pub fn register(&self, actor_id: u32, transport: &str) -> Result<pb::RegisterReply, Status> {
        if actor_id >= MAX_ACTOR_ID {
            return Err(Status::invalid_argument(format!("actor_id {actor_id} is not below {MAX_ACTOR_ID}")));
        }
        match transport {
            "grpc" => {}
            "shm" if self.cfg.service.shm => {}
            "shm" => return Err(Status::failed_precondition("this learner runs without the shm transport (service.shm = false)")),
            other => return Err(Status::invalid_argument(format!("transport must be grpc or shm, got '{other}'"))),
        }
        let Some(mut reply) = self.register.lock().unwrap_or_else(|p| p.into_inner()).clone() else {
            return Err(Status::unavailable(format!("the learner is in its offline stage ({})", self.lock().phase.name())));
        };
        let mut st = self.lock();
        if self.cfg.service.lockstep && st.actors.keys().any(|&id| id != actor_id) {
            return Err(Status::failed_precondition("lockstep mode takes exactly one actor"));
        }
        let rec = st.actors.entry(actor_id).or_insert_with(|| ActorRecord {
            transport: transport.to_owned(),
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
        rec.transport = transport.to_owned();
        rec.last_seen = Instant::now();
        rec.stopped = false;
        reply.next_episode = rec.next_episode;
        reply.policy_version = st.version;
        Ok(reply)
    }

    /// Counts `count` discarded episodes of `actor_id`, the last of them episode `through` of its
    /// stream, unless a message covering `through` was counted already (a resend); `last`: the
    /// actor has stopped.
    pub fn discarded(&self, actor_id: u32, count: u64, through: u64, last: bool) -> Result<(), Reject> {
        let mut st = self.lock();
        let rec = st.actors.get_mut(&actor_id).ok_or(Reject::UnknownActor(actor_id))?;
        rec.last_seen = Instant::now();
        rec.stopped |= last;
        if count == 0 || rec.discards_through.is_some_and(|t| through <= t) {
            return Ok(());
        }
        rec.discarded += count;
        rec.discards_through = Some(through);
        // A restarted actor goes on past these episodes, so its reports count.
        rec.next_episode = rec.next_episode.max(through + 1);
        st.episodes_discarded += count;
        Ok(())
    }

    /// Checks a rollout and stores it in D_A, waiting first while the actors are too far ahead
    /// of the updates. A duplicate (an actor resending after a reconnect) is accepted and not
    /// stored again. Nothing is stored unless every check passes.
    pub fn ingest(&self, r: Incoming) -> Result<(), Reject> {
        self.check_shape(&r)?;
        let mut st = self.lock();
        if r.discarded_since_last > 0
            && let Some(rec) = st.actors.get_mut(&r.actor_id)
            && !rec.received.contains(&r.episode)
        {
            rec.discarded += r.discarded_since_last;
            st.episodes_discarded += r.discarded_since_last;
        }
        let ticket = st.next_ticket;
        st.next_ticket += 1;
        st.waiting.push_back(ticket);
        let (mut st, admitted) = self.wait_for_room(st, &r, ticket);
        st.waiting.retain(|&t| t != ticket);
        if !matches!(admitted, Ok(true)) {
            // The next ticket may be stored now.
            drop(st);
            self.changed.notify_all();
            return admitted.map(|_| ());
        }
        let rows = Rows { steps: r.steps, obs: &r.obs, act: &r.act, rew: &r.rew, next_obs: &r.next_obs };
        st.d_a.push_rollout(rows, self.cfg.online.time_limit == TimeLimit::Terminal);
        st.episodes_kept += 1;
        st.steps_kept += r.steps as u64;
        let (version, kept_index) = (st.version, st.episodes_kept);
        let lag = version - r.policy_version;
        st.max_lag = st.max_lag.max(lag);
        if let Some(rec) = st.actors.get_mut(&r.actor_id) {
            rec.kept += 1;
            rec.lag = lag;
            rec.last_seen = Instant::now();
            rec.received.insert(r.episode);
            rec.next_episode = rec.next_episode.max(r.episode + 1);
        }
        st.pending.push_back(IngestLine {
            kept_index,
            actor: r.actor_id,
            episode: r.episode,
            episode_seed: r.episode_seed,
            policy_version: r.policy_version,
            lag,
            episode_return: r.episode_return,
            dtw: (r.dtw >= 0.0).then_some(r.dtw),
            steps: r.steps,
        });
        drop(st);
        self.changed.notify_all();
        Ok(())
    }

    /// Waits, holding ticket `ticket`, until `r` may be stored: it is the oldest waiting
    /// rollout and the actors are no more than `service.max_ahead_steps` ahead of the updates.
    /// `Ok(false)`: a duplicate of a rollout already stored. The caller removes the ticket.
    fn wait_for_room<'a>(&self, mut st: MutexGuard<'a, State>, r: &Incoming, ticket: u64) -> (MutexGuard<'a, State>, Result<bool, Reject>) {
        loop {
            if let Err(e) = self.check_known(&mut st, r) {
                return (st, Err(e));
            }
            if st.actors.get(&r.actor_id).is_some_and(|a| a.received.contains(&r.episode)) {
                return (st, Ok(false));
            }
            if st.done {
                if let Some(rec) = st.actors.get_mut(&r.actor_id) {
                    rec.late += 1;
                    rec.last_seen = Instant::now();
                }
                return (st, Err(Reject::Done));
            }
            // The budget is full: hold the actor until the run ends, then refuse (late).
            let full = st.episodes_kept >= self.cfg.online.episodes as u64;
            let ahead = st.steps_kept as f64 - self.steps_trained(st.updates);
            let room = ahead + r.steps as f64 <= self.cfg.service.max_ahead_steps as f64 || st.steps_kept == 0;
            if !full && room && st.waiting.front() == Some(&ticket) {
                return (st, Ok(true));
            }
            st = self.changed.wait_timeout(st, Duration::from_millis(200)).map(|(g, _)| g).unwrap_or_else(|p| p.into_inner().0);
        }
    }

    /// Counts a malformed message that never became an [`Incoming`].
    pub fn reject_malformed(&self, actor: u32, episode: u64, problem: String) -> Reject {
        let mut st = self.lock();
        st.rejected += 1;
        if let Some(rec) = st.actors.get_mut(&actor) {
            rec.rejected += 1;
        }
        Reject::Malformed { actor, episode, problem }
    }

    fn check_known(&self, st: &mut State, r: &Incoming) -> Result<(), Reject> {
        let current = st.version;
        let Some(rec) = st.actors.get_mut(&r.actor_id) else {
            st.rejected += 1;
            return Err(Reject::UnknownActor(r.actor_id));
        };
        if r.policy_version > current {
            rec.rejected += 1;
            st.rejected += 1;
            return Err(Reject::FutureVersion { actor: r.actor_id, episode: r.episode, claimed: r.policy_version, current });
        }
        Ok(())
    }

    fn check_shape(&self, r: &Incoming) -> Result<(), Reject> {
        let t = self.cfg.online.episode_steps;
        let (o, a) = (self.obs_dim, self.act_dim);
        let problem = if r.steps != t {
            Some(format!("{} steps, episodes have {t}", r.steps))
        } else if r.obs.len() != t * o || r.next_obs.len() != t * o {
            Some(format!("observations hold {} and {} values, want {} ({t} steps × {o})", r.obs.len(), r.next_obs.len(), t * o))
        } else if r.act.len() != t * a {
            Some(format!("actions hold {} values, want {} ({t} steps × {a})", r.act.len(), t * a))
        } else if !r.kept {
            Some("it is marked discarded; discarded episodes must not be shipped".to_owned())
        } else if let Some(bad) = [&r.obs, &r.act, &r.rew, &r.next_obs].iter().find_map(|v| v.iter().position(|x| !x.is_finite())) {
            Some(format!("non-finite value at position {bad}"))
        } else if r.act.iter().any(|x| x.abs() > 1.0) {
            Some("an action is outside [-1, 1]".to_owned())
        } else if !r.episode_return.is_finite() {
            Some("non-finite return".to_owned())
        } else {
            None
        };
        match problem {
            None => Ok(()),
            Some(problem) => Err(self.reject_malformed(r.actor_id, r.episode, problem)),
        }
    }

    /// The status reply.
    pub fn status(&self) -> pb::StatusReply {
        let st = self.lock();
        let now = Instant::now();
        let ups = match (st.rate.front(), st.rate.back()) {
            (Some(a), Some(b)) if b.0 > a.0 => (b.1 - a.1) as f64 / (b.0 - a.0).as_secs_f64(),
            _ => 0.0,
        };
        pb::StatusReply {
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
                .map(|(&id, r)| pb::ActorStatus {
                    id,
                    transport: r.transport.clone(),
                    kept: r.kept,
                    discarded: r.discarded,
                    rejected: r.rejected,
                    late: r.late,
                    lag: r.lag,
                    last_seen_seconds: now.duration_since(r.last_seen).as_secs_f64(),
                })
                .collect(),
            last_eval_success: st.last_eval.map_or(-1.0, |e| e.0),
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
    pub fn weights(&self) -> watch::Receiver<Arc<pb::PolicyWeights>> {
        self.weights.subscribe()
    }
}

/// The policy as a wire message.
pub fn weights_message(policy: &MlpPolicy, version: u64, updates: u64, done: bool) -> pb::PolicyWeights {
    pb::PolicyWeights {
        version,
        updates,
        layers: policy
            .layers
            .iter()
            .map(|l| pb::Layer { inputs: l.input as u32, outputs: l.output as u32, weight: l.weight.clone(), bias: l.bias.clone() })
            .collect(),
        done,
        gaussian: policy.gaussian,
    }
}

/// The gRPC face of [`Shared`].
#[derive(Debug, Clone)]
pub struct LearnerService {
    shared: Arc<Shared>,
}

type BoxStream<T> = Pin<Box<dyn Stream<Item = Result<T, Status>> + Send + 'static>>;

#[tonic::async_trait]
impl Learner for LearnerService {
    async fn register(&self, request: Request<pb::RegisterRequest>) -> Result<Response<pb::RegisterReply>, Status> {
        let r = request.into_inner();
        self.shared.register(r.actor_id, &r.transport).map(Response::new)
    }

    type SubmitRolloutsStream = BoxStream<pb::SubmitAck>;

    async fn submit_rollouts(&self, request: Request<Streaming<pb::ActorMessage>>) -> Result<Response<Self::SubmitRolloutsStream>, Status> {
        let mut inbound = request.into_inner();
        let (tx, rx) = mpsc::channel(4);
        let shared = self.shared.clone();
        tokio::spawn(async move {
            while let Some(msg) = inbound.next().await {
                let msg = match msg {
                    Ok(m) => m,
                    Err(_) => break, // the actor went away; what it sent before is kept
                };
                let shared2 = shared.clone();
                let (episode, result) = match msg.kind {
                    Some(pb::actor_message::Kind::Rollout(r)) => {
                        let episode = r.episode;
                        let res = tokio::task::spawn_blocking(move || shared2.ingest(Incoming::from(r))).await;
                        (episode, res.unwrap_or(Err(Reject::Done)))
                    }
                    Some(pb::actor_message::Kind::Discarded(d)) => (0, shared.discarded(d.actor_id, d.count, d.through_episode, d.last)),
                    None => (0, Err(Reject::Malformed { actor: 0, episode: 0, problem: "empty message".to_owned() })),
                };
                let policy_version = shared.lock().version;
                let reply = match result {
                    Ok(()) => Ok(pb::SubmitAck { episode, accepted: true, reason: String::new(), done: shared.is_done(), policy_version }),
                    Err(Reject::Done) => Ok(pb::SubmitAck { episode, accepted: false, reason: Reject::Done.to_string(), done: true, policy_version }),
                    Err(e) => Err(e.status()),
                };
                let stop = reply.is_err();
                if tx.send(reply).await.is_err() || stop {
                    break;
                }
            }
        });
        Ok(Response::new(Box::pin(ReceiverStream::new(rx))))
    }

    type SubscribeWeightsStream = BoxStream<pb::PolicyWeights>;

    async fn subscribe_weights(&self, _request: Request<pb::WeightsRequest>) -> Result<Response<Self::SubscribeWeightsStream>, Status> {
        let stream = WatchStream::new(self.shared.weights());
        // Ends after the final message (done = true).
        let mut finished = false;
        let stream = stream
            .take_while(move |w| {
                let go = !finished;
                finished = w.done;
                go
            })
            .map(|w| Ok((*w).clone()));
        Ok(Response::new(Box::pin(stream)))
    }

    async fn status(&self, _request: Request<pb::StatusRequest>) -> Result<Response<pb::StatusReply>, Status> {
        Ok(Response::new(self.shared.status()))
    }
}

/// Runs the learner as a service: offline stage, serve, train until the budget is kept, write
/// the run directory, tell the actors to stop.
pub fn run(cfg: &Config, run_dir: &Path, log: &mut dyn FnMut(&str)) -> Result<Report, TrainError> {
    let start = Instant::now();
    let mut out = RunDir::create(cfg, run_dir, start)?;
    let env = AnyEnv::new(cfg.task)?;
    let (obs_dim, act_dim) = (env.spec().obs_dim, env.spec().act_dim());
    let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed);
    let mut agent = Agent::new(cfg, obs_dim, act_dim);
    let mut service = Service::start(cfg, obs_dim, act_dim, start)?;
    let (shared, bound) = (service.shared.clone(), service.bound);
    log(&format!("serving on {bound} (gRPC{})", if cfg.service.shm { " and shared memory" } else { "" }));

    // The offline stage, with status served (its phases show); registration opens after it.
    let Offline { expert, threshold, seconds: offline_seconds } = offline_stage(cfg, &mut agent, &mut rng, log, &mut |p| shared.lock().phase = p)?;
    let mut reply = register_reply(cfg, obs_dim, act_dim, bound.port());
    if let Some(et) = early_termination(cfg, expert.as_ref(), threshold, obs_dim) {
        reply.early_termination = true;
        reply.s_th = et.s_th;
        reply.expert_prefixes = et.prefixes.iter().map(|p| pb::ExpertPrefix { observations: p.iter().map(|&v| v as f32).collect() }).collect();
    }
    {
        let mut st = shared.lock();
        st.phase = Phase::Online;
        st.expert_len = expert.as_ref().map_or(0, |e| e.len());
    }
    service.open(&agent.policy(), reply);
    let broadcast = &mut service.broadcast;

    // The trainer loop.
    let mut eval_env = AnyEnv::new(cfg.task)?;
    let (mut batch_a, mut batch_e) = (Batch::default(), Batch::default());
    let t = cfg.online.episode_steps as u64;
    let budget = cfg.online.episodes as u64;
    let mut next_eval = cfg.eval.every as u64;
    let mut sum = Summary::default();
    let mut line_episode: Option<IngestLine> = None;
    let evaluator = Evaluator::spawn(cfg, &shared)?;
    if expert.is_some() {
        // Where the offline stage leaves the policy: the learning curve's first point, as in
        // the single-process trainer (on the evaluator's thread, while the actors start).
        evaluator.submit(0, agent.updates(), agent.policy());
    }
    loop {
        match shared.wait_for_work(broadcast.since > 0, log) {
            Work::Update => {}
            Work::Publish => {
                broadcast.next(&shared, &agent.policy(), agent.updates());
                continue;
            }
            Work::Stop => {
                if broadcast.since > 0 {
                    broadcast.next(&shared, &agent.policy(), agent.updates());
                }
                break;
            }
        }
        agent.sample(&mut rng, &shared.lock().d_a, expert.as_ref(), &mut batch_a, &mut batch_e);
        let m = agent.update(&batch_a, &batch_e);
        sum.add(&m);
        broadcast.since += 1;
        let updates = agent.updates();
        // Lockstep publishes only when caught up: the actor's next episode uses all updates.
        if !cfg.service.lockstep && broadcast.since >= cfg.service.weights_every {
            broadcast.next(&shared, &agent.policy(), updates);
        }
        shared.record_update(updates, m, &mut line_episode);
        // The episode whose updates are now complete is logged.
        if let Some(ep) = line_episode.take_if(|ep| updates >= shared.update_target(ep.kept_index * t)) {
            let kept_index = ep.kept_index;
            out.metric(&metrics_line(&std::mem::take(&mut sum), ep, updates, out.elapsed()))?;
            if kept_index >= next_eval && kept_index < budget {
                next_eval += cfg.eval.every as u64;
                evaluator.submit(kept_index, updates, agent.policy());
            }
        }
        for done in evaluator.finished() {
            log_eval(&shared, &mut out, budget, done?, log)?;
        }
    }
    for done in evaluator.finish() {
        log_eval(&shared, &mut out, budget, done?, log)?;
    }
    // Episodes whose updates finished with the last one.
    if let Some(ep) = line_episode.take() {
        out.metric(&metrics_line(&sum, ep, agent.updates(), out.elapsed()))?;
    }
    for ep in std::mem::take(&mut shared.lock().pending) {
        out.metric(&metrics_line(&Summary::default(), ep, agent.updates(), out.elapsed()))?;
    }

    let mut policy = agent.policy();
    out.save_policy(&policy)?;
    let fin = evaluate(&mut eval_env, &mut policy, cfg.eval.episodes, cfg.seed);
    let (kept, discarded) = {
        let mut st = shared.lock();
        st.last_eval = Some((fin.success_rate, st.episodes_kept));
        st.phase = Phase::Done;
        st.done = true;
        (st.episodes_kept, st.episodes_discarded)
    };
    shared.changed.notify_all();
    out.eval(kept as usize, agent.updates(), &fin)?;
    broadcast.send(&shared, &policy, broadcast.version + 1, agent.updates(), true);
    shared.wait_for_goodbyes();
    let report = out.finish(Report {
        episodes: kept as usize,
        discarded: discarded as usize,
        updates: agent.updates(),
        s_th: threshold,
        offline_seconds,
        ..Report::from_eval(cfg, &fin)
    })?;
    std::fs::write(run_dir.join("status.json"), awet_proto::status_json(&shared.status())).map_err(io_error(run_dir))?;
    log(&format!(
        "done: {kept} episodes kept, {discarded} discarded by actors; success {:.0}%, return {:.2}; {:.0} s; run directory {}",
        100.0 * report.success_rate,
        report.mean_return,
        report.wall_seconds,
        run_dir.display()
    ));
    service.stop();
    Ok(report)
}

/// A finished periodic evaluation: episodes kept and updates when its policy was taken.
type Evaluated = Result<(u64, u64, EvalReport), TrainError>;

/// Runs the periodic §7 evaluations on a thread of their own, on a copy of the policy, so the
/// updates go on meanwhile (the single-process trainer, the paper's loop, evaluates in line;
/// the policy evaluated and the protocol are the same). Evaluations finish in the order they
/// were asked for.
struct Evaluator {
    to: Option<std::sync::mpsc::Sender<(u64, u64, MlpPolicy)>>,
    from: std::sync::mpsc::Receiver<Evaluated>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl Evaluator {
    fn spawn(cfg: &Config, shared: &Arc<Shared>) -> Result<Evaluator, TrainError> {
        let (to, jobs) = std::sync::mpsc::channel::<(u64, u64, MlpPolicy)>();
        let (done, from) = std::sync::mpsc::channel();
        let (task, episodes, seed, shared) = (cfg.task, cfg.eval.episodes, cfg.seed, Arc::clone(shared));
        let thread = std::thread::Builder::new()
            .name("evaluator".into())
            .spawn(move || {
                let mut env = match AnyEnv::new(task) {
                    Ok(env) => env,
                    Err(e) => {
                        let _ = done.send(Err(e.into()));
                        return;
                    }
                };
                for (kept, updates, mut policy) in jobs {
                    let report = evaluate(&mut env, &mut policy, episodes, seed);
                    shared.lock().last_eval = Some((report.success_rate, kept));
                    if done.send(Ok((kept, updates, report))).is_err() {
                        return;
                    }
                }
            })
            .map_err(TrainError::Thread)?;
        Ok(Evaluator { to: Some(to), from, thread: Some(thread) })
    }

    /// Queues an evaluation of `policy`, taken after `updates` updates with `kept` episodes kept.
    fn submit(&self, kept: u64, updates: u64, policy: MlpPolicy) {
        if let Some(to) = &self.to {
            // A send fails only if the thread has ended, and then it has sent its error.
            let _ = to.send((kept, updates, policy));
        }
    }

    /// The evaluations finished since the last call.
    fn finished(&self) -> Vec<Evaluated> {
        self.from.try_iter().collect()
    }

    /// Waits for the queued evaluations and returns them.
    fn finish(mut self) -> Vec<Evaluated> {
        self.to = None;
        if let Some(thread) = self.thread.take() {
            let _ = thread.join();
        }
        self.from.try_iter().collect()
    }
}

/// Writes a periodic evaluation to the run directory and the log (episode 0: the one after the
/// offline stage, which, as in the single-process trainer, does not count for
/// `first_episode_at_95`).
fn log_eval(shared: &Shared, out: &mut RunDir, budget: u64, (kept, updates, report): (u64, u64, EvalReport), log: &mut dyn FnMut(&str)) -> Result<(), TrainError> {
    if kept == 0 {
        out.eval_line(0, updates, &report)?;
        log(&format!("after the offline stage: eval success {:.0}%, return {:.2}", 100.0 * report.success_rate, report.mean_return));
        return Ok(());
    }
    out.eval(kept as usize, updates, &report)?;
    let st = shared.status();
    log(&format!(
        "episode {kept}/{budget} ({} discarded by actors): eval success {:.0}%, return {:.2}; {} updates, policy v{}, max lag {}; {:.0} s",
        st.episodes_discarded,
        100.0 * report.success_rate,
        report.mean_return,
        updates,
        st.policy_version,
        st.max_lag,
        out.elapsed()
    ));
    Ok(())
}

/// A serving learner without its trainer: the shared state, the gRPC server (with health and
/// reflection) and the shared-memory thread. Registration opens with [`Service::open`].
pub struct Service {
    pub shared: Arc<Shared>,
    /// The address the gRPC server listens on.
    pub bound: SocketAddr,
    broadcast: Broadcast,
    server: Server,
    runtime: tokio::runtime::Runtime,
}

impl std::fmt::Debug for Service {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Service").field("bound", &self.bound).finish_non_exhaustive()
    }
}

impl Service {
    /// Binds `service.listen` and starts serving status; actors that register are told to
    /// retry until [`Service::open`].
    pub fn start(cfg: &Config, obs_dim: usize, act_dim: usize, start: Instant) -> Result<Service, TrainError> {
        let listen_error = |e: String| TrainError::Listen(cfg.service.listen.clone(), e);
        let addr: SocketAddr = cfg.service.listen.parse().map_err(|_| listen_error("not an address".into()))?;
        let runtime = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build().map_err(|e| listen_error(e.to_string()))?;
        let listener = runtime.block_on(tokio::net::TcpListener::bind(addr)).map_err(|e| listen_error(e.to_string()))?;
        let bound = listener.local_addr().map_err(|e| listen_error(e.to_string()))?;
        let shared = Arc::new(Shared::new(cfg, obs_dim, act_dim, start));
        let broadcast = Broadcast { version: 0, since: 0, shm: spawn_shm(cfg, &shared, bound)? };
        let server = Server::spawn(&runtime, cfg, &shared, listener, bound)?;
        Ok(Service { shared, bound, broadcast, server, runtime })
    }

    /// Publishes the first policy (version 0) and opens registration with `reply`.
    pub fn open(&mut self, policy: &MlpPolicy, reply: pb::RegisterReply) {
        self.broadcast.send(&self.shared, policy, 0, 0, false);
        *self.shared.register.lock().unwrap_or_else(|p| p.into_inner()) = Some(reply);
    }

    /// Stops serving (after a moment for actors to read the final weights and acks).
    pub fn stop(self) {
        self.server.stop(self.runtime);
    }
}

/// What the trainer thread does next.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Work {
    /// One more update is due.
    Update,
    /// Caught up with the data: publish the updates made since the last version.
    Publish,
    /// The budget is kept (or the discard cap reached).
    Stop,
}

impl Shared {
    fn new(cfg: &Config, obs_dim: usize, act_dim: usize, start: Instant) -> Shared {
        let (weights, _) = watch::channel(Arc::new(pb::PolicyWeights::default()));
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
    fn wait_for_work(&self, unpublished: bool, log: &mut dyn FnMut(&str)) -> Work {
        let budget = self.cfg.online.episodes as u64;
        let mut st = self.lock();
        loop {
            if st.updates < self.update_target(st.steps_kept) {
                return Work::Update;
            }
            if st.episodes_kept >= budget {
                return Work::Stop;
            }
            // The single-process trainer's cap on attempts.
            if st.episodes_kept + st.episodes_discarded >= self.cfg.online.max_attempts() as u64 {
                log(&format!("stopping: {} episodes kept and {} discarded by ET, the cap of {} attempts", st.episodes_kept, st.episodes_discarded, self.cfg.online.max_attempts()));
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
    fn record_update(&self, updates: u64, m: UpdateMetrics, line_episode: &mut Option<IngestLine>) {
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

    /// Waits for every actor's goodbye, so the counts written next include all it shipped. An
    /// actor that has sent nothing for 10 s since the run ended (killed, or cut off) is not
    /// waited for; nor is anyone past 60 s. Silence before the end does not count: an actor held
    /// back by the update ratio is silent while its rollout waits.
    fn wait_for_goodbyes(&self) {
        let done_at = Instant::now();
        while done_at.elapsed() < Duration::from_secs(60) {
            let st = self.lock();
            if st.actors.values().all(|a| a.stopped || a.last_seen.max(done_at).elapsed() > Duration::from_secs(10)) {
                break;
            }
            drop(st);
            std::thread::sleep(Duration::from_millis(20));
        }
    }
}

/// Sends policy versions to both transports.
struct Broadcast {
    /// The newest version sent.
    version: u64,
    /// Updates since it.
    since: usize,
    /// The shared-memory thread's inbox, when shm is on.
    shm: Option<std::sync::mpsc::Sender<Arc<pb::PolicyWeights>>>,
}

impl Broadcast {
    fn send(&self, shared: &Shared, policy: &MlpPolicy, version: u64, updates: u64, done: bool) {
        let w = Arc::new(weights_message(policy, version, updates, done));
        shared.weights.send_replace(w.clone());
        if let Some(tx) = &self.shm {
            let _ = tx.send(w);
        }
    }

    /// Publishes the next version.
    fn next(&mut self, shared: &Shared, policy: &MlpPolicy, updates: u64) {
        self.version += 1;
        self.since = 0;
        shared.lock().version = self.version;
        self.send(shared, policy, self.version, updates, false);
    }
}

/// What registration tells every actor, before the offline stage fills in the ET check.
pub fn register_reply(cfg: &Config, obs_dim: usize, act_dim: usize, port: u16) -> pb::RegisterReply {
    let (shm_rollouts, shm_weights) = if cfg.service.shm {
        (awet_proto::shm::rollout_service(port), awet_proto::shm::weights_service(port))
    } else {
        (String::new(), String::new())
    };
    pb::RegisterReply {
        task: cfg.task.to_string(),
        episode_steps: cfg.online.episode_steps as u32,
        obs_dim: obs_dim as u32,
        act_dim: act_dim as u32,
        exploration_sigma: cfg.online.exploration_sigma,
        early_termination: false,
        s_th: 0.0,
        dtw_band: cfg.awet.dtw_band as i32,
        expert_prefixes: Vec::new(),
        run_seed: cfg.seed,
        seed_stride: MAX_ACTOR_ID as u64,
        policy_version: 0,
        lockstep: cfg.service.lockstep,
        shm_rollouts,
        shm_weights,
        next_episode: 0,
    }
}

/// Starts the shared-memory transport on its own thread (iceoryx2 ports stay on the thread that
/// made them), when shm is on; returns the inbox for the weights it publishes.
fn spawn_shm(cfg: &Config, shared: &Arc<Shared>, bound: SocketAddr) -> Result<Option<std::sync::mpsc::Sender<Arc<pb::PolicyWeights>>>, TrainError> {
    if !cfg.service.shm {
        return Ok(None);
    }
    let (tx, rx) = std::sync::mpsc::channel();
    let shared = shared.clone();
    let (max_actors, buffer) = (cfg.service.shm_max_actors, cfg.service.shm_buffer);
    let port = bound.port();
    let (ready_tx, ready_rx) = std::sync::mpsc::channel();
    std::thread::Builder::new()
        .name("shm".into())
        .spawn(move || crate::shm::serve(&shared, port, max_actors, buffer, rx, ready_tx))
        .map_err(|e| TrainError::Listen(bound.to_string(), e.to_string()))?;
    match ready_rx.recv() {
        Ok(Ok(())) => Ok(Some(tx)),
        Ok(Err(e)) => Err(TrainError::Listen(format!("shared memory {}", awet_proto::shm::rollout_service(port)), e)),
        Err(_) => Err(TrainError::Listen(bound.to_string(), "the shared-memory thread stopped".into())),
    }
}

/// The gRPC server (the learner, health and reflection), running on the tokio runtime.
struct Server {
    task: tokio::task::JoinHandle<Result<(), tonic::transport::Error>>,
    stop: tokio::sync::oneshot::Sender<()>,
}

impl Server {
    fn spawn(runtime: &tokio::runtime::Runtime, cfg: &Config, shared: &Arc<Shared>, listener: tokio::net::TcpListener, bound: SocketAddr) -> Result<Server, TrainError> {
        let (health, health_service) = tonic_health::server::health_reporter();
        let reflection = tonic_reflection::server::Builder::configure()
            .register_encoded_file_descriptor_set(awet_proto::FILE_DESCRIPTOR_SET)
            .build_v1()
            .map_err(|e| TrainError::Listen(bound.to_string(), e.to_string()))?;
        let limit = cfg.service.max_message_mib * 1024 * 1024;
        let service = LearnerServer::new(LearnerService { shared: shared.clone() }).max_decoding_message_size(limit).max_encoding_message_size(limit);
        let (stop, stop_rx) = tokio::sync::oneshot::channel::<()>();
        // TCP_NODELAY: without it a rollout's last segment waits for the actor's delayed ACK,
        // about 40 ms (measured by the transport benchmark).
        let task = runtime.spawn(async move {
            health.set_serving::<LearnerServer<LearnerService>>().await;
            tonic::transport::Server::builder()
                .add_service(health_service)
                .add_service(reflection)
                .add_service(service)
                .serve_with_incoming_shutdown(TcpIncoming::from(listener).with_nodelay(Some(true)), async {
                    let _ = stop_rx.await;
                })
                .await
        });
        Ok(Server { task, stop })
    }

    /// Gives actors a moment to read the final weights and acks, then stops serving.
    fn stop(self, runtime: tokio::runtime::Runtime) {
        std::thread::sleep(Duration::from_millis(500));
        let _ = self.stop.send(());
        // Graceful shutdown waits for open connections; a client that keeps one open gets 2 s.
        let _ = runtime.block_on(async { tokio::time::timeout(Duration::from_secs(2), self.task).await });
        runtime.shutdown_timeout(Duration::from_secs(1));
    }
}

/// The default run directory of a config.
pub fn default_run_dir(cfg: &Config) -> PathBuf {
    PathBuf::from(format!("runs/{}-seed{}", cfg.task, cfg.seed))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rollout(actor_id: u32, episode: u64) -> Incoming {
        let (t, o, a) = (50, 10, 2);
        Incoming {
            actor_id,
            episode,
            episode_seed: episode,
            policy_version: 0,
            kept: true,
            dtw: -1.0,
            episode_return: 0.0,
            steps: t,
            obs: vec![0.0; t * o],
            act: vec![0.0; t * a],
            rew: vec![0.0; t],
            next_obs: vec![0.0; t * o],
            discarded_since_last: 0,
        }
    }

    fn wait_until(shared: &Shared, what: impl Fn(&State) -> bool) {
        let t0 = Instant::now();
        while !what(&shared.lock()) {
            assert!(t0.elapsed() < Duration::from_secs(10), "timed out");
            std::thread::sleep(Duration::from_millis(5));
        }
    }

    /// Rollouts held back by `max_ahead_steps` are stored in the order they arrived, whichever
    /// thread wakes first, so no actor can be starved by another.
    #[test]
    fn held_rollouts_are_stored_in_arrival_order() {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../deploy/configs/reacher.toml");
        let cfg = Config::load(&path, &["service.max_ahead_steps=50".to_owned()]).expect("config");
        let shared = Arc::new(Shared::new(&cfg, 10, 2, Instant::now()));
        *shared.register.lock().unwrap() = Some(pb::RegisterReply::default());
        for id in [0, 1] {
            shared.register(id, "grpc").expect("register");
        }
        shared.ingest(rollout(0, 0)).expect("the first rollout is stored at once");
        // 50 steps ahead of the updates: each of these waits. Actor 0 sends two before actor 1's.
        let arrivals = [(0, 1), (0, 2), (1, 0), (0, 3)];
        let mut handles = Vec::new();
        for (n, &(id, ep)) in arrivals.iter().enumerate() {
            let s = Arc::clone(&shared);
            handles.push(std::thread::spawn(move || s.ingest(rollout(id, ep))));
            wait_until(&shared, |st| st.waiting.len() == n + 1);
        }
        let mut stored = Vec::new();
        for k in 2..=arrivals.len() as u64 + 1 {
            // The trainer catches up; exactly one held rollout fits.
            {
                let mut st = shared.lock();
                st.updates = st.steps_kept;
            }
            shared.changed.notify_all();
            wait_until(&shared, |st| st.episodes_kept == k);
            let st = shared.lock();
            let last = st.pending.back().expect("a line");
            stored.push((last.actor, last.episode));
        }
        for h in handles {
            h.join().expect("thread").expect("stored");
        }
        assert_eq!(stored, arrivals);
        assert!(shared.lock().waiting.is_empty());
    }
}
