//! The policy interface shared by scripted experts, learned policies and evaluation, and the
//! seed streams that keep training, evaluation and demo episodes apart.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::tasks::{AnyEnv, Env};

/// Something that picks an action for the current state of a task.
pub trait Policy {
    /// Called at the start of every episode, with that episode's seed.
    fn reset(&mut self, _seed: u64) {}

    /// Writes the normalized action (`[-1, 1]`, shape `[act_dim]`) for the env's current state.
    /// Learned policies read only `env.observation()`; scripted experts may read the simulator.
    fn act(&mut self, env: &AnyEnv, out: &mut [f64]);
}

/// Uniformly random normalized actions, seeded per episode: a floor for evaluations.
#[derive(Debug)]
pub struct RandomPolicy {
    rng: ChaCha8Rng,
}

impl Default for RandomPolicy {
    fn default() -> Self {
        RandomPolicy { rng: ChaCha8Rng::seed_from_u64(0) }
    }
}

impl Policy for RandomPolicy {
    fn reset(&mut self, seed: u64) {
        self.rng = ChaCha8Rng::seed_from_u64(seed ^ 0x5eed_0f_7a11d0);
    }

    fn act(&mut self, env: &AnyEnv, out: &mut [f64]) {
        debug_assert_eq!(out.len(), env.spec().act_dim());
        for a in out {
            *a = self.rng.random_range(-1.0..=1.0);
        }
    }
}

/// Independent seed streams: an episode's seed is a hash of (base seed, stream, index), so the
/// evaluation episodes of a run never repeat its training or demonstration episodes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u64)]
pub enum SeedStream {
    Demos = 1,
    Eval = 2,
    Train = 3,
    /// The exploration noise of an actor's training episodes (one generator per episode).
    Noise = 4,
}

/// The seed of episode `index` of `stream` under `base`.
pub fn episode_seed(base: u64, stream: SeedStream, index: u64) -> u64 {
    splitmix64(splitmix64(base ^ splitmix64(stream as u64)) ^ index)
}

fn splitmix64(mut x: u64) -> u64 {
    x = x.wrapping_add(0x9e37_79b9_7f4a_7c15);
    x = (x ^ (x >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    x = (x ^ (x >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    x ^ (x >> 31)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Streams and indices give distinct seeds, and the same inputs the same seed.
    #[test]
    fn seed_streams_differ() {
        let a = episode_seed(7, SeedStream::Eval, 0);
        assert_eq!(a, episode_seed(7, SeedStream::Eval, 0));
        assert_ne!(a, episode_seed(7, SeedStream::Train, 0));
        assert_ne!(a, episode_seed(7, SeedStream::Eval, 1));
        assert_ne!(a, episode_seed(8, SeedStream::Eval, 0));
    }
}
