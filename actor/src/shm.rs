//! The iceoryx2 transport for actors on the learner's host: rollouts as `[f32]` slices with a
//! `#[repr(C)]` header; weights from the learner's history-1 service. The publisher retries a
//! full learner queue until delivered (backpressure); nothing is dropped.

use awet_proto::shm::{self, RolloutHeader, KIND_DISCARDED, KIND_LAST, KIND_ROLLOUT};
use awet_proto::v1 as pb;
use std::time::{Duration, Instant};

use iceoryx2::prelude::*;

use crate::transport::{weights_from_wire, Flow, Shipment, Transport, Weights};
use tracing::warn;

/// The shared-memory transport.
pub struct ShmTransport {
    _node: Node<ipc::Service>,
    rollouts: shm::RolloutPublisher,
    /// Wakes the learner's reader after each sample.
    ready: iceoryx2::port::notifier::Notifier<ipc::Service>,
    weights: shm::WeightsSubscriber,
    obs_dim: usize,
    act_dim: usize,
    done: bool,
    buffer: Vec<f32>,
    patience: Duration,
}

impl std::fmt::Debug for ShmTransport {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ShmTransport").field("done", &self.done).finish_non_exhaustive()
    }
}

impl ShmTransport {
    /// Opens the learner's services (named in its registration reply). A learner that takes no
    /// rollout from its queue for `patience` is taken for dead: the send fails.
    pub fn open(reply: &pb::RegisterReply, patience: Duration) -> Result<Self, String> {
        if reply.shm_rollouts.is_empty() {
            return Err("the learner offers no shared-memory transport".into());
        }
        let (t, o, a) = (reply.episode_steps as usize, reply.obs_dim as usize, reply.act_dim as usize);
        let node = {
            set_log_level(LogLevel::Error);
            NodeBuilder::new().create::<ipc::Service>()
        }.map_err(|e| format!("iceoryx2 node: {e:?}"))?;
        let rollouts = shm::actor_rollouts(&node, &reply.shm_rollouts, shm::rollout_len(t, o, a), patience)?;
        let ready = shm::actor_ready(&node, &reply.shm_rollouts)?;
        let weights = shm::actor_weights(&node, &reply.shm_weights)?;
        Ok(ShmTransport { _node: node, rollouts, ready, weights, obs_dim: o, act_dim: a, done: false, buffer: Vec::new(), patience })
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
            if start.elapsed() > Duration::from_secs(30) {
                return Err("no learner subscribed to the shared-memory rollout service for 30 s".into());
            }
            std::thread::sleep(Duration::from_millis(5));
        }
    }
}

impl Transport for ShmTransport {
    fn ship(&mut self, s: &Shipment<'_>) -> Result<Flow, String> {
        let d = s.data;
        self.buffer.clear();
        for v in [&d.obs, &d.act, &d.rew, &d.next_obs] {
            self.buffer.extend(v.iter().map(|&x| x as f32));
        }
        self.send(RolloutHeader {
            kind: KIND_ROLLOUT,
            actor_id: s.actor_id,
            episode: s.episode,
            episode_seed: s.episode_seed,
            policy_version: s.policy_version,
            discarded_since_last: s.discarded_since_last,
            steps: d.steps as u32,
            obs_dim: self.obs_dim as u32,
            act_dim: self.act_dim as u32,
            kept: d.kept as u32,
            dtw: d.dtw.unwrap_or(-1.0),
            episode_return: d.episode_return,
        })
    }

    fn discarded(&mut self, actor_id: u32, count: u64, through: u64) -> Result<Flow, String> {
        self.buffer.clear();
        self.send(RolloutHeader { kind: KIND_DISCARDED, actor_id, episode: through, discarded_since_last: count, ..RolloutHeader::default() })
    }

    fn last(&mut self, actor_id: u32, discarded: u64, through: u64) -> Result<(), String> {
        self.buffer.clear();
        self.send(RolloutHeader { kind: KIND_LAST, actor_id, episode: through, discarded_since_last: discarded, ..RolloutHeader::default() }).map(|_| ())
    }

    fn poll_weights(&mut self) -> Option<Weights> {
        let mut newest = None;
        loop {
            match self.weights.receive() {
                Ok(Some(sample)) => {
                    let h = *sample.user_header();
                    let payload = sample.payload();
                    let n = (h.layers as usize).min(shm::MAX_LAYERS);
                    let mut layers = Vec::with_capacity(n);
                    let mut at = 0;
                    for i in 0..n {
                        let (n_in, n_out) = (h.sizes[i] as usize, h.sizes[i + 1] as usize);
                        let end = at + n_in * n_out + n_out;
                        if end > payload.len() {
                            warn!("shared-memory weights v{} are shorter than their header says", h.version);
                            break;
                        }
                        layers.push(pb::Layer {
                            inputs: n_in as u32,
                            outputs: n_out as u32,
                            weight: payload[at..at + n_in * n_out].to_vec(),
                            bias: payload[at + n_in * n_out..end].to_vec(),
                        });
                        at = end;
                    }
                    let w = pb::PolicyWeights { version: h.version, updates: h.updates, layers, done: h.done != 0, gaussian: h.gaussian != 0 };
                    match weights_from_wire(&w, self.obs_dim, self.act_dim) {
                        Ok(w) => {
                            self.done |= w.done;
                            newest = Some(w);
                        }
                        Err(e) => warn!("{e}"),
                    }
                }
                Ok(None) => return newest,
                Err(e) => {
                    warn!("shared-memory weights: {e:?}");
                    return newest;
                }
            }
        }
    }
}
