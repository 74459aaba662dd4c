//! The learner's shared-memory transport (iceoryx2): takes rollouts from same-host actors into
//! the same ingest path as gRPC, and publishes the weights. Runs on its own thread, since
//! iceoryx2 ports stay on the thread that made them. While ingest holds a rollout back
//! (backpressure), this thread stops reading, the queue fills, and the actors' publishers block.

use std::collections::VecDeque;
use std::sync::mpsc::Sender;
use std::sync::Arc;
use std::time::Duration;

use awet_common::protocol::{ActorMessage, ShmServices, Weights, WireError};
use awet_proto::shm;
use crossbeam_channel::SendTimeoutError;
use iceoryx2::port::update_connections::UpdateConnections;
use iceoryx2::prelude::*;
use tokio::sync::oneshot::error::TryRecvError;
use tracing::warn;

use super::inbox::Inbox;
use super::ingest::IngestError;

/// The names of the shared-memory services of a learner whose gRPC server listens on `port`.
pub(super) fn services(port: u16) -> ShmServices {
    ShmServices { rollouts: shm::rollout_service(port), weights: shm::weights_service(port) }
}

/// Serves until the process ends. `ready` hears whether the services could be made.
pub fn serve(
    inbox: &Inbox,
    port: u16,
    max_actors: usize,
    buffer: usize,
    ready: Sender<Result<(), String>>,
) {
    let mut weights = inbox.weights();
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
    // Messages go into the same inbox as gRPC's, from a helper thread, so this one keeps
    // publishing weights while the actors are held back. The hand-over holds one message: while
    // the inbox's queue is full, the helper waits, this thread stops reading, the iceoryx2
    // queue fills and the publishers block. Shared memory has no acknowledgement, so the helper
    // does not wait for the owner's answers (which would serialize the two threads); it logs
    // the refusals as they come.
    let (to_ingest, from_reader) = crossbeam_channel::bounded::<Message>(0);
    std::thread::scope(|scope| {
        scope.spawn(move || {
            let mut answers = VecDeque::new();
            for m in from_reader {
                match m.map_err(|(actor, episode, e)| inbox.reject(Some((actor, episode)), e)).and_then(|m| inbox.send_blocking(m)) {
                    Ok(answer) => answers.push_back(answer),
                    Err(e) => refused(&e),
                }
                while let Some(answer) = answers.front_mut() {
                    match answer.try_recv() {
                        Ok(Err(e)) => refused(&e),
                        Ok(Ok(())) | Err(TryRecvError::Closed) => {}
                        Err(TryRecvError::Empty) => break,
                    }
                    answers.pop_front();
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
            if weights.has_changed().unwrap_or(false) {
                let w = Arc::clone(&weights.borrow_and_update());
                busy = true;
                if let Err(e) = publish(&publisher, &w) {
                    warn!("shared-memory weights v{}: {e}", w.version);
                }
            }
            if pending.is_none() {
                match rollouts.receive() {
                    Ok(Some(sample)) => {
                        let h = *sample.user_header();
                        pending = Some(shm::message_from_sample(&h, sample.payload()).map_err(|e| (h.actor_id, h.episode, e)));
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

fn refused(e: &IngestError) {
    if *e != IngestError::Done {
        warn!("shared memory: rejected: {e}");
    }
}

/// What the reader hands to the ingest thread, in arrival order: a message, or why a sample
/// is not one (with the actor and episode its header names).
type Message = Result<ActorMessage, (u32, u64, WireError)>;

fn publish(publisher: &shm::WeightsPublisher, w: &Weights) -> Result<(), String> {
    let (header, values) = shm::weights_sample(w).map_err(|e| e.to_string())?;
    let mut sample = publisher.loan_slice_uninit(values.len()).map_err(|e| format!("loan: {e:?}"))?;
    *sample.user_header_mut() = header;
    sample.write_from_slice(&values).send().map_err(|e| format!("send: {e:?}"))?;
    Ok(())
}
