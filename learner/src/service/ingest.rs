//! Ingest: a rollout checked (shape, values, identity), held back while the actors are too far
//! ahead of the updates, admitted in arrival order, deduplicated, and stored in D_A.

use std::sync::MutexGuard;
use std::time::{Duration, Instant};

use awet_common::protocol::{Discarded, Rollout, Shape, WireError};

use crate::buffer::Rows;
use crate::config::TimeLimit;

use super::state::{IngestLine, Shared, State};

/// Why a rollout or discard report was not taken.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum IngestError {
    #[error("actor {0} is not registered")]
    UnknownActor(u32),
    #[error("rollout of actor {actor} episode {episode}: {source}")]
    Malformed { actor: u32, episode: u64, source: WireError },
    #[error("a message that names no actor: {0}")]
    Undecodable(WireError),
    #[error("rollout of actor {actor} episode {episode} claims policy version {claimed}, but the newest is {current}")]
    FutureVersion { actor: u32, episode: u64, claimed: u64, current: u64 },
    #[error("the run is finished")]
    Done,
}

impl Shared {
    /// Counts `count` discarded episodes of `actor_id`, the last of them episode `through` of its
    /// stream, unless a message covering `through` was counted already (a resend); `last`: the
    /// actor has stopped.
    pub fn discarded(&self, d: Discarded) -> Result<(), IngestError> {
        let Discarded { actor: actor_id, count, through, last } = d;
        let mut st = self.lock();
        let rec = st.actors.get_mut(&actor_id).ok_or(IngestError::UnknownActor(actor_id))?;
        rec.last_seen = Instant::now();
        rec.stopped |= last;
        if count == 0 || rec.discards_through.is_some_and(|t| through <= t) {
            return Ok(());
        }
        rec.discarded += count;
        rec.discards_through = Some(through);
        // A restarted actor goes on past these episodes, so its reports count.
        rec.next_episode = rec.next_episode.max(through + 1);
        st.episodes_discarded += count;
        Ok(())
    }

    /// Checks a rollout and stores it in D_A, waiting first while the actors are too far ahead
    /// of the updates. A duplicate (an actor resending after a reconnect) is accepted and not
    /// stored again. Nothing is stored unless every check passes.
    pub fn ingest(&self, r: Rollout) -> Result<(), IngestError> {
        self.check_shape(&r)?;
        let mut st = self.lock();
        if r.discarded_since_last > 0
            && let Some(rec) = st.actors.get_mut(&r.actor)
            && !rec.received.contains(&r.episode)
        {
            rec.discarded += r.discarded_since_last;
            st.episodes_discarded += r.discarded_since_last;
        }
        let ticket = st.next_ticket;
        st.next_ticket += 1;
        st.waiting.push_back(ticket);
        let (mut st, admitted) = self.wait_for_room(st, &r, ticket);
        st.waiting.retain(|&t| t != ticket);
        if !matches!(admitted, Ok(true)) {
            // The next ticket may be stored now.
            drop(st);
            self.changed.notify_all();
            return admitted.map(|_| ());
        }
        let rows = Rows { steps: r.steps, obs: &r.obs, act: &r.act, rew: &r.rew, next_obs: &r.next_obs };
        st.d_a.push_rollout(rows, self.cfg.online.time_limit == TimeLimit::Terminal);
        st.episodes_kept += 1;
        st.steps_kept += r.steps as u64;
        let (version, kept_index) = (st.version, st.episodes_kept);
        let lag = version - r.policy_version;
        st.max_lag = st.max_lag.max(lag);
        if let Some(rec) = st.actors.get_mut(&r.actor) {
            rec.kept += 1;
            rec.lag = lag;
            rec.last_seen = Instant::now();
            rec.received.insert(r.episode);
            rec.next_episode = rec.next_episode.max(r.episode + 1);
        }
        st.pending.push_back(IngestLine {
            kept_index,
            actor: r.actor,
            episode: r.episode,
            episode_seed: r.episode_seed,
            policy_version: r.policy_version,
            lag,
            episode_return: r.episode_return,
            dtw: r.dtw,
            steps: r.steps,
        });
        drop(st);
        self.changed.notify_all();
        Ok(())
    }

    /// Waits, holding ticket `ticket`, until `r` may be stored: it is the oldest waiting
    /// rollout and the actors are no more than `service.max_ahead_steps` ahead of the updates.
    /// `Ok(false)`: a duplicate of a rollout already stored. The caller removes the ticket.
    pub(super) fn wait_for_room<'a>(&self, mut st: MutexGuard<'a, State>, r: &Rollout, ticket: u64) -> (MutexGuard<'a, State>, Result<bool, IngestError>) {
        loop {
            if let Err(e) = self.check_known(&mut st, r) {
                return (st, Err(e));
            }
            if st.actors.get(&r.actor).is_some_and(|a| a.received.contains(&r.episode)) {
                return (st, Ok(false));
            }
            if st.done {
                if let Some(rec) = st.actors.get_mut(&r.actor) {
                    rec.late += 1;
                    rec.last_seen = Instant::now();
                }
                return (st, Err(IngestError::Done));
            }
            // The budget is full: hold the actor until the run ends, then refuse (late).
            let full = st.episodes_kept >= self.cfg.online.episodes as u64;
            let ahead = st.steps_kept as f64 - self.steps_trained(st.updates);
            let room = ahead + r.steps as f64 <= self.cfg.service.max_ahead_steps as f64 || st.steps_kept == 0;
            if !full && room && st.waiting.front() == Some(&ticket) {
                return (st, Ok(true));
            }
            st = self.changed.wait_timeout(st, Duration::from_millis(200)).map(|(g, _)| g).unwrap_or_else(|p| p.into_inner().0);
        }
    }

    /// Counts a malformed message (of `actor`'s `episode`, as far as it can be read).
    pub fn reject_malformed(&self, actor: u32, episode: u64, source: WireError) -> IngestError {
        let mut st = self.lock();
        st.rejected += 1;
        if let Some(rec) = st.actors.get_mut(&actor) {
            rec.rejected += 1;
        }
        IngestError::Malformed { actor, episode, source }
    }

    /// Counts a message that names no actor.
    pub fn reject_undecodable(&self, source: WireError) -> IngestError {
        self.lock().rejected += 1;
        IngestError::Undecodable(source)
    }

    pub(super) fn check_known(&self, st: &mut State, r: &Rollout) -> Result<(), IngestError> {
        let current = st.version;
        let Some(rec) = st.actors.get_mut(&r.actor) else {
            st.rejected += 1;
            return Err(IngestError::UnknownActor(r.actor));
        };
        if r.policy_version > current {
            rec.rejected += 1;
            st.rejected += 1;
            return Err(IngestError::FutureVersion { actor: r.actor, episode: r.episode, claimed: r.policy_version, current });
        }
        Ok(())
    }

    pub(super) fn check_shape(&self, r: &Rollout) -> Result<(), IngestError> {
        let shape = Shape { steps: self.cfg.online.episode_steps, obs_dim: self.obs_dim, act_dim: self.act_dim };
        r.check(shape).map_err(|e| self.reject_malformed(r.actor, r.episode, e))
    }
}

#[cfg(test)]
mod tests {
    use std::path::Path;
    use std::sync::Arc;

    use awet_common::protocol::{Registration, TransportKind};

    use super::*;
    use crate::config::Config;

    fn rollout(actor: u32, episode: u64) -> Rollout {
        let (t, o, a) = (50, 10, 2);
        Rollout {
            actor,
            episode,
            episode_seed: episode,
            policy_version: 0,
            dtw: None,
            episode_return: 0.0,
            discarded_since_last: 0,
            steps: t,
            obs: vec![0.0; t * o],
            act: vec![0.0; t * a],
            rew: vec![0.0; t],
            next_obs: vec![0.0; t * o],
        }
    }

    fn wait_until(shared: &Shared, what: impl Fn(&State) -> bool) {
        let t0 = Instant::now();
        while !what(&shared.lock()) {
            assert!(t0.elapsed() < Duration::from_secs(10), "timed out");
            std::thread::sleep(Duration::from_millis(5));
        }
    }

    /// Rollouts held back by `max_ahead_steps` are stored in the order they arrived, whichever
    /// thread wakes first, so no actor can be starved by another.
    #[test]
    fn held_rollouts_are_stored_in_arrival_order() {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../deploy/configs/reacher.toml");
        let cfg = Config::load(&path, &["service.max_ahead_steps=50".to_owned()]).expect("config");
        let shared = Arc::new(Shared::new(&cfg, 10, 2, Instant::now()));
        *shared.register.lock().unwrap() = Some(super::super::assignment(&cfg, 10, 2, None));
        for actor in [0, 1] {
            shared.register(Registration { actor, transport: TransportKind::Grpc }).expect("register");
        }
        shared.ingest(rollout(0, 0)).expect("the first rollout is stored at once");
        // 50 steps ahead of the updates: each of these waits. Actor 0 sends two before actor 1's.
        let arrivals = [(0, 1), (0, 2), (1, 0), (0, 3)];
        let mut handles = Vec::new();
        for (n, &(id, ep)) in arrivals.iter().enumerate() {
            let s = Arc::clone(&shared);
            handles.push(std::thread::spawn(move || s.ingest(rollout(id, ep))));
            wait_until(&shared, |st| st.waiting.len() == n + 1);
        }
        let mut stored = Vec::new();
        for k in 2..=arrivals.len() as u64 + 1 {
            // The trainer catches up; exactly one held rollout fits.
            {
                let mut st = shared.lock();
                st.updates = st.steps_kept;
            }
            shared.changed.notify_all();
            wait_until(&shared, |st| st.episodes_kept == k);
            let st = shared.lock();
            let last = st.pending.back().expect("a line");
            stored.push((last.actor, last.episode));
        }
        for h in handles {
            h.join().expect("thread").expect("stored");
        }
        assert_eq!(stored, arrivals);
        assert!(shared.lock().waiting.is_empty());
    }
}
