//! One conformance suite, run on both transports: the same cases through the actor's real
//! `GrpcTransport` and `ShmTransport` into the learner's real service (tonic server, iceoryx2
//! thread, the owner of D_A serving on its own thread, as the trainer loop does between
//! updates). What must hold whichever way a rollout travels: it arrives intact and once; a
//! broken or spoofed one is counted and stores nothing; discard reports count once; goodbyes are
//! heard; the weights arrive as published; after the end, a rollout is refused as late.
//!
//! Where the transports differ by design it is said: gRPC acknowledges each message (a refused
//! rollout is an error at the actor), shared memory does not (the learner counts it alone).

use std::path::Path;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use awet_actor::grpc::{register, spawn_weights, GrpcTransport};
use awet_actor::shm::ShmTransport;
use awet_actor::transport::{Flow, Transport};
use awet_common::mlp::MlpPolicy;
use awet_common::protocol::{Assignment, Discarded, Rollout, RolloutId, SessionKey, Status, TransportKind};
use awet_common::rollout::{Episode, RolloutScratch};
use awet_common::shutdown::Shutdown;
use awet_common::tasks::{AnyEnv, Env, TaskName};
use awet_learner::agent::Agent;
use awet_learner::config::Config;
use awet_learner::offline::Phase;
use awet_learner::service::{assignment, Owner, Service};
use awet_tests::raw::RawCodec;

const T: usize = 10;

/// A learner service without a trainer: the owner serves on its own thread until taken back.
struct Learner {
    service: Service,
    stop: Arc<AtomicBool>,
    serving: Option<JoinHandle<Owner>>,
    rt: tokio::runtime::Runtime,
    url: String,
    policy: MlpPolicy,
    dims: (usize, usize),
}

impl Learner {
    fn start() -> Learner {
        Learner::start_with(&[])
    }

    /// With config overrides beyond the suite's own.
    fn start_with(extra: &[&str]) -> Learner {
        let env = AnyEnv::new(TaskName::Pendulum).expect("pendulum");
        let dims = (env.spec().obs_dim, env.spec().act_dim());
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../deploy/configs/pendulum.toml");
        let mut overrides = ["actors.local=0", "service.listen=\"127.0.0.1:0\"", &format!("online.episode_steps={T}"), "online.episodes=1000"].map(str::to_owned).to_vec();
        overrides.extend(extra.iter().map(|s| (*s).to_owned()));
        let cfg = Config::load(&path, &overrides).unwrap_or_else(|e| panic!("{e}"));
        let (mut service, mut owner) = Service::start(&cfg, dims.0, dims.1, Instant::now(), &Shutdown::new()).unwrap_or_else(|e| panic!("{e}"));
        let policy = Agent::new(&cfg, dims.0, dims.1).policy();
        service.open(&mut owner, &policy, assignment(&cfg, dims.0, dims.1));
        let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(1).enable_all().build().expect("runtime");
        let url = format!("http://{}", service.bound);
        let mut l = Learner { service, stop: Arc::new(AtomicBool::new(false)), serving: None, rt, url, policy, dims };
        l.serve(owner);
        l
    }

    fn serve(&mut self, mut owner: Owner) {
        self.stop.store(false, Ordering::SeqCst);
        let stop = Arc::clone(&self.stop);
        self.serving = Some(std::thread::spawn(move || {
            while !stop.load(Ordering::SeqCst) {
                owner.serve(Duration::from_millis(5));
            }
            owner
        }));
    }

    /// Takes the owner back (it stops serving) to look at what it stored.
    fn owner(&mut self) -> Owner {
        self.stop.store(true, Ordering::SeqCst);
        self.serving.take().expect("serving").join().expect("the owner's thread")
    }

    /// An actor's transport of `kind`, registered as `actor`.
    fn transport(&self, kind: TransportKind, actor: u32) -> Box<dyn Transport> {
        let assigned = self.register(kind, actor);
        self.transport_for(kind, actor, &assigned)
    }

    /// Registers `actor` for `kind` as a new actor does (no previous session).
    fn register(&self, kind: TransportKind, actor: u32) -> Assignment {
        let (_, assigned) = self.rt.block_on(register(&self.url.as_str().into(), actor, kind, None, Duration::from_secs(10))).unwrap_or_else(|e| panic!("{e}"));
        assigned
    }

    /// The transport of the session `assigned`.
    fn transport_for(&self, kind: TransportKind, actor: u32, assigned: &Assignment) -> Box<dyn Transport> {
        let patience = Duration::from_secs(10);
        match kind {
            TransportKind::Shm => Box::new(ShmTransport::open(assigned, patience).unwrap_or_else(|e| panic!("{e}"))),
            TransportKind::Grpc => {
                let feed = spawn_weights(self.rt.handle(), self.url.as_str().into(), actor, assigned.shape, patience);
                Box::new(GrpcTransport::new(self.rt.handle().clone(), &self.url.as_str().into(), actor, assigned, feed, patience))
            }
        }
    }

    /// One registration call as any client can make it: the reply, or the refusal's code.
    fn raw_register(&self, kind: TransportKind, actor: u32, previous: Option<SessionKey>) -> Result<awet_proto::v1::RegisterReply, tonic::Code> {
        use awet_proto::v1 as pb;
        self.rt.block_on(async {
            let mut client = awet_proto::v1::learner_client::LearnerClient::connect(self.url.clone()).await.expect("connect");
            let request = pb::RegisterRequest { actor_id: actor, transport: kind.name().into(), previous_session: previous.map(SessionKey::to_bytes).unwrap_or_default() };
            client.register(request).await.map(tonic::Response::into_inner).map_err(|s| s.code())
        })
    }

    /// One message on its own rollout stream, as any client can send it: the ack's acceptance,
    /// or the refusal's code.
    fn raw_submit(&self, msg: awet_proto::v1::ActorMessage) -> Result<bool, tonic::Code> {
        self.rt.block_on(async {
            let mut client = awet_proto::v1::learner_client::LearnerClient::connect(self.url.clone()).await.expect("connect");
            match client.submit_rollouts(tokio_stream::iter(vec![msg])).await {
                Ok(resp) => match resp.into_inner().message().await {
                    Ok(Some(ack)) => Ok(ack.accepted),
                    Ok(None) => Err(tonic::Code::Ok),
                    Err(s) => Err(s.code()),
                },
                Err(s) => Err(s.code()),
            }
        })
    }

    /// Waits (bounded) until the status satisfies `what`.
    fn wait_for(&self, what: &str, ok: impl Fn(&Status) -> bool) -> Status {
        let start = Instant::now();
        loop {
            let s = self.service.inbox.status();
            if ok(&s) {
                return s;
            }
            assert!(start.elapsed() < Duration::from_secs(20), "{what}: not within 20 s; status {s:?}");
            std::thread::sleep(Duration::from_millis(5));
        }
    }

    fn end(mut self) {
        let owner = self.owner();
        self.service.stop(owner);
    }
}

/// A rollout of `actor`'s episode `episode` whose every value is distinct and exact in f32.
fn rollout(dims: (usize, usize), actor: u32, episode: u64) -> Rollout {
    let (o, a) = dims;
    let v = |n: usize, base: f32| (0..n).map(|i| base + i as f32 / 64.0).collect::<Vec<f32>>();
    let act = (0..T * a).map(|i| (i as f32 / 64.0).min(1.0) - 0.5).collect();
    let rew = v(T, -1.0 - episode as f32);
    Rollout {
        actor,
        episode,
        episode_seed: 1000 + episode,
        policy_version: 0,
        dtw: Some(0.25 + episode as f64),
        episode_return: rew.iter().map(|&r| f64::from(r)).sum(),
        discarded_since_last: 0,
        steps: T,
        obs: v(T * o, episode as f32),
        act,
        rew,
        next_obs: v(T * o, 0.5 + episode as f32),
    }
}

/// Episodes `range` of `actor` under `assigned`, rolled out with `policy` as an actor rolls
/// them out (the episode's own seeds), each claiming policy version 0.
fn episodes(assigned: &Assignment, actor: u32, policy: &MlpPolicy, range: std::ops::Range<u64>) -> Vec<Rollout> {
    let mut env = AnyEnv::new(assigned.task).expect("the task");
    let spec = assigned.rollout_spec();
    range
        .map(|episode| {
            let seeds = assigned.episode_seeds(actor, episode);
            let mut ep = Episode::default();
            seeds.roll_out(&mut env, &mut policy.clone(), &spec, &mut RolloutScratch::default(), &mut ep).expect("roll out");
            assert!(ep.kept, "no ET check here: every episode is kept");
            Rollout::from_episode(RolloutId { actor, episode, episode_seed: seeds.reset, policy_version: 0, discarded_since_last: 0 }, &ep)
        })
        .collect()
}

/// The ways a registered actor (holding its session key) can lie about an episode without
/// breaking any check but the replay, each applied to one of its real episodes `range` in turn:
/// a reward changed (and the return with it, so it is still their sum), an observation changed,
/// a reset seed that is not the episode's; then three episodes past `range` rolled out with
/// another policy than the version they claim. Each comes with the field its replay finds first.
fn tampered(assigned: &Assignment, actor: u32, policy: &MlpPolicy, range: std::ops::Range<u64>) -> Vec<(&'static str, &'static str, Rollout)> {
    let mut out = Vec::new();
    for (k, mut r) in episodes(assigned, actor, policy, range.clone()).into_iter().enumerate() {
        match k % 3 {
            0 => {
                r.rew[3] -= 0.01;
                r.episode_return -= 0.01;
                out.push(("an altered reward", "rewards at step 3", r));
            }
            1 => {
                r.obs[5] += 0.01;
                out.push(("an altered observation", "observations at step 1, dimension 2", r));
            }
            _ => {
                r.episode_seed ^= 1;
                out.push(("a reset seed not the episode's", "episode_seed", r));
            }
        }
    }
    let mut other = policy.clone();
    for v in &mut other.layers[0].weight {
        *v += 0.05;
    }
    let forged = episodes(assigned, actor, &other, range.end..range.end + 3);
    out.extend(forged.into_iter().map(|r| ("another policy than the version it claims", "actions at step 0", r)));
    out
}

/// With every rollout replayed (`trust.verify_fraction_loopback = 1`), an actor's honest
/// episodes match their replays and are stored; each tampered one is caught (the field and
/// step named at gRPC), counted against the actor and stores nothing: 100% detection.
fn replays_take_honest_rollouts_and_catch_tampered_ones(kind: TransportKind) {
    let mut l = Learner::start_with(&["trust.verify_fraction_loopback=1.0", "trust.verify_strikes=1000"]);
    let actor = 9;
    let assigned = l.register(kind, actor);
    let mut t = l.transport_for(kind, actor, &assigned);
    // Sent alternately: episodes 0-8 as rolled out, 9-20 tampered (three of each kind).
    let honest = episodes(&assigned, actor, &l.policy, 0..9);
    let forged = tampered(&assigned, actor, &l.policy, 9..18);
    let mut kinds = std::collections::BTreeMap::new();
    for (k, (what, field, f)) in forged.iter().enumerate() {
        if let Some(r) = honest.get(k) {
            assert_eq!(t.ship(r), Ok(Flow::Continue), "an honest episode");
        }
        *kinds.entry(*what).or_insert(0) += 1;
        let result = t.ship(f);
        match kind {
            TransportKind::Grpc => assert!(result.as_ref().is_err_and(|e| e.contains("replay") && e.contains(field)), "{what}: {result:?}"),
            TransportKind::Shm => assert_eq!(result, Ok(Flow::Continue), "{what}"),
        }
    }
    eprintln!("tampered rollouts sent: {kinds:?}");
    let (n, m) = (honest.len() as u64, forged.len() as u64);
    let s = l.wait_for("every rollout replayed", |s| s.replayed == n + m);
    assert_eq!((s.replay_mismatches, s.rejected), (m, m), "every tampered rollout caught: {s:?}");
    let a = actor_status(&s, actor);
    assert_eq!((a.replayed, a.replay_mismatches, a.rejected, a.kept, a.banned), (n, m, m, n, false));
    assert!(s.replay_seconds > 0.0);
    let owner = l.owner();
    let stored: Vec<u64> = owner.ingested().map(|i| i.episode).collect();
    assert_eq!((stored, owner.agent_buffer().len()), ((0..n).collect(), n as usize * T), "only the honest episodes are in D_A");
    l.serve(owner);
    l.end();
}

/// Past `trust.verify_strikes` mismatches an actor is cut off: its session is revoked (its
/// next rollout, honest or not, is refused), and its id cannot be registered again, with its
/// old key or without one.
fn an_actor_whose_replays_differ_is_cut_off(kind: TransportKind) {
    let l = Learner::start_with(&["trust.verify_fraction_loopback=1.0", "trust.verify_strikes=2"]);
    let actor = 10;
    let assigned = l.register(kind, actor);
    let mut t = l.transport_for(kind, actor, &assigned);
    let honest = episodes(&assigned, actor, &l.policy, 0..3);
    let forged = tampered(&assigned, actor, &l.policy, 3..5);
    assert_eq!(t.ship(&honest[0]), Ok(Flow::Continue));
    for (_, _, f) in &forged[..2] {
        let _ = t.ship(f);
    }
    let s = l.wait_for("cut off", |s| actor_status(s, actor).banned);
    assert_eq!((s.episodes_kept, s.replay_mismatches), (1, 2));
    let result = t.ship(&honest[1]);
    match kind {
        TransportKind::Grpc => assert!(result.as_ref().is_err_and(|e| e.contains("cut off")), "{result:?}"),
        TransportKind::Shm => assert_eq!(result, Ok(Flow::Continue)),
    }
    // A gRPC actor's stream ended with the refusal, and registering again is refused: its
    // rollout never arrived. Sent with the old key on a stream of its own, it is refused too.
    if kind == TransportKind::Grpc {
        let m = awet_common::protocol::ActorMessage::Rollout(honest[2].clone());
        assert_eq!(l.raw_submit(awet_proto::v1::ActorMessage::sealed(&m, assigned.session)), Err(tonic::Code::PermissionDenied));
    }
    let s = l.wait_for("the next rollout refused", |s| s.rejected == 3);
    assert_eq!(s.episodes_kept, 1, "nothing more stored");
    for previous in [None, Some(assigned.session)] {
        assert_eq!(l.raw_register(kind, actor, previous).map(|_| ()), Err(tonic::Code::PermissionDenied), "registration with {previous:?}");
    }
    l.end();
}

fn actor_status(s: &Status, id: u32) -> awet_common::protocol::ActorStatus {
    s.actors.iter().find(|a| a.id == id).cloned().unwrap_or_else(|| panic!("actor {id} in {s:?}"))
}

/// Each case, once per transport.
macro_rules! conformance {
    ($($case:ident),* $(,)?) => {
        mod grpc {
            $(#[test] fn $case() { super::$case(awet_common::protocol::TransportKind::Grpc) })*
        }
        mod shm {
            $(#[test] fn $case() { super::$case(awet_common::protocol::TransportKind::Shm) })*
        }
    };
}

conformance!(
    rollouts_arrive_intact_with_their_identity,
    a_resent_rollout_is_stored_once,
    broken_rollouts_are_counted_and_store_nothing,
    a_spoofed_actor_id_is_refused,
    discard_reports_count_once_and_goodbyes_are_heard,
    impossible_claims_are_refused,
    a_live_session_keeps_its_id,
    a_lapsed_session_frees_its_id,
    weights_arrive_as_published,
    after_the_end_a_rollout_is_refused_as_late,
    replays_take_honest_rollouts_and_catch_tampered_ones,
    an_actor_whose_replays_differ_is_cut_off,
);

fn rollouts_arrive_intact_with_their_identity(kind: TransportKind) {
    let mut l = Learner::start();
    let mut t = l.transport(kind, 3);
    let sent = [rollout(l.dims, 3, 0), rollout(l.dims, 3, 1)];
    for r in &sent {
        assert_eq!(t.ship(r), Ok(Flow::Continue));
    }
    let s = l.wait_for("two stored", |s| s.episodes_kept == 2);
    assert_eq!((actor_status(&s, 3).kept, actor_status(&s, 3).transport), (2, kind));
    let owner = l.owner();
    let d_a = owner.agent_buffer();
    assert_eq!(d_a.len(), 2 * T);
    let (o, a) = l.dims;
    for (k, r) in sent.iter().enumerate() {
        for step in 0..T {
            let (obs, act, rew, next_obs, done) = d_a.transition(k * T + step).expect("stored");
            assert_eq!(obs, &r.obs[step * o..(step + 1) * o]);
            assert_eq!(act, &r.act[step * a..(step + 1) * a]);
            assert_eq!(rew, r.rew[step]);
            assert_eq!(next_obs, &r.next_obs[step * o..(step + 1) * o]);
            assert!(!done, "time_limit = bootstrap stores no terminal step");
        }
    }
    let ids: Vec<_> = owner.ingested().map(|i| (i.actor, i.episode, i.episode_seed, i.policy_version, i.dtw, i.episode_return, i.steps)).collect();
    let want: Vec<_> = sent.iter().map(|r| (r.actor, r.episode, r.episode_seed, r.policy_version, r.dtw, r.episode_return, r.steps)).collect();
    assert_eq!(ids, want);
    l.serve(owner);
    l.end();
}

fn a_resent_rollout_is_stored_once(kind: TransportKind) {
    let mut l = Learner::start();
    let mut t = l.transport(kind, 1);
    let r = rollout(l.dims, 1, 0);
    for _ in 0..3 {
        assert_eq!(t.ship(&r), Ok(Flow::Continue), "a resend is accepted");
    }
    assert_eq!(t.ship(&rollout(l.dims, 1, 1)), Ok(Flow::Continue));
    // One actor's messages arrive in order: once two are stored, the resends were answered.
    let s = l.wait_for("two stored", |s| s.episodes_kept >= 2);
    assert_eq!(s.rejected, 0);
    let owner = l.owner();
    let episodes: Vec<u64> = owner.ingested().map(|i| i.episode).collect();
    assert_eq!((episodes, owner.agent_buffer().len()), (vec![0, 1], 2 * T), "the resends stored nothing");
    l.serve(owner);
    l.end();
}

fn broken_rollouts_are_counted_and_store_nothing(kind: TransportKind) {
    let l = Learner::start();
    let mut t = l.transport(kind, 2);
    let good = rollout(l.dims, 2, 0);
    let mut broken = Vec::new();
    let mut r = good.clone();
    r.obs.pop();
    broken.push(("an observation short", r));
    let mut r = good.clone();
    r.rew[3] = f32::NAN;
    broken.push(("a NaN reward", r));
    let mut r = good.clone();
    r.next_obs[0] = f32::INFINITY;
    broken.push(("an infinite observation", r));
    let mut r = good.clone();
    r.act[1] = 1.5;
    broken.push(("an action outside [-1, 1]", r));
    let mut r = good.clone();
    r.episode_return = f64::NAN;
    broken.push(("a NaN return", r));
    let mut r = good.clone();
    r.dtw = Some(-1.0);
    broken.push(("a negative DTW distance", r));
    let mut r = good.clone();
    r.rew[2] = 0.5;
    broken.push(("a positive reward", r));
    let mut r = good.clone();
    r.episode_return = -12345.0;
    broken.push(("a return that is not the sum of the rewards", r));
    let mut r = good.clone();
    r.policy_version = 1_000_000;
    broken.push(("a policy version from the future", r));
    let n = broken.len() as u64;
    for (what, r) in &broken {
        let result = t.ship(r);
        // gRPC answers each message; shared memory has no answer to give.
        match kind {
            TransportKind::Grpc => assert!(result.is_err(), "{what}: accepted"),
            TransportKind::Shm => assert_eq!(result, Ok(Flow::Continue), "{what}"),
        }
    }
    let s = l.wait_for("every broken rollout counted", |s| s.rejected == n);
    assert_eq!(actor_status(&s, 2).rejected, n, "counted against the actor");
    assert_eq!((s.episodes_kept, s.agent_buffer), (0, 0), "D_A untouched");
    // The transport still works, and the good one is stored.
    assert_eq!(t.ship(&good), Ok(Flow::Continue));
    l.wait_for("the good rollout stored", |s| s.episodes_kept == 1 && s.agent_buffer == T as u64);
    l.end();
}

fn a_spoofed_actor_id_is_refused(kind: TransportKind) {
    let l = Learner::start();
    let mut t = l.transport(kind, 4);
    // Registered as actor 4, shipping as actor 9 (never registered).
    let result = t.ship(&rollout(l.dims, 9, 0));
    if kind == TransportKind::Grpc {
        assert!(result.is_err(), "accepted");
    }
    let s = l.wait_for("the spoofed rollout counted", |s| s.rejected == 1);
    assert_eq!((s.episodes_kept, s.agent_buffer), (0, 0));
    assert!(s.actors.iter().all(|a| a.id != 9), "no record made for the spoofed id");
    l.end();
}

fn discard_reports_count_once_and_goodbyes_are_heard(kind: TransportKind) {
    let l = Learner::start();
    let mut t = l.transport(kind, 5);
    let report = Discarded { actor: 5, count: 3, through: 5, last: false };
    for _ in 0..2 {
        assert_eq!(t.report(&report), Ok(Flow::Continue));
    }
    assert_eq!(t.report(&Discarded { actor: 5, count: 2, through: 9, last: false }), Ok(Flow::Continue));
    l.wait_for("the reports counted", |s| s.episodes_discarded == 5);
    // Discards reported with a rollout count too.
    let mut r = rollout(l.dims, 5, 10);
    r.discarded_since_last = 4;
    assert_eq!(t.ship(&r), Ok(Flow::Continue));
    let s = l.wait_for("the rollout's discards counted", |s| s.episodes_kept == 1);
    assert_eq!((s.episodes_discarded, actor_status(&s, 5).discarded), (9, 9), "the resent report counted once");
    assert!(!actor_status(&s, 5).stopped);
    assert_eq!(t.report(&Discarded { actor: 5, count: 1, through: 11, last: true }), Ok(Flow::Continue));
    let s = l.wait_for("the goodbye heard", |s| actor_status(s, 5).stopped);
    assert_eq!(s.episodes_discarded, 10);
    l.end();
}

/// Values no legal episode holds and counts no actor can have: a reward under the task's floor
/// (an absurd one too), an episode index far past the actor's, more discards than the indices
/// before a rollout hold, a discard report for more episodes than its indices hold or far ahead.
/// Each is refused, counted against the actor, and changes nothing.
fn impossible_claims_are_refused(kind: TransportKind) {
    let l = Learner::start();
    let mut t = l.transport(kind, 8);
    let with_return = |mut r: Rollout| {
        r.episode_return = r.rew.iter().map(|&v| f64::from(v)).sum();
        r
    };
    let mut rollouts = Vec::new();
    let mut r = rollout(l.dims, 8, 0);
    r.rew[1] = -20.0;
    rollouts.push(("a reward under Pendulum's floor", with_return(r)));
    let mut r = rollout(l.dims, 8, 1);
    r.rew[0] = -1e30;
    rollouts.push(("an absurd finite reward", with_return(r)));
    rollouts.push(("an episode index far ahead", rollout(l.dims, 8, 1_000_000)));
    let mut r = rollout(l.dims, 8, 2);
    r.discarded_since_last = 2000;
    rollouts.push(("more discards than the indices before it", r));
    for (what, r) in &rollouts {
        let result = t.ship(r);
        match kind {
            TransportKind::Grpc => assert!(result.is_err(), "{what}: accepted"),
            TransportKind::Shm => assert_eq!(result, Ok(Flow::Continue), "{what}"),
        }
    }
    let reports = [("2000 discards through episode 5", Discarded { actor: 8, count: 2000, through: 5, last: false }), ("a report far ahead", Discarded { actor: 8, count: 1, through: 1_000_000, last: false })];
    for (what, d) in &reports {
        let result = t.report(d);
        match kind {
            TransportKind::Grpc => assert!(result.is_err(), "{what}: accepted"),
            TransportKind::Shm => assert_eq!(result, Ok(Flow::Continue), "{what}"),
        }
    }
    let n = (rollouts.len() + reports.len()) as u64;
    let s = l.wait_for("every impossible claim counted", |s| s.rejected == n);
    assert_eq!(actor_status(&s, 8).rejected, n, "counted against the actor");
    assert_eq!((s.episodes_kept, s.episodes_discarded, s.agent_buffer), (0, 0, 0), "nothing counted or stored");
    // The actor's real episodes go on being taken.
    assert_eq!(t.ship(&rollout(l.dims, 8, 0)), Ok(Flow::Continue));
    l.wait_for("the good one stored", |s| s.episodes_kept == 1);
    l.end();
}

/// A live session keeps its actor id. A second registration of it is refused, without a key
/// or with a wrong one; messages for it that carry another key (a rogue on the rollout stream,
/// or a second publisher on the actor's own shared-memory service) are refused and counted,
/// against no actor, and store nothing. The real actor goes on; presenting its key it gets its
/// session back (a lost reply costs nothing); once it has said goodbye, a new caller may take
/// the id, with a new key.
fn a_live_session_keeps_its_id(kind: TransportKind) {
    use awet_common::protocol::ActorMessage;
    use awet_proto::v1 as pb;

    let l = Learner::start();
    let assigned = l.register(kind, 3);
    let key = assigned.session;
    let mut t = l.transport_for(kind, 3, &assigned);
    let wrong = SessionKey(key.0 ^ 1);
    for previous in [None, Some(wrong)] {
        assert_eq!(l.raw_register(kind, 3, previous).map(|_| ()), Err(tonic::Code::AlreadyExists), "a second registration with {previous:?}");
    }
    let rogue = [ActorMessage::Rollout(rollout(l.dims, 3, 0)), ActorMessage::Discarded(Discarded { actor: 3, count: 1, through: 0, last: true })];
    // Held until its samples are read: a dropped publisher's unread samples go with it.
    let mut _publisher = None;
    match kind {
        TransportKind::Grpc => {
            for m in &rogue {
                for k in [wrong, SessionKey(0)] {
                    assert_eq!(l.raw_submit(pb::ActorMessage::sealed(m, k)), Err(tonic::Code::PermissionDenied), "{m:?}");
                }
            }
        }
        TransportKind::Shm => {
            // The service names are no secret; the key is.
            let mut r = l.transport_for(kind, 3, &Assignment { session: wrong, ..assigned.clone() });
            assert_eq!(r.ship(&rollout(l.dims, 3, 0)), Ok(Flow::Continue));

            assert_eq!(r.report(&Discarded { actor: 3, count: 1, through: 0, last: false }), Ok(Flow::Continue));
            _publisher = Some(r);
        }
    }
    let n = if kind == TransportKind::Grpc { 4 } else { 2 };
    let s = l.wait_for("the rogue's messages counted", |s| s.rejected == n);
    assert_eq!((s.episodes_kept, s.episodes_discarded, s.agent_buffer), (0, 0, 0), "nothing stored or counted");
    assert_eq!(actor_status(&s, 3).rejected, 0, "not counted against the real actor");
    assert!(!actor_status(&s, 3).stopped, "the rogue's goodbye was not heard");
    assert_eq!(t.ship(&rollout(l.dims, 3, 0)), Ok(Flow::Continue));
    l.wait_for("the real actor's rollout stored", |s| s.episodes_kept == 1);
    let again = l.raw_register(kind, 3, Some(key)).expect("the same actor re-registers");
    assert_eq!(again.session, key.to_bytes(), "its session goes on");
    assert_eq!(t.report(&Discarded { actor: 3, count: 0, through: 0, last: true }), Ok(Flow::Continue));
    l.wait_for("the goodbye heard", |s| actor_status(s, 3).stopped);
    let next = l.raw_register(kind, 3, None).expect("a new caller after the goodbye");
    assert_ne!(next.session, key.to_bytes(), "a new session");
    l.end();
}

/// A session silent for `trust.session_timeout_s` lapses: a new caller gets the id with a new
/// key, the old key no longer speaks for it (refused and counted), and the new session's
/// rollouts are taken.
fn a_lapsed_session_frees_its_id(kind: TransportKind) {
    let l = Learner::start_with(&["trust.session_timeout_s=0.5"]);
    let first = l.register(kind, 4);
    let mut old = l.transport_for(kind, 4, &first);
    assert_eq!(old.ship(&rollout(l.dims, 4, 0)), Ok(Flow::Continue));
    l.wait_for("the first session's rollout stored", |s| s.episodes_kept == 1);
    std::thread::sleep(Duration::from_millis(700));
    let second = l.register(kind, 4);
    assert_ne!(second.session, first.session);
    let result = old.ship(&rollout(l.dims, 4, 1));
    match kind {
        TransportKind::Grpc => assert!(result.as_ref().is_err_and(|e| e.contains("session")), "{result:?}"),
        TransportKind::Shm => assert_eq!(result, Ok(Flow::Continue)),
    }
    let s = l.wait_for("the lapsed session's rollout refused", |s| s.rejected == 1);
    assert_eq!(s.episodes_kept, 1);
    let mut new = l.transport_for(kind, 4, &second);
    assert_eq!(new.ship(&rollout(l.dims, 4, 1)), Ok(Flow::Continue));
    l.wait_for("the new session's rollout stored", |s| s.episodes_kept == 2);
    l.end();
}

fn weights_arrive_as_published(kind: TransportKind) {
    let l = Learner::start();
    let mut t = l.transport(kind, 6);
    // Polls until `version` arrives; every version seen on the way is returned too.
    let poll = |t: &mut Box<dyn Transport>, version: u64| {
        let (start, mut seen) = (Instant::now(), Vec::new());
        loop {
            if let Some(w) = t.poll_weights() {
                seen.push(w.version);
                if w.version == version {
                    return (w, seen);
                }
            }
            assert!(start.elapsed() < Duration::from_secs(20), "weights v{version} did not arrive (saw {seen:?})");
            std::thread::sleep(Duration::from_millis(5));
        }
    };
    let (w, _) = poll(&mut t, 0);
    assert_eq!((w.policy.layers.clone(), w.policy.head, w.done), (l.policy.layers.clone(), awet_common::mlp::Head::Deterministic, false));
    let mut next = l.policy.clone();
    for v in &mut next.layers[0].weight {
        *v += 0.125;
    }
    let mut broken = next.clone();
    broken.layers[1].bias[0] = f32::NAN;
    // A policy with a non-finite weight is never broadcast.
    l.service.send_weights(&broken, 1, 10, false);
    l.service.send_weights(&next, 2, 17, false);
    let (w, seen) = poll(&mut t, 2);
    assert!(!seen.contains(&1), "the non-finite policy arrived: {seen:?}");
    assert_eq!((w.policy.layers, w.updates, w.done), (next.layers.clone(), 17, false));
    // The end of the run still reaches the actors, with the last good policy.
    l.service.send_weights(&broken, 3, 20, true);
    let (w, _) = poll(&mut t, 3);
    assert_eq!((w.policy.layers, w.done), (next.layers, true));
    l.end();
}

fn after_the_end_a_rollout_is_refused_as_late(kind: TransportKind) {
    let mut l = Learner::start();
    let mut t = l.transport(kind, 7);
    assert_eq!(t.ship(&rollout(l.dims, 7, 0)), Ok(Flow::Continue));
    l.wait_for("the first stored", |s| s.episodes_kept == 1);
    let mut owner = l.owner();
    owner.finish(Phase::Done);
    l.serve(owner);
    let flow = t.ship(&rollout(l.dims, 7, 1));
    if kind == TransportKind::Grpc {
        assert_eq!(flow, Ok(Flow::Done), "the ack says the run is over");
    }
    let s = l.wait_for("the late rollout counted", |s| actor_status(s, 7).late == 1);
    assert_eq!((s.episodes_kept, s.agent_buffer, s.phase.as_str()), (1, T as u64, "done"));
    l.end();
}

/// gRPC alone: calls abandoned while their rollouts wait (the owner busy, as under
/// backpressure) leave nothing behind: no thread per call, and none of their rollouts is stored
/// once the owner serves again (the queued one is dropped and counted as abandoned, the waiting
/// ones leave the queue). A real actor's rollout is then stored as usual.
/// A stopped learner gives its port back whole. Its shared-memory services are named after the
/// port, and the OS may hand a freed port to the next learner in the same process (the suites do
/// this all day): that learner must make them again and serve shared-memory actors on them.
#[test]
fn a_stopped_learners_port_serves_the_next_learner() {
    let first = Learner::start();
    let port = first.service.bound.port();
    let mut t = first.transport(TransportKind::Shm, 0);
    assert_eq!(t.ship(&rollout(first.dims, 0, 0)), Ok(Flow::Continue));
    first.wait_for("one stored", |s| s.episodes_kept == 1);
    drop(t);
    first.end();
    let listen = format!("service.listen=\"127.0.0.1:{port}\"");
    let l = Learner::start_with(&[&listen]);
    let mut t = l.transport(TransportKind::Shm, 0);
    assert_eq!(t.ship(&rollout(l.dims, 0, 0)), Ok(Flow::Continue));
    let s = l.wait_for("one stored on the same port", |s| s.episodes_kept == 1);
    assert_eq!(actor_status(&s, 0).transport, TransportKind::Shm);
    l.end();
}

#[test]
fn abandoned_grpc_calls_leave_nothing_behind() {
    use awet_common::protocol::ActorMessage;
    use awet_proto::v1 as pb;
    use awet_proto::v1::learner_client::LearnerClient;

    let threads = || std::fs::read_dir("/proc/self/task").map(|d| d.count()).unwrap_or(0);
    let mut l = Learner::start();
    let assigned = l.register(TransportKind::Grpc, 8);
    let mut actor = l.transport_for(TransportKind::Grpc, 8, &assigned);
    let before = threads();
    let owner = l.owner();
    let (url, dims) = (l.url.clone(), l.dims);
    l.rt.block_on(async {
        let mut calls = Vec::new();
        for k in 0..200u64 {
            let (url, msg) = (url.clone(), pb::ActorMessage::sealed(&ActorMessage::Rollout(rollout(dims, 8, 100 + k)), assigned.session));
            calls.push(tokio::spawn(async move {
                let mut client = LearnerClient::connect(url).await.expect("connect");
                let requests = tokio_stream::iter(vec![msg]);
                let mut acks = client.submit_rollouts(requests).await.expect("call").into_inner();
                acks.message().await
            }));
        }
        // Time for the calls to reach the learner and wait there (a call that had not would
        // only make the test weaker, never wrong).
        tokio::time::sleep(Duration::from_secs(2)).await;
        assert!(calls.iter().all(|c| !c.is_finished()), "a call was answered while the owner was busy");
        for c in &calls {
            c.abort();
        }
        // Time for the learner to hear the cancellations (a rollout whose cancellation arrives
        // after the owner took it is stored, which is still exactly once: the actor's resend
        // would be a duplicate; here the owner stays busy until they are heard).
        tokio::time::sleep(Duration::from_secs(1)).await;
    });
    l.serve(owner);
    let s = l.wait_for("the queued rollout dropped", |s| s.abandoned >= 1);
    assert_eq!((s.episodes_kept, s.agent_buffer), (0, 0), "an abandoned rollout was stored");
    assert!(threads() <= before + 8, "threads grew from {before} to {}", threads());
    assert_eq!(actor.ship(&rollout(dims, 8, 0)), Ok(Flow::Continue));
    let s = l.wait_for("the real rollout stored", |s| s.episodes_kept == 1);
    assert_eq!(actor_status(&s, 8).kept, 1);
    l.end();
}

/// gRPC alone: a message over `service.max_message_mib` (16 MiB) is answered with
/// `RESOURCE_EXHAUSTED` and counted, not met with silence, and the learner goes on.
#[test]
fn an_oversized_grpc_message_is_answered_and_counted() {
    use awet_common::protocol::ActorMessage;
    use awet_proto::v1 as pb;
    use awet_proto::v1::learner_client::LearnerClient;

    let l = Learner::start();
    let mut actor = l.transport(TransportKind::Grpc, 11);
    let mut huge = rollout(l.dims, 11, 1);
    huge.obs = vec![0.0; 5_500_000];
    let msg = pb::ActorMessage::sealed(&ActorMessage::Rollout(huge), SessionKey(0));
    let code = l.rt.block_on(async {
        let client = LearnerClient::connect(l.url.clone()).await.expect("connect");
        let mut client = client.max_encoding_message_size(64 << 20).max_decoding_message_size(64 << 20);
        match client.submit_rollouts(tokio_stream::iter(vec![msg])).await {
            Ok(resp) => match resp.into_inner().message().await {
                Err(s) => s.code(),
                Ok(a) => panic!("the oversized message got {a:?}"),
            },
            Err(s) => s.code(),
        }
    });
    assert_eq!(code, tonic::Code::ResourceExhausted);
    l.wait_for("the oversized message counted", |s| s.rejected == 1);
    assert_eq!(actor.ship(&rollout(l.dims, 11, 0)), Ok(Flow::Continue));
    l.wait_for("a good rollout stored after it", |s| s.episodes_kept == 1);
    l.end();
}

/// gRPC alone: bytes that are no `ActorMessage` (an invalid wire type, a length past the end, a
/// truncated varint) are each answered with `INVALID_ARGUMENT` and counted, not met with
/// silence or an OK end of stream, and the learner goes on.
#[test]
fn undecodable_grpc_messages_are_answered_and_counted() {
    let l = Learner::start();
    let mut actor = l.transport(TransportKind::Grpc, 12);
    let garbage: [&[u8]; 3] = [&[0xff, 0xff, 0xff, 0xff], &[0x0a, 0x7f, 0x01], &[0x08, 0xff]];
    for bytes in garbage {
        let code = l.rt.block_on(async {
            let channel = tonic::transport::Endpoint::from_shared(l.url.clone()).expect("url").connect().await.expect("connect");
            let mut grpc = tonic::client::Grpc::new(channel);
            grpc.ready().await.expect("ready");
            let path = tonic::codegen::http::uri::PathAndQuery::from_static("/awet.v1.Learner/SubmitRollouts");
            let request = tonic::Request::new(tokio_stream::iter(vec![bytes.to_vec()]));
            match grpc.streaming(request, path, RawCodec).await {
                Ok(resp) => match resp.into_inner().message().await {
                    Err(s) => s.code(),
                    Ok(a) => panic!("{bytes:?}: answered {a:?}"),
                },
                Err(s) => s.code(),
            }
        });
        assert_eq!(code, tonic::Code::InvalidArgument, "{bytes:?}");
    }
    l.wait_for("the undecodable messages counted", |s| s.rejected == garbage.len() as u64);
    assert_eq!(actor.ship(&rollout(l.dims, 12, 0)), Ok(Flow::Continue));
    l.wait_for("a good rollout stored after them", |s| s.episodes_kept == 1);
    l.end();
}

/// gRPC alone: a message with no content (no rollout, no discard report) names no actor. It is
/// answered with `INVALID_ARGUMENT` and counted as rejected, against no actor (it used to be
/// counted as actor 0's).
#[test]
fn an_empty_grpc_message_is_refused_against_no_actor() {
    use awet_proto::v1 as pb;
    use awet_proto::v1::learner_client::LearnerClient;

    let l = Learner::start();
    let mut actor = l.transport(TransportKind::Grpc, 0);
    let code = l.rt.block_on(async {
        let mut client = LearnerClient::connect(l.url.clone()).await.expect("connect");
        match client.submit_rollouts(tokio_stream::iter(vec![pb::ActorMessage { kind: None, session: Vec::new() }])).await {
            Ok(resp) => match resp.into_inner().message().await {
                Err(s) => s.code(),
                Ok(a) => panic!("the empty message got {a:?}"),
            },
            Err(s) => s.code(),
        }
    });
    assert_eq!(code, tonic::Code::InvalidArgument);
    let s = l.wait_for("the empty message counted", |s| s.rejected == 1);
    assert_eq!(actor_status(&s, 0).rejected, 0, "counted against actor 0");
    assert_eq!(actor.ship(&rollout(l.dims, 0, 0)), Ok(Flow::Continue));
    l.wait_for("a good rollout stored after it", |s| s.episodes_kept == 1);
    l.end();
}
