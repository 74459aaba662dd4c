//! The shared-memory (iceoryx2) wire layout, for actors on the learner's host.
//!
//! Two publish–subscribe services per learner, named after its listen port:
//! - `awet/<port>/rollouts/<actor>`: one service per actor, slices of `f32` with a
//!   [`RolloutHeader`]; each sample is one kept episode, `obs | act | rew | next_obs` row-major
//!   (or no payload and only a discard count). The actor publishes, the learner subscribes and
//!   reads the actors' services in turn. No safe overflow: a full learner queue blocks the
//!   actor's publisher (backpressure), it never overwrites.
//! - `awet/<port>/weights`: slices of `f32` with a [`WeightsHeader`], each layer's `W` then `b`.
//!   The learner publishes with history 1, so an actor that joins late gets the newest at once;
//!   only the newest weights matter, so older unread ones may be replaced.
//! - `awet/<port>/rollouts-ready`: an event service; an actor notifies after each rollout
//!   sample it sent, so the learner's reader sleeps on it instead of polling.

use awet_common::mlp::{Dense, Head};
use awet_common::protocol::{ActorMessage, Discarded, Rollout, SessionKey, Weights, WireError};
use iceoryx2::prelude::ZeroCopySend;

/// The most layers a policy sent over shared memory may have.
pub const MAX_LAYERS: usize = 8;

/// Sample kinds of the rollout service.
pub const KIND_ROLLOUT: u32 = 1;
pub const KIND_DISCARDED: u32 = 2;
/// The actor's last sample (with its last discard count).
pub const KIND_LAST: u32 = 3;

/// The rollout service of actor `actor` of a learner listening on `port`: one per actor, so
/// the learner can read them in turn (a single service's subscriber always serves its first
/// publisher's queue first, which starved the others under backpressure).
pub fn rollout_service(port: u16, actor: u32) -> String {
    format!("awet/{port}/rollouts/{actor}")
}

/// The event that wakes the learner's reader, shared by its actors.
pub fn ready_event(port: u16) -> String {
    format!("awet/{port}/rollouts-ready")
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
    /// 1 when `dtw` holds the ET check's distance S.
    pub has_dtw: u32,
    pub reserved: u32,
    pub dtw: f64,
    pub episode_return: f64,
    /// The sender's session key (see [`SessionKey::halves`]).
    pub session_hi: u64,
    pub session_lo: u64,
}

impl RolloutHeader {
    /// The session key the sample carries.
    pub fn session(&self) -> SessionKey {
        SessionKey::from_halves(self.session_hi, self.session_lo)
    }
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
    /// The policy's head: 0 deterministic, 1 SAC's tanh-Gaussian, 2 the unsquashed Gaussian
    /// (as `PolicyWeights.gaussian` and `unsquashed`).
    pub head: u32,
}

/// The `f32` count of a rollout payload (`None`: more than this machine can address).
pub fn rollout_len(steps: usize, obs_dim: usize, act_dim: usize) -> Option<usize> {
    obs_dim.checked_mul(2)?.checked_add(act_dim)?.checked_add(1)?.checked_mul(steps)
}

/// The `f32` count of a weights payload (`None`: more layers than [`MAX_LAYERS`] or more values
/// than this machine can address).
pub fn weights_len(h: &WeightsHeader) -> Option<usize> {
    let n = h.layers as usize;
    if n > MAX_LAYERS {
        return None;
    }
    (0..n).try_fold(0usize, |sum, i| (h.sizes[i] as usize).checked_add(1)?.checked_mul(h.sizes[i + 1] as usize)?.checked_add(sum))
}

/// A rollout as session `session` sends it: its header, and its payload written into `payload`.
pub fn rollout_sample(r: &Rollout, session: SessionKey, payload: &mut Vec<f32>) -> RolloutHeader {
    let (session_hi, session_lo) = session.halves();
    payload.clear();
    for v in [&r.obs, &r.act, &r.rew, &r.next_obs] {
        payload.extend_from_slice(v);
    }
    let per_step = |n: usize| if r.steps == 0 { 0 } else { (n / r.steps) as u32 };
    RolloutHeader {
        kind: KIND_ROLLOUT,
        actor_id: r.actor,
        episode: r.episode,
        episode_seed: r.episode_seed,
        policy_version: r.policy_version,
        discarded_since_last: r.discarded_since_last,
        steps: r.steps as u32,
        obs_dim: per_step(r.obs.len()),
        act_dim: per_step(r.act.len()),
        kept: 1,
        has_dtw: r.dtw.is_some() as u32,
        reserved: 0,
        dtw: r.dtw.unwrap_or(0.0),
        episode_return: r.episode_return,
        session_hi,
        session_lo,
    }
}

/// A discard report (or, with `last`, the actor's goodbye) as a sample without payload.
pub fn discarded_header(d: &Discarded, session: SessionKey) -> RolloutHeader {
    let (session_hi, session_lo) = session.halves();
    RolloutHeader { kind: if d.last { KIND_LAST } else { KIND_DISCARDED }, actor_id: d.actor, episode: d.through, discarded_since_last: d.count, session_hi, session_lo, ..RolloutHeader::default() }
}

/// A rollout-service sample as a message, if its header and payload agree. Nothing in the
/// header is trusted: sizes that overflow or disagree with the payload are refused, not used.
pub fn message_from_sample(h: &RolloutHeader, payload: &[f32]) -> Result<ActorMessage, WireError> {
    match h.kind {
        KIND_DISCARDED | KIND_LAST => {
            return Ok(ActorMessage::Discarded(Discarded { actor: h.actor_id, count: h.discarded_since_last, through: h.episode, last: h.kind == KIND_LAST }));
        }
        KIND_ROLLOUT => {}
        k => return Err(WireError::invalid("kind", format!("unknown sample kind {k}"))),
    }
    if h.kept != 1 {
        return Err(WireError::invalid("kept", "it is marked discarded; discarded episodes must not be shipped"));
    }
    let (t, o, a) = (h.steps as usize, h.obs_dim as usize, h.act_dim as usize);
    let want = rollout_len(t, o, a);
    if want != Some(payload.len()) {
        return Err(WireError::invalid("steps", format!("payload holds {} values, the header's {t} steps × (2 × {o} + {a} + 1) make {want:?}", payload.len())));
    }
    let (obs, rest) = payload.split_at(t * o);
    let (act, rest) = rest.split_at(t * a);
    let (rew, next_obs) = rest.split_at(t);
    let dtw = match h.has_dtw {
        0 => None,
        1 => Some(h.dtw),
        other => return Err(WireError::invalid("has_dtw", format!("{other}; 0 or 1"))),
    };
    Ok(ActorMessage::Rollout(Rollout {
        actor: h.actor_id,
        episode: h.episode,
        episode_seed: h.episode_seed,
        policy_version: h.policy_version,
        dtw,
        episode_return: h.episode_return,
        discarded_since_last: h.discarded_since_last,
        steps: t,
        obs: obs.to_vec(),
        act: act.to_vec(),
        rew: rew.to_vec(),
        next_obs: next_obs.to_vec(),
    }))
}

/// Weights as a sample: header and payload (each layer's `W` then `b`).
pub fn weights_sample(w: &Weights) -> Result<(WeightsHeader, Vec<f32>), WireError> {
    let layers = &w.policy.layers;
    if layers.len() > MAX_LAYERS {
        return Err(WireError::invalid("layers", format!("{}; shared memory carries at most {MAX_LAYERS}", layers.len())));
    }
    let mut header = WeightsHeader { version: w.version, updates: w.updates, done: w.done as u32, layers: layers.len() as u32, sizes: [0; MAX_LAYERS + 1], head: head_code(w.policy.head) };
    for (i, l) in layers.iter().enumerate() {
        header.sizes[i] = l.input as u32;
        header.sizes[i + 1] = l.output as u32;
    }
    let mut values = Vec::with_capacity(weights_len(&header).unwrap_or(0));
    for l in layers {
        values.extend_from_slice(&l.weight);
        values.extend_from_slice(&l.bias);
    }
    if weights_len(&header) != Some(values.len()) {
        return Err(WireError::invalid("layers", "layer sizes do not match their values"));
    }
    Ok((header, values))
}

/// A weights sample as weights, if its header and payload agree.
pub fn weights_from_sample(h: &WeightsHeader, payload: &[f32]) -> Result<Weights, WireError> {
    if weights_len(h) != Some(payload.len()) {
        return Err(WireError::invalid("sizes", format!("v{}: the payload holds {} values, the header's {} layers of sizes {:?} do not", h.version, payload.len(), h.layers, h.sizes)));
    }
    let mut layers = Vec::with_capacity(h.layers as usize);
    let mut at = 0;
    for i in 0..h.layers as usize {
        let (n_in, n_out) = (h.sizes[i] as usize, h.sizes[i + 1] as usize);
        let end = at + n_in * n_out + n_out;
        layers.push(Dense { input: n_in, output: n_out, weight: payload[at..at + n_in * n_out].to_vec(), bias: payload[at + n_in * n_out..end].to_vec() });
        at = end;
    }
    let flag = |field: &'static str, v: u32| match v {
        0 | 1 => Ok(v == 1),
        other => Err(WireError::invalid(field, format!("{other}; 0 or 1"))),
    };
    let head = match h.head {
        0 => Head::Deterministic,
        1 => Head::TanhGaussian,
        2 => Head::Gaussian,
        other => return Err(WireError::invalid("head", format!("{other}; 0, 1 or 2"))),
    };
    Weights::from_layers(h.version, h.updates, flag("done", h.done)?, head, layers)
}

/// [`WeightsHeader::head`]'s code of a policy head.
fn head_code(head: Head) -> u32 {
    match head {
        Head::Deterministic => 0,
        Head::TanhGaussian => 1,
        Head::Gaussian => 2,
    }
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

/// The learner's end of one actor's rollout service: room for 2 publishers (a restarted actor's
/// new one beside the old one's remains) and a queue of `buffer` rollouts; no safe overflow, so
/// a full queue blocks the publisher.
pub fn learner_rollouts(node: &Node<ipc::Service>, name: &str, buffer: usize) -> Result<RolloutSubscriber, String> {
    let depth = buffer;
    let service = node
        .service_builder(&service_name(name)?)
        .publish_subscribe::<[f32]>()
        .user_header::<RolloutHeader>()
        .max_publishers(2)
        .max_subscribers(1)
        .history_size(0)
        .subscriber_max_buffer_size(depth)
        .enable_safe_overflow(false)
        .open_or_create()
        .map_err(|e| format!("rollout service {name}: {e:?}"))?;
    service.subscriber_builder().buffer_size(depth).create().map_err(|e| format!("rollout subscriber {name}: {e:?}"))
}

/// The learner's end of the rollout-ready event (see [`ready_event`]).
pub fn learner_ready(node: &Node<ipc::Service>, name: &str, max_actors: usize) -> Result<Listener<ipc::Service>, String> {
    let service = node
        .service_builder(&service_name(name)?)
        .event()
        .max_notifiers(2 * max_actors)
        .max_listeners(1)
        .open_or_create()
        .map_err(|e| format!("event service {name}: {e:?}"))?;
    service.listener_builder().create().map_err(|e| format!("event listener {name}: {e:?}"))
}

/// An actor's end of the rollout-ready event.
pub fn actor_ready(node: &Node<ipc::Service>, name: &str) -> Result<Notifier<ipc::Service>, String> {
    let service = node.service_builder(&service_name(name)?).event().open().map_err(|e| format!("event service {name}: {e:?}"))?;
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

#[cfg(test)]
mod tests {
    use super::*;

    const KEY: SessionKey = SessionKey(0xfeed_0000_0000_0000_0000_0000_0000_beef);

    fn rollout() -> Rollout {
        Rollout { actor: 3, episode: 9, episode_seed: 11, policy_version: 2, dtw: Some(0.5), episode_return: -2.0, discarded_since_last: 4, steps: 2, obs: vec![0.1; 6], act: vec![0.5; 2], rew: vec![-1.0; 2], next_obs: vec![0.2; 6] }
    }

    #[test]
    fn samples_round_trip() {
        let mut payload = Vec::new();
        let r = rollout();
        let h = rollout_sample(&r, KEY, &mut payload);
        assert_eq!(message_from_sample(&h, &payload), Ok(ActorMessage::Rollout(r.clone())));
        assert_eq!(h.session(), KEY);
        let none = Rollout { dtw: None, ..r };
        let h = rollout_sample(&none, KEY, &mut payload);
        assert_eq!(message_from_sample(&h, &payload), Ok(ActorMessage::Rollout(none)));
        let d = Discarded { actor: 3, count: 20, through: 30, last: true };
        assert_eq!(message_from_sample(&discarded_header(&d, KEY), &[]), Ok(ActorMessage::Discarded(d)));
        let dense = |i: usize, o: usize| Dense { input: i, output: o, weight: (0..i * o).map(|v| v as f32).collect(), bias: vec![0.5; o] };
        let w = Weights::from_layers(5, 100, true, Head::Deterministic, vec![dense(3, 4), dense(4, 1)]).expect("weights");
        let (h, values) = weights_sample(&w).expect("sample");
        assert_eq!(weights_from_sample(&h, &values), Ok(w));
    }

    /// Headers from a hostile or broken peer: sizes that overflow, disagree with the payload, or
    /// flags that are neither 0 nor 1 are refused without touching the payload.
    #[test]
    fn hostile_headers_are_refused() {
        let mut payload = Vec::new();
        let good = rollout_sample(&rollout(), KEY, &mut payload);
        let cases = [
            RolloutHeader { steps: 1 << 31, obs_dim: u32::MAX, ..good },
            RolloutHeader { steps: u32::MAX, obs_dim: u32::MAX, act_dim: u32::MAX, ..good },
            RolloutHeader { steps: good.steps + 1, ..good },
            RolloutHeader { obs_dim: 1, ..good },
            RolloutHeader { kind: 99, ..good },
            RolloutHeader { kept: 0, ..good },
            RolloutHeader { has_dtw: 2, ..good },
        ];
        for h in cases {
            assert!(message_from_sample(&h, &payload).is_err(), "{h:?}");
        }
        let w = WeightsHeader { layers: 2, sizes: [u32::MAX; MAX_LAYERS + 1], ..WeightsHeader::default() };
        assert!(weights_from_sample(&w, &[0.0; 4]).is_err());
        let w = WeightsHeader { layers: MAX_LAYERS as u32 + 1, ..WeightsHeader::default() };
        assert!(weights_from_sample(&w, &[]).is_err());
        let g = Weights::from_layers(1, 1, false, Head::Gaussian, vec![Dense { input: 1, output: 2, weight: vec![0.5, 0.0], bias: vec![0.0; 2] }]).expect("weights");
        let (h, values) = weights_sample(&g).expect("sample");
        assert_eq!(weights_from_sample(&h, &values).map(|w| w.policy.head), Ok(Head::Gaussian));
        let e = weights_from_sample(&WeightsHeader { head: 3, ..h }, &values).expect_err("no fourth head");
        assert!(e.to_string().contains("head"), "{e}");
    }
}
