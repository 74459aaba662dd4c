//! Weight broadcast: each new policy version to the gRPC subscribers (a `watch`) and to the
//! shared-memory thread.

use std::sync::Arc;

use awet_common::mlp::MlpPolicy;
use awet_proto::v1 as pb;

use super::grpc::weights_message;
use super::state::Shared;

/// Sends policy versions to both transports.
pub(super) struct Broadcast {
    /// The newest version sent.
    pub(super) version: u64,
    /// Updates since it.
    pub(super) since: usize,
    /// The shared-memory thread's inbox, when shm is on.
    pub(super) shm: Option<std::sync::mpsc::Sender<Arc<pb::PolicyWeights>>>,
}

impl Broadcast {
    pub(super) fn send(&self, shared: &Shared, policy: &MlpPolicy, version: u64, updates: u64, done: bool) {
        let w = Arc::new(weights_message(policy, version, updates, done));
        shared.weights.send_replace(w.clone());
        if let Some(tx) = &self.shm {
            let _ = tx.send(w);
        }
    }

    /// Publishes the next version.
    pub(super) fn next(&mut self, shared: &Shared, policy: &MlpPolicy, updates: u64) {
        self.version += 1;
        self.since = 0;
        shared.lock().version = self.version;
        self.send(shared, policy, self.version, updates, false);
    }
}
