//! The gRPC edge: the `Learner` service's handlers, the server (with health and reflection),
//! and the conversions between wire messages and the service's types.

use std::net::SocketAddr;
use std::pin::Pin;
use std::sync::Arc;
use std::time::Duration;

use awet_common::mlp::MlpPolicy;
use awet_proto::v1 as pb;
use awet_proto::v1::learner_server::{Learner, LearnerServer};
use tokio::sync::mpsc;
use tokio_stream::wrappers::{ReceiverStream, WatchStream};
use tokio_stream::{Stream, StreamExt};
use tonic::transport::server::TcpIncoming;
use tonic::{Request, Response, Status, Streaming};

use crate::config::Config;
use crate::error::TrainError;

use super::ingest::{Incoming, Reject};
use super::state::{Refusal, Shared, MAX_ACTOR_ID};

impl From<pb::Rollout> for Incoming {
    fn from(r: pb::Rollout) -> Self {
        Incoming {
            actor_id: r.actor_id,
            episode: r.episode,
            episode_seed: r.episode_seed,
            policy_version: r.policy_version,
            kept: r.kept,
            dtw: r.dtw,
            episode_return: r.episode_return,
            steps: r.rewards.len(),
            obs: r.observations,
            act: r.actions,
            rew: r.rewards,
            next_obs: r.next_observations,
            discarded_since_last: r.discarded_since_last,
        }
    }
}

impl From<&Reject> for Status {
    fn from(r: &Reject) -> Status {
        match r {
            Reject::UnknownActor(_) => Status::failed_precondition(r.to_string()),
            Reject::Malformed { .. } | Reject::FutureVersion { .. } => Status::invalid_argument(r.to_string()),
            Reject::Done => Status::cancelled(r.to_string()),
        }
    }
}

impl From<&Refusal> for Status {
    fn from(r: &Refusal) -> Status {
        match r {
            Refusal::ActorId(_) | Refusal::Transport(_) => Status::invalid_argument(r.to_string()),
            Refusal::NoShm | Refusal::Lockstep => Status::failed_precondition(r.to_string()),
            Refusal::Offline(_) => Status::unavailable(r.to_string()),
        }
    }
}

/// The policy as a wire message.
pub fn weights_message(policy: &MlpPolicy, version: u64, updates: u64, done: bool) -> pb::PolicyWeights {
    pb::PolicyWeights {
        version,
        updates,
        layers: policy
            .layers
            .iter()
            .map(|l| pb::Layer { inputs: l.input as u32, outputs: l.output as u32, weight: l.weight.clone(), bias: l.bias.clone() })
            .collect(),
        done,
        gaussian: policy.gaussian,
    }
}

/// The gRPC face of [`Shared`].
#[derive(Debug, Clone)]
pub struct LearnerService {
    shared: Arc<Shared>,
}

pub(super) type BoxStream<T> = Pin<Box<dyn Stream<Item = Result<T, Status>> + Send + 'static>>;

#[tonic::async_trait]
impl Learner for LearnerService {
    async fn register(&self, request: Request<pb::RegisterRequest>) -> Result<Response<pb::RegisterReply>, Status> {
        let r = request.into_inner();
        self.shared.register(r.actor_id, &r.transport).map(Response::new).map_err(|e| Status::from(&e))
    }

    type SubmitRolloutsStream = BoxStream<pb::SubmitAck>;

    async fn submit_rollouts(&self, request: Request<Streaming<pb::ActorMessage>>) -> Result<Response<Self::SubmitRolloutsStream>, Status> {
        let mut inbound = request.into_inner();
        let (tx, rx) = mpsc::channel(4);
        let shared = self.shared.clone();
        tokio::spawn(async move {
            while let Some(msg) = inbound.next().await {
                let msg = match msg {
                    Ok(m) => m,
                    Err(_) => break, // the actor went away; what it sent before is kept
                };
                let shared2 = shared.clone();
                let (episode, result) = match msg.kind {
                    Some(pb::actor_message::Kind::Rollout(r)) => {
                        let episode = r.episode;
                        let res = tokio::task::spawn_blocking(move || shared2.ingest(Incoming::from(r))).await;
                        (episode, res.unwrap_or(Err(Reject::Done)))
                    }
                    Some(pb::actor_message::Kind::Discarded(d)) => (0, shared.discarded(d.actor_id, d.count, d.through_episode, d.last)),
                    None => (0, Err(Reject::Malformed { actor: 0, episode: 0, problem: "empty message".to_owned() })),
                };
                let policy_version = shared.lock().version;
                let reply = match result {
                    Ok(()) => Ok(pb::SubmitAck { episode, accepted: true, reason: String::new(), done: shared.is_done(), policy_version }),
                    Err(Reject::Done) => Ok(pb::SubmitAck { episode, accepted: false, reason: Reject::Done.to_string(), done: true, policy_version }),
                    Err(e) => Err(Status::from(&e)),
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
        let stream = WatchStream::new(self.shared.weights());
        // Ends after the final message (done = true).
        let mut finished = false;
        let stream = stream
            .take_while(move |w| {
                let go = !finished;
                finished = w.done;
                go
            })
            .map(|w| Ok((*w).clone()));
        Ok(Response::new(Box::pin(stream)))
    }

    async fn status(&self, _request: Request<pb::StatusRequest>) -> Result<Response<pb::StatusReply>, Status> {
        Ok(Response::new(self.shared.status()))
    }
}

/// What registration tells every actor, before the offline stage fills in the ET check.
pub fn register_reply(cfg: &Config, obs_dim: usize, act_dim: usize, port: u16) -> pb::RegisterReply {
    let (shm_rollouts, shm_weights) = if cfg.service.shm {
        (awet_proto::shm::rollout_service(port), awet_proto::shm::weights_service(port))
    } else {
        (String::new(), String::new())
    };
    pb::RegisterReply {
        task: cfg.task.to_string(),
        episode_steps: cfg.online.episode_steps as u32,
        obs_dim: obs_dim as u32,
        act_dim: act_dim as u32,
        exploration_sigma: cfg.online.exploration_sigma,
        early_termination: false,
        s_th: 0.0,
        dtw_band: cfg.awet.dtw_band as i32,
        expert_prefixes: Vec::new(),
        run_seed: cfg.seed,
        seed_stride: MAX_ACTOR_ID as u64,
        policy_version: 0,
        lockstep: cfg.service.lockstep,
        shm_rollouts,
        shm_weights,
        next_episode: 0,
    }
}

/// The gRPC server (the learner, health and reflection), running on the tokio runtime.
pub(super) struct Server {
    task: tokio::task::JoinHandle<Result<(), tonic::transport::Error>>,
    stop: tokio::sync::oneshot::Sender<()>,
}

impl Server {
    pub(super) fn spawn(runtime: &tokio::runtime::Runtime, cfg: &Config, shared: &Arc<Shared>, listener: tokio::net::TcpListener, bound: SocketAddr) -> Result<Server, TrainError> {
        let (health, health_service) = tonic_health::server::health_reporter();
        let reflection = tonic_reflection::server::Builder::configure()
            .register_encoded_file_descriptor_set(awet_proto::FILE_DESCRIPTOR_SET)
            .build_v1()
            .map_err(|e| TrainError::Listen(bound.to_string(), e.to_string()))?;
        let limit = cfg.service.max_message_mib * 1024 * 1024;
        let service = LearnerServer::new(LearnerService { shared: shared.clone() }).max_decoding_message_size(limit).max_encoding_message_size(limit);
        let (stop, stop_rx) = tokio::sync::oneshot::channel::<()>();
        // TCP_NODELAY: without it a rollout's last segment waits for the actor's delayed ACK,
        // about 40 ms (measured by the transport benchmark).
        let task = runtime.spawn(async move {
            health.set_serving::<LearnerServer<LearnerService>>().await;
            tonic::transport::Server::builder()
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

    /// Gives actors a moment to read the final weights and acks, then stops serving.
    pub(super) fn stop(self, runtime: tokio::runtime::Runtime) {
        std::thread::sleep(Duration::from_millis(500));
        let _ = self.stop.send(());
        // Graceful shutdown waits for open connections; a client that keeps one open gets 2 s.
        let _ = runtime.block_on(async { tokio::time::timeout(Duration::from_secs(2), self.task).await });
        runtime.shutdown_timeout(Duration::from_secs(1));
    }
}
