//! The actor's loop: take the newest weights between episodes (an episode never waits for
//! newer ones, except the lockstep actor, which waits for the weights that follow its last
//! kept episode), roll out with the ET check, ship kept episodes, count discarded ones.

use std::time::{Duration, Instant};

use awet_common::protocol::{Assignment, Discarded, Rollout, RolloutId, Shape, Weights};
use awet_common::rollout::{Episode, RolloutScratch};
use awet_common::shutdown::Shutdown;
use awet_common::tasks::{AnyEnv, Env};
use serde::Serialize;
use tracing::{info, info_span, warn};

use crate::grpc::{register, spawn_weights, GrpcTransport, LearnerAddr};
use crate::shm::ShmTransport;
use crate::transport::{Flow, Transport};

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
pub use awet_common::protocol::TransportKind as Kind;

/// Registers with the learner at `learner` (retrying for `patience`), opens the transport and
/// runs the actor's loop until the learner finishes or `shutdown` is requested.
pub fn join(learner: &LearnerAddr, actor_id: u32, kind: Kind, max_episodes: Option<u64>, patience: Duration, shutdown: &Shutdown) -> Result<Summary, String> {
    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(1).enable_all().build().map_err(|e| e.to_string())?;
    let name = kind.name();
    let _actor = info_span!("actor", id = actor_id, transport = name).entered();
    let registered = rt.block_on(async {
        tokio::select! {
            r = register(learner, actor_id, kind, None, patience) => Some(r),
            () = shutdown.wait() => None,
        }
    });
    let Some(registered) = registered else {
        info!("stopped on request before registering");
        return Ok(Summary { id: actor_id, transport: name.to_owned(), stopped: true, ..Summary::default() });
    };
    let (_, assigned) = registered?;
    info!("registered with {} ({}, {name} transport, policy v{})", learner.url, assigned.task, assigned.policy_version);
    let mut transport: Box<dyn Transport> = match kind {
        Kind::Grpc => {
            let feed = spawn_weights(rt.handle(), learner.clone(), actor_id, assigned.shape, patience);
            Box::new(GrpcTransport::new(rt.handle().clone(), learner, actor_id, &assigned, feed, patience))
        }
        Kind::Shm => Box::new(ShmTransport::open(&assigned, patience)?),
    };
    run(actor_id, name, &assigned, transport.as_mut(), max_episodes, shutdown)
}

/// Runs until the learner finishes (or `max_episodes` episodes were rolled out, or `shutdown`
/// is requested: the episode under way is not shipped, and the goodbye goes out as at the end).
pub fn run(
    actor_id: u32,
    transport_name: &str,
    reply: &Assignment,
    transport: &mut dyn Transport,
    max_episodes: Option<u64>,
    shutdown: &Shutdown,
) -> Result<Summary, String> {
    let mut env = AnyEnv::new(reply.task).map_err(|e| e.to_string())?;
    let task_shape = Shape { steps: reply.shape.steps, obs_dim: env.spec().obs_dim, act_dim: env.spec().act_dim() };
    if task_shape != reply.shape {
        return Err(format!("the learner assigns {} with {:?}, but that task has {:?} here", reply.task, reply.shape, task_shape));
    }
    let spec = reply.rollout_spec();
    let mut summary = Summary { id: actor_id, transport: transport_name.to_owned(), ..Summary::default() };
    let (mut scratch, mut episode) = (RolloutScratch::default(), Episode::default());

    // The first weights: wait for them (there is nothing to roll out before).
    let start = Instant::now();
    let mut current: Weights = loop {
        if let Some(w) = transport.poll_weights() {
            break w;
        }
        if shutdown.is_triggered() {
            summary.stopped = true;
            transport.report(&Discarded { actor: actor_id, count: 0, through: reply.next_episode.saturating_sub(1), last: true })?;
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
        // Each episode has its own seeds (reset and noise), so the learner can replay it.
        let seeds = reply.episode_seeds(actor_id, index);
        seeds.roll_out(&mut env, &mut current.policy, &spec, &mut scratch, &mut episode).map_err(|e| e.to_string())?;
        let flow = if episode.failed {
            summary.failed += 1;
            Flow::Continue
        } else if !episode.kept {
            summary.discarded += 1;
            unreported += 1;
            if unreported >= DISCARD_REPORT {
                let f = transport.report(&Discarded { actor: actor_id, count: unreported, through: index, last: false })?;
                unreported = 0;
                f
            } else {
                Flow::Continue
            }
        } else {
            let id = RolloutId { actor: actor_id, episode: index, episode_seed: seeds.reset, policy_version: current.version, discarded_since_last: unreported };
            let f = transport.ship(&Rollout::from_episode(id, &episode))?;
            unreported = 0;
            if f == Flow::Ended {
                summary.finished = true;
                break;
            }
            summary.kept += 1;
            last_kept_version = Some(current.version);
            if summary.kept % 50 == 0 {
                info!("{} kept, {} discarded, policy v{}", summary.kept, summary.discarded, current.version);
            }
            f
        };
        index += 1;
        if matches!(flow, Flow::Done | Flow::Ended) {
            summary.finished = true;
            break;
        }
        if let Some(w) = transport.poll_weights() {
            note(&w, &mut summary);
            current = w;
        }
    }
    // Goodbye, with the discards not yet reported (the learner counts them either way).
    if let Err(e) = transport.report(&Discarded { actor: actor_id, count: unreported, through: index.saturating_sub(1), last: true }) {
        warn!("could not say goodbye: {e}");
    }
    Ok(summary)
}
