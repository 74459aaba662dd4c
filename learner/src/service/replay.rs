//! Replay verification (`trust.verify_fraction`): the environments and the actors' policy
//! inference are deterministic (MuJoCo; the float32 MLP every actor runs), and each episode has
//! its own seeds, for the reset and for the exploration noise ([`Assignment::episode_seeds`]).
//! So the learner can roll an episode out again with the policy version it claims and compare
//! it with what was sent, value by value. Replays run at the edges (a blocking task for gRPC,
//! the shared-memory thread), never on the training thread; the owner counts the outcome
//! against the actor (see `State::replayed`).

use std::collections::VecDeque;
use std::sync::{Arc, Mutex, PoisonError, RwLock};
use std::time::Instant;

use awet_common::protocol::{Assignment, Rollout, Weights};
use awet_common::rollout::{Episode, RolloutScratch, RolloutSpec};
use awet_common::tasks::AnyEnv;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::config::TrustConfig;

/// Where an actor's messages come from, which sets the share of its rollouts replayed.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Origin {
    /// Shared memory, or gRPC from a loopback address.
    Local,
    /// gRPC from another host.
    Remote,
}

impl Origin {
    /// The origin of a gRPC peer (`None`: the transport did not say, taken as remote).
    pub fn of(peer: Option<std::net::SocketAddr>) -> Origin {
        match peer {
            Some(a) if a.ip().is_loopback() => Origin::Local,
            _ => Origin::Remote,
        }
    }
}

/// Why a replayed rollout was not taken.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum Mismatch {
    /// Not a strike against the actor: the learner no longer has that version.
    #[error("policy version {version} is older than every version the learner keeps for replay (the {kept} newest at most, trust.verify_history)")]
    Unavailable { version: u64, kept: usize },
    #[error("episode_seed {claimed} is not this episode's reset seed {expected}")]
    Seed { claimed: u64, expected: u64 },
    #[error("its replay ran {replayed} steps, the rollout has {claimed}")]
    Steps { claimed: usize, replayed: usize },
    #[error("its replay was discarded by the ET check (S = {dtw:?}) or the simulation failed, but the rollout was shipped as kept")]
    NotKept { dtw: Option<f64> },
    #[error("{field} at step {step}, dimension {dim}: {claimed} in the rollout, {replayed} in its replay")]
    Value { field: &'static str, step: usize, dim: usize, claimed: f64, replayed: f64 },
    #[error("{field}: {claimed:?} in the rollout, {replayed:?} in its replay")]
    Total { field: &'static str, claimed: Option<f64>, replayed: Option<f64> },
}

impl Mismatch {
    /// Whether it counts toward `trust.verify_strikes` (a replay that ran and differed).
    pub fn is_strike(&self) -> bool {
        !matches!(self, Mismatch::Unavailable { .. })
    }
}

/// What one replay found, and what it cost.
#[derive(Debug, Clone, PartialEq)]
pub struct Verdict {
    pub result: Result<(), Mismatch>,
    pub seconds: f64,
}

/// The run's episodes as actors roll them out: what registration assigns.
#[derive(Debug)]
struct Run {
    assignment: Assignment,
    spec: RolloutSpec,
}

/// The replay check shared by the edges, and the policy versions it may need.
#[derive(Debug)]
pub struct Replay {
    fraction: f64,
    fraction_local: f64,
    tolerance: f64,
    keep: usize,
    /// The newest `keep` versions broadcast, oldest first.
    history: Mutex<VecDeque<Arc<Weights>>>,
    run: RwLock<Option<Arc<Run>>>,
    /// Environments free for a replay (one is made when none is).
    envs: Mutex<Vec<AnyEnv>>,
    /// Which rollouts are replayed: drawn from the OS's entropy, so an actor cannot tell.
    draw: Mutex<ChaCha8Rng>,
    /// Replays under way on gRPC's blocking threads, at most one per core: more streams wait
    /// their turn rather than each taking a thread.
    pub(super) running: tokio::sync::Semaphore,
    /// The version the shared-memory thread last published: what a shm actor that registers
    /// now may start from (the shm thread can be behind the broadcast).
    shm_published: std::sync::atomic::AtomicU64,
}

impl Replay {
    pub fn new(trust: &TrustConfig) -> Replay {
        Replay {
            fraction: trust.verify_fraction,
            fraction_local: trust.verify_fraction_loopback,
            tolerance: trust.verify_tolerance,
            keep: trust.verify_history,
            history: Mutex::new(VecDeque::new()),
            run: RwLock::new(None),
            envs: Mutex::new(Vec::new()),
            draw: Mutex::new(ChaCha8Rng::from_os_rng()),
            shm_published: std::sync::atomic::AtomicU64::new(0),
            running: tokio::sync::Semaphore::new(std::thread::available_parallelism().map_or(2, std::num::NonZeroUsize::get)),
        }
    }

    /// Whether any rollout may be replayed (else no version is kept).
    pub fn enabled(&self) -> bool {
        self.fraction > 0.0 || self.fraction_local > 0.0
    }

    /// The run's assignment (registration is open): the episodes replays roll out, with the
    /// ET check's expert prefixes as the actors hold them (the wire carries them as float32).
    pub fn open(&self, a: &Assignment) {
        let mut spec = a.rollout_spec();
        if let Some(et) = &mut spec.early_termination {
            for v in et.prefixes.iter_mut().flatten() {
                *v = f64::from(*v as f32);
            }
        }
        let run = Run { spec, assignment: a.clone() };
        *self.run.write().unwrap_or_else(PoisonError::into_inner) = Some(Arc::new(run));
    }

    /// A version that went out to the actors.
    pub fn record(&self, w: &Arc<Weights>) {
        if !self.enabled() {
            return;
        }
        let mut h = self.history.lock().unwrap_or_else(PoisonError::into_inner);
        if h.back().is_some_and(|last| last.version == w.version) {
            h.pop_back();
        }
        h.push_back(Arc::clone(w));
        while h.len() > self.keep {
            h.pop_front();
        }
    }

    /// The shared-memory thread published `version`.
    pub fn published_shm(&self, version: u64) {
        self.shm_published.store(version, std::sync::atomic::Ordering::Release);
    }

    /// The oldest version an actor registering now over `transport` may roll out with, when
    /// the newest recorded is `newest`: gRPC subscribers get the newest, shm subscribers the
    /// last sample the shm thread published.
    pub fn start_version(&self, transport: awet_common::protocol::TransportKind, newest: u64) -> u64 {
        match transport {
            awet_common::protocol::TransportKind::Grpc => newest,
            awet_common::protocol::TransportKind::Shm => newest.min(self.shm_published.load(std::sync::atomic::Ordering::Acquire)),
        }
    }

    /// Drops the versions older than `floor`, the oldest any live actor may still claim (the
    /// owner's [`State::version_floor`](super::state::State::version_floor)); the newest stays.
    pub fn keep_from(&self, floor: u64) {
        if !self.enabled() {
            return;
        }
        let mut h = self.history.lock().unwrap_or_else(PoisonError::into_inner);
        while h.len() > 1 && h.front().is_some_and(|w| w.version < floor) {
            h.pop_front();
        }
    }

    /// The versions kept now (oldest, newest, count), for tests and status.
    pub fn kept(&self) -> Option<(u64, u64, usize)> {
        let h = self.history.lock().unwrap_or_else(PoisonError::into_inner);
        Some((h.front()?.version, h.back()?.version, h.len()))
    }

    /// Whether to replay the next rollout from `origin` (a fresh draw each call).
    pub fn chosen(&self, origin: Origin) -> bool {
        let p = match origin {
            Origin::Local => self.fraction_local,
            Origin::Remote => self.fraction,
        };
        p > 0.0 && (p >= 1.0 || self.draw.lock().unwrap_or_else(PoisonError::into_inner).random_bool(p))
    }

    /// Rolls `r` out again (its shape already checked at the edge) and compares.
    pub fn verify(&self, r: &Rollout) -> Verdict {
        let t0 = Instant::now();
        let result = self.replay(r);
        Verdict { result, seconds: t0.elapsed().as_secs_f64() }
    }

    fn replay(&self, r: &Rollout) -> Result<(), Mismatch> {
        let run = self.run.read().unwrap_or_else(PoisonError::into_inner).clone();
        let weights = self.history.lock().unwrap_or_else(PoisonError::into_inner).iter().rev().find(|w| w.version == r.policy_version).cloned();
        let (Some(run), Some(weights)) = (run, weights) else {
            return Err(Mismatch::Unavailable { version: r.policy_version, kept: self.keep });
        };
        let seeds = run.assignment.episode_seeds(r.actor, r.episode);
        if seeds.reset != r.episode_seed {
            return Err(Mismatch::Seed { claimed: r.episode_seed, expected: seeds.reset });
        }
        let mut env = self.envs.lock().unwrap_or_else(PoisonError::into_inner).pop();
        if env.is_none() {
            // The task was made at start-up, so it can be made again.
            env = AnyEnv::new(run.assignment.task).ok();
        }
        let Some(mut env) = env else {
            return Err(Mismatch::NotKept { dtw: None });
        };
        let mut policy = weights.policy.clone();
        let mut episode = Episode::default();
        let rolled = seeds.roll_out(&mut env, &mut policy, &run.spec, &mut RolloutScratch::default(), &mut episode);
        self.envs.lock().unwrap_or_else(PoisonError::into_inner).push(env);
        if rolled.is_err() || !episode.kept {
            return Err(Mismatch::NotKept { dtw: episode.dtw });
        }
        self.compare(r, &episode)
    }

    /// The first value of `r`, in time, that is not what its replay `ep` gave.
    fn compare(&self, r: &Rollout, ep: &Episode) -> Result<(), Mismatch> {
        if r.steps != ep.steps {
            return Err(Mismatch::Steps { claimed: r.steps, replayed: ep.steps });
        }
        let tol = self.tolerance;
        let close = |claimed: f64, replayed: f64| (claimed - replayed).abs() <= tol * replayed.abs().max(1.0);
        let (o, a) = (ep.obs.len() / ep.steps.max(1), ep.act.len() / ep.steps.max(1));
        for step in 0..ep.steps {
            let rows: [(&'static str, &[f32], &[f64]); 4] = [
                ("observations", &r.obs[step * o..(step + 1) * o], &ep.obs[step * o..(step + 1) * o]),
                ("actions", &r.act[step * a..(step + 1) * a], &ep.act[step * a..(step + 1) * a]),
                ("rewards", &r.rew[step..=step], &ep.rew[step..=step]),
                ("next_observations", &r.next_obs[step * o..(step + 1) * o], &ep.next_obs[step * o..(step + 1) * o]),
            ];
            for (field, claimed, replayed) in rows {
                // The rollout carries float32: the replay is rounded the same way first.
                let differs = claimed.iter().zip(replayed).map(|(&c, &p)| (f64::from(c), f64::from(p as f32))).enumerate().find(|&(_, (c, p))| !close(c, p));
                if let Some((dim, (claimed, replayed))) = differs {
                    return Err(Mismatch::Value { field, step, dim, claimed, replayed });
                }
            }
        }
        if !close(r.episode_return, ep.episode_return) {
            return Err(Mismatch::Total { field: "episode_return", claimed: Some(r.episode_return), replayed: Some(ep.episode_return) });
        }
        match (r.dtw, ep.dtw) {
            (None, None) => Ok(()),
            (Some(c), Some(p)) if close(c, p) => Ok(()),
            (claimed, replayed) => Err(Mismatch::Total { field: "dtw", claimed, replayed }),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn weights(version: u64) -> Arc<Weights> {
        Arc::new(Weights { version, updates: 0, done: false, policy: awet_common::mlp::MlpPolicy::from_dense(Vec::new()) })
    }

    /// The versions a live actor may claim stay, older ones go (the newest always stays), and
    /// `trust.verify_history` caps the count; with replay off nothing is kept.
    #[test]
    fn versions_are_kept_from_the_floor_and_up_to_the_cap() {
        let trust = TrustConfig { verify_fraction_loopback: 1.0, verify_history: 5, ..TrustConfig::default() };
        let replay = Replay::new(&trust);
        for v in 0..4 {
            replay.record(&weights(v));
        }
        replay.keep_from(2);
        assert_eq!(replay.kept(), Some((2, 3, 2)));
        replay.keep_from(10);
        assert_eq!(replay.kept(), Some((3, 3, 1)), "the newest stays");
        for v in 4..12 {
            replay.record(&weights(v));
        }
        assert_eq!(replay.kept(), Some((7, 11, 5)), "capped");
        let off = Replay::new(&TrustConfig { verify_fraction: 0.0, ..TrustConfig::default() });
        off.record(&weights(0));
        assert_eq!(off.kept(), None);
        assert!(!off.chosen(Origin::Remote) && !off.chosen(Origin::Local));
    }
}
