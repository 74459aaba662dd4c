//! What the actor's loop needs from a transport: ship a kept episode, report discards, and
//! hand over newer weights. Wire types stop here.

use awet_common::mlp::{Dense, MlpPolicy};
use awet_common::rollout::Episode;
use awet_proto::v1 as pb;

/// A kept episode and what the learner must know about it.
#[derive(Debug)]
pub struct Shipment<'a> {
    pub actor_id: u32,
    pub episode: u64,
    pub episode_seed: u64,
    pub policy_version: u64,
    pub discarded_since_last: u64,
    pub data: &'a Episode,
}

/// Whether the run goes on.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Flow {
    Continue,
    /// The learner has finished.
    Done,
}

/// A policy version received from the learner.
#[derive(Debug, Clone)]
pub struct Weights {
    pub version: u64,
    pub policy: MlpPolicy,
    pub done: bool,
}

/// A transport between one actor and the learner.
pub trait Transport {
    /// Delivers a kept episode (blocking while the learner holds the actors back).
    fn ship(&mut self, s: &Shipment<'_>) -> Result<Flow, String>;
    /// Reports `count` episodes discarded by ET since the last report, the last of them episode
    /// `through` of the actor's stream.
    fn discarded(&mut self, actor_id: u32, count: u64, through: u64) -> Result<Flow, String>;
    /// The actor's goodbye, with its last discard count (episodes up to `through`).
    fn last(&mut self, actor_id: u32, discarded: u64, through: u64) -> Result<(), String>;
    /// Newer weights than those last returned, if any arrived.
    fn poll_weights(&mut self) -> Option<Weights>;
}

/// Checks wire weights against the task's sizes and turns them into a policy.
pub fn weights_from_wire(w: &pb::PolicyWeights, obs_dim: usize, act_dim: usize) -> Result<Weights, String> {
    let mut layers = Vec::with_capacity(w.layers.len());
    let mut input = obs_dim;
    for (i, l) in w.layers.iter().enumerate() {
        let (n_in, n_out) = (l.inputs as usize, l.outputs as usize);
        if n_in != input || l.weight.len() != n_in * n_out || l.bias.len() != n_out {
            return Err(format!("weights v{}: layer {i} is inconsistent ({n_in}×{n_out}, {} weights, {} biases)", w.version, l.weight.len(), l.bias.len()));
        }
        if l.weight.iter().chain(&l.bias).any(|v| !v.is_finite()) {
            return Err(format!("weights v{}: layer {i} has non-finite values", w.version));
        }
        layers.push(Dense { input: n_in, output: n_out, weight: l.weight.clone(), bias: l.bias.clone() });
        input = n_out;
    }
    // A Gaussian (SAC) policy's last layer gives [mean, log σ].
    let outputs = if w.gaussian { 2 * act_dim } else { act_dim };
    if layers.is_empty() || input != outputs {
        return Err(format!("weights v{}: the network does not map {obs_dim} observations to {outputs} outputs ({act_dim} actions)", w.version));
    }
    let policy = MlpPolicy::from_dense(layers);
    Ok(Weights { version: w.version, policy: if w.gaussian { policy.into_gaussian() } else { policy }, done: w.done })
}

/// A kept episode as a wire message.
pub fn rollout_to_wire(s: &Shipment<'_>) -> pb::Rollout {
    let f = |v: &[f64]| v.iter().map(|&x| x as f32).collect::<Vec<f32>>();
    pb::Rollout {
        actor_id: s.actor_id,
        episode: s.episode,
        episode_seed: s.episode_seed,
        policy_version: s.policy_version,
        kept: s.data.kept,
        dtw: s.data.dtw.unwrap_or(-1.0),
        episode_return: s.data.episode_return,
        observations: f(&s.data.obs),
        actions: f(&s.data.act),
        rewards: f(&s.data.rew),
        next_observations: f(&s.data.next_obs),
        discarded_since_last: s.discarded_since_last,
    }
}
