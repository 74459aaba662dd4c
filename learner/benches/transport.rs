//! Rollout delivery over iceoryx2 shared memory and over gRPC on loopback, through the real
//! transports on both sides: the actor's `ShmTransport` / `GrpcTransport` ship an episode, the
//! learner's service (its shm thread or its tonic server) decodes and validates it, and the
//! owner of D_A stores it. Delivery ends when the rollout is in D_A. Both transports carry the same payloads, in the
//! same run, into the same learner.
//!
//! Run: `cargo bench -p awet-learner --bench transport` (after `deploy/setup.sh`). Prints one
//! JSON line per payload and transport:
//! - latency: one rollout at a time, from `ship` to stored (p50, p90, p99, µs);
//! - throughput: rollouts shipped back to back by one actor until all are stored.
//!
//! gRPC runs twice per payload, in the same run: plain HTTP/2 without a token (`grpc`), and the
//! secure set-up, TLS (rustls, a test CA's certificate made here by rcgen) with a bearer token
//! (`grpc-tls-token`), each against its own learner.

use std::path::Path;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use awet_actor::grpc::{register, spawn_weights, GrpcTransport, LearnerAddr};
use awet_actor::shm::ShmTransport;
use awet_actor::transport::Transport;
use awet_common::protocol::{Rollout, RolloutId, TransportKind};
use awet_common::rollout::Episode;
use awet_common::tasks::{AnyEnv, Env, TaskName};
use awet_learner::agent::Agent;
use awet_learner::config::Config;
use awet_learner::service::{assignment, Service};
use rand::{Rng, SeedableRng};
use serde::Serialize;

/// (task, steps per rollout, latency samples, throughput rollouts)
const CASES: [(TaskName, usize, usize, usize); 3] =
    [(TaskName::Reacher, 50, 1000, 3000), (TaskName::Pusher, 50, 1000, 3000), (TaskName::Pusher, 1000, 200, 500)];

#[derive(Debug, Serialize)]
struct Row {
    task: String,
    steps: usize,
    /// f32 values of one rollout's obs, actions, rewards and next obs, as bytes.
    payload_bytes: usize,
    transport: &'static str,
    latency_us_p50: f64,
    latency_us_p90: f64,
    latency_us_p99: f64,
    rollouts_per_s: f64,
    mib_per_s: f64,
}

fn episode(rng: &mut impl Rng, steps: usize, obs_dim: usize, act_dim: usize) -> Episode {
    let mut v = |n: usize, r: f64| (0..n).map(|_| rng.random_range(-r..r)).collect::<Vec<f64>>();
    // Rewards are <= 0 in every task, and the return is their sum (the learner checks both).
    let rew: Vec<f64> = v(steps, 1.0).into_iter().map(|r| -r.abs()).collect();
    Episode {
        steps,
        obs: v(steps * obs_dim, 2.0),
        act: v(steps * act_dim, 1.0),
        episode_return: rew.iter().sum(),
        rew,
        next_obs: v(steps * obs_dim, 2.0),
        dtw: Some(0.5),
        kept: true,
        failed: false,
    }
}

fn percentile(sorted: &[f64], p: f64) -> f64 {
    sorted[((sorted.len() - 1) as f64 * p).round() as usize]
}

/// Ships `n` rollouts one at a time, each after the last is stored: seconds per delivery.
fn latencies(service: &Service, t: &mut dyn Transport, actor_id: u32, ep: &Episode, next: &mut u64, n: usize) -> Vec<f64> {
    let mut out = Vec::with_capacity(n);
    for _ in 0..n {
        let before = service.wait_until_kept(0, Duration::ZERO);
        let start = Instant::now();
        ship(t, actor_id, ep, next);
        let after = service.wait_until_kept(before + 1, Duration::from_secs(30));
        assert_eq!(after, before + 1, "a rollout was not stored within 30 s");
        out.push(start.elapsed().as_secs_f64());
    }
    out
}

/// Ships `n` rollouts back to back; seconds until all are stored.
fn throughput(service: &Service, t: &mut dyn Transport, actor_id: u32, ep: &Episode, next: &mut u64, n: usize) -> f64 {
    let before = service.wait_until_kept(0, Duration::ZERO);
    let start = Instant::now();
    for _ in 0..n {
        ship(t, actor_id, ep, next);
    }
    let after = service.wait_until_kept(before + n as u64, Duration::from_secs(120));
    assert_eq!(after, before + n as u64, "rollouts were not stored within 120 s");
    start.elapsed().as_secs_f64()
}

fn ship(t: &mut dyn Transport, actor_id: u32, ep: &Episode, next: &mut u64) {
    // As the actor's loop does: the episode becomes a rollout (float32), then ships.
    let id = RolloutId { actor: actor_id, episode: *next, episode_seed: *next, policy_version: 0, discarded_since_last: 0 };
    *next += 1;
    if let Err(e) = t.ship(&Rollout::from_episode(id, ep)) {
        panic!("actor {actor_id}: {e}");
    }
}

/// The bench's token.
const TOKEN: &str = "bench-token-0123456789abcdef";

/// A CA and a certificate for 127.0.0.1 it signed, written into `dir`: (cert, key, ca).
fn certificates(dir: &Path) -> (std::path::PathBuf, std::path::PathBuf, std::path::PathBuf) {
    use rcgen::{BasicConstraints, CertificateParams, IsCa, Issuer, KeyPair};
    let mut params = CertificateParams::new(Vec::<String>::new()).expect("params");
    params.is_ca = IsCa::Ca(BasicConstraints::Unconstrained);
    let ca_key = KeyPair::generate().expect("key");
    let ca = params.self_signed(&ca_key).expect("CA");
    let issuer = Issuer::new(params, ca_key);
    let key = KeyPair::generate().expect("key");
    let cert = CertificateParams::new(vec!["127.0.0.1".to_owned()]).expect("params").signed_by(&key, &issuer).expect("certificate");
    let paths = (dir.join("learner.pem"), dir.join("learner.key"), dir.join("ca.pem"));
    for (path, text) in [(&paths.0, cert.pem()), (&paths.1, key.serialize_pem()), (&paths.2, ca.pem())] {
        std::fs::write(path, text).expect("write a PEM file");
    }
    paths
}

fn main() {
    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(1).enable_all().build().expect("tokio runtime");
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
    let pki = tempfile::tempdir().expect("tempdir");
    let (cert, key, ca) = certificates(pki.path());
    for (task, steps, n_lat, n_tp) in CASES {
        for secure in [false, true] {
            let env = AnyEnv::new(task).unwrap_or_else(|e| panic!("{task}: {e} (run deploy/setup.sh)"));
            let (obs_dim, act_dim) = (env.spec().obs_dim, env.spec().act_dim());
            let overrides = [
                "actors.local=0".to_owned(),
                "service.listen=\"127.0.0.1:0\"".to_owned(),
                format!("online.episode_steps={steps}"),
                // No trainer runs here: nothing holds the actors back.
                "service.max_ahead_steps=1000000000".to_owned(),
                "online.episodes=1000000".to_owned(),
            ];
            let path = Path::new(env!("CARGO_MANIFEST_DIR")).join(format!("../deploy/configs/{task}.toml"));
            let mut cfg = Config::load(&path, &overrides).unwrap_or_else(|e| panic!("{e}"));
            if secure {
                cfg.service.token = awet_learner::config::Secret(Some(TOKEN.to_owned()));
                cfg.service.tls = Some(awet_proto::tls::ServerFiles { cert: cert.clone(), key: key.clone(), client_ca: None });
            }
            let (mut service, mut owner) = Service::start(&cfg, obs_dim, act_dim, Instant::now(), &awet_common::shutdown::Shutdown::new()).unwrap_or_else(|e| panic!("{e}"));
            let policy = Agent::new(&cfg, obs_dim, act_dim).policy();
            service.open(&mut owner, &policy, assignment(&cfg, obs_dim, act_dim));
            // The owner of D_A serves on its own thread, as the trainer loop would between updates.
            let stop = Arc::new(AtomicBool::new(false));
            let serving = {
                let stop = Arc::clone(&stop);
                std::thread::spawn(move || {
                    while !stop.load(Ordering::Relaxed) {
                        owner.serve(Duration::from_millis(100));
                    }
                    owner
                })
            };
            let url = format!("{}://{}", if secure { "https" } else { "http" }, service.bound);
            let files = awet_proto::tls::ClientFiles { ca: secure.then(|| ca.clone()), ..Default::default() };
            let to = LearnerAddr::from_flags(&url, None, &files).unwrap_or_else(|e| panic!("{e}"));
            let to = LearnerAddr { auth: awet_proto::auth::Bearer::new(secure.then_some(TOKEN)).expect("bearer"), ..to };
            let ep = episode(&mut rng, steps, obs_dim, act_dim);
            let payload_bytes = 4 * (ep.obs.len() + ep.act.len() + ep.rew.len() + ep.next_obs.len());
            let kinds: &[(u32, TransportKind)] = if secure { &[(1, TransportKind::Grpc)] } else { &[(0, TransportKind::Shm), (1, TransportKind::Grpc)] };
            for &(actor_id, kind) in kinds {
                let patience = Duration::from_secs(10);
                let name = if secure { "grpc-tls-token" } else { kind.name() };
                let (_, assigned) = rt.block_on(register(&to, actor_id, kind, None, patience)).unwrap_or_else(|e| panic!("{e}"));
                let mut transport: Box<dyn Transport> = if kind == TransportKind::Shm {
                    Box::new(ShmTransport::open(&assigned, patience).unwrap_or_else(|e| panic!("{e}")))
                } else {
                    let feed = spawn_weights(rt.handle(), to.clone(), actor_id, assigned.shape, patience);
                    Box::new(GrpcTransport::new(rt.handle().clone(), &to, actor_id, &assigned, feed, patience))
                };
                let mut next = 0u64;
                // Warm-up: connections made, buffers allocated.
                latencies(&service, transport.as_mut(), actor_id, &ep, &mut next, 50);
                let mut lat = latencies(&service, transport.as_mut(), actor_id, &ep, &mut next, n_lat);
                lat.sort_by(f64::total_cmp);
                let secs = throughput(&service, transport.as_mut(), actor_id, &ep, &mut next, n_tp);
                let row = Row {
                    task: task.to_string(),
                    steps,
                    payload_bytes,
                    transport: name,
                    latency_us_p50: 1e6 * percentile(&lat, 0.5),
                    latency_us_p90: 1e6 * percentile(&lat, 0.9),
                    latency_us_p99: 1e6 * percentile(&lat, 0.99),
                    rollouts_per_s: n_tp as f64 / secs,
                    mib_per_s: (n_tp * payload_bytes) as f64 / secs / (1024.0 * 1024.0),
                };
                println!("{}", serde_json::to_string(&row).unwrap_or_default());
            }
            stop.store(true, Ordering::Relaxed);
            service.stop(serving.join().expect("the owner's thread"));
        }
    }
}
