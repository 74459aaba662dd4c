//! The iceoryx2 transport for actors on the learner's host: rollouts as `[f32]` slices with a
//! `#[repr(C)]` header; weights from the learner's history-1 service. The publisher retries a
//! full learner queue until delivered (backpressure); nothing is dropped.

use std::time::{Duration, Instant};

use awet_common::protocol::{Assignment, Discarded, Rollout, SessionKey, Shape, Weights};
use awet_proto::shm::{self, RolloutHeader};
use iceoryx2::prelude::*;
use tracing::warn;

use crate::transport::{Flow, Transport};

/// The shared-memory transport.
pub struct ShmTransport {
    _node: Node<ipc::Service>,
    rollouts: shm::RolloutPublisher,
    /// Wakes the learner's reader after each sample.
    ready: iceoryx2::port::notifier::Notifier<ipc::Service>,
    weights: shm::WeightsSubscriber,
    shape: Shape,
    done: bool,
    buffer: Vec<f32>,
    patience: Duration,
    /// The session registration gave; every sample carries it.
    session: SessionKey,
    /// Weights received but not yet handed over.
    newest: Option<Weights>,
}

impl std::fmt::Debug for ShmTransport {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ShmTransport").field("done", &self.done).finish_non_exhaustive()
    }
}

impl ShmTransport {
    /// Opens the learner's services (named in its registration reply). A learner that takes no
    /// rollout from its queue for `patience` is taken for dead: the send fails.
    pub fn open(assigned: &Assignment, patience: Duration) -> Result<Self, String> {
        let Some(services) = &assigned.shm else {
            return Err("the learner offers no shared-memory transport".into());
        };
        let shape = assigned.shape;
        let len = shm::rollout_len(shape.steps, shape.obs_dim, shape.act_dim).ok_or("the assigned rollout size overflows")?;
        let node = {
            set_log_level(LogLevel::Error);
            NodeBuilder::new().create::<ipc::Service>()
        }.map_err(|e| format!("iceoryx2 node: {e:?}"))?;
        let rollouts = shm::actor_rollouts(&node, &services.rollouts, len, patience)?;
        let ready = shm::actor_ready(&node, &services.ready)?;
        let weights = shm::actor_weights(&node, &services.weights)?;
        Ok(ShmTransport { _node: node, rollouts, ready, weights, shape, done: false, buffer: Vec::new(), patience, session: assigned.session, newest: None })
    }

    /// Sends one sample, and again until the learner's subscriber has it: a send that reached
    /// no subscriber (the connection not made yet) is not a delivery.
    fn send(&mut self, header: RolloutHeader) -> Result<Flow, String> {
        let start = Instant::now();
        loop {
            let mut sample = self.rollouts.loan_slice_uninit(self.buffer.len()).map_err(|e| format!("shared-memory loan: {e:?}"))?;
            *sample.user_header_mut() = header;
            let delivered = sample.write_from_slice(&self.buffer).send().map_err(|e| {
                if start.elapsed() >= self.patience {
                    format!("the learner took nothing from its shared-memory queue for {} s (it has stopped?)", self.patience.as_secs())
                } else {
                    format!("shared-memory send: {e:?}")
                }
            })?;
            if delivered > 0 {
                // A lost wake-up only delays the sample until the reader's next look (1 ms).
                let _ = self.ready.notify();
                return Ok(if self.done { Flow::Done } else { Flow::Continue });
            }
            // No reader: the learner has not connected yet, or it has finished and gone.
            if self.refresh_weights() {
                return Ok(Flow::Ended);
            }
            if start.elapsed() > Duration::from_secs(30) {
                return Err("no learner subscribed to the shared-memory rollout service for 30 s".into());
            }
            std::thread::sleep(Duration::from_millis(5));
        }
    }
}

impl Transport for ShmTransport {
    fn ship(&mut self, r: &Rollout) -> Result<Flow, String> {
        let header = shm::rollout_sample(r, self.session, &mut self.buffer);
        self.send(header)
    }

    fn report(&mut self, d: &Discarded) -> Result<Flow, String> {
        self.buffer.clear();
        self.send(shm::discarded_header(d, self.session))
    }

    fn poll_weights(&mut self) -> Option<Weights> {
        self.refresh_weights();
        self.newest.take()
    }
}

impl ShmTransport {
    /// Takes the weights that arrived into `newest`; returns whether the final ones have.
    fn refresh_weights(&mut self) -> bool {
        loop {
            match self.weights.receive() {
                Ok(Some(sample)) => {
                    let checked = shm::weights_from_sample(sample.user_header(), sample.payload()).and_then(|w| w.check(self.shape.obs_dim, self.shape.act_dim).map(|()| w));
                    match checked {
                        Ok(w) => {
                            self.done |= w.done;
                            self.newest = Some(w);
                        }
                        Err(e) => warn!("shared-memory weights refused: {e}"),
                    }
                }
                Ok(None) => return self.done,
                Err(e) => {
                    warn!("shared-memory weights: {e:?}");
                    return self.done;
                }
            }
        }
    }
}
