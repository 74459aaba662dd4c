//! Weight broadcast: each new policy version into the one `watch` that both transports read
//! (the gRPC subscriptions and the shared-memory thread).

use std::sync::Arc;

use awet_common::mlp::MlpPolicy;
use awet_common::protocol::Weights;
use tokio::sync::watch;

use super::owner::Owner;

/// Sends policy versions to both transports.
#[derive(Debug)]
pub(super) struct Broadcast {
    /// The newest version sent.
    pub(super) version: u64,
    /// Updates since it.
    pub(super) since: usize,
    weights: watch::Sender<Arc<Weights>>,
}

impl Broadcast {
    /// A broadcast with nothing sent yet, and the receiving end the transports subscribe from.
    pub(super) fn new() -> (Broadcast, watch::Receiver<Arc<Weights>>) {
        let none = Weights { version: 0, updates: 0, done: false, policy: MlpPolicy::from_dense(Vec::new()) };
        let (weights, rx) = watch::channel(Arc::new(none));
        (Broadcast { version: 0, since: 0, weights }, rx)
    }

    pub(super) fn send(&self, policy: &MlpPolicy, version: u64, updates: u64, done: bool) {
        self.weights.send_replace(Arc::new(Weights { version, updates, done, policy: policy.clone() }));
    }

    /// Publishes the next version (recorded in the state first, so acks never run ahead of it).
    pub(super) fn next(&mut self, owner: &mut Owner, policy: &MlpPolicy, updates: u64) {
        self.version += 1;
        self.since = 0;
        owner.st.version = self.version;
        owner.publish();
        self.send(policy, self.version, updates, false);
    }
}
