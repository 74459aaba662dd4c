//! Ingest: a rollout checked (shape, values, identity), held back while the actors are too far
//! ahead of the updates, admitted in arrival order, deduplicated, and stored in D_A.

use std::sync::MutexGuard;
use std::time::{Duration, Instant};

use crate::buffer::Rows;
use crate::config::TimeLimit;

use super::state::{IngestLine, Shared, State};

/// A kept episode as it arrives, before it is checked.
#[derive(Debug, Clone)]
pub struct Incoming {
    pub actor_id: u32,
    pub episode: u64,
    pub episode_seed: u64,
    pub policy_version: u64,
    pub kept: bool,
    pub dtw: f64,
    pub episode_return: f64,
    pub steps: usize,
    pub obs: Vec<f32>,
    pub act: Vec<f32>,
    pub rew: Vec<f32>,
    pub next_obs: Vec<f32>,
    pub discarded_since_last: u64,
}

/// Why a rollout was not taken.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum Reject {
    #[error("actor {0} is not registered")]
    UnknownActor(u32),
    #[error("rollout of actor {actor} episode {episode}: {problem}")]
    Malformed { actor: u32, episode: u64, problem: String },
    #[error("rollout of actor {actor} episode {episode} claims policy version {claimed}, but the newest is {current}")]
    FutureVersion { actor: u32, episode: u64, claimed: u64, current: u64 },
    #[error("the run is finished")]
    Done,
}

impl Shared {
    /// Counts `count` discarded episodes of `actor_id`, the last of them episode `through` of its
    /// stream, unless a message covering `through` was counted already (a resend); `last`: the
    /// actor has stopped.
    pub fn discarded(&self, actor_id: u32, count: u64, through: u64, last: bool) -> Result<(), Reject> {
        let mut st = self.lock();
        let rec = st.actors.get_mut(&actor_id).ok_or(Reject::UnknownActor(actor_id))?;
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
    pub fn ingest(&self, r: Incoming) -> Result<(), Reject> {
        self.check_shape(&r)?;
        let mut st = self.lock();
        if r.discarded_since_last > 0
            && let Some(rec) = st.actors.get_mut(&r.actor_id)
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
        if let Some(rec) = st.actors.get_mut(&r.actor_id) {
            rec.kept += 1;
            rec.lag = lag;
            rec.last_seen = Instant::now();
            rec.received.insert(r.episode);
            rec.next_episode = rec.next_episode.max(r.episode + 1);
        }
        st.pending.push_back(IngestLine {
            kept_index,
            actor: r.actor_id,
            episode: r.episode,
            episode_seed: r.episode_seed,
            policy_version: r.policy_version,
            lag,
            episode_return: r.episode_return,
            dtw: (r.dtw >= 0.0).then_some(r.dtw),
            steps: r.steps,
        });
        drop(st);
        self.changed.notify_all();
        Ok(())
    }

    /// Waits, holding ticket `ticket`, until `r` may be stored: it is the oldest waiting
    /// rollout and the actors are no more than `service.max_ahead_steps` ahead of the updates.
    /// `Ok(false)`: a duplicate of a rollout already stored. The caller removes the ticket.
    pub(super) fn wait_for_room<'a>(&self, mut st: MutexGuard<'a, State>, r: &Incoming, ticket: u64) -> (MutexGuard<'a, State>, Result<bool, Reject>) {
        loop {
            if let Err(e) = self.check_known(&mut st, r) {
                return (st, Err(e));
            }
            if st.actors.get(&r.actor_id).is_some_and(|a| a.received.contains(&r.episode)) {
                return (st, Ok(false));
            }
            if st.done {
                if let Some(rec) = st.actors.get_mut(&r.actor_id) {
                    rec.late += 1;
                    rec.last_seen = Instant::now();
                }
                return (st, Err(Reject::Done));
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

    /// Counts a malformed message that never became an [`Incoming`].
    pub fn reject_malformed(&self, actor: u32, episode: u64, problem: String) -> Reject {
        let mut st = self.lock();
        st.rejected += 1;
        if let Some(rec) = st.actors.get_mut(&actor) {
            rec.rejected += 1;
        }
        Reject::Malformed { actor, episode, problem }
    }

    pub(super) fn check_known(&self, st: &mut State, r: &Incoming) -> Result<(), Reject> {
        let current = st.version;
        let Some(rec) = st.actors.get_mut(&r.actor_id) else {
            st.rejected += 1;
            return Err(Reject::UnknownActor(r.actor_id));
        };
        if r.policy_version > current {
            rec.rejected += 1;
            st.rejected += 1;
            return Err(Reject::FutureVersion { actor: r.actor_id, episode: r.episode, claimed: r.policy_version, current });
        }
        Ok(())
    }

    pub(super) fn check_shape(&self, r: &Incoming) -> Result<(), Reject> {
        let t = self.cfg.online.episode_steps;
        let (o, a) = (self.obs_dim, self.act_dim);
        let problem = if r.steps != t {
            Some(format!("{} steps, episodes have {t}", r.steps))
        } else if r.obs.len() != t * o || r.next_obs.len() != t * o {
            Some(format!("observations hold {} and {} values, want {} ({t} steps × {o})", r.obs.len(), r.next_obs.len(), t * o))
        } else if r.act.len() != t * a {
            Some(format!("actions hold {} values, want {} ({t} steps × {a})", r.act.len(), t * a))
        } else if !r.kept {
            Some("it is marked discarded; discarded episodes must not be shipped".to_owned())
        } else if let Some(bad) = [&r.obs, &r.act, &r.rew, &r.next_obs].iter().find_map(|v| v.iter().position(|x| !x.is_finite())) {
            Some(format!("non-finite value at position {bad}"))
        } else if r.act.iter().any(|x| x.abs() > 1.0) {
            Some("an action is outside [-1, 1]".to_owned())
        } else if !r.episode_return.is_finite() {
            Some("non-finite return".to_owned())
        } else {
            None
        };
        match problem {
            None => Ok(()),
            Some(problem) => Err(self.reject_malformed(r.actor_id, r.episode, problem)),
        }
    }

}

#[cfg(test)]
mod tests {
    use std::path::Path;
    use std::sync::Arc;

    use awet_proto::v1 as pb;

    use super::*;
    use crate::config::Config;

    fn rollout(actor_id: u32, episode: u64) -> Incoming {
        let (t, o, a) = (50, 10, 2);
        Incoming {
            actor_id,
            episode,
            episode_seed: episode,
            policy_version: 0,
            kept: true,
            dtw: -1.0,
            episode_return: 0.0,
            steps: t,
            obs: vec![0.0; t * o],
            act: vec![0.0; t * a],
            rew: vec![0.0; t],
            next_obs: vec![0.0; t * o],
            discarded_since_last: 0,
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
        *shared.register.lock().unwrap() = Some(pb::RegisterReply::default());
        for id in [0, 1] {
            shared.register(id, "grpc").expect("register");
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
