//! The learner's shared-memory transport (iceoryx2): takes rollouts from same-host actors into
//! the same ingest path as gRPC, and publishes the weights. Runs on its own thread, since
//! iceoryx2 ports stay on the thread that made them. While ingest holds a rollout back
//! (backpressure), this thread stops reading, the queue fills, and the actors' publishers block.

use std::sync::mpsc::{Receiver, Sender};

use crossbeam_channel::SendTimeoutError;
use std::sync::Arc;
use std::time::Duration;

use awet_proto::shm::{self, RolloutHeader, WeightsHeader, KIND_DISCARDED, KIND_LAST, KIND_ROLLOUT, MAX_LAYERS};
use awet_proto::v1 as pb;
use iceoryx2::port::update_connections::UpdateConnections;
use iceoryx2::prelude::*;

use super::ingest::{Incoming, Reject};
use super::state::Shared;
use tracing::warn;

/// Serves until the process ends. `ready` hears whether the services could be made.
pub fn serve(
    shared: &Shared,
    port: u16,
    max_actors: usize,
    buffer: usize,
    weights: Receiver<Arc<pb::PolicyWeights>>,
    ready: Sender<Result<(), String>>,
) {
    let ports = (|| {
        let node = {
            set_log_level(LogLevel::Error);
            NodeBuilder::new().create::<ipc::Service>()
        }.map_err(|e| format!("iceoryx2 node: {e:?}"))?;
        let rollouts = shm::learner_rollouts(&node, &shm::rollout_service(port), max_actors, buffer)?;
        let ready = shm::learner_ready(&node, &shm::rollout_service(port), max_actors)?;
        // Sized for the policy as first published; larger ones reallocate.
        let publisher = shm::learner_weights(&node, &shm::weights_service(port), max_actors, 1 << 16)?;
        Ok::<_, String>((node, rollouts, ready, publisher))
    })();
    let (_node, rollouts, ready, publisher) = match ports {
        Ok(p) => {
            let _ = ready.send(Ok(()));
            p
        }
        Err(e) => {
            let _ = ready.send(Err(e));
            return;
        }
    };
    // Rollouts go through the same blocking ingest as gRPC's, on a helper thread, so this one
    // keeps publishing weights while the actors are held back. The hand-over holds one message:
    // while it is taken, this thread stops reading, the queue fills and the publishers block.
    let (to_ingest, from_reader) = crossbeam_channel::bounded::<Message>(0);
    std::thread::scope(|scope| {
        scope.spawn(move || {
            for m in from_reader {
                let result = match m {
                    Message::Rollout(r) => shared.ingest(r),
                    Message::Discarded { actor, count, through, last } => shared.discarded(actor, count, through, last),
                    Message::Malformed { actor, episode, problem } => Err(shared.reject_malformed(actor, episode, problem)),
                };
                match result {
                    Ok(()) | Err(Reject::Done) => {}
                    Err(e) => warn!("shared memory: rejected: {e}"),
                }
            }
        });
        let mut pending: Option<Message> = None;
        let mut last_connect = std::time::Instant::now();
        loop {
            let mut busy = false;
            // New subscribers get the newest weights (history) when connections update.
            if last_connect.elapsed() > Duration::from_millis(10) {
                last_connect = std::time::Instant::now();
                if let Err(e) = publisher.update_connections() {
                    warn!("shared-memory weights connections: {e:?}");
                }
            }
            // Only the newest weights matter. After the final ones the thread keeps reading
            // (rollouts still queued are counted as late, and no actor stays blocked) until
            // the process ends.
            let mut newest = None;
            while let Ok(w) = weights.try_recv() {
                newest = Some(w);
            }
            if let Some(w) = newest {
                busy = true;
                if let Err(e) = publish(&publisher, &w) {
                    warn!("shared-memory weights v{}: {e}", w.version);
                }
            }
            if pending.is_none() {
                match rollouts.receive() {
                    Ok(Some(sample)) => {
                        let h = *sample.user_header();
                        pending = Some(match h.kind {
                            KIND_DISCARDED | KIND_LAST => Message::Discarded { actor: h.actor_id, count: h.discarded_since_last, through: h.episode, last: h.kind == KIND_LAST },
                            KIND_ROLLOUT => match incoming(&h, sample.payload()) {
                                Ok(r) => Message::Rollout(r),
                                Err(problem) => Message::Malformed { actor: h.actor_id, episode: h.episode, problem },
                            },
                            k => Message::Malformed { actor: h.actor_id, episode: h.episode, problem: format!("unknown sample kind {k}") },
                        });
                    }
                    Ok(None) => {}
                    Err(e) => warn!("shared-memory receive: {e:?}"),
                }
            }
            if let Some(m) = pending.take() {
                // Waits up to 1 ms for the ingest thread, then looks at the weights again.
                match to_ingest.send_timeout(m, Duration::from_millis(1)) {
                    Ok(()) => busy = true,
                    Err(SendTimeoutError::Timeout(m)) => {
                        pending = Some(m);
                        busy = true;
                    }
                    Err(SendTimeoutError::Disconnected(_)) => return,
                }
            }
            // Idle: sleep until an actor's notify, or 1 ms to look at the weights.
            if !busy
                && let Err(e) = ready.timed_wait(|_| {}, Duration::from_millis(1))
            {
                warn!("shared-memory event: {e:?}");
                std::thread::sleep(Duration::from_millis(1));
            }
        }
    });
}

/// What the reader hands to the ingest thread, in arrival order.
enum Message {
    Rollout(Incoming),
    Discarded { actor: u32, count: u64, through: u64, last: bool },
    Malformed { actor: u32, episode: u64, problem: String },
}

/// A rollout sample as an [`Incoming`], if its header and payload agree.
fn incoming(h: &RolloutHeader, payload: &[f32]) -> Result<Incoming, String> {
    let (t, o, a) = (h.steps as usize, h.obs_dim as usize, h.act_dim as usize);
    let want = shm::rollout_len(t, o, a);
    if payload.len() != want {
        return Err(format!("payload holds {} values, the header's {t} steps × (2 × {o} + {a} + 1) make {want}", payload.len()));
    }
    let (obs, rest) = payload.split_at(t * o);
    let (act, rest) = rest.split_at(t * a);
    let (rew, next_obs) = rest.split_at(t);
    Ok(Incoming {
        actor_id: h.actor_id,
        episode: h.episode,
        episode_seed: h.episode_seed,
        policy_version: h.policy_version,
        kept: h.kept != 0,
        dtw: h.dtw,
        episode_return: h.episode_return,
        steps: t,
        obs: obs.to_vec(),
        act: act.to_vec(),
        rew: rew.to_vec(),
        next_obs: next_obs.to_vec(),
        discarded_since_last: h.discarded_since_last,
    })
}

fn publish(publisher: &shm::WeightsPublisher, w: &pb::PolicyWeights) -> Result<(), String> {
    if w.layers.len() > MAX_LAYERS {
        return Err(format!("{} layers; shared memory carries at most {MAX_LAYERS}", w.layers.len()));
    }
    let mut header = WeightsHeader { version: w.version, updates: w.updates, done: w.done as u32, layers: w.layers.len() as u32, sizes: [0; MAX_LAYERS + 1], gaussian: w.gaussian as u32 };
    for (i, l) in w.layers.iter().enumerate() {
        header.sizes[i] = l.inputs;
        header.sizes[i + 1] = l.outputs;
    }
    let len = shm::weights_len(&header);
    let mut sample = publisher.loan_slice_uninit(len).map_err(|e| format!("loan: {e:?}"))?;
    *sample.user_header_mut() = header;
    let mut values = Vec::with_capacity(len);
    for l in &w.layers {
        values.extend_from_slice(&l.weight);
        values.extend_from_slice(&l.bias);
    }
    if values.len() != len {
        return Err("layer sizes do not match their values".into());
    }
    sample.write_from_slice(&values).send().map_err(|e| format!("send: {e:?}"))?;
    Ok(())
}
