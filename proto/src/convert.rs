//! The gRPC edge: `awet.v1` messages to and from the protocol's own types
//! ([`awet_common::protocol`]). Incoming messages convert with `TryFrom`, which checks what a
//! message says about itself and names the bad field; outgoing ones with `From`.

use awet_common::mlp::{Dense, Head};
use awet_common::protocol::{ActorMessage, ActorStatus, Assignment, Discarded, Registration, Rollout, SessionKey, Shape, ShmServices, Status, TransportKind, Weights, WireError};
use awet_common::rollout::EarlyTermination;

use crate::v1;

fn usize_of(field: &'static str, v: u32) -> Result<usize, WireError> {
    usize::try_from(v).map_err(|_| WireError::invalid(field, format!("{v} does not fit this machine")))
}

impl TryFrom<v1::RegisterRequest> for Registration {
    type Error = WireError;

    fn try_from(r: v1::RegisterRequest) -> Result<Self, WireError> {
        let previous = SessionKey::from_bytes("previous_session", &r.previous_session)?;
        Ok(Registration { actor: r.actor_id, transport: TransportKind::parse("transport", &r.transport)?, previous: (previous != SessionKey(0)).then_some(previous) })
    }
}

impl From<&Registration> for v1::RegisterRequest {
    fn from(r: &Registration) -> Self {
        v1::RegisterRequest { actor_id: r.actor, transport: r.transport.name().to_owned(), previous_session: r.previous.map(SessionKey::to_bytes).unwrap_or_default() }
    }
}

impl From<&Assignment> for v1::RegisterReply {
    fn from(a: &Assignment) -> Self {
        let et = a.early_termination.as_ref();
        let (shm_rollouts, shm_ready, shm_weights) = a.shm.as_ref().map_or_else(Default::default, |s| (s.rollouts.clone(), s.ready.clone(), s.weights.clone()));
        v1::RegisterReply {
            task: a.task.to_string(),
            episode_steps: a.shape.steps as u32,
            obs_dim: a.shape.obs_dim as u32,
            act_dim: a.shape.act_dim as u32,
            exploration_sigma: a.exploration_sigma,
            early_termination: et.is_some(),
            s_th: et.map_or(0.0, |e| e.s_th),
            dtw_band: et.and_then(|e| e.band).map(|b| b as u32),
            expert_prefixes: et.map_or_else(Vec::new, |e| e.prefixes.iter().map(|p| v1::ExpertPrefix { observations: p.iter().map(|&v| v as f32).collect() }).collect()),
            run_seed: a.run_seed,
            seed_stride: a.seed_stride,
            policy_version: a.policy_version,
            lockstep: a.lockstep,
            shm_rollouts,
            shm_weights,
            next_episode: a.next_episode,
            shm_ready,
            session: a.session.to_bytes(),
        }
    }
}

impl TryFrom<v1::RegisterReply> for Assignment {
    type Error = WireError;

    fn try_from(r: v1::RegisterReply) -> Result<Self, WireError> {
        let task = r.task.parse().map_err(|e| WireError::invalid("task", format!("{e}")))?;
        let shm = match (r.shm_rollouts.is_empty(), r.shm_ready.is_empty(), r.shm_weights.is_empty()) {
            (true, true, true) => None,
            (false, false, false) => Some(ShmServices { rollouts: r.shm_rollouts, ready: r.shm_ready, weights: r.shm_weights }),
            _ => return Err(WireError::invalid("shm_rollouts", "the shared-memory services come together: shm_rollouts, shm_ready and shm_weights all named or none")),
        };
        let early_termination = r.early_termination.then(|| EarlyTermination {
            s_th: r.s_th,
            band: r.dtw_band.map(|b| b as usize),
            prefixes: r.expert_prefixes.into_iter().map(|p| p.observations.into_iter().map(f64::from).collect()).collect(),
        });
        Assignment {
            task,
            shape: Shape { steps: usize_of("episode_steps", r.episode_steps)?, obs_dim: usize_of("obs_dim", r.obs_dim)?, act_dim: usize_of("act_dim", r.act_dim)? },
            exploration_sigma: r.exploration_sigma,
            early_termination,
            run_seed: r.run_seed,
            seed_stride: r.seed_stride,
            policy_version: r.policy_version,
            lockstep: r.lockstep,
            shm,
            next_episode: r.next_episode,
            session: SessionKey::from_bytes("session", &r.session)?,
        }
        .validate()
    }
}

impl From<&Rollout> for v1::Rollout {
    fn from(r: &Rollout) -> Self {
        v1::Rollout {
            actor_id: r.actor,
            episode: r.episode,
            episode_seed: r.episode_seed,
            policy_version: r.policy_version,
            kept: true,
            dtw: r.dtw,
            episode_return: r.episode_return,
            observations: r.obs.clone(),
            actions: r.act.clone(),
            rewards: r.rew.clone(),
            next_observations: r.next_obs.clone(),
            discarded_since_last: r.discarded_since_last,
        }
    }
}

impl TryFrom<v1::Rollout> for Rollout {
    type Error = WireError;

    fn try_from(r: v1::Rollout) -> Result<Self, WireError> {
        if !r.kept {
            return Err(WireError::invalid("kept", "false: it is marked discarded; discarded episodes must not be shipped"));
        }
        Ok(Rollout {
            actor: r.actor_id,
            episode: r.episode,
            episode_seed: r.episode_seed,
            policy_version: r.policy_version,
            dtw: r.dtw,
            episode_return: r.episode_return,
            discarded_since_last: r.discarded_since_last,
            steps: r.rewards.len(),
            obs: r.observations,
            act: r.actions,
            rew: r.rewards,
            next_obs: r.next_observations,
        })
    }
}

impl From<&Discarded> for v1::Discarded {
    fn from(d: &Discarded) -> Self {
        v1::Discarded { actor_id: d.actor, count: d.count, last: d.last, through_episode: d.through }
    }
}

impl v1::ActorMessage {
    /// `m` as session `session` sends it.
    pub fn sealed(m: &ActorMessage, session: SessionKey) -> Self {
        let kind = match m {
            ActorMessage::Rollout(r) => v1::actor_message::Kind::Rollout(r.into()),
            ActorMessage::Discarded(d) => v1::actor_message::Kind::Discarded(d.into()),
        };
        v1::ActorMessage { kind: Some(kind), session: session.to_bytes() }
    }

    /// The session key the message carries (the zero key when it carries none).
    pub fn session(&self) -> Result<SessionKey, WireError> {
        SessionKey::from_bytes("session", &self.session)
    }
}

impl TryFrom<v1::ActorMessage> for ActorMessage {
    type Error = WireError;

    fn try_from(m: v1::ActorMessage) -> Result<Self, WireError> {
        match m.kind {
            Some(v1::actor_message::Kind::Rollout(r)) => Ok(ActorMessage::Rollout(r.try_into()?)),
            Some(v1::actor_message::Kind::Discarded(d)) => Ok(ActorMessage::Discarded(Discarded { actor: d.actor_id, count: d.count, through: d.through_episode, last: d.last })),
            None => Err(WireError::Missing { field: "kind" }),
        }
    }
}

impl From<&Weights> for v1::PolicyWeights {
    fn from(w: &Weights) -> Self {
        v1::PolicyWeights {
            version: w.version,
            updates: w.updates,
            layers: w.policy.layers.iter().map(|l| v1::Layer { inputs: l.input as u32, outputs: l.output as u32, weight: l.weight.clone(), bias: l.bias.clone() }).collect(),
            done: w.done,
            gaussian: w.policy.head.flags().0,
            unsquashed: w.policy.head.flags().1,
        }
    }
}

impl TryFrom<v1::PolicyWeights> for Weights {
    type Error = WireError;

    fn try_from(w: v1::PolicyWeights) -> Result<Self, WireError> {
        let layers = w
            .layers
            .into_iter()
            .map(|l| Ok(Dense { input: usize_of("layers.inputs", l.inputs)?, output: usize_of("layers.outputs", l.outputs)?, weight: l.weight, bias: l.bias }))
            .collect::<Result<Vec<_>, WireError>>()?;
        let head = Head::from_flags(w.gaussian, w.unsquashed).ok_or_else(|| WireError::invalid("unsquashed", "set without gaussian"))?;
        Weights::from_layers(w.version, w.updates, w.done, head, layers)
    }
}

impl From<&Status> for v1::StatusReply {
    fn from(s: &Status) -> Self {
        v1::StatusReply {
            phase: s.phase.clone(),
            task: s.task.clone(),
            episodes_kept: s.episodes_kept,
            episodes_discarded: s.episodes_discarded,
            steps_kept: s.steps_kept,
            steps_discarded: s.steps_discarded,
            updates: s.updates,
            updates_per_second: s.updates_per_second,
            policy_version: s.policy_version,
            actors: s
                .actors
                .iter()
                .map(|a| v1::ActorStatus {
                    id: a.id,
                    transport: a.transport.name().to_owned(),
                    kept: a.kept,
                    discarded: a.discarded,
                    rejected: a.rejected,
                    lag: a.lag,
                    last_seen_seconds: a.last_seen_seconds,
                    late: a.late,
                    stopped: a.stopped,
                    replayed: a.replayed,
                    replay_mismatches: a.replay_mismatches,
                    banned: a.banned,
                })
                .collect(),
            last_eval_success: s.last_eval_success,
            last_eval_episodes: s.last_eval_episodes,
            a_a: s.a_a,
            q_agent: s.q_agent,
            q_expert: s.q_expert,
            agent_buffer: s.agent_buffer,
            expert_buffer: s.expert_buffer,
            rejected: s.rejected,
            abandoned: s.abandoned,
            withheld_policies: s.withheld_policies,
            skipped_updates: s.skipped_updates,
            idle_seconds: s.idle_seconds,
            lost_after_checkpoint: s.lost_after_checkpoint,
            replayed: s.replayed,
            replay_mismatches: s.replay_mismatches,
            replay_seconds: s.replay_seconds,
            episode_budget: s.episode_budget,
            wall_seconds: s.wall_seconds,
            max_lag: s.max_lag,
        }
    }
}

impl TryFrom<v1::StatusReply> for Status {
    type Error = WireError;

    fn try_from(s: v1::StatusReply) -> Result<Self, WireError> {
        let actors = s
            .actors
            .into_iter()
            .map(|a| {
                Ok(ActorStatus {
                    id: a.id,
                    transport: TransportKind::parse("actors.transport", &a.transport)?,
                    kept: a.kept,
                    discarded: a.discarded,
                    rejected: a.rejected,
                    late: a.late,
                    lag: a.lag,
                    last_seen_seconds: a.last_seen_seconds,
                    stopped: a.stopped,
                    replayed: a.replayed,
                    replay_mismatches: a.replay_mismatches,
                    banned: a.banned,
                })
            })
            .collect::<Result<Vec<_>, WireError>>()?;
        Ok(Status {
            phase: s.phase,
            task: s.task,
            episodes_kept: s.episodes_kept,
            episodes_discarded: s.episodes_discarded,
            steps_kept: s.steps_kept,
            steps_discarded: s.steps_discarded,
            episode_budget: s.episode_budget,
            updates: s.updates,
            updates_per_second: s.updates_per_second,
            policy_version: s.policy_version,
            max_lag: s.max_lag,
            last_eval_success: s.last_eval_success,
            last_eval_episodes: s.last_eval_episodes,
            a_a: s.a_a,
            q_agent: s.q_agent,
            q_expert: s.q_expert,
            agent_buffer: s.agent_buffer,
            expert_buffer: s.expert_buffer,
            rejected: s.rejected,
            abandoned: s.abandoned,
            withheld_policies: s.withheld_policies,
            skipped_updates: s.skipped_updates,
            idle_seconds: s.idle_seconds,
            lost_after_checkpoint: s.lost_after_checkpoint,
            replayed: s.replayed,
            replay_mismatches: s.replay_mismatches,
            replay_seconds: s.replay_seconds,
            wall_seconds: s.wall_seconds,
            actors,
        })
    }
}

#[cfg(test)]
mod tests {
    use awet_common::tasks::TaskName;

    use super::*;

    fn assignment() -> Assignment {
        Assignment {
            task: TaskName::Reacher,
            shape: Shape { steps: 4, obs_dim: 10, act_dim: 2 },
            exploration_sigma: 0.1,
            early_termination: Some(EarlyTermination { s_th: 2.5, band: Some(3), prefixes: vec![vec![0.25; 20], vec![0.5; 20]] }),
            run_seed: 7,
            seed_stride: 1 << 16,
            policy_version: 3,
            lockstep: false,
            shm: Some(ShmServices { rollouts: "awet/1/rollouts/0".into(), ready: "awet/1/rollouts-ready".into(), weights: "awet/1/weights".into() }),
            next_episode: 12,
            session: SessionKey(0x0123_4567_89ab_cdef_fedc_ba98_7654_3210),
        }
    }

    /// What goes out comes back the same (values chosen exact in float32).
    #[test]
    fn messages_round_trip() {
        let a = assignment();
        assert_eq!(Assignment::try_from(v1::RegisterReply::from(&a)), Ok(a.clone()));
        let no_et = Assignment { early_termination: None, shm: None, ..a };
        assert_eq!(Assignment::try_from(v1::RegisterReply::from(&no_et)), Ok(no_et));
        let r = Rollout { actor: 1, episode: 2, episode_seed: 3, policy_version: 4, dtw: None, episode_return: -1.5, discarded_since_last: 5, steps: 1, obs: vec![0.5], act: vec![0.25], rew: vec![-1.0], next_obs: vec![0.75] };
        let key = SessionKey(u128::MAX - 5);
        let m = ActorMessage::Rollout(r.clone());
        let sealed = v1::ActorMessage::sealed(&m, key);
        assert_eq!(sealed.session(), Ok(key));
        assert_eq!(ActorMessage::try_from(sealed), Ok(m));
        let d = ActorMessage::Discarded(Discarded { actor: 1, count: 20, through: 40, last: true });
        assert_eq!(ActorMessage::try_from(v1::ActorMessage::sealed(&d, key)), Ok(d));
        let again = Registration { actor: 3, transport: TransportKind::Shm, previous: Some(key) };
        assert_eq!(Registration::try_from(v1::RegisterRequest::from(&again)), Ok(again));
        let first = Registration { previous: None, ..again };
        assert_eq!(Registration::try_from(v1::RegisterRequest::from(&first)), Ok(first));
        let with_dtw = Rollout { dtw: Some(0.5), ..r };
        assert_eq!(Rollout::try_from(v1::Rollout::from(&with_dtw)), Ok(with_dtw));
    }

    /// A hostile or broken peer's message names the field it broke.
    #[test]
    fn bad_messages_name_their_field() {
        let field = |e: WireError| match e {
            WireError::Invalid { field, .. } | WireError::Missing { field } => field,
        };
        assert_eq!(ActorMessage::try_from(v1::ActorMessage { kind: None, session: Vec::new() }).map_err(field), Err("kind"));
        assert_eq!(v1::ActorMessage { kind: None, session: vec![1; 15] }.session().map_err(field), Err("session"));
        let discarded = v1::Rollout { kept: false, ..v1::Rollout::default() };
        assert_eq!(Rollout::try_from(discarded).map_err(field), Err("kept"));
        let req = v1::RegisterRequest { actor_id: 0, transport: "carrier pigeon".into(), previous_session: Vec::new() };
        assert_eq!(Registration::try_from(req).map_err(field), Err("transport"));
        let req = v1::RegisterRequest { actor_id: 0, transport: "grpc".into(), previous_session: vec![0; 17] };
        assert_eq!(Registration::try_from(req).map_err(field), Err("previous_session"));
        let mut reply = v1::RegisterReply::from(&assignment());
        reply.session.clear();
        assert_eq!(Assignment::try_from(reply).map_err(|e| e.to_string()), Err("session is missing".to_owned()));
        let mut reply = v1::RegisterReply::from(&assignment());
        reply.task = "cartpole".into();
        assert_eq!(Assignment::try_from(reply).map_err(field), Err("task"));
        let mut reply = v1::RegisterReply::from(&assignment());
        reply.shm_weights.clear();
        assert_eq!(Assignment::try_from(reply).map_err(field), Err("shm_rollouts"));
        let mut reply = v1::RegisterReply::from(&assignment());
        reply.expert_prefixes[1].observations.push(f32::NAN);
        assert_eq!(Assignment::try_from(reply).map_err(field), Err("expert_prefixes"));
        let w = v1::PolicyWeights { layers: vec![v1::Layer { inputs: 2, outputs: 2, weight: vec![0.0; 3], bias: vec![0.0; 2] }], ..v1::PolicyWeights::default() };
        assert_eq!(Weights::try_from(w).map_err(field), Err("layers"));
        let layer = v1::Layer { inputs: 1, outputs: 2, weight: vec![0.5, 0.0], bias: vec![0.0; 2] };
        let w = v1::PolicyWeights { layers: vec![layer.clone()], unsquashed: true, ..v1::PolicyWeights::default() };
        assert_eq!(Weights::try_from(w).map_err(field), Err("unsquashed"));
        for head in [Head::Deterministic, Head::TanhGaussian, Head::Gaussian] {
            let (gaussian, unsquashed) = head.flags();
            let w = v1::PolicyWeights { layers: vec![layer.clone()], gaussian, unsquashed, ..v1::PolicyWeights::default() };
            assert_eq!(Weights::try_from(w).map(|w| w.policy.head), Ok(head));
        }
        let s = v1::StatusReply { actors: vec![v1::ActorStatus { transport: "udp".into(), ..v1::ActorStatus::default() }], ..v1::StatusReply::default() };
        assert_eq!(Status::try_from(s).map_err(field), Err("actors.transport"));
    }
}
