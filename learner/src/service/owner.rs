//! The one owner of the training state: the trainer loop's thread holds the [`State`] and the
//! inbox's receiving ends, answers every message between updates, and publishes a snapshot
//! after each change for the edges to read.

use std::sync::Arc;
use std::time::{Duration, Instant};

use awet_common::shutdown::Shutdown;
use tokio::runtime::Handle;

use crate::offline::Phase;

use super::ingest::{Admission, IngestError};
use super::inbox::{Control, Envelope, Queues, Snapshot};
use super::state::{State, Work};

/// How long an idle owner waits for a message before it looks at the stop request again.
const IDLE: Duration = Duration::from_millis(100);

/// The owner of a service run's state.
#[derive(Debug)]
pub struct Owner {
    pub(super) st: State,
    queues: Queues,
    /// A rollout taken from the queue that may not be stored yet (backpressure, or a full
    /// budget): while it waits, the queue behind it does too.
    held: Option<Envelope>,
    handle: Handle,
    shutdown: Shutdown,
}

/// What one wait brought.
enum Arrival {
    Rollout(Envelope),
    Control(Control),
    Nothing,
}

impl Owner {
    pub(super) fn new(st: State, queues: Queues, handle: Handle, shutdown: Shutdown) -> Owner {
        let owner = Owner { st, queues, held: None, handle, shutdown };
        owner.publish();
        owner
    }

    /// Publishes the state's snapshot for the edges.
    pub(super) fn publish(&self) {
        self.queues.replay.keep_from(self.st.version_floor());
        self.queues.snapshot.send_replace(Arc::new(Snapshot {
            status: self.st.status(),
            done: self.st.done,
            open: self.st.assignment.is_some(),
            at: Instant::now(),
            last: self.st.last,
            checkpoint_at: self.st.checkpoint_at,
        }));
    }

    /// D_A, for inspection (the transport conformance tests read what was stored).
    pub fn agent_buffer(&self) -> &crate::buffer::AgentBuffer {
        &self.st.d_a
    }

    /// The ingested episodes whose metrics lines are not written yet, oldest first.
    pub fn ingested(&self) -> impl Iterator<Item = &super::state::IngestLine> {
        self.st.pending.iter()
    }

    pub(super) fn set_phase(&mut self, phase: Phase) {
        self.st.phase = phase;
        self.publish();
    }

    /// Answers everything that has arrived, storing rollouts as far as the pacing allows; with
    /// a nonzero `wait` and nothing to answer, first waits up to `wait` for a message (or the
    /// stop request). Returns whether anything was answered.
    pub fn serve(&mut self, wait: Duration) -> bool {
        let mut answered = self.drain();
        if !answered && !wait.is_zero() {
            match self.wait(wait) {
                Arrival::Rollout(e) => self.take(e),
                Arrival::Control(c) => self.control(c),
                Arrival::Nothing => return false,
            }
            answered = true;
            self.drain();
        }
        answered
    }

    /// Answers what has arrived without waiting.
    fn drain(&mut self) -> bool {
        let mut answered = false;
        while let Ok(c) = self.queues.control.try_recv() {
            self.control(c);
            answered = true;
        }
        loop {
            if let Some(e) = &self.held
                && e.reply.is_closed()
            {
                // Its sender went away while it waited: dropped, not stored.
                self.held = None;
                self.st.abandoned += 1;
                answered = true;
            }
            if let Some(e) = &self.held {
                match self.st.admit(&e.rollout) {
                    Admission::Held => break,
                    outcome => {
                        let e = self.held.take().expect("held");
                        self.answer(e.reply, outcome);
                        answered = true;
                    }
                }
            }
            match self.queues.rollouts.try_recv() {
                Ok(e) => {
                    self.take(e);
                    answered = true;
                }
                Err(_) => break,
            }
        }
        answered
    }

    /// Waits up to `wait` for a control message, a rollout (unless one is held) or the stop
    /// request.
    fn wait(&mut self, wait: Duration) -> Arrival {
        let (queues, holding, shutdown) = (&mut self.queues, self.held.is_some(), &self.shutdown);
        let stopping = shutdown.is_triggered();
        self.handle.block_on(async {
            tokio::select! {
                Some(c) = queues.control.recv() => Arrival::Control(c),
                Some(e) = queues.rollouts.recv(), if !holding => Arrival::Rollout(e),
                () = shutdown.wait(), if !stopping => Arrival::Nothing,
                () = tokio::time::sleep(wait) => Arrival::Nothing,
            }
        })
    }

    /// A rollout taken from the queue: answered now, or held.
    fn take(&mut self, Envelope { rollout: r, key, replay, reply }: Envelope) {
        self.st.heard();
        if reply.is_closed() {
            // Its sender went away while it was queued: dropped, not stored.
            self.st.abandoned += 1;
            self.publish();
            return;
        }
        if let Err(e) = self.st.authenticate(r.actor, key) {
            self.publish();
            let _ = reply.send(Err(e));
            return;
        }
        if let Some(source) = self.st.out_of_bounds(&r) {
            self.st.malformed(Some(r.actor));
            let (actor, episode) = (r.actor, r.episode);
            self.publish();
            let _ = reply.send(Err(IngestError::Malformed { actor, episode, source }));
            return;
        }
        // A resend of a stored episode was checked when it was stored (its version may be gone).
        if let Some(verdict) = replay.filter(|_| !self.st.stored(&r))
            && let Err(e) = self.st.replayed(r.actor, r.episode, verdict)
        {
            self.publish();
            let _ = reply.send(Err(e));
            return;
        }
        self.st.first_after_resume(&r);
        self.st.arrived(&r);
        match self.st.admit(&r) {
            Admission::Held => self.held = Some(Envelope { rollout: r, key, replay: None, reply }),
            outcome => self.answer(reply, outcome),
        }
    }

    fn answer(&self, reply: super::inbox::Reply<Result<(), IngestError>>, outcome: Admission) {
        self.publish();
        let _ = reply.send(match outcome {
            Admission::Stored | Admission::Duplicate => Ok(()),
            Admission::Refused(e) => Err(e),
            Admission::Held => unreachable!("a held rollout is not answered"),
        });
    }

    fn control(&mut self, c: Control) {
        if !matches!(c, Control::Rejected(_)) {
            self.st.heard();
        }
        match c {
            Control::Register(r, reply) => {
                let start = self.queues.replay.start_version(r.transport, self.st.version);
                let result = self.st.register(r, start);
                self.publish();
                let _ = reply.send(result);
            }
            Control::Discarded(d, key, reply) => {
                let result = self.st.authenticate(d.actor, key).and_then(|()| self.st.discarded(d));
                self.publish();
                let _ = reply.send(result);
            }
            Control::Rejected(actor) => {
                self.st.malformed(actor);
                self.publish();
            }
        }
    }

    /// Serves until there is work for the trainer: an update, a publication (`unpublished`
    /// updates and nothing to train on) or the end of the run.
    pub(super) fn next_work(&mut self, unpublished: bool) -> Work {
        loop {
            self.serve(Duration::ZERO);
            self.st.stop_requested |= self.shutdown.is_triggered();
            match self.st.work(unpublished) {
                Work::Wait => {
                    self.st.warn_if_idle();
                    self.serve(IDLE);
                }
                work => return work,
            }
        }
    }

    /// Ends the run (`phase`: done or stopped): no rollout is stored from now on; those held
    /// or queued are refused as late when they are answered.
    pub fn finish(&mut self, phase: Phase) {
        self.st.phase = phase;
        self.st.done = true;
        self.serve(Duration::ZERO);
        self.publish();
    }

    /// Serves until every actor has said goodbye (see [`State::goodbyes_said`]) or `limit`
    /// passes, so the counts written next include all they shipped.
    pub(super) fn wait_for_goodbyes(&mut self, limit: Duration) {
        let done_at = Instant::now();
        while done_at.elapsed() < limit && !self.st.goodbyes_said(done_at) {
            self.serve(Duration::from_millis(20));
        }
    }
}

#[cfg(test)]
mod tests {
    use std::path::Path;

    use awet_common::protocol::{ActorMessage, Registration, Rollout, TransportKind};

    use super::super::inbox::inbox;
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

    /// Rollouts held back by `max_ahead_steps` are stored in the order they arrived, whichever
    /// transport's thread sent them, so no actor can be starved by another.
    #[test]
    fn held_rollouts_are_stored_in_arrival_order() {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../deploy/configs/reacher.toml");
        let cfg = Config::load(&path, &["service.max_ahead_steps=50".to_owned()]).expect("config");
        let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(1).enable_all().build().expect("runtime");
        let mut st = State::new(&cfg, 10, 2, Instant::now());
        st.assignment = Some(super::super::assignment(&cfg, 10, 2));
        let (_weights, weights_rx) = tokio::sync::watch::channel(Arc::new(awet_common::protocol::Weights { version: 0, updates: 0, done: false, policy: awet_common::mlp::MlpPolicy::from_dense(Vec::new()) }));
        // Room in the queue for all four, so each arrival is seen queued before the next is
        // sent; senders waiting on a full queue are served in the same FIFO order (tokio's
        // bounded channel guarantees it).
        let replay = Arc::new(super::super::Replay::new(&cfg.trust));
        let (edge, queues) = inbox(st.shape, 8, Snapshot { status: st.status(), done: false, open: false, at: Instant::now(), last: st.last, checkpoint_at: None }, weights_rx, None, replay);
        let mut owner = Owner::new(st, queues, rt.handle().clone(), Shutdown::new());
        let mut keys = Vec::new();
        for actor in [0, 1] {
            let e = edge.clone();
            let reg = rt.spawn(async move { e.register(Registration { actor, transport: TransportKind::Grpc, previous: None }).await });
            while !reg.is_finished() {
                owner.serve(Duration::from_millis(5));
            }
            keys.push(rt.block_on(reg).expect("task").expect("registered").session);
        }
        let send = |actor: u32, episode: u64| {
            let (e, key) = (edge.clone(), keys[actor as usize]);
            let rt = rt.handle().clone();
            std::thread::spawn(move || rt.block_on(e.submit(ActorMessage::Rollout(rollout(actor, episode)), key, super::super::Origin::Local)))
        };
        let first = send(0, 0);
        while !first.is_finished() {
            owner.serve(Duration::from_millis(5));
        }
        first.join().expect("thread").expect("the first rollout is stored at once");
        // 50 steps ahead of the updates: each of these waits. Actor 0 sends two before actor 1's.
        let arrivals = [(0, 1), (0, 2), (1, 0), (0, 3)];
        let mut handles = Vec::new();
        for &(id, ep) in &arrivals {
            handles.push(send(id, ep));
            // Each is in the queue (or held) before the next is sent.
            let t0 = Instant::now();
            while owner.held.is_none() || owner.queues.rollouts.len() + 1 < handles.len() {
                owner.serve(Duration::from_millis(1));
                assert!(t0.elapsed() < Duration::from_secs(10), "timed out");
            }
        }
        let mut stored = Vec::new();
        for k in 2..=arrivals.len() as u64 + 1 {
            // The trainer catches up; exactly one held rollout fits.
            owner.st.updates = owner.st.steps_kept;
            owner.serve(Duration::ZERO);
            assert_eq!(owner.st.episodes_kept, k);
            let last = owner.st.pending.back().expect("a line");
            stored.push((last.actor, last.episode));
        }
        for h in handles {
            h.join().expect("thread").expect("stored");
        }
        assert_eq!(stored, arrivals);
        assert!(owner.held.is_none());
    }
}
