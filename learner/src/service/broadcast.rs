//! Weight broadcast: each new policy version into the one `watch` that both transports read
//! (the gRPC subscriptions and the shared-memory thread).

use std::sync::Arc;

use awet_common::mlp::MlpPolicy;
use awet_common::protocol::Weights;

use super::state::Shared;

/// Sends policy versions to both transports.
pub(super) struct Broadcast {
    /// The newest version sent.
    pub(super) version: u64,
    /// Updates since it.
    pub(super) since: usize,
}

impl Broadcast {
    pub(super) fn send(&self, shared: &Shared, policy: &MlpPolicy, version: u64, updates: u64, done: bool) {
        shared.weights.send_replace(Arc::new(Weights { version, updates, done, policy: policy.clone() }));
    }

    /// Publishes the next version.
    pub(super) fn next(&mut self, shared: &Shared, policy: &MlpPolicy, updates: u64) {
        self.version += 1;
        self.since = 0;
        shared.lock().version = self.version;
        self.send(shared, policy, self.version, updates, false);
    }
}
