mod broadcast;
mod evaluator;
mod grpc;
mod inbox;
mod ingest;
mod owner;
mod replay;
mod resume;
mod shm;
mod state;

use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use awet_common::eval::evaluate;
use awet_common::mlp::MlpPolicy;
use awet_common::protocol::{Assignment, Shape};
use awet_common::shutdown::Shutdown;
use awet_common::tasks::{AnyEnv, Env};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use tracing::{info, info_span};

use crate::agent::Agent;
use crate::buffer::Batch;
use crate::config::Config;
use crate::error::TrainError;
use crate::offline::{early_termination, offline_stage, Phase};
use crate::report::{Report, Summary};
use crate::rundir::{io_error, RunDir};

use broadcast::Broadcast;
use evaluator::{log_eval, Evaluator};
use grpc::Server;
use inbox::{Snapshot, QUEUED_ROLLOUTS};
use state::{metrics_line, State, Work};

pub use grpc::LearnerService;
pub use inbox::Inbox;
pub use ingest::IngestError;
pub use owner::Owner;
pub use replay::{Mismatch, Origin, Replay, Verdict};
pub use state::{IngestLine, Refusal, MAX_ACTOR_ID};

/// Runs the learner as a service: offline stage, serve, train until the budget is kept, write
/// the run directory, tell the actors to stop. With `resume`, it continues the run in
/// `run_dir` from its newest valid checkpoint instead (see [`resume`]). Checkpoints are written
/// after the offline stage, every `checkpoint.every` kept episodes and on a requested stop. A
/// requested `shutdown` ends the run early and cleanly (see [`finish_stopped`]) with
/// [`TrainError::Stopped`].
pub fn run(cfg: &Config, run_dir: &Path, resume: bool, shutdown: &Shutdown) -> Result<Report, TrainError> {
    let start = Instant::now();
    let _lock = crate::rundir::lock(run_dir)?;
    let found = if resume { crate::rundir::to_resume(run_dir)? } else { None };
    let fresh_out = if found.is_none() { Some(RunDir::create(cfg, run_dir, start)?) } else { None };
    let env = AnyEnv::new(cfg.task)?;
    let (obs_dim, act_dim) = (env.spec().obs_dim, env.spec().act_dim());
    let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed);
    let mut agent = Agent::new(cfg, obs_dim, act_dim);
    let (mut service, mut owner) = Service::start(cfg, obs_dim, act_dim, start, shutdown)?;
    let bound = service.bound;
    write_address(run_dir, bound)?;
    info!("serving on {bound} (gRPC{})", if cfg.service.shm { " and shared memory" } else { "" });
    let mut evaluator = Evaluator::spawn(cfg)?;
    let (mut out, offline, mut looping, first_version) = match (found, fresh_out) {
        (Some((path, c)), _) => {
            let r = resume::restore(cfg, run_dir, &path, &c, &mut owner.st, &mut agent, &mut rng)?;
            info!("resumed from {}: {} episodes kept, {} updates; policy versions go on from v{}", path.display(), owner.st.episodes_kept, agent.updates(), r.version);
            for (kept, updates, policy) in r.evaluations {
                evaluator.submit(kept, updates, policy);
            }
            (r.out, r.offline, r.looping, r.version)
        }
        (None, Some(out)) => {
            // The offline stage, with status served (its phases show); registration opens after it.
            let offline = info_span!("offline").in_scope(|| offline_stage(cfg, &mut agent, &mut rng, shutdown, &mut |p| owner.set_phase(p)))?;
            if offline.expert.is_some() {
                // Where the offline stage leaves the policy: the learning curve's first point, as
                // in the single-process trainer (on the evaluator's thread, while the actors start).
                evaluator.submit(0, agent.updates(), agent.policy());
            }
            (out, offline, resume::LoopState { next_eval: cfg.eval.every as u64, ..Default::default() }, 0)
        }
        (None, None) => unreachable!("a run directory is made when there is nothing to resume"),
    };
    let (expert, threshold, offline_seconds) = (offline.expert.as_ref(), offline.threshold, offline.seconds);
    let et = early_termination(cfg, expert, threshold, obs_dim);
    owner.st.expert_len = expert.map_or(0, |e| e.len());
    owner.st.envelope = expert.map(|d_e| ingest::Envelope::around(d_e, cfg.trust.obs_margin));
    service.open_at(&mut owner, &agent.policy(), Assignment { early_termination: et, ..assignment(cfg, obs_dim, act_dim) }, first_version, agent.updates());
    // Restored shared-memory actors do not register again (their transport does not notice the
    // restart): their rollout services are served from the start.
    let shm_actors: Vec<u32> = owner.st.actors.iter().filter(|(_, r)| r.resumed && r.transport == awet_common::protocol::TransportKind::Shm).map(|(&id, _)| id).collect();
    for id in shm_actors {
        if let Err(e) = service.runtime.block_on(service.inbox.open_shm(id)) {
            tracing::warn!("shared-memory actor {id} of the checkpoint: {e}");
        }
    }
    let writer = crate::checkpoint::Writer::new(crate::checkpoint::folder(run_dir));
    let budget = cfg.online.episodes as u64;
    // Writes a checkpoint once the evaluations asked for so far are logged.
    let checkpoint = |index: u64, out: &mut RunDir, owner: &mut Owner, evaluator: &mut Evaluator, agent: &Agent, rng: &ChaCha8Rng, looping: &resume::LoopState| -> Result<(), TrainError> {
        let t0 = Instant::now();
        for done in evaluator.finished() {
            log_eval(owner, out, budget, done?)?;
        }
        let waiting: Vec<_> = evaluator.in_flight().collect();
        let c = resume::snapshot(cfg, out, &owner.st, agent, rng, &offline, looping, &waiting)?;
        tracing::debug!("checkpoint {index}: {:.1} ms of snapshot, {} evaluations in flight kept", 1e3 * t0.elapsed().as_secs_f64(), waiting.len());
        writer.submit(c, index);
        owner.st.checkpoint_at = Some(Instant::now());
        Ok(())
    };
    if first_version == 0 {
        checkpoint(0, &mut out, &mut owner, &mut evaluator, &agent, &rng, &looping)?;
    }
    let broadcast = &mut service.broadcast;
    broadcast.since = looping.weights_since;

    // The trainer loop: the one owner answers every message between updates.
    let _online = info_span!("online").entered();
    let mut eval_env = AnyEnv::new(cfg.task)?;
    let (mut batch_a, mut batch_e) = (Batch::default(), Batch::default());
    let t = cfg.online.episode_steps as u64;
    loop {
        match owner.next_work(broadcast.since > 0) {
            Work::Update => {}
            Work::Publish => {
                broadcast.next(&mut owner, &agent.policy(), agent.updates());
                continue;
            }
            Work::Stop | Work::Wait => {
                if broadcast.since > 0 {
                    broadcast.next(&mut owner, &agent.policy(), agent.updates());
                }
                break;
            }
        }
        agent.sample(&mut rng, &owner.st.d_a, expert, &mut batch_a, &mut batch_e);
        let m = agent.update(&batch_a, &batch_e);
        looping.sum.add(&m);
        broadcast.since += 1;
        let updates = agent.updates();
        // Lockstep publishes only when caught up: the actor's next episode uses all updates.
        if !cfg.service.lockstep && broadcast.since >= cfg.service.weights_every {
            broadcast.next(&mut owner, &agent.policy(), updates);
        }
        owner.st.record_update(updates, m, &mut looping.line_episode);
        owner.publish();
        // The episode whose updates are now complete is logged.
        if let Some(ep) = looping.line_episode.take_if(|ep| updates >= owner.st.update_target(ep.kept_index * t)) {
            let kept_index = ep.kept_index;
            out.metric(&metrics_line(&std::mem::take(&mut looping.sum), ep, updates, out.elapsed()))?;
            if kept_index >= looping.next_eval && kept_index < budget {
                looping.next_eval += cfg.eval.every as u64;
                evaluator.submit(kept_index, updates, agent.policy());
            }
            if kept_index % cfg.checkpoint.every as u64 == 0 && kept_index < budget {
                looping.weights_since = broadcast.since;
                checkpoint(kept_index, &mut out, &mut owner, &mut evaluator, &agent, &rng, &looping)?;
            }
        }
        for done in evaluator.finished() {
            log_eval(&mut owner, &mut out, budget, done?)?;
        }
    }
    let stopped = owner.st.stop_requested;
    if stopped {
        // What a resumed run continues from: the episodes stored but not yet logged stay in it.
        looping.weights_since = broadcast.since;
        checkpoint(owner.st.episodes_kept, &mut out, &mut owner, &mut evaluator, &agent, &rng, &looping)?;
        evaluator.abandon();
    } else {
        for done in evaluator.finish() {
            log_eval(&mut owner, &mut out, budget, done?)?;
        }
    }
    writer.finish();
    // Episodes whose updates finished with the last one.
    if let Some(ep) = looping.line_episode.take() {
        out.metric(&metrics_line(&looping.sum, ep, agent.updates(), out.elapsed()))?;
    }
    for ep in std::mem::take(&mut owner.st.pending) {
        out.metric(&metrics_line(&Summary::default(), ep, agent.updates(), out.elapsed()))?;
    }

    let mut policy = agent.policy();
    out.save_policy(&policy, eval_env.spec())?;
    let counts = |r: Report, owner: &Owner| Report {
        episodes: owner.st.episodes_kept as usize,
        discarded: owner.st.episodes_discarded as usize,
        updates: agent.updates(),
        s_th: threshold,
        offline_seconds,
        lost_after_checkpoint: owner.st.lost_after_checkpoint,
        ..r
    };
    if stopped {
        out.finish(counts(Report { status: crate::report::Status::Interrupted, ..Report::from_eval(cfg, &awet_common::eval::EvalReport::default()) }, &owner))?;
        return finish_stopped(service, owner, &mut out, &policy, agent.updates());
    }
    let fin = evaluate(&mut eval_env, &mut policy, cfg.eval.episodes, cfg.seed);
    owner.st.last_eval = Some((fin.success_rate, owner.st.episodes_kept));
    owner.finish(Phase::Done);
    let (kept, discarded) = (owner.st.episodes_kept, owner.st.episodes_discarded);
    out.eval(kept as usize, agent.updates(), &fin)?;
    broadcast.send(&policy, broadcast.version + 1, agent.updates(), true);
    owner.wait_for_goodbyes(GOODBYES);
    let report = out.finish(counts(Report::from_eval(cfg, &fin), &owner))?;
    write_status(&owner, run_dir)?;
    info!(
        "done: {kept} episodes kept, {discarded} discarded by actors; success {:.0}%, return {:.2}; {:.0} s; run directory {}",
        100.0 * report.success_rate,
        report.mean_return,
        report.wall_seconds,
        run_dir.display()
    );
    service.stop(owner);
    Ok(report)
}

/// Writes the final status to `RUN_DIR/status.json` (the object `awet status --json` prints).
fn write_status(owner: &Owner, run_dir: &Path) -> Result<(), TrainError> {
    let json = serde_json::to_string(&owner.st.status()).map_err(std::io::Error::other).map_err(io_error(run_dir))?;
    std::fs::write(run_dir.join("status.json"), json).map_err(io_error(run_dir))
}

/// What registration assigns every actor of `cfg`, before the offline stage adds the ET check
/// (and the gRPC edge a shared-memory actor's own services).
pub fn assignment(cfg: &Config, obs_dim: usize, act_dim: usize) -> Assignment {
    Assignment {
        task: cfg.task,
        shape: Shape { steps: cfg.online.episode_steps, obs_dim, act_dim },
        exploration_sigma: cfg.online.exploration_sigma,
        early_termination: None,
        run_seed: cfg.seed,
        seed_stride: MAX_ACTOR_ID as u64,
        policy_version: 0,
        lockstep: cfg.service.lockstep,
        shm: None,
        next_episode: 0,
        // Each registration draws its own.
        session: awet_common::protocol::SessionKey(0),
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
fn finish_stopped(service: Service, mut owner: Owner, out: &mut RunDir, policy: &MlpPolicy, updates: u64) -> Result<Report, TrainError> {
    owner.finish(Phase::Stopped);
    let (kept, discarded) = (owner.st.episodes_kept, owner.st.episodes_discarded);
    service.broadcast.send(policy, service.broadcast.version + 1, updates, true);
    owner.wait_for_goodbyes(GOODBYES_STOPPED);
    out.flush()?;
    write_status(&owner, out.path())?;
    info!("stopped on request: {kept} episodes kept, {discarded} discarded by actors; policy written, no final evaluation; run directory {}", out.path().display());
    service.stop(owner);
    Err(TrainError::Stopped { kept })
}

/// A serving learner without its trainer: the edges (the gRPC server with health and
/// reflection, the shared-memory thread) and the broadcast. The state they feed is the
/// [`Owner`] that [`Service::start`] returns beside it. Registration opens with
/// [`Service::open`].
pub struct Service {
    pub inbox: Inbox,
    /// The address the gRPC server listens on.
    pub bound: SocketAddr,
    broadcast: Broadcast,
    /// Before `server` and `runtime`: dropped first, the shared-memory thread stops while the
    /// runtime it uses is still there.
    shm: Option<ShmThread>,
    server: Server,
    runtime: tokio::runtime::Runtime,
}

/// The shared-memory thread, stopped and joined on drop: its iceoryx2 services are named after
/// the listen port, so they must be gone before the port is given back (a later learner in the
/// same process that is given that port makes them again; while they lived, it could not).
struct ShmThread {
    stop: std::sync::Arc<std::sync::atomic::AtomicBool>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl Drop for ShmThread {
    fn drop(&mut self) {
        self.stop.store(true, std::sync::atomic::Ordering::Release);
        if let Some(thread) = self.thread.take()
            && thread.join().is_err()
        {
            tracing::error!("the shared-memory thread panicked");
        }
    }
}

impl std::fmt::Debug for Service {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Service").field("bound", &self.bound).finish_non_exhaustive()
    }
}

impl Service {
    /// Binds `service.listen` and starts serving status; actors that register are told to
    /// retry until [`Service::open`]. The owner hears a requested `shutdown` (as [`Work::Stop`]).
    pub fn start(cfg: &Config, obs_dim: usize, act_dim: usize, start: Instant, shutdown: &Shutdown) -> Result<(Service, Owner), TrainError> {
        let addr = cfg.service.listen;
        let listen_error = |e: String| TrainError::Listen(addr.to_string(), e);
        let runtime = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build().map_err(|e| listen_error(e.to_string()))?;
        let listener = runtime.block_on(tokio::net::TcpListener::bind(addr)).map_err(|e| listen_error(e.to_string()))?;
        let bound = listener.local_addr().map_err(|e| listen_error(e.to_string()))?;
        let st = State::new(cfg, obs_dim, act_dim, start);
        let replay = std::sync::Arc::new(Replay::new(&cfg.trust));
        let (broadcast, weights) = Broadcast::new(std::sync::Arc::clone(&replay));
        let first = Snapshot { status: st.status(), done: false, open: false, at: Instant::now(), last: st.last, checkpoint_at: None };
        let (shm_tx, shm_rx) = std::sync::mpsc::channel();
        let (inbox, queues) = inbox::inbox(st.shape, QUEUED_ROLLOUTS, first, weights, cfg.service.shm.then_some(shm_tx), std::sync::Arc::clone(&replay));
        let owner = Owner::new(st, queues, runtime.handle().clone(), shutdown.clone());
        let shm = spawn_shm(cfg, &inbox, runtime.handle().clone(), bound, shm_rx)?;
        let server = Server::spawn(&runtime, cfg, &inbox, listener, bound)?;
        if let Some(addr) = cfg.service.metrics {
            let exporter = crate::metrics::Exporter::serve(addr, runtime.handle())?;
            info!("metrics (Prometheus) on http://{}/metrics", exporter.addr);
            let feed = inbox.clone();
            runtime.spawn(async move { feed.feed_metrics(exporter).await });
        }
        Ok((Service { inbox, bound, broadcast, shm, server, runtime }, owner))
    }

    /// Publishes the first policy (version 0) and opens registration with `assignment`.
    pub fn open(&mut self, owner: &mut Owner, policy: &MlpPolicy, assignment: Assignment) {
        self.open_at(owner, policy, assignment, 0, 0);
    }

    /// [`Service::open`] with the policy published as `version` after `updates` updates (a
    /// resumed run).
    fn open_at(&mut self, owner: &mut Owner, policy: &MlpPolicy, assignment: Assignment, version: u64, updates: u64) {
        self.broadcast.version = version;
        owner.st.version = version;
        if !self.broadcast.send(policy, version, updates, false) {
            tracing::error!("the offline stage left a policy with a non-finite weight: not broadcast, actors get no weights");
        }
        owner.st.phase = Phase::Online;
        self.broadcast.replay.open(&assignment);
        owner.st.assignment = Some(assignment);
        // Silence counts from here (actors could not register before).
        owner.st.heard();
        owner.publish();
    }

    /// Sends a policy version to both transports (the trainer loop's broadcast does this in a
    /// run; tools and tests that serve without one call it).
    pub fn send_weights(&self, policy: &MlpPolicy, version: u64, updates: u64, done: bool) {
        self.broadcast.send(policy, version, updates, done);
    }

    /// Waits until at least `n` episodes are in D_A (or `timeout` passes); returns how many
    /// are. The owner must be serving on another thread.
    pub fn wait_until_kept(&self, n: u64, timeout: Duration) -> u64 {
        self.runtime.block_on(self.inbox.wait_until_kept(n, timeout))
    }

    /// Stops serving: the owner goes first (what still waits for it is answered "finished"),
    /// then, after a moment for actors to read the final weights and acks, the shared-memory
    /// thread and the server.
    pub fn stop(self, owner: Owner) {
        drop(owner);
        std::thread::sleep(Duration::from_millis(500));
        drop(self.shm);
        self.server.stop(self.runtime);
    }
}

/// Starts the shared-memory transport on its own thread (iceoryx2 ports stay on the thread that
/// made them), when shm is on; it reads the weights from the same `watch` as gRPC.
fn spawn_shm(cfg: &Config, inbox: &Inbox, runtime: tokio::runtime::Handle, bound: SocketAddr, opens: std::sync::mpsc::Receiver<inbox::ShmOpen>) -> Result<Option<ShmThread>, TrainError> {
    if !cfg.service.shm {
        return Ok(None);
    }
    let inbox = inbox.clone();
    let (max_actors, buffer) = (cfg.service.shm_max_actors, cfg.service.shm_buffer);
    let port = bound.port();
    let (ready_tx, ready_rx) = std::sync::mpsc::channel();
    let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let stopped = std::sync::Arc::clone(&stop);
    let thread = std::thread::Builder::new()
        .name("shm".into())
        .spawn(move || shm::serve(&inbox, &runtime, port, (max_actors, buffer), &opens, ready_tx, &stopped))
        .map_err(|e| TrainError::Listen(bound.to_string(), e.to_string()))?;
    let shm = ShmThread { stop, thread: Some(thread) };
    match ready_rx.recv() {
        Ok(Ok(())) => Ok(Some(shm)),
        Ok(Err(e)) => Err(TrainError::Listen(format!("shared memory awet/{port}/*"), e)),
        Err(_) => Err(TrainError::Listen(bound.to_string(), "the shared-memory thread stopped".into())),
    }
}

/// The default run directory of a config.
pub fn default_run_dir(cfg: &Config) -> PathBuf {
    PathBuf::from(format!("runs/{}-seed{}", cfg.task, cfg.seed))
}
