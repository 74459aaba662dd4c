//! What the actor's loop needs from a transport: ship a kept rollout, report discards, and hand
//! over newer weights, all as the protocol's own types (`awet_common::protocol`); each
//! transport converts to its wire format inside.

use awet_common::protocol::{Discarded, Rollout, Weights};

/// Whether the run goes on.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Flow {
    Continue,
    /// The learner has finished.
    Done,
    /// The learner had finished before the message reached it: not delivered (over shared
    /// memory, where the learner's reader is gone once the run is over).
    Ended,
}

/// A transport between one actor and the learner.
pub trait Transport {
    /// Delivers a kept rollout (blocking while the learner holds the actors back).
    fn ship(&mut self, r: &Rollout) -> Result<Flow, String>;
    /// Reports discarded episodes; with `d.last`, this is the actor's goodbye (the learner may
    /// be gone already, so it is not waited for long).
    fn report(&mut self, d: &Discarded) -> Result<Flow, String>;
    /// Newer weights than those last returned, if any arrived (checked against the task).
    fn poll_weights(&mut self) -> Option<Weights>;
}
