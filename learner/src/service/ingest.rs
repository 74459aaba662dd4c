//! Ingest, on the owner's thread: a rollout checked against what the learner knows of its
//! actor, held back while the actors are too far ahead of the updates, deduplicated, and stored
//! in D_A; discard reports counted once. The arrival order is the inbox's (one FIFO queue for
//! both transports), and a rollout is taken from it only when the one before is stored.

use std::time::Instant;

use awet_common::protocol::{Discarded, Rollout, SessionKey, WireError};

use crate::buffer::Rows;
use crate::config::TimeLimit;

use super::replay::{Mismatch, Verdict};
use super::state::{IngestLine, State};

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
    #[error("a message for actor {actor} does not carry that actor's session key (register first, or the session lapsed and another caller holds the id)")]
    Session { actor: u32 },
    #[error("actor {actor} was cut off after trust.verify_strikes rollouts whose replay differed from what it sent")]
    Banned { actor: u32 },
    #[error("rollout of actor {actor} episode {episode} is not what its replay gives: {mismatch}")]
    Replay { actor: u32, episode: u64, mismatch: Mismatch },
    #[error("the run is finished")]
    Done,
}

/// The observations the service accepts: D_E's range per dimension widened on each side by
/// `trust.obs_margin` times that range (at least 1).
#[derive(Debug, Clone, PartialEq)]
pub(super) struct Envelope {
    lo: Vec<f32>,
    hi: Vec<f32>,
}

impl Envelope {
    pub(super) fn around(d_e: &crate::buffer::ExpertBuffer, margin: f64) -> Envelope {
        let dim = d_e.obs_dim();
        let (mut lo, mut hi) = (vec![f64::INFINITY; dim], vec![f64::NEG_INFINITY; dim]);
        for row in d_e.episodes.iter().flat_map(|ep| ep.chunks_exact(dim)) {
            for (i, &v) in row.iter().enumerate() {
                lo[i] = lo[i].min(v);
                hi[i] = hi[i].max(v);
            }
        }
        let widen = |lo: f64, hi: f64| {
            let pad = margin * (hi - lo).max(1.0);
            ((lo - pad) as f32, (hi + pad) as f32)
        };
        let (lo, hi) = lo.iter().zip(&hi).map(|(&l, &h)| if l <= h { widen(l, h) } else { (f32::MIN, f32::MAX) }).unzip();
        Envelope { lo, hi }
    }

    /// The first value of `rows` (`[steps, dim]`) outside the envelope, as an error on `field`.
    fn check(&self, field: &'static str, rows: &[f32]) -> Result<(), WireError> {
        let dim = self.lo.len().max(1);
        match rows.iter().enumerate().find(|&(k, v)| !(self.lo[k % dim]..=self.hi[k % dim]).contains(v)) {
            None => Ok(()),
            Some((k, v)) => Err(WireError::invalid(field, format!("{v} at step {} dimension {} is outside [{}, {}] (D_E's range widened by trust.obs_margin)", k / dim, k % dim, self.lo[k % dim], self.hi[k % dim]))),
        }
    }
}

/// What becomes of a rollout taken from the inbox.
#[derive(Debug, PartialEq)]
pub(super) enum Admission {
    /// Stored in D_A.
    Stored,
    /// A duplicate of a rollout already stored (an actor resending after a reconnect):
    /// accepted, not stored again.
    Duplicate,
    /// Not yet: the actors are more than `service.max_ahead_steps` ahead of the updates, or
    /// the budget is full (then it waits for the end of the run, and is refused as late).
    Held,
    Refused(IngestError),
}

impl State {
    /// Counts `d.count` discarded episodes of `d.actor`, the last of them episode `d.through`
    /// of its stream, unless a report covering `through` was counted already (a resend);
    /// `d.last`: the actor has stopped.
    pub(super) fn discarded(&mut self, d: Discarded) -> Result<(), IngestError> {
        let Discarded { actor, count, through, last } = d;
        let window = self.cfg.trust.episode_window;
        let rec = self.actors.get_mut(&actor).ok_or(IngestError::UnknownActor(actor))?;
        let fresh = count > 0 && rec.discards_through.is_none_or(|t| through > t);
        // The actor's episodes are indices 0..=through: no more can have been discarded, and
        // `through` cannot run far past what the learner has heard of.
        let bound = if !fresh {
            None
        } else if !rec.resumed && through >= rec.next_episode.saturating_add(window) {
            Some(WireError::invalid("through_episode", format!("{through} is more than trust.episode_window ({window}) past the actor's next episode {}", rec.next_episode)))
        } else if rec.kept.saturating_add(rec.discarded).saturating_add(count) > through.saturating_add(1) {
            Some(WireError::invalid("count", format!("{count} more discarded, after {} kept and {} discarded, is more episodes than indices 0..={through} hold", rec.kept, rec.discarded)))
        } else {
            None
        };
        if let Some(source) = bound {
            rec.rejected += 1;
            self.rejected += 1;
            return Err(IngestError::Malformed { actor, episode: through, source });
        }
        if rec.resumed && fresh {
            rec.resumed = false;
            let gap = (through + 1).saturating_sub(count).saturating_sub(rec.next_episode);
            self.lost_after_checkpoint += gap;
        }
        rec.last_seen = Instant::now();
        rec.stopped |= last;
        if count == 0 || rec.discards_through.is_some_and(|t| through <= t) {
            return Ok(());
        }
        rec.discarded += count;
        rec.discards_through = Some(through);
        // A restarted actor goes on past these episodes, so its reports count.
        rec.next_episode = rec.next_episode.max(through + 1);
        self.episodes_discarded += count;
        Ok(())
    }

    /// Refuses (and counts) a message for a registered `actor` that does not carry its session
    /// key; it is not counted against the actor, whom it did not come from. A message for an
    /// unknown actor is left to the checks that name it.
    pub(super) fn authenticate(&mut self, actor: u32, key: SessionKey) -> Result<(), IngestError> {
        match self.actors.get(&actor) {
            Some(rec) if rec.session != key => {
                self.rejected += 1;
                Err(IngestError::Session { actor })
            }
            Some(rec) if rec.banned => {
                self.rejected += 1;
                Err(IngestError::Banned { actor })
            }
            _ => Ok(()),
        }
    }

    /// Counts the replay of a rollout of `actor` (authenticated): a match lets it on; a
    /// mismatch rejects it and counts against the actor, and its `trust.verify_strikes`-th cuts
    /// the actor off (its session is revoked and its id refused for the rest of the run).
    pub(super) fn replayed(&mut self, actor: u32, episode: u64, verdict: Verdict) -> Result<(), IngestError> {
        let strikes = self.cfg.trust.verify_strikes;
        let Some(rec) = self.actors.get_mut(&actor) else {
            return Err(IngestError::UnknownActor(actor));
        };
        self.replayed += 1;
        self.replay_seconds += verdict.seconds;
        let Err(mismatch) = verdict.result else {
            rec.replayed += 1;
            return Ok(());
        };
        rec.rejected += 1;
        self.rejected += 1;
        if mismatch.is_strike() {
            rec.replay_mismatches += 1;
            self.replay_mismatches += 1;
            tracing::warn!("actor {actor} episode {episode}: {mismatch} (mismatch {} of trust.verify_strikes = {strikes})", rec.replay_mismatches);
            if rec.replay_mismatches >= strikes && !rec.banned {
                rec.banned = true;
                tracing::error!("actor {actor} is cut off: {} of its rollouts were not what their replays give; its session is revoked and its id refused for the rest of the run", rec.replay_mismatches);
            }
        }
        Err(IngestError::Replay { actor, episode, mismatch })
    }

    /// Counts a message the edge refused (of `actor`, when it names one).
    pub(super) fn malformed(&mut self, actor: Option<u32>) {
        self.rejected += 1;
        if let Some(rec) = actor.and_then(|a| self.actors.get_mut(&a)) {
            rec.rejected += 1;
        }
    }

    /// Why `r` is outside what the service accepts beyond its shape, if it is: a reward under
    /// the task's floor, an observation outside the envelope, an episode index far past the
    /// actor's next one, or more discards than the indices before it hold. A resend of a stored
    /// episode is checked for its values only.
    pub(super) fn out_of_bounds(&self, r: &Rollout) -> Option<WireError> {
        let floor = self.cfg.task.reward_min() as f32;
        if let Some((t, v)) = r.rew.iter().enumerate().find(|&(_, &v)| v < floor) {
            return Some(WireError::invalid("rewards", format!("{v} at step {t} is below the task's floor {floor}")));
        }
        if let Some(env) = &self.envelope
            && let Err(e) = env.check("observations", &r.obs).and_then(|()| env.check("next_observations", &r.next_obs))
        {
            return Some(e);
        }
        let rec = self.actors.get(&r.actor)?;
        if rec.received.contains(&r.episode) {
            return None;
        }
        let window = self.cfg.trust.episode_window;
        if !rec.resumed && r.episode >= rec.next_episode.saturating_add(window) {
            return Some(WireError::invalid("episode", format!("{} is more than trust.episode_window ({window}) past the actor's next episode {}", r.episode, rec.next_episode)));
        }
        let before = rec.kept.saturating_add(rec.discarded).saturating_add(r.discarded_since_last);
        if before > r.episode {
            return Some(WireError::invalid("discarded_since_last", format!("{} more discarded, after {} kept and {} discarded, is more episodes than indices 0..{} hold", r.discarded_since_last, rec.kept, rec.discarded, r.episode)));
        }
        None
    }

    /// The first rollout of an actor restored from a checkpoint: the indices it skips past the
    /// record's next episode (less the discards it reports) were run after the checkpoint.
    pub(super) fn first_after_resume(&mut self, r: &Rollout) {
        if let Some(rec) = self.actors.get_mut(&r.actor)
            && rec.resumed
            && !rec.received.contains(&r.episode)
        {
            rec.resumed = false;
            let gap = r.episode.saturating_sub(r.discarded_since_last).saturating_sub(rec.next_episode);
            self.lost_after_checkpoint += gap;
        }
    }

    /// Counts the discards a rollout reports, once: when it first arrives (a resend of a stored
    /// episode reports nothing new).
    pub(super) fn arrived(&mut self, r: &Rollout) {
        if r.discarded_since_last > 0
            && let Some(rec) = self.actors.get_mut(&r.actor)
            && !rec.received.contains(&r.episode)
        {
            rec.discarded += r.discarded_since_last;
            self.episodes_discarded += r.discarded_since_last;
        }
    }

    /// Decides on `r` (already checked against the run's shape at the edge) and stores it when
    /// it may be. Nothing is stored unless every check passes.
    pub(super) fn admit(&mut self, r: &Rollout) -> Admission {
        let current = self.version;
        let Some(rec) = self.actors.get_mut(&r.actor) else {
            self.rejected += 1;
            return Admission::Refused(IngestError::UnknownActor(r.actor));
        };
        if r.policy_version > current {
            rec.rejected += 1;
            self.rejected += 1;
            return Admission::Refused(IngestError::FutureVersion { actor: r.actor, episode: r.episode, claimed: r.policy_version, current });
        }
        if rec.received.contains(&r.episode) {
            return Admission::Duplicate;
        }
        if self.done {
            rec.late += 1;
            rec.last_seen = Instant::now();
            return Admission::Refused(IngestError::Done);
        }
        let full = self.episodes_kept >= self.cfg.online.episodes as u64;
        let ahead = self.steps_kept as f64 - self.steps_trained(self.updates);
        let room = ahead + r.steps as f64 <= self.cfg.service.max_ahead_steps as f64 || self.steps_kept == 0;
        if full || !room {
            return Admission::Held;
        }
        self.store(r);
        Admission::Stored
    }

    fn store(&mut self, r: &Rollout) {
        let rows = Rows { steps: r.steps, obs: &r.obs, act: &r.act, rew: &r.rew, next_obs: &r.next_obs };
        self.d_a.push_rollout(rows, self.cfg.online.time_limit == TimeLimit::Terminal);
        self.episodes_kept += 1;
        self.steps_kept += r.steps as u64;
        let (version, kept_index) = (self.version, self.episodes_kept);
        let lag = version - r.policy_version;
        self.max_lag = self.max_lag.max(lag);
        if let Some(rec) = self.actors.get_mut(&r.actor) {
            rec.kept += 1;
            rec.lag = lag;
            rec.last_seen = Instant::now();
            rec.received.insert(r.episode);
            rec.version_floor = rec.version_floor.max(r.policy_version);
            rec.next_episode = rec.next_episode.max(r.episode + 1);
        }
        self.pending.push_back(IngestLine {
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
    }
}
