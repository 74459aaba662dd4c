//! The learner's shared-memory transport (iceoryx2): takes rollouts from same-host actors into
//! the same ingest path as gRPC, and publishes the weights. Runs on its own thread, since
//! iceoryx2 ports stay on the thread that made them. While ingest holds a rollout back
//! (backpressure), this thread stops reading, the queue fills, and the actors' publishers block.

use std::collections::VecDeque;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{Receiver, Sender};
use std::sync::Arc;
use std::time::Duration;

use awet_common::protocol::{ActorMessage, ShmServices, Weights, WireError};
use awet_proto::shm;
use iceoryx2::port::update_connections::UpdateConnections;
use iceoryx2::prelude::*;
use tokio::sync::oneshot::error::TryRecvError;
use tracing::warn;

use super::inbox::{Answer, Inbox, Offered, Parcel, ShmOpen};
use super::ingest::IngestError;
use super::replay::Origin;

/// Serves until `stop` is set (the service's stop, or its drop); its iceoryx2 services go with
/// it, so a later learner on the same port can make them again. `ready` hears whether the
/// services could be made; `opens` brings the registrations of shared-memory actors, each
/// answered once that actor's own rollout service is made. `sizes`: the most actors, and each
/// actor's rollout buffer.
pub fn serve(
    inbox: &Inbox,
    runtime: &tokio::runtime::Handle,
    port: u16,
    (max_actors, buffer): (usize, usize),
    opens: &Receiver<ShmOpen>,
    ready: Sender<Result<(), String>>,
    stop: &AtomicBool,
) {
    let mut weights = inbox.weights();
    let ports = (|| {
        let node = {
            set_log_level(LogLevel::Error);
            NodeBuilder::new().create::<ipc::Service>()
        }.map_err(|e| format!("iceoryx2 node: {e:?}"))?;
        let ready = shm::learner_ready(&node, &shm::ready_event(port), max_actors)?;
        // Sized for the policy as first published; larger ones reallocate.
        let publisher = shm::learner_weights(&node, &shm::weights_service(port), max_actors, 1 << 16)?;
        Ok::<_, String>((node, ready, publisher))
    })();
    let (node, ready, publisher) = match ports {
        Ok(p) => {
            let _ = ready.send(Ok(()));
            p
        }
        Err(e) => {
            let _ = ready.send(Err(e));
            return;
        }
    };
    // Messages go into the same inbox as gRPC's. While the inbox's queue is full, one message
    // per shm actor waits here, each holding its own place in the queue's line as each gRPC
    // call does (so eight shm actors have eight places, not the one of their reader thread);
    // an actor whose message waits is not read, its iceoryx2 queue fills and its publisher
    // blocks. This thread keeps publishing weights meanwhile. Shared memory has no
    // acknowledgement, so the owner's answers are not waited for (which would serialize the
    // two threads); refusals are logged as they come.
    let mut pending: Vec<Option<Parcel>> = Vec::new();
    let mut answers: VecDeque<Answer> = VecDeque::new();
    let mut last_connect = std::time::Instant::now();
    // Each shared-memory actor's own rollout service, read in turn.
    let mut actors: Vec<(u32, shm::RolloutSubscriber)> = Vec::new();
    let mut turn = 0;
    while !stop.load(Ordering::Acquire) {
        let mut busy = false;
        while let Ok((actor, answer)) = opens.try_recv() {
            busy = true;
            let _ = answer.send(open_actor(&node, port, max_actors, buffer, actor, &mut actors));
            pending.resize_with(actors.len(), || None);
        }
        // New subscribers get the newest weights (history) when connections update.
        if last_connect.elapsed() > Duration::from_millis(10) {
            last_connect = std::time::Instant::now();
            if let Err(e) = publisher.update_connections() {
                warn!("shared-memory weights connections: {e:?}");
            }
        }
        // Only the newest weights matter. After the final ones the thread keeps reading
        // (rollouts still queued are counted as late, and no actor stays blocked) until
        // the service stops.
        if weights.has_changed().unwrap_or(false) {
            let w = Arc::clone(&weights.borrow_and_update());
            busy = true;
            match publish(&publisher, &w) {
                Ok(()) => inbox.published_shm(w.version),
                Err(e) => warn!("shared-memory weights v{}: {e}", w.version),
            }
        }
        // One sample from each actor that has none waiting.
        for ((actor, subscriber), slot) in actors.iter().zip(pending.iter_mut()) {
            if slot.is_some() {
                continue;
            }
            match subscriber.receive() {
                Ok(Some(sample)) => {
                    busy = true;
                    let h = *sample.user_header();
                    let m = message(*actor, &h, sample.payload());
                    match m.map_err(|(actor, episode, e)| inbox.reject(Some((actor, episode)), e)).and_then(|m| {
                        let replay = matches!(m, ActorMessage::Rollout(_)) && inbox.replay_chosen(Origin::Local);
                        inbox.parcel(m, h.session(), replay)
                    }) {
                        Ok(p) => *slot = Some(p),
                        Err(e) => refused(&e),
                    }
                }
                Ok(None) => {}
                Err(e) => warn!("shared-memory receive from actor {actor}: {e:?}"),
            }
        }
        // Offer each waiting message, the actor after the one last delivered first; once in
        // line, the queue serves them in the order they joined it. None blocks, except that
        // when nothing else moved, the first waits up to 1 ms for its place (woken as soon as
        // the owner takes one), then the weights are looked at again.
        let mut blocked = false;
        for k in 0..pending.len() {
            let i = (turn + 1 + k) % pending.len();
            let Some(p) = pending[i].take() else { continue };
            let wait = if busy || blocked { Duration::ZERO } else { Duration::from_millis(1) };
            blocked |= !wait.is_zero();
            match inbox.offer(runtime, p, wait) {
                Ok(Offered::Delivered(answer)) => {
                    answers.push_back(answer);
                    busy = true;
                    turn = i;
                }
                Ok(Offered::Waiting(p)) => pending[i] = Some(*p),
                Err(e) => refused(&e),
            }
        }
        busy |= blocked;
        while let Some(answer) = answers.front_mut() {
            match answer.try_recv() {
                Ok(Err(e)) => refused(&e),
                Ok(Ok(())) | Err(TryRecvError::Closed) => {}
                Err(TryRecvError::Empty) => break,
            }
            answers.pop_front();
        }
        // Idle, or every waiting message still in line: sleep until an actor's notify, or 1 ms
        // to look at the weights and the line again.
        if !busy
            && let Err(e) = ready.timed_wait(|_| {}, Duration::from_millis(1))
        {
            warn!("shared-memory event: {e:?}");
            std::thread::sleep(Duration::from_millis(1));
        }
    }
}

/// Makes (or finds) `actor`'s rollout service and returns the names the actor needs.
fn open_actor(node: &Node<ipc::Service>, port: u16, max_actors: usize, buffer: usize, actor: u32, actors: &mut Vec<(u32, shm::RolloutSubscriber)>) -> Result<ShmServices, String> {
    let rollouts = shm::rollout_service(port, actor);
    if !actors.iter().any(|(a, _)| *a == actor) {
        if actors.len() >= max_actors {
            return Err(format!("this learner serves at most {max_actors} shared-memory actors (service.shm_max_actors)"));
        }
        actors.push((actor, shm::learner_rollouts(node, &rollouts, buffer)?));
    }
    Ok(ShmServices { rollouts, ready: shm::ready_event(port), weights: shm::weights_service(port) })
}

/// A sample from `actor`'s own service as a message: it must speak for that actor (a sample
/// naming another is refused, counted against the service's actor).
fn message(actor: u32, h: &shm::RolloutHeader, payload: &[f32]) -> Message {
    if h.actor_id != actor {
        return Err((actor, h.episode, WireError::invalid("actor_id", format!("{} in a sample on actor {actor}'s own service", h.actor_id))));
    }
    shm::message_from_sample(h, payload).map_err(|e| (actor, h.episode, e))
}

fn refused(e: &IngestError) {
    if *e != IngestError::Done {
        warn!("shared memory: rejected: {e}");
    }
}

/// A sample as a message, or why it is not one (with the actor and episode its header names).
type Message = Result<ActorMessage, (u32, u64, WireError)>;

fn publish(publisher: &shm::WeightsPublisher, w: &Weights) -> Result<(), String> {
    let (header, values) = shm::weights_sample(w).map_err(|e| e.to_string())?;
    let mut sample = publisher.loan_slice_uninit(values.len()).map_err(|e| format!("loan: {e:?}"))?;
    *sample.user_header_mut() = header;
    sample.write_from_slice(&values).send().map_err(|e| format!("send: {e:?}"))?;
    Ok(())
}
