//! The gRPC edge: the `Learner` service's handlers and the server (with health and reflection).
//! Messages convert to the protocol's types on arrival (`awet_proto::convert`), and the service's
//! errors to gRPC statuses here.

use std::net::SocketAddr;
use std::pin::Pin;
use std::time::Duration;

use awet_common::protocol::{ActorMessage, Registration, TransportKind};
use awet_proto::v1 as pb;
use awet_proto::v1::learner_server::{Learner, LearnerServer};
use tokio::sync::mpsc;
use tokio_stream::wrappers::{ReceiverStream, WatchStream};
use tokio_stream::{Stream, StreamExt};
use tonic::transport::server::TcpIncoming;
use tonic::{Request, Response, Status, Streaming};

use crate::config::Config;
use crate::error::TrainError;

use super::inbox::Inbox;
use super::ingest::IngestError;
use super::replay::Origin;
use super::state::Refusal;

impl From<IngestError> for Status {
    fn from(e: IngestError) -> Status {
        match e {
            IngestError::UnknownActor(_) => Status::failed_precondition(e.to_string()),
            IngestError::Malformed { .. } | IngestError::Undecodable(_) | IngestError::FutureVersion { .. } => Status::invalid_argument(e.to_string()),
            IngestError::Session { .. } | IngestError::Banned { .. } => Status::permission_denied(e.to_string()),
            IngestError::Replay { .. } => Status::invalid_argument(e.to_string()),
            IngestError::Done => Status::cancelled(e.to_string()),
        }
    }
}

impl From<Refusal> for Status {
    fn from(r: Refusal) -> Status {
        match r {
            Refusal::ActorId(_) | Refusal::Wire(_) => Status::invalid_argument(r.to_string()),
            Refusal::NoShm | Refusal::Lockstep | Refusal::Shm(_) => Status::failed_precondition(r.to_string()),
            Refusal::Offline(_) => Status::unavailable(r.to_string()),
            Refusal::Finished => Status::cancelled(r.to_string()),
            Refusal::Taken { .. } => Status::already_exists(r.to_string()),
            Refusal::Banned(_) => Status::permission_denied(r.to_string()),
        }
    }
}

/// The answer to a message the stream could not decode: `RESOURCE_EXHAUSTED` for one over
/// `service.max_message_mib`, `INVALID_ARGUMENT` for bytes that are no message; `None` when the
/// stream failed for another cause (the client went away).
fn undecodable(status: &Status) -> Option<Status> {
    match status.code() {
        tonic::Code::OutOfRange | tonic::Code::ResourceExhausted => Some(Status::resource_exhausted(status.message())),
        tonic::Code::Internal | tonic::Code::InvalidArgument if status.message().contains("decode") => Some(Status::invalid_argument(status.message())),
        _ => None,
    }
}

/// Who a wire message says it is from, before it is converted (so a bad one is counted against
/// its actor); `None` for a message that names no one.
fn sender(m: &pb::ActorMessage) -> Option<(u32, u64)> {
    match &m.kind {
        Some(pb::actor_message::Kind::Rollout(r)) => Some((r.actor_id, r.episode)),
        Some(pb::actor_message::Kind::Discarded(d)) => Some((d.actor_id, d.through_episode)),
        None => None,
    }
}

/// The gRPC face of the [`Inbox`].
#[derive(Debug, Clone)]
pub struct LearnerService {
    inbox: Inbox,
}

pub(super) type BoxStream<T> = Pin<Box<dyn Stream<Item = Result<T, Status>> + Send + 'static>>;

#[tonic::async_trait]
impl Learner for LearnerService {
    async fn register(&self, request: Request<pb::RegisterRequest>) -> Result<Response<pb::RegisterReply>, Status> {
        let registration = Registration::try_from(request.into_inner()).map_err(Refusal::Wire)?;
        let mut assigned = self.inbox.register(registration).await?;
        // A shared-memory actor gets its own rollout service, made before it hears the name.
        assigned.shm = match registration.transport {
            TransportKind::Shm => Some(self.inbox.open_shm(registration.actor).await?),
            TransportKind::Grpc => None,
        };
        Ok(Response::new(pb::RegisterReply::from(&assigned)))
    }

    type SubmitRolloutsStream = BoxStream<pb::SubmitAck>;

    async fn submit_rollouts(&self, request: Request<Streaming<pb::ActorMessage>>) -> Result<Response<Self::SubmitRolloutsStream>, Status> {
        let origin = Origin::of(request.remote_addr());
        let mut inbound = request.into_inner();
        let (tx, rx) = mpsc::channel(4);
        let inbox = self.inbox.clone();
        tokio::spawn(async move {
            while let Some(msg) = inbound.next().await {
                let msg = match msg {
                    Ok(m) => m,
                    Err(status) => {
                        // A message too large or undecodable is answered with why (and counted),
                        // then the stream ends; an actor that went away hears nothing. What was
                        // sent before is kept.
                        if let Some(reply) = undecodable(&status) {
                            let _ = inbox.reject(None, awet_common::protocol::WireError::invalid("message", status.message().to_owned()));
                            let _ = tx.send(Err(reply)).await;
                        }
                        break;
                    }
                };
                let from = sender(&msg);
                let (episode, result) = match msg.session().and_then(|key| Ok((ActorMessage::try_from(msg)?, key))) {
                    Ok((m, key)) => {
                        let episode = match &m {
                            ActorMessage::Rollout(r) => r.episode,
                            ActorMessage::Discarded(_) => 0,
                        };
                        // A client that goes away while its rollout waits (backpressure)
                        // takes it out of the queue: nothing is held for a caller who left.
                        tokio::select! {
                            r = inbox.submit(m, key, origin) => (episode, r),
                            () = tx.closed() => break,
                        }
                    }
                    Err(e) => (from.map_or(0, |f| f.1), Err(inbox.reject(from, e))),
                };
                let policy_version = inbox.policy_version();
                let reply = match result {
                    Ok(()) => Ok(pb::SubmitAck { episode, accepted: true, reason: String::new(), done: inbox.is_done(), policy_version }),
                    Err(IngestError::Done) => Ok(pb::SubmitAck { episode, accepted: false, reason: IngestError::Done.to_string(), done: true, policy_version }),
                    Err(e) => Err(Status::from(e)),
                };
                let stop = reply.is_err();
                if tx.send(reply).await.is_err() || stop {
                    break;
                }
            }
        });
        Ok(Response::new(Box::pin(ReceiverStream::new(rx))))
    }

    type SubscribeWeightsStream = BoxStream<pb::PolicyWeights>;

    async fn subscribe_weights(&self, _request: Request<pb::WeightsRequest>) -> Result<Response<Self::SubscribeWeightsStream>, Status> {
        let stream = WatchStream::new(self.inbox.weights());
        // Ends after the final message (done = true).
        let mut finished = false;
        let stream = stream
            .take_while(move |w| {
                let go = !finished;
                finished = w.done;
                go
            })
            .map(|w| Ok(pb::PolicyWeights::from(&*w)));
        Ok(Response::new(Box::pin(stream)))
    }

    async fn status(&self, _request: Request<pb::StatusRequest>) -> Result<Response<pb::StatusReply>, Status> {
        Ok(Response::new(pb::StatusReply::from(&self.inbox.status())))
    }
}

/// The gRPC server (the learner, health and reflection), running on the tokio runtime.
pub(super) struct Server {
    task: tokio::task::JoinHandle<Result<(), tonic::transport::Error>>,
    stop: tokio::sync::oneshot::Sender<()>,
}

impl Server {
    pub(super) fn spawn(runtime: &tokio::runtime::Runtime, cfg: &Config, inbox: &Inbox, listener: tokio::net::TcpListener, bound: SocketAddr) -> Result<Server, TrainError> {
        let (health, health_service) = tonic_health::server::health_reporter();
        let reflection = tonic_reflection::server::Builder::configure()
            .register_encoded_file_descriptor_set(awet_proto::FILE_DESCRIPTOR_SET)
            .build_v1()
            .map_err(|e| TrainError::Listen(bound.to_string(), e.to_string()))?;
        let limit = cfg.service.max_message_mib * 1024 * 1024;
        let service = LearnerServer::new(LearnerService { inbox: inbox.clone() }).max_decoding_message_size(limit).max_encoding_message_size(limit);
        // Every call but health and reflection carries the token, when the learner has one.
        let check = awet_proto::auth::Check::new(cfg.service.token.0.as_deref()).map_err(|e| TrainError::Listen(bound.to_string(), e))?;
        let service = tonic::service::interceptor::InterceptedService::new(service, check);
        let mut builder = tonic::transport::Server::builder();
        if let Some(tls) = &cfg.service.tls {
            let config = tls.config().map_err(|e| TrainError::Listen(bound.to_string(), e))?;
            builder = builder.tls_config(config).map_err(|e| TrainError::Listen(bound.to_string(), format!("TLS: {e}")))?;
        }
        let (stop, stop_rx) = tokio::sync::oneshot::channel::<()>();
        // TCP_NODELAY: without it a rollout's last segment waits for the actor's delayed ACK,
        // about 40 ms (measured by the transport benchmark).
        let task = runtime.spawn(async move {
            health.set_serving::<LearnerServer<LearnerService>>().await;
            builder
                .add_service(health_service)
                .add_service(reflection)
                .add_service(service)
                .serve_with_incoming_shutdown(TcpIncoming::from(listener).with_nodelay(Some(true)), async {
                    let _ = stop_rx.await;
                })
                .await
        });
        Ok(Server { task, stop })
    }

    /// Stops serving (the caller has given actors their moment to read the final weights and acks).
    pub(super) fn stop(self, runtime: tokio::runtime::Runtime) {
        let _ = self.stop.send(());
        // Graceful shutdown waits for open connections; a client that keeps one open gets 2 s.
        let _ = runtime.block_on(async { tokio::time::timeout(Duration::from_secs(2), self.task).await });
        runtime.shutdown_timeout(Duration::from_secs(1));
    }
}
