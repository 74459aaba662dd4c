//! The gRPC transport: a bidirectional rollout stream whose acks confirm each delivery, and a
//! weights subscription fed by a background task. On any failure it re-registers with backoff
//! and resends the unacknowledged rollout (the learner drops duplicates, so each arrives once).

use std::sync::{Arc, Mutex};
use std::time::Duration;

use awet_common::protocol::{Assignment, Discarded, Registration, Rollout, SessionKey, Shape, TransportKind, Weights};
use awet_proto::v1 as pb;
use awet_proto::auth::Bearer;
use awet_proto::v1::learner_client::LearnerClient;
use tokio::runtime::Handle;
use tokio::sync::{mpsc, Notify};
use tonic::service::interceptor::InterceptedService;
use tonic::transport::{Channel, ClientTlsConfig, Endpoint};

use crate::transport::{Flow, Transport};
use tracing::warn;

/// The largest message either side accepts, matching the learner's default.
pub const MAX_MESSAGE: usize = 16 * 1024 * 1024;

/// Where the learner is, the credential every call to it carries, and (for an `https://`
/// learner) the TLS config that checks its certificate.
#[derive(Debug, Clone)]
pub struct LearnerAddr {
    pub url: String,
    pub auth: Bearer,
    pub tls: Option<ClientTlsConfig>,
}

impl From<&str> for LearnerAddr {
    /// A plain-HTTP learner that takes calls without a token.
    fn from(url: &str) -> Self {
        LearnerAddr { url: url.to_owned(), auth: Bearer::default(), tls: None }
    }
}

impl LearnerAddr {
    /// The address as the command line gives it: the URL, the token (from `token_file` or
    /// `AWET_TOKEN`) and the TLS files (required for `https://`, refused for `http://`).
    pub fn from_flags(url: &str, token_file: Option<&std::path::Path>, tls: &awet_proto::tls::ClientFiles) -> Result<LearnerAddr, String> {
        let auth = awet_proto::auth::read_token(token_file).and_then(|t| Bearer::new(t.as_deref()))?;
        Ok(LearnerAddr { url: url.to_owned(), auth, tls: tls.config(url)? })
    }

    /// An endpoint for the learner (TLS set up when the address has it).
    pub fn endpoint(&self) -> Result<Endpoint, String> {
        awet_proto::tls::endpoint(&self.url, self.tls.as_ref())
    }
}

/// A client of the learner whose calls carry its token.
pub type Client = LearnerClient<InterceptedService<Channel, Bearer>>;

/// Connects to the learner, retrying with backoff (0.1 s doubling to 2 s) for up to `patience`.
pub async fn connect(to: &LearnerAddr, patience: Duration) -> Result<Client, String> {
    let url = &to.url;
    let endpoint = to.endpoint()?.connect_timeout(Duration::from_secs(2))
        // A connection that stops answering pings is dropped, so a subscription cannot hang on it.
        .http2_keep_alive_interval(Duration::from_secs(10))
        .keep_alive_timeout(Duration::from_secs(20));
    let start = tokio::time::Instant::now();
    let mut wait = Duration::from_millis(100);
    loop {
        match endpoint.connect().await {
            Ok(ch) => return Ok(LearnerClient::with_interceptor(ch, to.auth.clone()).max_decoding_message_size(MAX_MESSAGE).max_encoding_message_size(MAX_MESSAGE)),
            Err(e) if start.elapsed() >= patience => return Err(format!("learner {url} unreachable for {:.0} s: {e}", patience.as_secs_f64())),
            Err(_) => {}
        }
        tokio::time::sleep(wait).await;
        wait = (wait * 2).min(Duration::from_secs(2));
    }
}

/// Registers, retrying while the learner is unreachable or still in its offline stage, or
/// while another session holds the id (until that one lapses); `previous`: the session this
/// actor held, which lets it back in at once. The reply is checked ([`Assignment`]'s
/// conversion) before anything uses it.
pub async fn register(to: &LearnerAddr, actor_id: u32, transport: TransportKind, previous: Option<SessionKey>, patience: Duration) -> Result<(Client, Assignment), String> {
    let url = &to.url;
    let start = tokio::time::Instant::now();
    let mut wait = Duration::from_millis(100);
    let request = pb::RegisterRequest::from(&Registration { actor: actor_id, transport, previous });
    let mut warned = false;
    loop {
        let left = patience.saturating_sub(start.elapsed());
        let mut client = connect(to, left).await?;
        match client.register(request.clone()).await {
            Ok(r) => {
                let assigned = Assignment::try_from(r.into_inner()).map_err(|e| format!("the registration reply of {url}: {e}"))?;
                return Ok((client, assigned));
            }
            Err(s) if matches!(s.code(), tonic::Code::Unavailable | tonic::Code::Unknown) && start.elapsed() < patience => {}
            Err(s) if s.code() == tonic::Code::AlreadyExists && start.elapsed() < patience => {
                if !std::mem::replace(&mut warned, true) {
                    warn!("{}; waiting", s.message());
                }
            }
            Err(s) => return Err(format!("registering with {url}: {}", s.message())),
        }
        tokio::time::sleep(wait).await;
        wait = (wait * 2).min(Duration::from_secs(2));
    }
}

/// How long the subscription may stay silent while the learner's acks report newer versions
/// before it is renewed.
const SILENCE: Duration = Duration::from_secs(2);

/// The newest weights the subscription task has seen.
#[derive(Debug)]
struct Latest {
    weights: Option<Weights>,
    fresh: bool,
    error: Option<String>,
    /// When the subscription last delivered (or was last renewed).
    heard: std::time::Instant,
}

/// A subscription silent for this long is renewed, whatever the acks say: renewing costs one
/// copy of the current weights (ignored if not newer), and a stalled stream (seen in the
/// service tests under load, cause not found) would otherwise hold an actor that ships nothing
/// (one discarding by ET) on its old policy.
const RENEW_SILENT: Duration = Duration::from_secs(3);

/// Keeps a weights subscription open (reconnecting) and stores the newest version. The
/// subscription is renewed when it ends or fails (each reason logged through `poll`), when the
/// learner's acks show it has fallen behind ([`WeightsFeed::learner_at`]), and after
/// [`RENEW_SILENT`] without a message.
pub fn spawn_weights(handle: &Handle, to: LearnerAddr, actor_id: u32, shape: Shape, patience: Duration) -> WeightsFeed {
    let latest = Arc::new(Mutex::new(Latest { weights: None, fresh: false, error: None, heard: std::time::Instant::now() }));
    let renew = Arc::new(Notify::new());
    let (shared, kick) = (latest.clone(), renew.clone());
    handle.spawn(async move {
        loop {
            let mut client = match connect(&to, patience).await {
                Ok(c) => c,
                Err(e) => {
                    lock(&shared).error = Some(format!("weights subscription: {e}"));
                    return;
                }
            };
            let why = match client.subscribe_weights(pb::WeightsRequest { actor_id }).await {
                Ok(stream) => {
                    let mut stream = stream.into_inner();
                    loop {
                        let next = tokio::select! {
                            m = stream.message() => m,
                            () = kick.notified() => break "it fell behind the learner's acks".to_owned(),
                            () = tokio::time::sleep(RENEW_SILENT) => break String::new(),
                        };
                        match next {
                            Ok(Some(w)) => match checked_weights(w, shape) {
                                Ok(w) => {
                                    let done = w.done;
                                    let mut l = lock(&shared);
                                    l.heard = std::time::Instant::now();
                                    // A renewed subscription starts with the current weights again.
                                    if done || l.weights.as_ref().is_none_or(|have| w.version > have.version) {
                                        l.weights = Some(w);
                                        l.fresh = true;
                                    }
                                    if done {
                                        return;
                                    }
                                }
                                Err(e) => lock(&shared).error = Some(format!("weights refused: {e}")),
                            },
                            Ok(None) => break "the learner ended it".to_owned(),
                            Err(s) => break s.message().to_owned(),
                        }
                    }
                }
                Err(s) => format!("subscribing failed: {}", s.message()),
            };
            // A silent renewal is routine; the others are worth a line in the log.
            if !why.is_empty() {
                lock(&shared).error = Some(format!("weights subscription renewed: {why}"));
            }
            tokio::time::sleep(Duration::from_millis(200)).await;
        }
    });
    WeightsFeed { latest, renew }
}

/// Wire weights converted and checked against the task's sizes.
fn checked_weights(w: pb::PolicyWeights, shape: Shape) -> Result<Weights, awet_common::protocol::WireError> {
    let w = Weights::try_from(w)?;
    w.check(shape.obs_dim, shape.act_dim)?;
    Ok(w)
}

fn lock(m: &Mutex<Latest>) -> std::sync::MutexGuard<'_, Latest> {
    m.lock().unwrap_or_else(|p| p.into_inner())
}

/// The actor's side of [`spawn_weights`].
#[derive(Debug, Clone)]
pub struct WeightsFeed {
    latest: Arc<Mutex<Latest>>,
    renew: Arc<Notify>,
}

impl WeightsFeed {
    /// Newer weights than the last call returned.
    pub fn poll(&self) -> Option<Weights> {
        let mut l = lock(&self.latest);
        if let Some(e) = l.error.take() {
            warn!("{e}");
        }
        if !l.fresh {
            return None;
        }
        l.fresh = false;
        l.weights.clone()
    }

    /// The learner reports `version` as its newest policy: renew the subscription if it has
    /// delivered nothing newer for [`SILENCE`].
    pub fn learner_at(&self, version: u64) {
        let mut l = lock(&self.latest);
        let have = l.weights.as_ref().map_or(0, |w| w.version);
        if version > have && l.heard.elapsed() > SILENCE {
            l.heard = std::time::Instant::now();
            self.renew.notify_one();
        }
    }
}

/// One open rollout stream.
struct Stream {
    tx: mpsc::Sender<pb::ActorMessage>,
    acks: tonic::Streaming<pb::SubmitAck>,
}

/// The gRPC transport.
pub struct GrpcTransport {
    handle: Handle,
    to: LearnerAddr,
    actor_id: u32,
    patience: Duration,
    stream: Option<Stream>,
    weights: WeightsFeed,
    /// The current session's key: every message carries it, and a re-registration presents it.
    session: SessionKey,
}

impl std::fmt::Debug for GrpcTransport {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("GrpcTransport").field("url", &self.to.url).field("actor_id", &self.actor_id).finish_non_exhaustive()
    }
}

impl GrpcTransport {
    /// The transport of the session `assigned` (the reply to this actor's registration).
    pub fn new(handle: Handle, to: &LearnerAddr, actor_id: u32, assigned: &Assignment, weights: WeightsFeed, patience: Duration) -> Self {
        GrpcTransport { handle, to: to.clone(), actor_id, patience, stream: None, weights, session: assigned.session }
    }

    fn open(&mut self) -> Result<(), String> {
        let (to, id, patience, previous) = (self.to.clone(), self.actor_id, self.patience, self.session);
        let (stream, session) = self.handle.block_on(async move {
            let (mut client, assigned) = register(&to, id, TransportKind::Grpc, Some(previous), patience).await?;
            let (tx, rx) = mpsc::channel(2);
            let acks = client
                .submit_rollouts(tokio_stream::wrappers::ReceiverStream::new(rx))
                .await
                .map_err(|s| format!("opening the rollout stream: {}", s.message()))?
                .into_inner();
            Ok::<_, String>((Stream { tx, acks }, assigned.session))
        })?;
        self.stream = Some(stream);
        // A learner that lost the session (it started over) gives a new one.
        self.session = session;
        Ok(())
    }

    /// Sends one message and waits for its ack; reconnects and resends on transport failures.
    fn send(&mut self, msg: pb::ActorMessage) -> Result<Flow, String> {
        let mut wait = Duration::from_millis(100);
        let start = std::time::Instant::now();
        loop {
            if self.stream.is_none()
                && let Err(e) = self.open()
            {
                return Err(e);
            }
            let Some(stream) = self.stream.as_mut() else { continue };
            // Sealed with the session of this attempt (a re-registration may have begun another).
            let mut msg2 = msg.clone();
            msg2.session = self.session.to_bytes();
            let result = self.handle.block_on(async {
                stream.tx.send(msg2).await.map_err(|_| None)?;
                match stream.acks.message().await {
                    Ok(Some(ack)) => Ok(ack),
                    Ok(None) => Err(None),
                    Err(s) => Err(Some(s)),
                }
            });
            if let Ok(ack) = &result {
                self.weights.learner_at(ack.policy_version);
            }
            match result {
                Ok(ack) if ack.done => return Ok(Flow::Done),
                Ok(ack) if ack.accepted => return Ok(Flow::Continue),
                Ok(ack) => return Err(format!("learner rejected the rollout: {}", ack.reason)),
                Err(Some(s)) if matches!(s.code(), tonic::Code::InvalidArgument | tonic::Code::FailedPrecondition | tonic::Code::PermissionDenied) => {
                    return Err(format!("learner rejected the rollout: {}", s.message()));
                }
                Err(_) => {
                    // The connection broke: reconnect and resend (at most once more stored).
                    self.stream = None;
                    if start.elapsed() > self.patience {
                        return Err(format!("learner {} unreachable", self.to.url));
                    }
                    std::thread::sleep(wait);
                    wait = (wait * 2).min(Duration::from_secs(2));
                }
            }
        }
    }
}

impl Transport for GrpcTransport {
    fn ship(&mut self, r: &Rollout) -> Result<Flow, String> {
        // `send` seals every attempt with the session of that attempt.
        self.send(pb::ActorMessage { kind: Some(pb::actor_message::Kind::Rollout(r.into())), session: Vec::new() })
    }

    fn report(&mut self, d: &Discarded) -> Result<Flow, String> {
        if d.last {
            // The learner may be gone already: do not wait long for it.
            self.patience = self.patience.min(Duration::from_secs(3));
        }
        self.send(pb::ActorMessage { kind: Some(pb::actor_message::Kind::Discarded(d.into())), session: Vec::new() })
    }

    fn poll_weights(&mut self) -> Option<Weights> {
        self.weights.poll()
    }
}
