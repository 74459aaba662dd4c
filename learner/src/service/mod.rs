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

mod broadcast;
mod evaluator;
mod grpc;
mod ingest;
mod shm;
mod state;

use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::{Duration, Instant};

use awet_common::eval::evaluate;
use awet_common::mlp::MlpPolicy;
use awet_common::protocol::{Assignment, Shape, ShmServices};
use awet_common::shutdown::Shutdown;
use awet_common::tasks::{AnyEnv, Env};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use tracing::{info, info_span};

use crate::agent::Agent;
use crate::buffer::Batch;
use crate::config::Config;
use crate::error::TrainError;
use crate::offline::{early_termination, offline_stage, Offline, Phase};
use crate::report::{Report, Summary};
use crate::rundir::{io_error, RunDir};

use broadcast::Broadcast;
use evaluator::{log_eval, Evaluator};
use grpc::Server;
pub use grpc::LearnerService;
pub use ingest::IngestError;
pub use state::{Refusal, Shared, MAX_ACTOR_ID};
use state::{metrics_line, IngestLine, Work};

/// Runs the learner as a service: offline stage, serve, train until the budget is kept, write
/// the run directory, tell the actors to stop. A requested `shutdown` ends the run early and
/// cleanly (see [`finish_stopped`]) with [`TrainError::Stopped`].
pub fn run(cfg: &Config, run_dir: &Path, shutdown: &Shutdown) -> Result<Report, TrainError> {
    let start = Instant::now();
    let mut out = RunDir::create(cfg, run_dir, start)?;
    let env = AnyEnv::new(cfg.task)?;
    let (obs_dim, act_dim) = (env.spec().obs_dim, env.spec().act_dim());
    let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed);
    let mut agent = Agent::new(cfg, obs_dim, act_dim);
    let mut service = Service::start(cfg, obs_dim, act_dim, start, shutdown)?;
    let (shared, bound) = (service.shared.clone(), service.bound);
    write_address(run_dir, bound)?;
    info!("serving on {bound} (gRPC{})", if cfg.service.shm { " and shared memory" } else { "" });

    // The offline stage, with status served (its phases show); registration opens after it.
    let Offline { expert, threshold, seconds: offline_seconds } =
        info_span!("offline").in_scope(|| offline_stage(cfg, &mut agent, &mut rng, shutdown, &mut |p| shared.lock().phase = p))?;
    let et = early_termination(cfg, expert.as_ref(), threshold, obs_dim);
    let reply = Assignment { early_termination: et, ..assignment(cfg, obs_dim, act_dim, Some(bound.port())) };
    {
        let mut st = shared.lock();
        st.phase = Phase::Online;
        st.expert_len = expert.as_ref().map_or(0, |e| e.len());
    }
    service.open(&agent.policy(), reply);
    let broadcast = &mut service.broadcast;

    // The trainer loop.
    let _online = info_span!("online").entered();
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
        match shared.wait_for_work(broadcast.since > 0) {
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
            log_eval(&shared, &mut out, budget, done?)?;
        }
    }
    let stopped = shared.lock().stop_requested;
    if stopped {
        evaluator.abandon();
    } else {
        for done in evaluator.finish() {
            log_eval(&shared, &mut out, budget, done?)?;
        }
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
    if stopped {
        return finish_stopped(service, &mut out, &policy, agent.updates());
    }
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
    shared.wait_for_goodbyes(GOODBYES);
    let report = out.finish(Report {
        episodes: kept as usize,
        discarded: discarded as usize,
        updates: agent.updates(),
        s_th: threshold,
        offline_seconds,
        ..Report::from_eval(cfg, &fin)
    })?;
    write_status(&shared, run_dir)?;
    info!(
        "done: {kept} episodes kept, {discarded} discarded by actors; success {:.0}%, return {:.2}; {:.0} s; run directory {}",
        100.0 * report.success_rate,
        report.mean_return,
        report.wall_seconds,
        run_dir.display()
    );
    service.stop();
    Ok(report)
}

/// Writes the final status to `RUN_DIR/status.json` (the object `awet status --json` prints).
fn write_status(shared: &Shared, run_dir: &Path) -> Result<(), TrainError> {
    let json = serde_json::to_string(&shared.status()).map_err(std::io::Error::other).map_err(io_error(run_dir))?;
    std::fs::write(run_dir.join("status.json"), json).map_err(io_error(run_dir))
}

/// What registration assigns every actor of `cfg` (its shared-memory services named after the
/// gRPC `port`), before the offline stage adds the ET check.
pub fn assignment(cfg: &Config, obs_dim: usize, act_dim: usize, port: Option<u16>) -> Assignment {
    Assignment {
        task: cfg.task,
        shape: Shape { steps: cfg.online.episode_steps, obs_dim, act_dim },
        exploration_sigma: cfg.online.exploration_sigma,
        early_termination: None,
        run_seed: cfg.seed,
        seed_stride: MAX_ACTOR_ID as u64,
        policy_version: 0,
        lockstep: cfg.service.lockstep,
        shm: port.filter(|_| cfg.service.shm).map(|p| ShmServices { rollouts: awet_proto::shm::rollout_service(p), weights: awet_proto::shm::weights_service(p) }),
        next_episode: 0,
    }
}

/// Writes the bound address to `RUN_DIR/address` (one line, `IP:PORT`), by a rename, so a
/// reader sees the whole line or no file: how scripts and tests find a learner started on port 0.
fn write_address(run_dir: &Path, bound: SocketAddr) -> Result<(), TrainError> {
    let (tmp, path) = (run_dir.join("address.tmp"), run_dir.join("address"));
    std::fs::write(&tmp, format!("{bound}\n")).and_then(|()| std::fs::rename(&tmp, &path)).map_err(io_error(run_dir))
}

/// How long the end of a run waits for the actors' goodbyes, and how long a stopped one does.
const GOODBYES: Duration = Duration::from_secs(60);
const GOODBYES_STOPPED: Duration = Duration::from_secs(2);

/// The end of a run stopped on request: tells the actors it is over (final weights with
/// `done`), waits briefly for their goodbyes, writes `status.json` (phase `stopped`) beside the
/// metrics and the policy already written, and stops serving. No final evaluation, no
/// `report.json`: the run did not reach its budget.
fn finish_stopped(service: Service, out: &mut RunDir, policy: &MlpPolicy, updates: u64) -> Result<Report, TrainError> {
    let shared = service.shared.clone();
    let (kept, discarded) = {
        let mut st = shared.lock();
        st.phase = Phase::Stopped;
        st.done = true;
        (st.episodes_kept, st.episodes_discarded)
    };
    shared.changed.notify_all();
    let version = service.broadcast.version + 1;
    service.broadcast.send(&shared, policy, version, updates, true);
    shared.wait_for_goodbyes(GOODBYES_STOPPED);
    out.flush()?;
    write_status(&shared, out.path())?;
    info!("stopped on request: {kept} episodes kept, {discarded} discarded by actors; policy written, no final evaluation; run directory {}", out.path().display());
    service.stop();
    Err(TrainError::Stopped { kept })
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
    /// retry until [`Service::open`]. Once `shutdown` is requested the trainer loop hears it
    /// (as [`Work::Stop`]).
    pub fn start(cfg: &Config, obs_dim: usize, act_dim: usize, start: Instant, shutdown: &Shutdown) -> Result<Service, TrainError> {
        let listen_error = |e: String| TrainError::Listen(cfg.service.listen.clone(), e);
        let addr: SocketAddr = cfg.service.listen.parse().map_err(|_| listen_error("not an address".into()))?;
        let runtime = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build().map_err(|e| listen_error(e.to_string()))?;
        let listener = runtime.block_on(tokio::net::TcpListener::bind(addr)).map_err(|e| listen_error(e.to_string()))?;
        let bound = listener.local_addr().map_err(|e| listen_error(e.to_string()))?;
        let shared = Arc::new(Shared::new(cfg, obs_dim, act_dim, start));
        spawn_shm(cfg, &shared, bound)?;
        let broadcast = Broadcast { version: 0, since: 0 };
        let server = Server::spawn(&runtime, cfg, &shared, listener, bound)?;
        let (stop, watched) = (shutdown.clone(), Arc::clone(&shared));
        runtime.spawn(async move {
            stop.wait().await;
            watched.request_stop();
        });
        Ok(Service { shared, bound, broadcast, server, runtime })
    }

    /// Publishes the first policy (version 0) and opens registration with `reply`.
    pub fn open(&mut self, policy: &MlpPolicy, reply: Assignment) {
        self.broadcast.send(&self.shared, policy, 0, 0, false);
        *self.shared.register.lock().unwrap_or_else(|p| p.into_inner()) = Some(reply);
    }

    /// Stops serving (after a moment for actors to read the final weights and acks).
    pub fn stop(self) {
        self.server.stop(self.runtime);
    }
}

/// Starts the shared-memory transport on its own thread (iceoryx2 ports stay on the thread that
/// made them), when shm is on; it reads the weights from the same `watch` as gRPC.
fn spawn_shm(cfg: &Config, shared: &Arc<Shared>, bound: SocketAddr) -> Result<(), TrainError> {
    if !cfg.service.shm {
        return Ok(());
    }
    let rx = shared.weights();
    let shared = shared.clone();
    let (max_actors, buffer) = (cfg.service.shm_max_actors, cfg.service.shm_buffer);
    let port = bound.port();
    let (ready_tx, ready_rx) = std::sync::mpsc::channel();
    std::thread::Builder::new()
        .name("shm".into())
        .spawn(move || shm::serve(&shared, port, max_actors, buffer, rx, ready_tx))
        .map_err(|e| TrainError::Listen(bound.to_string(), e.to_string()))?;
    match ready_rx.recv() {
        Ok(Ok(())) => Ok(()),
        Ok(Err(e)) => Err(TrainError::Listen(format!("shared memory {}", awet_proto::shm::rollout_service(port)), e)),
        Err(_) => Err(TrainError::Listen(bound.to_string(), "the shared-memory thread stopped".into())),
    }
}

/// The default run directory of a config.
pub fn default_run_dir(cfg: &Config) -> PathBuf {
    PathBuf::from(format!("runs/{}-seed{}", cfg.task, cfg.seed))
}
