//! Weight broadcast: each new policy version into the one `watch` that both transports read
//! (the gRPC subscriptions and the shared-memory thread).

use std::sync::Arc;

use awet_common::mlp::MlpPolicy;
use awet_common::protocol::Weights;
use tokio::sync::watch;
use tracing::error;

use super::owner::Owner;
use super::replay::Replay;

/// Sends policy versions to both transports.
#[derive(Debug)]
pub(super) struct Broadcast {
    /// The newest version sent.
    pub(super) version: u64,
    /// Updates since it.
    pub(super) since: usize,
    weights: watch::Sender<Arc<Weights>>,
    /// Keeps the versions sent, for replays.
    pub(super) replay: Arc<Replay>,
}

impl Broadcast {
    /// A broadcast with nothing sent yet, and the receiving end the transports subscribe from.
    pub(super) fn new(replay: Arc<Replay>) -> (Broadcast, watch::Receiver<Arc<Weights>>) {
        let none = Weights { version: 0, updates: 0, done: false, policy: MlpPolicy::from_dense(Vec::new()) };
        let (weights, rx) = watch::channel(Arc::new(none));
        (Broadcast { version: 0, since: 0, weights, replay }, rx)
    }

    /// Sends `policy` as `version`, unless a weight is not finite: such a policy is never
    /// broadcast (the actors keep the last good one; a final `done` message carries that one).
    /// Returns whether `policy` went out.
    pub(super) fn send(&self, policy: &MlpPolicy, version: u64, updates: u64, done: bool) -> bool {
        let finite = policy.layers.iter().all(|l| l.weight.iter().chain(&l.bias).all(|v| v.is_finite()));
        if finite {
            let w = Arc::new(Weights { version, updates, done, policy: policy.clone() });
            self.replay.record(&w);
            self.weights.send_replace(w);
        } else if done {
            let last = self.weights.borrow().policy.clone();
            self.weights.send_replace(Arc::new(Weights { version, updates, done, policy: last }));
        }
        finite
    }

    /// Publishes the next version (recorded in the state first, so acks never run ahead of it);
    /// a policy with a non-finite weight is withheld, counted and logged instead.
    pub(super) fn next(&mut self, owner: &mut Owner, policy: &MlpPolicy, updates: u64) {
        self.since = 0;
        if !self.send(policy, self.version + 1, updates, false) {
            owner.st.withheld += 1;
            owner.publish();
            error!("after {updates} updates the policy has a non-finite weight: not broadcast (the actors keep version {})", self.version);
            return;
        }
        self.version += 1;
        owner.st.version = self.version;
        owner.publish();
    }
}
