//! Fuzz harnesses for every wire decoder, on the stable toolchain (proptest): the gRPC messages
//! as bytes (protobuf decoding, then `TryFrom` into the protocol's types, then the learner's
//! check against the run's shape) and the shared-memory samples (header and payload). Inputs are
//! random bytes, valid messages with bytes flipped, cut or inserted, and headers built from edge
//! values. Each harness asserts that nothing panics and that whatever is accepted is consistent.
//!
//! `AWET_FUZZ_CASES` sets the inputs per harness (default 2000, the CI run); docs/RESULTS.md has
//! the figures of a 1 000 000-input run:
//! `AWET_FUZZ_CASES=1000000 cargo test --release -p awet-proto --test fuzz`.

use awet_common::mlp::{Dense, Head};
use rand::SeedableRng;
use awet_common::protocol::{ActorMessage, Assignment, Registration, Rollout, SessionKey, Shape, Status, Weights};
use awet_proto::shm::{self, RolloutHeader, WeightsHeader, MAX_LAYERS};
use awet_proto::v1;
use prost::Message;
use proptest::prelude::*;

fn config() -> ProptestConfig {
    let cases = std::env::var("AWET_FUZZ_CASES").ok().and_then(|v| v.parse().ok()).unwrap_or(2000);
    ProptestConfig { cases, max_shrink_iters: 2000, ..ProptestConfig::default() }
}

/// The run the learner checks rollouts against (Reacher's sizes, T = 4 to keep inputs short).
const SHAPE: Shape = Shape { steps: 4, obs_dim: 10, act_dim: 2 };

/// Floats a hostile peer would try, and ordinary ones.
fn float() -> impl Strategy<Value = f32> {
    prop_oneof![
        3 => -2.0f32..2.0,
        1 => prop::sample::select(vec![0.0, -0.0, 1.0, -1.0, 1.0000001, f32::NAN, f32::INFINITY, f32::NEG_INFINITY, f32::MAX, f32::MIN, f32::MIN_POSITIVE, 3.4e38, -1e30, 1e-45]),
        1 => any::<f32>(),
    ]
}

/// Unsigned values at the edges of their type, and small ones.
fn edge_u32() -> impl Strategy<Value = u32> {
    prop_oneof![3 => 0u32..12, 1 => prop::sample::select(vec![u32::MAX, u32::MAX - 1, 1 << 31, 1 << 16, 1 << 30]), 1 => any::<u32>()]
}

fn edge_u64() -> impl Strategy<Value = u64> {
    prop_oneof![3 => 0u64..64, 1 => prop::sample::select(vec![u64::MAX, u64::MAX - 1, 1 << 63, 1 << 32]), 1 => any::<u64>()]
}

fn floats(len: impl Into<prop::collection::SizeRange>) -> impl Strategy<Value = Vec<f32>> {
    prop::collection::vec(float(), len)
}

/// A rollout near the run's shape: often exactly it, sometimes a step or a value off.
fn rollout() -> impl Strategy<Value = Rollout> {
    let steps = prop_oneof![4 => Just(SHAPE.steps), 1 => 0usize..7];
    (steps, edge_u32(), edge_u64(), edge_u64(), edge_u64(), prop::option::of(prop_oneof![0.0f64..50.0, any::<f64>()]), edge_u64(), any::<bool>())
        .prop_flat_map(|(t, actor, episode, seed, version, dtw, discarded, consistent_return)| {
            let (o, a) = (SHAPE.obs_dim, SHAPE.act_dim);
            let rew = prop_oneof![3 => prop::collection::vec(-3.0f32..=0.0, t), 1 => floats(t)];
            (floats(t * o..=t * o + 1), floats(t * a), rew, floats(t * o), any::<f64>()).prop_map(move |(obs, act, rew, next_obs, ret)| {
                let sum: f64 = rew.iter().map(|&r| f64::from(r)).sum();
                Rollout {
                    actor,
                    episode,
                    episode_seed: seed,
                    policy_version: version,
                    dtw,
                    episode_return: if consistent_return { sum } else { ret },
                    discarded_since_last: discarded,
                    steps: rew.len(),
                    obs,
                    act,
                    rew,
                    next_obs,
                }
            })
        })
}

/// Valid encodings with up to 8 bytes overwritten, then cut short or with bytes inserted.
fn mutated(valid: impl Strategy<Value = Vec<u8>>) -> impl Strategy<Value = Vec<u8>> {
    (valid, prop::collection::vec((any::<prop::sample::Index>(), any::<u8>()), 0..8), prop::option::of(any::<prop::sample::Index>()), prop::collection::vec(any::<u8>(), 0..4))
        .prop_map(|(mut bytes, flips, cut, insert)| {
            if !bytes.is_empty() {
                for (at, b) in flips {
                    let i = at.index(bytes.len());
                    bytes[i] = b;
                }
                if let Some(cut) = cut {
                    let at = cut.index(bytes.len() + 1);
                    if insert.is_empty() {
                        bytes.truncate(at);
                    } else {
                        bytes.splice(at..at, insert);
                    }
                }
            }
            bytes
        })
}

/// Bytes: random ones, or a mutated valid encoding.
fn wire(valid: impl Strategy<Value = Vec<u8>> + 'static) -> impl Strategy<Value = Vec<u8>> {
    prop_oneof![1 => prop::collection::vec(any::<u8>(), 0..256), 4 => mutated(valid)]
}

fn actor_message_bytes() -> impl Strategy<Value = Vec<u8>> {
    let message = prop_oneof![
        3 => (rollout(), any::<u128>()).prop_map(|(r, key)| v1::ActorMessage::sealed(&ActorMessage::Rollout(r), SessionKey(key))),
        1 => (edge_u32(), edge_u64(), edge_u64(), any::<bool>(), any::<u128>()).prop_map(|(actor, count, through, last, key)| {
            v1::ActorMessage::sealed(&ActorMessage::Discarded(awet_common::protocol::Discarded { actor, count, through, last }), SessionKey(key))
        }),
    ];
    wire(message.prop_map(|m| m.encode_to_vec()))
}

/// What the learner asserts of a rollout it accepted.
fn assert_consistent(r: &Rollout) {
    let Shape { steps, obs_dim, act_dim } = SHAPE;
    assert_eq!((r.steps, r.rew.len(), r.obs.len(), r.next_obs.len(), r.act.len()), (steps, steps, steps * obs_dim, steps * obs_dim, steps * act_dim));
    assert!(r.obs.iter().chain(&r.next_obs).chain(&r.act).chain(&r.rew).all(|v| v.is_finite()));
    assert!(r.act.iter().all(|a| a.abs() <= 1.0) && r.rew.iter().all(|&v| v <= 0.0));
    let sum: f64 = r.rew.iter().map(|&v| f64::from(v)).sum();
    assert!(r.episode_return.is_finite() && (r.episode_return - sum).abs() <= 1e-6 * (1.0 + sum.abs()));
    assert!(r.dtw.is_none_or(|d| d.is_finite() && d >= 0.0));
}

/// Weights for the run's shape (10 observations to 2 actions, or to 4 outputs for a Gaussian
/// head of either form) through 0 to 2 hidden layers.
fn weights() -> impl Strategy<Value = Weights> {
    let head = prop::sample::select(vec![Head::Deterministic, Head::TanhGaussian, Head::Gaussian]);
    (prop::collection::vec(1usize..6, 0..=2), edge_u64(), edge_u64(), any::<bool>(), head).prop_flat_map(|(hidden, version, updates, done, head)| {
        let sizes: Vec<usize> = std::iter::once(SHAPE.obs_dim).chain(hidden).chain(std::iter::once(if head.is_stochastic() { 2 } else { 1 } * SHAPE.act_dim)).collect();
        let layers: Vec<_> = sizes.windows(2).map(|w| (Just(w[0]), Just(w[1]), prop::collection::vec(-1.0f32..1.0, w[0] * w[1]), prop::collection::vec(-1.0f32..1.0, w[1]))).collect();
        layers.prop_map(move |layers| {
            let dense = layers.into_iter().map(|(input, output, weight, bias)| Dense { input, output, weight, bias }).collect();
            Weights::from_layers(version, updates, done, head, dense).expect("generated weights are consistent")
        })
    })
}

/// Weights an actor decoded: it checks them against its task, as the actor does, and runs
/// the ones that pass on an observation (finite weights can still overflow to a non-finite
/// action; the point here is that nothing panics or allocates without bound).
fn assert_runs(w: Weights) {
    if w.check(SHAPE.obs_dim, SHAPE.act_dim).is_err() {
        return;
    }
    let mut policy = w.policy;
    let mut out = vec![0.0; SHAPE.act_dim];
    policy.forward(&[0.5; SHAPE.obs_dim], &mut out);
    policy.sample(&[0.5; SHAPE.obs_dim], &mut rand_chacha::ChaCha8Rng::seed_from_u64(0), &mut out);
    assert!(out.iter().all(|a| (-1.0..=1.0).contains(a)), "an action outside [-1, 1]: {out:?}");
}

fn assignment() -> impl Strategy<Value = v1::RegisterReply> {
    (edge_u32(), edge_u32(), edge_u32(), any::<f64>(), any::<bool>(), any::<f64>(), prop::option::of(edge_u32()), prop::collection::vec(floats(0..12), 0..3), edge_u64(), any::<bool>()).prop_map(
        |(steps, obs_dim, act_dim, sigma, et, s_th, band, prefixes, stride, shm)| v1::RegisterReply {
            task: "reacher".into(),
            episode_steps: steps,
            obs_dim,
            act_dim,
            exploration_sigma: sigma,
            early_termination: et,
            s_th,
            dtw_band: band,
            expert_prefixes: prefixes.into_iter().map(|observations| v1::ExpertPrefix { observations }).collect(),
            run_seed: 7,
            seed_stride: stride,
            policy_version: 3,
            lockstep: false,
            shm_rollouts: if shm { "awet/1/rollouts/0".into() } else { String::new() },
            shm_weights: if shm { "awet/1/weights".into() } else { String::new() },
            next_episode: 0,
            shm_ready: if shm { "awet/1/rollouts-ready".into() } else { String::new() },
            session: SessionKey(9).to_bytes(),
        },
    )
}

fn status() -> impl Strategy<Value = v1::StatusReply> {
    (edge_u64(), edge_u64(), any::<f64>(), prop::option::of(any::<f64>()), prop::collection::vec((edge_u32(), prop::sample::select(vec!["grpc", "shm", "ipc", ""]), edge_u64(), any::<f64>()), 0..3)).prop_map(
        |(kept, updates, ups, success, actors)| v1::StatusReply {
            phase: "online".into(),
            task: "reacher".into(),
            episodes_kept: kept,
            updates,
            updates_per_second: ups,
            last_eval_success: success,
            actors: actors.into_iter().map(|(id, transport, lag, seen)| v1::ActorStatus { id, transport: transport.into(), lag, last_seen_seconds: seen, ..Default::default() }).collect(),
            ..Default::default()
        },
    )
}

/// A shared-memory rollout header from edge values, and a payload that is often exactly the
/// length the header implies and otherwise any length up to 128 values.
fn shm_rollout() -> impl Strategy<Value = (RolloutHeader, Vec<f32>)> {
    let header = (prop_oneof![4 => Just(shm::KIND_ROLLOUT), 1 => edge_u32()], edge_u32(), edge_u64(), edge_u32(), prop_oneof![2 => Just(10u32), 1 => edge_u32()], prop_oneof![2 => Just(2u32), 1 => edge_u32()], prop_oneof![4 => Just(1u32), 1 => edge_u32()], prop_oneof![2 => 0u32..2, 1 => edge_u32()], any::<f64>(), any::<f64>());
    (header, edge_u64(), edge_u64(), edge_u64()).prop_flat_map(|((kind, actor_id, episode, steps, obs_dim, act_dim, kept, has_dtw, dtw, episode_return), seed, version, discarded)| {
        let h = RolloutHeader { kind, actor_id, episode, episode_seed: seed, policy_version: version, discarded_since_last: discarded, steps, obs_dim, act_dim, kept, has_dtw, reserved: 0, dtw, episode_return, session_hi: seed, session_lo: version };
        let exact = shm::rollout_len(steps as usize, obs_dim as usize, act_dim as usize).filter(|&n| n <= 4096);
        let len = match exact {
            Some(n) => prop_oneof![3 => Just(n), 1 => 0usize..128].boxed(),
            None => (0usize..128).boxed(),
        };
        len.prop_flat_map(move |n| floats(n).prop_map(move |payload| (h, payload)))
    })
}

fn shm_weights() -> impl Strategy<Value = (WeightsHeader, Vec<f32>)> {
    let size = prop_oneof![3 => prop::sample::select(vec![2u32, 4, 10]), 3 => 0u32..6, 1 => edge_u32()];
    (edge_u64(), edge_u64(), prop_oneof![2 => 0u32..2, 1 => edge_u32()], prop_oneof![4 => 0u32..5, 1 => edge_u32()], prop::array::uniform9(size), prop_oneof![2 => 0u32..4, 1 => edge_u32()]).prop_flat_map(
        |(version, updates, done, layers, sizes, head)| {
            let h = WeightsHeader { version, updates, done, layers, sizes, head };
            let len = match shm::weights_len(&h).filter(|&n| n <= 4096) {
                Some(n) => prop_oneof![3 => Just(n), 1 => 0usize..128].boxed(),
                None => (0usize..128).boxed(),
            };
            len.prop_flat_map(move |n| floats(n).prop_map(move |payload| (h, payload)))
        },
    )
}

proptest! {
    #![proptest_config(config())]

    /// The learner's gRPC edge: bytes → `v1::ActorMessage` → `ActorMessage` → the run's check.
    #[test]
    fn grpc_actor_messages(bytes in actor_message_bytes()) {
        if let Ok(m) = v1::ActorMessage::decode(bytes.as_slice())
            && m.session().is_ok()
            && let Ok(ActorMessage::Rollout(r)) = ActorMessage::try_from(m)
            && r.check(SHAPE).is_ok()
        {
            assert_consistent(&r);
        }
    }

    /// The learner's registration edge.
    #[test]
    fn grpc_registrations(bytes in wire((edge_u32(), prop::sample::select(vec!["grpc", "shm", "ipc", "", "GRPC"]), prop::collection::vec(any::<u8>(), 0..=17)).prop_map(|(actor_id, t, previous_session)| v1::RegisterRequest { actor_id, transport: t.into(), previous_session }.encode_to_vec()))) {
        if let Ok(m) = v1::RegisterRequest::decode(bytes.as_slice())
            && let Ok(r) = Registration::try_from(m.clone())
        {
            prop_assert_eq!(r.actor, m.actor_id);
        }
    }

    /// The actor's edge: the learner's weights, which the actor then runs.
    #[test]
    fn grpc_policy_weights(bytes in wire(weights().prop_map(|w| v1::PolicyWeights::from(&w).encode_to_vec()))) {
        if let Ok(m) = v1::PolicyWeights::decode(bytes.as_slice())
            && let Ok(w) = Weights::try_from(m)
        {
            assert_runs(w);
        }
    }

    /// The actor's edge: the registration reply.
    #[test]
    fn grpc_assignments(bytes in wire(assignment().prop_map(|a| a.encode_to_vec()))) {
        if let Ok(m) = v1::RegisterReply::decode(bytes.as_slice())
            && let Ok(a) = Assignment::try_from(m)
        {
            prop_assert!(a.shape.steps > 0 && a.shape.steps % 2 == 0 && a.seed_stride > 0 && a.exploration_sigma.is_finite());
        }
    }

    /// `awet status`'s edge.
    #[test]
    fn grpc_status(bytes in wire(status().prop_map(|s| s.encode_to_vec()))) {
        if let Ok(m) = v1::StatusReply::decode(bytes.as_slice()) {
            let _ = Status::try_from(m);
        }
    }

    /// The learner's shared-memory edge: a rollout sample's header and payload.
    #[test]
    fn shm_rollout_samples((header, payload) in shm_rollout()) {
        if let Ok(ActorMessage::Rollout(r)) = shm::message_from_sample(&header, &payload) {
            prop_assert_eq!(shm::rollout_len(r.steps, header.obs_dim as usize, header.act_dim as usize), Some(payload.len()));
            if r.check(SHAPE).is_ok() {
                assert_consistent(&r);
            }
        }
    }

    /// The actor's shared-memory edge: a weights sample.
    #[test]
    fn shm_weights_samples((header, payload) in shm_weights()) {
        let got = shm::weights_from_sample(&header, &payload);
        prop_assert!(header.head <= 2 || got.is_err(), "head {} is no head", header.head);
        if let Ok(w) = got {
            prop_assert_eq!(w.policy.layers.len(), header.layers as usize);
            prop_assert_eq!(w.policy.head.is_stochastic(), header.head != 0);
            assert_runs(w);
        }
    }

    /// What survives the edge is what was sent, over either transport.
    #[test]
    fn valid_rollouts_round_trip(r in rollout(), key in any::<u128>()) {
        let key = SessionKey(key);
        let wire = v1::ActorMessage::decode(v1::ActorMessage::sealed(&ActorMessage::Rollout(r.clone()), key).encode_to_vec().as_slice()).expect("decodes");
        prop_assert_eq!(wire.session(), Ok(key));
        let back = ActorMessage::try_from(wire);
        prop_assert!(matches!(&back, Ok(ActorMessage::Rollout(b)) if same(b, &r)), "{back:?}");
        let mut payload = Vec::new();
        let header = shm::rollout_sample(&r, key, &mut payload);
        prop_assert_eq!(header.session(), key);
        if r.steps > 0 && r.obs.len() == r.steps * SHAPE.obs_dim && r.next_obs.len() == r.obs.len() {
            let back = shm::message_from_sample(&header, &payload).expect("a consistent rollout decodes");
            prop_assert!(matches!(&back, ActorMessage::Rollout(b) if same(b, &r)), "{back:?}");
        }
    }
}

/// The same rollout, float for float (NaN equal to NaN; −0 equal to 0, which protobuf does
/// not send: it is a default value).
fn same(a: &Rollout, b: &Rollout) -> bool {
    let eq = |x: f64, y: f64| x == y || (x.is_nan() && y.is_nan());
    let all = |x: &[f32], y: &[f32]| x.len() == y.len() && x.iter().zip(y).all(|(&p, &q)| eq(p.into(), q.into()));
    (a.actor, a.episode, a.episode_seed, a.policy_version, a.discarded_since_last, a.steps) == (b.actor, b.episode, b.episode_seed, b.policy_version, b.discarded_since_last, b.steps)
        && eq(a.episode_return, b.episode_return)
        && match (a.dtw, b.dtw) {
            (Some(x), Some(y)) => eq(x, y),
            (x, y) => x.is_none() && y.is_none(),
        }
        && all(&a.obs, &b.obs)
        && all(&a.act, &b.act)
        && all(&a.rew, &b.rew)
        && all(&a.next_obs, &b.next_obs)
}

/// Every layer count up to the most shared memory carries, at the sizes a header can claim.
#[test]
fn max_layers_is_the_header_bound() {
    let h = WeightsHeader { layers: MAX_LAYERS as u32, sizes: [u32::MAX; MAX_LAYERS + 1], ..WeightsHeader::default() };
    assert_eq!(shm::weights_len(&h), None);
    assert!(shm::weights_from_sample(&h, &[]).is_err());
}
