//! The actor–learner protocol as both sides use it: what registration assigns an actor, a kept
//! rollout, a discard report, a policy version and the learner's status. Every wire format (the
//! gRPC messages and the shared-memory samples of `awet-proto`) converts to and from these at
//! its edge, with `TryFrom` returning a [`WireError`] that names the bad field; nothing past the
//! edge sees a wire type or a sentinel value.
//!
//! The checks split in two: a conversion checks what a message says about itself (lengths that
//! agree, finite numbers, a task that exists), and [`Rollout::check`] / [`Weights::check`] check
//! it against the run (T, the task's sizes), which only the receiver knows.

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::policy::{episode_seed, SeedStream};
use crate::mlp::{Dense, Head, MlpPolicy};
use crate::rollout::{roll_out, EarlyTermination, Episode, RolloutScratch, RolloutSpec};
use crate::tasks::{AnyEnv, EnvError, TaskName};

/// A message field that does not hold what the protocol allows.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum WireError {
    #[error("{field} is missing")]
    Missing { field: &'static str },
    #[error("{field}: {problem}")]
    Invalid { field: &'static str, problem: String },
}

impl WireError {
    pub fn invalid(field: &'static str, problem: impl Into<String>) -> WireError {
        WireError::Invalid { field, problem: problem.into() }
    }
}

/// The sizes every rollout of a run has: T steps of `obs_dim` observations and `act_dim`
/// actions.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Shape {
    pub steps: usize,
    pub obs_dim: usize,
    pub act_dim: usize,
}

/// How an actor's rollouts and weights travel.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum TransportKind {
    /// gRPC, any host.
    Grpc,
    /// iceoryx2 shared memory, same host.
    Shm,
}

impl TransportKind {
    pub fn name(self) -> &'static str {
        match self {
            TransportKind::Grpc => "grpc",
            TransportKind::Shm => "shm",
        }
    }

    /// The protocol's name of a transport (`grpc`, `shm`).
    pub fn parse(field: &'static str, name: &str) -> Result<TransportKind, WireError> {
        match name {
            "grpc" => Ok(TransportKind::Grpc),
            "shm" => Ok(TransportKind::Shm),
            other => Err(WireError::invalid(field, format!("must be grpc or shm, got '{other}'"))),
        }
    }
}

/// An actor's session secret: registration gives one (128 random bits from the OS-seeded
/// generator), and every rollout and discard report after it carries it, so no other client
/// can speak for that actor id. Its `Debug` does not show it.
#[derive(Clone, Copy, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
pub struct SessionKey(pub u128);

impl std::fmt::Debug for SessionKey {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(if self.0 == 0 { "SessionKey(none)" } else { "SessionKey(..)" })
    }
}

impl SessionKey {
    /// A fresh secret (never the zero key, which stands for "none").
    pub fn random() -> SessionKey {
        use rand::Rng;
        SessionKey(rand::rng().random::<u128>() | 1)
    }

    /// The key as the wire carries it: 16 bytes, big-endian.
    pub fn to_bytes(self) -> Vec<u8> {
        self.0.to_be_bytes().to_vec()
    }

    /// From `field`'s bytes: 16 of them, or none for the zero key.
    pub fn from_bytes(field: &'static str, bytes: &[u8]) -> Result<SessionKey, WireError> {
        match bytes.len() {
            0 => Ok(SessionKey(0)),
            16 => Ok(SessionKey(u128::from_be_bytes(bytes.try_into().map_err(|_| WireError::invalid(field, "not 16 bytes"))?))),
            n => Err(WireError::invalid(field, format!("{n} bytes; a session key has 16"))),
        }
    }

    /// As two `u64`s (high, low), for the shared-memory header.
    pub fn halves(self) -> (u64, u64) {
        ((self.0 >> 64) as u64, self.0 as u64)
    }

    pub fn from_halves(hi: u64, lo: u64) -> SessionKey {
        SessionKey((u128::from(hi) << 64) | u128::from(lo))
    }
}

/// An actor asking to join; `previous` is the session it held, when it re-registers (after a
/// broken connection, or with a resumed learner): it proves that this is the same actor.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Registration {
    pub actor: u32,
    pub transport: TransportKind,
    pub previous: Option<SessionKey>,
}

/// The names of the learner's shared-memory services for one actor.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ShmServices {
    /// The actor's own rollout service.
    pub rollouts: String,
    /// The event that wakes the learner's reader.
    pub ready: String,
    pub weights: String,
}

/// What registration assigns an actor: the task and its episode, the ET check, the seeds of its
/// episodes and where its stream resumes.
#[derive(Debug, Clone, PartialEq)]
pub struct Assignment {
    pub task: TaskName,
    pub shape: Shape,
    /// σ of the exploration noise, on normalized actions.
    pub exploration_sigma: f64,
    /// The half-episode check (`None`: keep every episode).
    pub early_termination: Option<EarlyTermination>,
    pub run_seed: u64,
    /// Episode `i` of actor `a` is attempt `a + i × seed_stride` of the run's training stream.
    pub seed_stride: u64,
    /// The newest policy version at registration.
    pub policy_version: u64,
    /// One actor; the learner updates after each of its kept episodes.
    pub lockstep: bool,
    /// Offered when the learner serves shared memory.
    pub shm: Option<ShmServices>,
    /// The actor's first episode index (past every episode the learner has from it).
    pub next_episode: u64,
    /// The session's secret, which its messages carry.
    pub session: SessionKey,
}

impl Assignment {
    /// The seeds of episode `index` of `actor`: the environment's reset seed (attempt
    /// `actor + index × seed_stride` of the run's training stream) and the seed of the episode's
    /// own exploration-noise generator (the same attempt of the noise stream). Both depend on
    /// nothing but the episode, so the learner can replay any episode it is sent.
    pub fn episode_seeds(&self, actor: u32, index: u64) -> EpisodeSeeds {
        let attempt = (actor as u64).wrapping_add(index.wrapping_mul(self.seed_stride.max(1)));
        EpisodeSeeds { reset: episode_seed(self.run_seed, SeedStream::Train, attempt), noise: episode_seed(self.run_seed, SeedStream::Noise, attempt) }
    }

    /// What one episode of this assignment needs besides the policy.
    pub fn rollout_spec(&self) -> RolloutSpec {
        RolloutSpec { episode_steps: self.shape.steps, exploration_sigma: self.exploration_sigma, early_termination: self.early_termination.clone() }
    }

    /// Checks the fields a wire format cannot check by itself; every conversion into an
    /// `Assignment` ends with it.
    pub fn validate(self) -> Result<Assignment, WireError> {
        let Shape { steps, obs_dim, act_dim } = self.shape;
        if steps == 0 || steps % 2 != 0 {
            return Err(WireError::invalid("episode_steps", format!("{steps}; T must be even and positive")));
        }
        if obs_dim == 0 || act_dim == 0 {
            return Err(WireError::invalid("obs_dim", format!("{obs_dim} observations and {act_dim} actions; both must be positive")));
        }
        if !(self.exploration_sigma.is_finite() && self.exploration_sigma >= 0.0) {
            return Err(WireError::invalid("exploration_sigma", format!("{}; must be finite and not negative", self.exploration_sigma)));
        }
        if self.session == SessionKey(0) {
            return Err(WireError::Missing { field: "session" });
        }
        if self.seed_stride == 0 {
            return Err(WireError::invalid("seed_stride", "0; must be positive"));
        }
        if let Some(et) = &self.early_termination {
            if !(et.s_th.is_finite() && et.s_th >= 0.0) {
                return Err(WireError::invalid("s_th", format!("{}; must be finite and not negative", et.s_th)));
            }
            if et.prefixes.is_empty() {
                return Err(WireError::invalid("expert_prefixes", "none; the ET check needs at least one"));
            }
            let want = steps / 2 * obs_dim;
            if let Some((i, p)) = et.prefixes.iter().enumerate().find(|(_, p)| p.len() != want || p.iter().any(|v| !v.is_finite())) {
                return Err(WireError::invalid("expert_prefixes", format!("prefix {i} holds {} values (want {want}: T/2 = {} steps × {obs_dim}) or a non-finite one", p.len(), steps / 2)));
            }
        }
        Ok(self)
    }
}

/// A kept episode as an actor ships it: its identity, what the ET check measured, the
/// transitions (row-major, float32) and the discards since the actor's last message. Being a
/// `Rollout` means being kept: a discarded episode is only ever counted ([`Discarded`]).
#[derive(Debug, Clone, PartialEq)]
pub struct Rollout {
    pub actor: u32,
    /// Index of the episode in the actor's stream.
    pub episode: u64,
    pub episode_seed: u64,
    /// The policy version it was rolled out with.
    pub policy_version: u64,
    /// S at T/2 (`None`: no check ran).
    pub dtw: Option<f64>,
    pub episode_return: f64,
    pub discarded_since_last: u64,
    pub steps: usize,
    pub obs: Vec<f32>,
    pub act: Vec<f32>,
    pub rew: Vec<f32>,
    pub next_obs: Vec<f32>,
}

/// The seeds one actor episode is rolled out from (see [`Assignment::episode_seeds`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct EpisodeSeeds {
    /// The environment's reset seed (a rollout's `episode_seed`).
    pub reset: u64,
    /// The seed of the episode's exploration-noise generator (ChaCha8).
    pub noise: u64,
}

impl EpisodeSeeds {
    /// Rolls out the episode these seeds name into `out`: what an actor ships, and what the
    /// learner's replay check runs again.
    pub fn roll_out(&self, env: &mut AnyEnv, policy: &mut MlpPolicy, spec: &RolloutSpec, scratch: &mut RolloutScratch, out: &mut Episode) -> Result<(), EnvError> {
        let mut rng = ChaCha8Rng::seed_from_u64(self.noise);
        roll_out(env, policy, spec, self.reset, &mut rng, scratch, out)
    }
}

/// Who shipped a rollout, and with what.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RolloutId {
    pub actor: u32,
    pub episode: u64,
    pub episode_seed: u64,
    pub policy_version: u64,
    pub discarded_since_last: u64,
}

impl Rollout {
    /// A kept episode, its values rounded to float32 as they travel.
    pub fn from_episode(id: RolloutId, ep: &Episode) -> Rollout {
        let f = |v: &[f64]| v.iter().map(|&x| x as f32).collect::<Vec<f32>>();
        Rollout {
            actor: id.actor,
            episode: id.episode,
            episode_seed: id.episode_seed,
            policy_version: id.policy_version,
            dtw: ep.dtw,
            episode_return: ep.episode_return,
            discarded_since_last: id.discarded_since_last,
            steps: ep.steps,
            obs: f(&ep.obs),
            act: f(&ep.act),
            rew: f(&ep.rew),
            next_obs: f(&ep.next_obs),
        }
    }

    /// Checks it against the run: T steps of the task's sizes, finite values, actions in
    /// [−1, 1], rewards <= 0 (every task's are), a return that is their sum, a finite DTW
    /// distance >= 0.
    pub fn check(&self, shape: Shape) -> Result<(), WireError> {
        let Shape { steps: t, obs_dim: o, act_dim: a } = shape;
        if self.steps != t || self.rew.len() != t {
            return Err(WireError::invalid("rewards", format!("{} steps, episodes have {t}", self.rew.len())));
        }
        if self.obs.len() != t * o || self.next_obs.len() != t * o {
            return Err(WireError::invalid("observations", format!("observations hold {} and {} values, want {} ({t} steps × {o})", self.obs.len(), self.next_obs.len(), t * o)));
        }
        if self.act.len() != t * a {
            return Err(WireError::invalid("actions", format!("actions hold {} values, want {} ({t} steps × {a})", self.act.len(), t * a)));
        }
        for (field, v) in [("observations", &self.obs), ("actions", &self.act), ("rewards", &self.rew), ("next_observations", &self.next_obs)] {
            if let Some(bad) = v.iter().position(|x| !x.is_finite()) {
                return Err(WireError::invalid(field, format!("non-finite value at position {bad}")));
            }
        }
        if self.act.iter().any(|x| x.abs() > 1.0) {
            return Err(WireError::invalid("actions", "an action is outside [-1, 1]"));
        }
        if let Some(bad) = self.rew.iter().position(|&r| r > 0.0) {
            return Err(WireError::invalid("rewards", format!("{} at step {bad}; every task's reward is <= 0", self.rew[bad])));
        }
        if !self.episode_return.is_finite() {
            return Err(WireError::invalid("episode_return", "non-finite return"));
        }
        // The return is the sum of the f64 rewards; the f32 ones sent differ from them by at
        // most 2^-24 relative each, all of one sign, so their sum is within 1e-7 relative.
        let sum: f64 = self.rew.iter().map(|&r| f64::from(r)).sum();
        if (self.episode_return - sum).abs() > 1e-6 * (1.0 + sum.abs()) {
            return Err(WireError::invalid("episode_return", format!("{} is not the sum of the rewards ({sum})", self.episode_return)));
        }
        if self.dtw.is_some_and(|d| !(d.is_finite() && d >= 0.0)) {
            return Err(WireError::invalid("dtw", format!("{:?}; a DTW distance is finite and not negative", self.dtw)));
        }
        Ok(())
    }
}

/// Episodes an actor discarded by ET: `count` of them, the last being episode `through` of its
/// stream; `last`: the actor's goodbye.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Discarded {
    pub actor: u32,
    pub count: u64,
    pub through: u64,
    pub last: bool,
}

/// What an actor sends on its rollout stream.
#[derive(Debug, Clone, PartialEq)]
pub enum ActorMessage {
    Rollout(Rollout),
    Discarded(Discarded),
}

/// One policy version as the learner publishes it.
#[derive(Debug, Clone, PartialEq)]
pub struct Weights {
    pub version: u64,
    /// Updates behind it.
    pub updates: u64,
    /// The run is over: this is the final policy.
    pub done: bool,
    pub policy: MlpPolicy,
}

impl Weights {
    /// From layers as a wire format lists them: each layer's input is the previous one's
    /// output, its weight holds `input × output` values, and every value is finite.
    pub fn from_layers(version: u64, updates: u64, done: bool, head: Head, layers: Vec<Dense>) -> Result<Weights, WireError> {
        if layers.is_empty() {
            return Err(WireError::invalid("layers", "none"));
        }
        for (i, l) in layers.iter().enumerate() {
            if l.weight.len() != l.input * l.output || l.bias.len() != l.output || (i > 0 && layers[i - 1].output != l.input) {
                return Err(WireError::invalid("layers", format!("layer {i} is inconsistent ({}×{}, {} weights, {} biases)", l.input, l.output, l.weight.len(), l.bias.len())));
            }
            if l.weight.iter().chain(&l.bias).any(|v| !v.is_finite()) {
                return Err(WireError::invalid("layers", format!("layer {i} has non-finite values")));
            }
        }
        Ok(Weights { version, updates, done, policy: MlpPolicy::from_dense(layers).with_head(head) })
    }

    /// Checks that the network maps the task's observations to its actions (a Gaussian head
    /// gives `[mean, log σ]`, twice the actions).
    pub fn check(&self, obs_dim: usize, act_dim: usize) -> Result<(), WireError> {
        let outputs = if self.policy.head.is_stochastic() { 2 * act_dim } else { act_dim };
        let (first, last) = (self.policy.layers.first().map_or(0, |l| l.input), self.policy.layers.last().map_or(0, |l| l.output));
        if first != obs_dim || last != outputs {
            return Err(WireError::invalid("layers", format!("v{}: the network maps {first} inputs to {last} outputs, not {obs_dim} observations to {outputs} ({act_dim} actions)", self.version)));
        }
        Ok(())
    }
}

/// One actor as the learner's status shows it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ActorStatus {
    pub id: u32,
    pub transport: TransportKind,
    pub kept: u64,
    pub discarded: u64,
    pub rejected: u64,
    pub late: u64,
    /// Policy versions between the one its last rollout used and the newest.
    pub lag: u64,
    pub last_seen_seconds: f64,
    /// Said goodbye.
    pub stopped: bool,
    /// Its rollouts the learner replayed (`trust.verify_fraction`) and found as sent, and
    /// those whose replay differed (rejected).
    #[serde(default)]
    pub replayed: u64,
    #[serde(default)]
    pub replay_mismatches: u64,
    /// Cut off for `trust.verify_strikes` mismatches: its session is revoked and its id refused
    /// for the rest of the run.
    #[serde(default)]
    pub banned: bool,
}

/// What the learner is doing: the status query's answer and `RUN_DIR/status.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Status {
    pub phase: String,
    pub task: String,
    pub episodes_kept: u64,
    pub episodes_discarded: u64,
    pub steps_kept: u64,
    pub steps_discarded: u64,
    pub episode_budget: u64,
    pub updates: u64,
    pub updates_per_second: f64,
    pub policy_version: u64,
    pub max_lag: u64,
    /// The newest evaluation's success rate (`None` before the first).
    pub last_eval_success: Option<f64>,
    /// Kept episodes at that evaluation.
    pub last_eval_episodes: u64,
    pub a_a: f64,
    pub q_agent: f64,
    pub q_expert: f64,
    pub agent_buffer: u64,
    pub expert_buffer: u64,
    pub rejected: u64,
    /// Rollouts dropped unstored because their sender went away while they waited.
    pub abandoned: u64,
    /// Policy versions not broadcast because a weight was not finite.
    pub withheld_policies: u64,
    /// Updates skipped (nothing changed) because a loss was not finite.
    pub skipped_updates: u64,
    /// Seconds since any actor last sent a message, while registration is open.
    pub idle_seconds: f64,
    /// Episode indices the actors ran after the checkpoint a resumed run started from, which it
    /// does not have.
    pub lost_after_checkpoint: u64,
    /// Rollouts replayed (over all actors, matched or not), those that did not match, and the
    /// mean seconds one replay took.
    #[serde(default)]
    pub replayed: u64,
    #[serde(default)]
    pub replay_mismatches: u64,
    #[serde(default)]
    pub replay_seconds: f64,
    pub wall_seconds: f64,
    pub actors: Vec<ActorStatus>,
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rollout() -> Rollout {
        let (t, o, a) = (4, 3, 1);
        Rollout {
            actor: 0,
            episode: 0,
            episode_seed: 0,
            policy_version: 0,
            dtw: Some(1.0),
            episode_return: -2.0,
            discarded_since_last: 0,
            steps: t,
            obs: vec![0.0; t * o],
            act: vec![0.5; t * a],
            rew: vec![-0.5; t],
            next_obs: vec![0.0; t * o],
        }
    }

    const SHAPE: Shape = Shape { steps: 4, obs_dim: 3, act_dim: 1 };

    /// Each broken field is named.
    #[test]
    fn a_bad_rollout_names_its_field() {
        assert_eq!(rollout().check(SHAPE), Ok(()));
        let field = |r: Rollout| match r.check(SHAPE) {
            Err(WireError::Invalid { field, .. }) => field,
            other => panic!("{other:?}"),
        };
        let mut r = rollout();
        r.obs.pop();
        assert_eq!(field(r), "observations");
        let mut r = rollout();
        r.next_obs[2] = f32::INFINITY;
        assert_eq!(field(r), "next_observations");
        let mut r = rollout();
        r.act[0] = 1.5;
        assert_eq!(field(r), "actions");
        let mut r = rollout();
        r.episode_return = f64::NAN;
        assert_eq!(field(r), "episode_return");
        let mut r = rollout();
        r.dtw = Some(-1.0);
        assert_eq!(field(r), "dtw");
        let mut r = rollout();
        r.rew[1] = 0.25;
        assert_eq!(field(r), "rewards");
        let mut r = rollout();
        r.episode_return = -12345.0;
        assert_eq!(field(r), "episode_return");
        let mut r = rollout();
        r.steps = 2;
        r.rew.truncate(2);
        assert_eq!(field(r), "rewards");
    }

    #[test]
    fn weights_are_checked_layer_by_layer_and_against_the_task() {
        let dense = |i: usize, o: usize| Dense { input: i, output: o, weight: vec![0.1; i * o], bias: vec![0.0; o] };
        let w = Weights::from_layers(3, 0, false, Head::Deterministic, vec![dense(3, 8), dense(8, 1)]).expect("consistent");
        assert_eq!(w.check(3, 1), Ok(()));
        assert!(w.check(4, 1).is_err() && w.check(3, 2).is_err());
        let g = Weights::from_layers(3, 0, false, Head::Gaussian, vec![dense(3, 8), dense(8, 2)]).expect("consistent");
        assert_eq!(g.check(3, 1), Ok(()));
        assert!(Weights::from_layers(0, 0, false, Head::Deterministic, vec![dense(3, 8), dense(7, 1)]).is_err(), "a broken chain");
        assert!(Weights::from_layers(0, 0, false, Head::Deterministic, Vec::new()).is_err(), "no layers");
        let mut nan = dense(3, 1);
        nan.bias[0] = f32::NAN;
        assert!(Weights::from_layers(0, 0, false, Head::Deterministic, vec![nan]).is_err(), "a NaN");
    }

    #[test]
    fn an_assignment_is_validated() {
        let a = Assignment {
            task: TaskName::Pendulum,
            shape: Shape { steps: 4, obs_dim: 3, act_dim: 1 },
            exploration_sigma: 0.1,
            early_termination: Some(EarlyTermination { s_th: 1.0, band: None, prefixes: vec![vec![0.0; 6]] }),
            run_seed: 0,
            seed_stride: 1 << 16,
            policy_version: 0,
            lockstep: false,
            shm: None,
            next_episode: 0,
            session: SessionKey(7),
        };
        assert!(a.clone().validate().is_ok());
        let field = |a: Assignment| match a.validate() {
            Err(WireError::Invalid { field, .. }) => field,
            other => panic!("{other:?}"),
        };
        assert_eq!(field(Assignment { shape: Shape { steps: 3, ..a.shape }, ..a.clone() }), "episode_steps");
        assert_eq!(field(Assignment { exploration_sigma: f64::NAN, ..a.clone() }), "exploration_sigma");
        assert_eq!(field(Assignment { seed_stride: 0, ..a.clone() }), "seed_stride");
        assert!(matches!(Assignment { session: SessionKey(0), ..a.clone() }.validate(), Err(WireError::Missing { field: "session" })));
        let short = Some(EarlyTermination { s_th: 1.0, band: None, prefixes: vec![vec![0.0; 5]] });
        assert_eq!(field(Assignment { early_termination: short, ..a.clone() }), "expert_prefixes");
    }
}
