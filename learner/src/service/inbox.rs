//! The inbox: how the transports reach the one owner of the training state. Both edges (the
//! gRPC handlers and the shared-memory thread) check a message against the run's shape, then
//! send it here: rollouts into one bounded FIFO queue (a full queue makes the sender wait, which
//! is the backpressure, and the queue's order is the arrival order), registrations and discard
//! reports into a control queue the owner always reads. Each message carries a reply channel.
//! What the edges read back (status, done, the policy version) is the snapshot the owner
//! publishes after every change; the weights come from the broadcast's `watch`.

use std::future::Future;
use std::pin::Pin;
use std::sync::Arc;
use std::time::{Duration, Instant};

use awet_common::protocol::{ActorMessage, Assignment, Registration, Rollout, SessionKey, Shape, ShmServices, Status, Weights, WireError};
use tokio::runtime::Handle;
use tokio::sync::{mpsc, oneshot, watch};

use super::ingest::IngestError;
use super::replay::{Origin, Replay, Verdict};
use super::state::Refusal;

/// Rollouts queued for the owner beyond the one it holds; senders past these wait in order.
pub(super) const QUEUED_ROLLOUTS: usize = 1;

pub(super) type Reply<T> = oneshot::Sender<T>;

/// A checked rollout, the session key it came with, what its replay found (when it was
/// replayed), and where its answer goes.
#[derive(Debug)]
pub(super) struct Envelope {
    pub(super) rollout: Rollout,
    pub(super) key: SessionKey,
    pub(super) replay: Option<Verdict>,
    pub(super) reply: Reply<Result<(), IngestError>>,
}

/// Where the owner's answer to a message comes.
pub(super) type Answer = oneshot::Receiver<Result<(), IngestError>>;

/// A place in the rollout queue's line, held while the queue is full.
type Place = Pin<Box<dyn Future<Output = Result<mpsc::OwnedPermit<Envelope>, mpsc::error::SendError<()>>> + Send>>;

/// A message checked by its edge and ready for the owner.
pub(super) struct Parcel {
    item: Item,
    answer: Answer,
    place: Option<Place>,
}

impl std::fmt::Debug for Parcel {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Parcel").field("item", &self.item).field("waiting", &self.place.is_some()).finish_non_exhaustive()
    }
}

#[derive(Debug)]
enum Item {
    Rollout(Envelope),
    Control(Control),
}

/// What [`Inbox::offer`] did with a parcel.
#[derive(Debug)]
pub(super) enum Offered {
    /// In the owner's queue; its answer comes here.
    Delivered(Answer),
    /// The queue stayed full: offer it again.
    Waiting(Box<Parcel>),
}

/// What the owner answers besides rollouts.
#[derive(Debug)]
pub(super) enum Control {
    Register(Registration, Reply<Result<Assignment, Refusal>>),
    Discarded(awet_common::protocol::Discarded, SessionKey, Reply<Result<(), IngestError>>),
    /// A message the edge refused, counted against the actor it names.
    Rejected(Option<u32>),
}

/// A request to the shared-memory thread to serve an actor's own rollout service (made if it
/// is not yet), answered with the names the actor needs.
pub(super) type ShmOpen = (u32, std::sync::mpsc::Sender<Result<ShmServices, String>>);

/// What the owner last published.
#[derive(Debug, Clone)]
pub(super) struct Snapshot {
    pub(super) status: Status,
    /// The run is over (done or stopped).
    pub(super) done: bool,
    /// Registration is open (the offline stage is over).
    pub(super) open: bool,
    pub(super) at: Instant,
    /// The last update's metrics and when the newest checkpoint was taken (for the metrics
    /// endpoint; not in the status reply).
    pub(super) last: crate::agent::UpdateMetrics,
    pub(super) checkpoint_at: Option<Instant>,
}

/// The receiving ends, for the owner.
#[derive(Debug)]
pub(super) struct Queues {
    pub(super) rollouts: mpsc::Receiver<Envelope>,
    pub(super) control: mpsc::UnboundedReceiver<Control>,
    pub(super) snapshot: watch::Sender<Arc<Snapshot>>,
    /// The edges' replay check, which the owner tells which versions may still be claimed.
    pub(super) replay: Arc<Replay>,
}

/// The sending ends, for the transports' edges.
#[derive(Debug, Clone)]
pub struct Inbox {
    shape: Shape,
    rollouts: mpsc::Sender<Envelope>,
    control: mpsc::UnboundedSender<Control>,
    snapshot: watch::Receiver<Arc<Snapshot>>,
    weights: watch::Receiver<Arc<Weights>>,
    /// The shared-memory thread's requests, when shm is on.
    shm: Option<std::sync::mpsc::Sender<ShmOpen>>,
    replay: Arc<Replay>,
}

/// An inbox and its queues (room for `queued` rollouts); `first` is the snapshot to show
/// before the owner publishes one.
pub(super) fn inbox(shape: Shape, queued: usize, first: Snapshot, weights: watch::Receiver<Arc<Weights>>, shm: Option<std::sync::mpsc::Sender<ShmOpen>>, replay: Arc<Replay>) -> (Inbox, Queues) {
    let (rollouts_tx, rollouts) = mpsc::channel(queued);
    let (control_tx, control) = mpsc::unbounded_channel();
    let (snapshot, snapshot_rx) = watch::channel(Arc::new(first));
    let queues = Queues { rollouts, control, snapshot, replay: Arc::clone(&replay) };
    (Inbox { shape, rollouts: rollouts_tx, control: control_tx, snapshot: snapshot_rx, weights, shm, replay }, queues)
}

impl Inbox {
    /// Registers an actor (refused while the learner is in its offline stage).
    pub async fn register(&self, r: Registration) -> Result<Assignment, Refusal> {
        let snap = Arc::clone(&self.snapshot.borrow());
        if !snap.open {
            // The owner is busy with the offline stage: the actor retries.
            return Err(Refusal::Offline(snap.status.phase.clone()));
        }
        let (tx, rx) = oneshot::channel();
        self.control.send(Control::Register(r, tx)).map_err(|_| Refusal::Finished)?;
        rx.await.unwrap_or(Err(Refusal::Finished))
    }

    /// The shared-memory services of `actor` (its own rollout service is made first, so the
    /// actor can open it as soon as it hears the names).
    pub async fn open_shm(&self, actor: u32) -> Result<ShmServices, Refusal> {
        let Some(shm) = &self.shm else { return Err(Refusal::NoShm) };
        let (tx, rx) = std::sync::mpsc::channel();
        shm.send((actor, tx)).map_err(|_| Refusal::Shm("the shared-memory thread has stopped".into()))?;
        let answer = tokio::task::spawn_blocking(move || rx.recv_timeout(Duration::from_secs(10))).await;
        match answer {
            Ok(Ok(result)) => result.map_err(Refusal::Shm),
            _ => Err(Refusal::Shm("the shared-memory thread did not answer within 10 s".into())),
        }
    }

    /// Delivers a message of session `key` from `origin` and waits for the owner's answer. A
    /// rollout is checked against the run's shape first (and replayed, when it is drawn for
    /// that, on a blocking thread), and waits its turn in the queue while the learner holds the
    /// actors back.
    pub async fn submit(&self, m: ActorMessage, key: SessionKey, origin: Origin) -> Result<(), IngestError> {
        let replay = matches!(m, ActorMessage::Rollout(_)) && self.replay_chosen(origin);
        let parcel = if replay {
            let _turn = self.replay.running.acquire().await.map_err(|_| IngestError::Done)?;
            let me = self.clone();
            tokio::task::spawn_blocking(move || me.parcel(m, key, true)).await.map_err(|_| IngestError::Done)?
        } else {
            self.parcel(m, key, false)
        };
        let Parcel { item, answer, .. } = parcel?;
        match item {
            Item::Rollout(e) => self.rollouts.send(e).await.map_err(|_| IngestError::Done)?,
            Item::Control(c) => self.control.send(c).map_err(|_| IngestError::Done)?,
        }
        answer.await.unwrap_or(Err(IngestError::Done))
    }

    /// A message checked (a rollout against the run's shape, then replayed if `replay`) and
    /// made ready for the owner. A replay blocks for as long as the episode takes to simulate.
    pub(super) fn parcel(&self, m: ActorMessage, key: SessionKey, replay: bool) -> Result<Parcel, IngestError> {
        let (tx, answer) = oneshot::channel();
        let item = match m {
            ActorMessage::Rollout(r) => {
                self.check(&r)?;
                let replay = replay.then(|| self.replay.verify(&r));
                Item::Rollout(Envelope { rollout: r, key, replay, reply: tx })
            }
            ActorMessage::Discarded(d) => Item::Control(Control::Discarded(d, key, tx)),
        };
        Ok(Parcel { item, answer, place: None })
    }

    /// [`Inbox::submit`] for a thread outside the async runtime (the shared-memory edge), which
    /// must not block for long: delivers `p` if the rollout queue has room within `wait`, or
    /// gives it back still holding its place in the queue's line (offer it again). The owner's
    /// answer comes on the returned channel.
    pub(super) fn offer(&self, runtime: &Handle, mut p: Parcel, wait: Duration) -> Result<Offered, IngestError> {
        let envelope = match p.item {
            Item::Control(c) => {
                self.control.send(c).map_err(|_| IngestError::Done)?;
                return Ok(Offered::Delivered(p.answer));
            }
            Item::Rollout(e) => e,
        };
        if p.place.is_none() {
            match self.rollouts.try_send(envelope) {
                Ok(()) => return Ok(Offered::Delivered(p.answer)),
                Err(mpsc::error::TrySendError::Closed(_)) => return Err(IngestError::Done),
                Err(mpsc::error::TrySendError::Full(e)) => {
                    p.item = Item::Rollout(e);
                    p.place = Some(Box::pin(self.rollouts.clone().reserve_owned()));
                }
            }
        } else {
            p.item = Item::Rollout(envelope);
        }
        let place = p.place.as_mut().expect("a place in line");
        match runtime.block_on(async { tokio::time::timeout(wait, place).await }) {
            Ok(Ok(permit)) => {
                let Item::Rollout(e) = p.item else { unreachable!("a rollout waits in line") };
                permit.send(e);
                Ok(Offered::Delivered(p.answer))
            }
            Ok(Err(_)) => Err(IngestError::Done),
            Err(_) => Ok(Offered::Waiting(Box::new(p))),
        }
    }

    /// The shared-memory thread published `version` (see [`Replay::start_version`]).
    pub(super) fn published_shm(&self, version: u64) {
        self.replay.published_shm(version);
    }

    /// Whether to replay the next rollout from `origin` (see [`Replay::chosen`]).
    pub(super) fn replay_chosen(&self, origin: Origin) -> bool {
        self.replay.chosen(origin)
    }

    fn check(&self, r: &Rollout) -> Result<(), IngestError> {
        r.check(self.shape).map_err(|e| self.reject(Some((r.actor, r.episode)), e))
    }

    /// Counts a message the edge refused (against the actor and episode it names, if any) and
    /// says why.
    pub fn reject(&self, from: Option<(u32, u64)>, source: WireError) -> IngestError {
        let _ = self.control.send(Control::Rejected(from.map(|f| f.0)));
        match from {
            Some((actor, episode)) => IngestError::Malformed { actor, episode, source },
            None => IngestError::Undecodable(source),
        }
    }

    /// What the learner is doing (its wall time and the actors' silences brought up to now).
    pub fn status(&self) -> Status {
        let snap = Arc::clone(&self.snapshot.borrow());
        let since = snap.at.elapsed().as_secs_f64();
        let mut status = snap.status.clone();
        status.wall_seconds += since;
        if snap.open && !snap.done {
            status.idle_seconds += since;
        }
        for a in &mut status.actors {
            a.last_seen_seconds += since;
        }
        status
    }

    /// Records the learner's state into `exporter` now and at every change (at least once a
    /// second), until the run is over.
    pub(super) async fn feed_metrics(&self, exporter: crate::metrics::Exporter) {
        let mut rx = self.snapshot.clone();
        loop {
            let snap = Arc::clone(&rx.borrow_and_update());
            let age = snap.checkpoint_at.map(|t| t.elapsed().as_secs_f64());
            exporter.record(&crate::metrics::Sample::from_status(&self.status(), &snap.last, age));
            if snap.done {
                return;
            }
            tokio::select! {
                changed = rx.changed() => if changed.is_err() { return },
                () = tokio::time::sleep(Duration::from_secs(1)) => {}
            }
        }
    }

    /// The run is over.
    pub fn is_done(&self) -> bool {
        self.snapshot.borrow().done
    }

    /// The newest policy version the owner has recorded.
    pub fn policy_version(&self) -> u64 {
        self.snapshot.borrow().status.policy_version
    }

    /// The newest weights.
    pub fn weights(&self) -> watch::Receiver<Arc<Weights>> {
        self.weights.clone()
    }

    /// Waits until at least `n` episodes are in D_A (or `timeout` passes); returns how many
    /// are.
    pub async fn wait_until_kept(&self, n: u64, timeout: Duration) -> u64 {
        let mut rx = self.snapshot.clone();
        let _ = tokio::time::timeout(timeout, rx.wait_for(|s| s.status.episodes_kept >= n)).await;
        let kept = rx.borrow().status.episodes_kept;
        kept
    }
}
