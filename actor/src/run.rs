//! The actor's loop: take the newest weights between episodes (an episode never waits for
//! newer ones, except the lockstep actor, which waits for the weights that follow its last
//! kept episode), roll out with the ET check, ship kept episodes, count discarded ones.

use std::time::{Duration, Instant};

use awet_common::policy::{episode_seed, SeedStream};
use awet_common::rollout::{roll_out, EarlyTermination, Episode, RolloutScratch, RolloutSpec};
use awet_common::shutdown::Shutdown;
use awet_common::tasks::{AnyEnv, TaskName};
use awet_proto::v1 as pb;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::Serialize;
use tracing::{info, info_span, warn};

use crate::grpc::{register, spawn_weights, GrpcTransport};
use crate::shm::ShmTransport;
use crate::transport::{Flow, Shipment, Transport, Weights};

/// Discards are reported at least every this many.
const DISCARD_REPORT: u64 = 20;

/// What the actor did, printed as JSON when it ends.
#[derive(Debug, Default, Clone, Serialize)]
pub struct Summary {
    pub id: u32,
    pub transport: String,
    pub kept: u64,
    pub discarded: u64,
    pub failed: u64,
    pub first_version: Option<u64>,
    pub last_version: Option<u64>,
    pub versions_seen: u64,
    /// The learner said the run is over.
    pub finished: bool,
    /// Stopped on request (SIGINT, SIGTERM) before that.
    pub stopped: bool,
}

/// How rollouts and weights travel.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Kind {
    /// gRPC, any host.
    Grpc,
    /// iceoryx2 shared memory, same host.
    Shm,
}

impl Kind {
    pub fn name(self) -> &'static str {
        match self {
            Kind::Grpc => "grpc",
            Kind::Shm => "shm",
        }
    }
}

/// Registers with the learner at `learner` (retrying for `patience`), opens the transport and
/// runs the actor's loop until the learner finishes or `shutdown` is requested.
pub fn join(learner: &str, actor_id: u32, kind: Kind, max_episodes: Option<u64>, patience: Duration, shutdown: &Shutdown) -> Result<Summary, String> {
    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(1).enable_all().build().map_err(|e| e.to_string())?;
    let name = kind.name();
    let _actor = info_span!("actor", id = actor_id, transport = name).entered();
    let registered = rt.block_on(async {
        tokio::select! {
            r = register(learner, actor_id, name, patience) => Some(r),
            () = shutdown.wait() => None,
        }
    });
    let Some(registered) = registered else {
        info!("stopped on request before registering");
        return Ok(Summary { id: actor_id, transport: name.to_owned(), stopped: true, ..Summary::default() });
    };
    let (_, reply) = registered?;
    info!("registered with {learner} ({}, {name} transport, policy v{})", reply.task, reply.policy_version);
    let mut transport: Box<dyn Transport> = match kind {
        Kind::Grpc => {
            let feed = spawn_weights(rt.handle(), learner.to_owned(), actor_id, reply.obs_dim as usize, reply.act_dim as usize, patience);
            Box::new(GrpcTransport::new(rt.handle().clone(), learner, actor_id, feed, patience))
        }
        Kind::Shm => Box::new(ShmTransport::open(&reply, patience)?),
    };
    run(actor_id, name, &reply, transport.as_mut(), max_episodes, shutdown)
}

/// The rollout spec the learner's registration describes.
pub fn spec_from_reply(r: &pb::RegisterReply) -> RolloutSpec {
    RolloutSpec {
        episode_steps: r.episode_steps as usize,
        exploration_sigma: r.exploration_sigma,
        early_termination: r.early_termination.then(|| EarlyTermination {
            s_th: r.s_th,
            band: usize::try_from(r.dtw_band).ok(),
            prefixes: r.expert_prefixes.iter().map(|p| p.observations.iter().map(|&v| v as f64).collect()).collect(),
        }),
    }
}

/// Runs until the learner finishes (or `max_episodes` episodes were rolled out, or `shutdown`
/// is requested: the episode under way is not shipped, and the goodbye goes out as at the end).
pub fn run(
    actor_id: u32,
    transport_name: &str,
    reply: &pb::RegisterReply,
    transport: &mut dyn Transport,
    max_episodes: Option<u64>,
    shutdown: &Shutdown,
) -> Result<Summary, String> {
    let task: TaskName = reply.task.parse().map_err(|e| format!("learner's task: {e}"))?;
    let mut env = AnyEnv::new(task).map_err(|e| e.to_string())?;
    let spec = spec_from_reply(reply);
    let mut summary = Summary { id: actor_id, transport: transport_name.to_owned(), ..Summary::default() };
    let mut rng = ChaCha8Rng::seed_from_u64(reply.run_seed ^ ((actor_id as u64 + 1) << 32) ^ reply.next_episode);
    let (mut scratch, mut episode) = (RolloutScratch::default(), Episode::default());

    // The first weights: wait for them (there is nothing to roll out before).
    let start = Instant::now();
    let mut current: Weights = loop {
        if let Some(w) = transport.poll_weights() {
            break w;
        }
        if shutdown.is_triggered() {
            summary.stopped = true;
            transport.last(actor_id, 0, reply.next_episode.saturating_sub(1))?;
            return Ok(summary);
        }
        if start.elapsed() > Duration::from_secs(120) {
            return Err("no weights from the learner within 120 s".into());
        }
        std::thread::sleep(Duration::from_millis(5));
    };
    let note = |w: &Weights, s: &mut Summary| {
        s.first_version.get_or_insert(w.version);
        s.last_version = Some(w.version);
        s.versions_seen += 1;
    };
    note(&current, &mut summary);
    let mut last_kept_version: Option<u64> = None;
    let mut unreported = 0u64;
    let mut index = reply.next_episode;
    loop {
        if current.done {
            summary.finished = true;
            break;
        }
        if shutdown.is_triggered() {
            info!("stopped on request");
            summary.stopped = true;
            break;
        }
        if max_episodes.is_some_and(|m| summary.kept + summary.discarded + summary.failed >= m) {
            break;
        }
        // Lockstep: the learner updates after each kept episode; roll out with what follows.
        if reply.lockstep && last_kept_version == Some(current.version) {
            match transport.poll_weights() {
                Some(w) => {
                    note(&w, &mut summary);
                    current = w;
                }
                None => std::thread::sleep(Duration::from_millis(1)),
            }
            continue;
        }
        let attempt = actor_id as u64 + index * reply.seed_stride.max(1);
        let seed = episode_seed(reply.run_seed, SeedStream::Train, attempt);
        roll_out(&mut env, &mut current.policy, &spec, seed, &mut rng, &mut scratch, &mut episode).map_err(|e| e.to_string())?;
        let flow = if episode.failed {
            summary.failed += 1;
            Flow::Continue
        } else if !episode.kept {
            summary.discarded += 1;
            unreported += 1;
            if unreported >= DISCARD_REPORT {
                let f = transport.discarded(actor_id, unreported, index)?;
                unreported = 0;
                f
            } else {
                Flow::Continue
            }
        } else {
            let s = Shipment {
                actor_id,
                episode: index,
                episode_seed: seed,
                policy_version: current.version,
                discarded_since_last: unreported,
                data: &episode,
            };
            let f = transport.ship(&s)?;
            unreported = 0;
            summary.kept += 1;
            last_kept_version = Some(current.version);
            if summary.kept % 50 == 0 {
                info!("{} kept, {} discarded, policy v{}", summary.kept, summary.discarded, current.version);
            }
            f
        };
        index += 1;
        if flow == Flow::Done {
            summary.finished = true;
            break;
        }
        if let Some(w) = transport.poll_weights() {
            note(&w, &mut summary);
            current = w;
        }
    }
    // Goodbye, with the discards not yet reported (the learner counts them either way).
    if let Err(e) = transport.last(actor_id, unreported, index.saturating_sub(1)) {
        warn!("could not say goodbye: {e}");
    }
    Ok(summary)
}
