//! The shared-memory (iceoryx2) wire layout, for actors on the learner's host.
//!
//! Two publish–subscribe services per learner, named after its listen port:
//! - `awet/<port>/rollouts`: slices of `f32` with a [`RolloutHeader`]; each sample is one kept
//!   episode, `obs | act | rew | next_obs` row-major (or no payload and only a discard count).
//!   Actors publish, the learner subscribes. No safe overflow: a full learner queue blocks the
//!   actor's publisher (backpressure), it never overwrites.
//! - `awet/<port>/weights`: slices of `f32` with a [`WeightsHeader`], each layer's `W` then `b`.
//!   The learner publishes with history 1, so an actor that joins late gets the newest at once;
//!   only the newest weights matter, so older unread ones may be replaced.
//! - `awet/<port>/rollouts-ready`: an event service; an actor notifies after each rollout
//!   sample it sent, so the learner's reader sleeps on it instead of polling.

use iceoryx2::prelude::ZeroCopySend;

/// The most layers a policy sent over shared memory may have.
pub const MAX_LAYERS: usize = 8;

/// Sample kinds of the rollout service.
pub const KIND_ROLLOUT: u32 = 1;
pub const KIND_DISCARDED: u32 = 2;
/// The actor's last sample (with its last discard count).
pub const KIND_LAST: u32 = 3;

/// The rollout service's name for a learner listening on `port`.
pub fn rollout_service(port: u16) -> String {
    format!("awet/{port}/rollouts")
}

/// The name of the event that wakes the learner's reader, for a rollout service `rollouts`.
pub fn ready_event(rollouts: &str) -> String {
    format!("{rollouts}-ready")
}

/// The weights service's name for a learner listening on `port`.
pub fn weights_service(port: u16) -> String {
    format!("awet/{port}/weights")
}

/// Header of one rollout sample. Field meanings are those of `awet.v1.Rollout`.
#[derive(Debug, Default, Clone, Copy, ZeroCopySend)]
#[repr(C)]
pub struct RolloutHeader {
    pub kind: u32,
    pub actor_id: u32,
    pub episode: u64,
    pub episode_seed: u64,
    pub policy_version: u64,
    pub discarded_since_last: u64,
    pub steps: u32,
    pub obs_dim: u32,
    pub act_dim: u32,
    pub kept: u32,
    pub dtw: f64,
    pub episode_return: f64,
}

/// Header of one weights sample: layer `i` maps `sizes[i]` inputs to `sizes[i + 1]` outputs.
#[derive(Debug, Default, Clone, Copy, ZeroCopySend)]
#[repr(C)]
pub struct WeightsHeader {
    pub version: u64,
    pub updates: u64,
    pub done: u32,
    pub layers: u32,
    pub sizes: [u32; MAX_LAYERS + 1],
    /// 1 for SAC's Gaussian policy (as `PolicyWeights.gaussian`).
    pub gaussian: u32,
}

/// The `f32` count of a rollout payload.
pub fn rollout_len(steps: usize, obs_dim: usize, act_dim: usize) -> usize {
    steps * (2 * obs_dim + act_dim + 1)
}

/// The `f32` count of a weights payload.
pub fn weights_len(h: &WeightsHeader) -> usize {
    let n = (h.layers as usize).min(MAX_LAYERS);
    (0..n).map(|i| (h.sizes[i] as usize + 1) * h.sizes[i + 1] as usize).sum()
}

use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;

/// The rollout service's ports are `[f32]` samples with a [`RolloutHeader`].
pub type RolloutPublisher = Publisher<ipc::Service, [f32], RolloutHeader>;
pub type RolloutSubscriber = Subscriber<ipc::Service, [f32], RolloutHeader>;
/// The weights service's ports are `[f32]` samples with a [`WeightsHeader`].
pub type WeightsPublisher = Publisher<ipc::Service, [f32], WeightsHeader>;
pub type WeightsSubscriber = Subscriber<ipc::Service, [f32], WeightsHeader>;

fn service_name(name: &str) -> Result<ServiceName, String> {
    ServiceName::new(name).map_err(|e| format!("service name {name}: {e:?}"))
}

/// The learner's end of the rollout service: created with room for `max_actors` publishers and
/// a queue of `buffer` rollouts per actor (each publisher–subscriber connection has its own);
/// no safe overflow, so a full queue blocks publishers.
pub fn learner_rollouts(node: &Node<ipc::Service>, name: &str, max_actors: usize, buffer: usize) -> Result<RolloutSubscriber, String> {
    let depth = buffer;
    let service = node
        .service_builder(&service_name(name)?)
        .publish_subscribe::<[f32]>()
        .user_header::<RolloutHeader>()
        .max_publishers(max_actors)
        .max_subscribers(1)
        .history_size(0)
        .subscriber_max_buffer_size(depth)
        .enable_safe_overflow(false)
        .open_or_create()
        .map_err(|e| format!("rollout service {name}: {e:?}"))?;
    service.subscriber_builder().buffer_size(depth).create().map_err(|e| format!("rollout subscriber {name}: {e:?}"))
}

/// The learner's end of the rollout-ready event (see [`ready_event`]).
pub fn learner_ready(node: &Node<ipc::Service>, rollouts: &str, max_actors: usize) -> Result<Listener<ipc::Service>, String> {
    let name = ready_event(rollouts);
    let service = node
        .service_builder(&service_name(&name)?)
        .event()
        .max_notifiers(max_actors)
        .max_listeners(1)
        .open_or_create()
        .map_err(|e| format!("event service {name}: {e:?}"))?;
    service.listener_builder().create().map_err(|e| format!("event listener {name}: {e:?}"))
}

/// An actor's end of the rollout-ready event.
pub fn actor_ready(node: &Node<ipc::Service>, rollouts: &str) -> Result<Notifier<ipc::Service>, String> {
    let name = ready_event(rollouts);
    let service = node.service_builder(&service_name(&name)?).event().open().map_err(|e| format!("event service {name}: {e:?}"))?;
    service.notifier_builder().create().map_err(|e| format!("event notifier {name}: {e:?}"))
}

/// The learner's end of the weights service: history 1 so late subscribers get the newest.
pub fn learner_weights(node: &Node<ipc::Service>, name: &str, max_actors: usize, max_len: usize) -> Result<WeightsPublisher, String> {
    let service = node
        .service_builder(&service_name(name)?)
        .publish_subscribe::<[f32]>()
        .user_header::<WeightsHeader>()
        .max_publishers(1)
        .max_subscribers(max_actors + 1)
        .history_size(1)
        .subscriber_max_buffer_size(1)
        .enable_safe_overflow(true)
        .open_or_create()
        .map_err(|e| format!("weights service {name}: {e:?}"))?;
    service
        .publisher_builder()
        .initial_max_slice_len(max_len)
        .allocation_strategy(AllocationStrategy::PowerOfTwo)
        .create()
        .map_err(|e| format!("weights publisher {name}: {e:?}"))
}

/// An actor's end of the rollout service (which the learner made). A publisher that finds the
/// learner's queue full retries until it is delivered: backpressure, never overwrite. After
/// `patience` of retries for one sample (the learner has stopped reading: it died) the send
/// fails instead.
pub fn actor_rollouts(node: &Node<ipc::Service>, name: &str, max_len: usize, patience: std::time::Duration) -> Result<RolloutPublisher, String> {
    let service = node
        .service_builder(&service_name(name)?)
        .publish_subscribe::<[f32]>()
        .user_header::<RolloutHeader>()
        .open()
        .map_err(|e| format!("rollout service {name}: {e:?}"))?;
    service
        .publisher_builder()
        .initial_max_slice_len(max_len)
        .allocation_strategy(AllocationStrategy::PowerOfTwo)
        .backpressure_strategy(BackpressureStrategy::RetryUntilDelivered)
        // Held back by the learner: sleep between retries instead of spinning on a core the
        // learner needs.
        .set_backpressure_handler(move |info: &iceoryx2::port::BackpressureInfo| {
            if info.elapsed_time >= patience {
                return iceoryx2::port::BackpressureAction::DiscardDataAndFail;
            }
            std::thread::sleep(std::time::Duration::from_micros(if info.retries < 10 { 50 } else { 1000 }));
            iceoryx2::port::BackpressureAction::Retry
        })
        .create()
        .map_err(|e| format!("rollout publisher {name}: {e:?}"))
}

/// An actor's end of the weights service.
pub fn actor_weights(node: &Node<ipc::Service>, name: &str) -> Result<WeightsSubscriber, String> {
    let service = node
        .service_builder(&service_name(name)?)
        .publish_subscribe::<[f32]>()
        .user_header::<WeightsHeader>()
        .open()
        .map_err(|e| format!("weights service {name}: {e:?}"))?;
    service.subscriber_builder().buffer_size(1).create().map_err(|e| format!("weights subscriber {name}: {e:?}"))
}
