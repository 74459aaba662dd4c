//! The AWET actor–learner wire protocol, generated from `proto/awet.proto`. Wire types stop at
//! the edge: the learner and the actors convert them to their own types on arrival.

#![allow(missing_debug_implementations, clippy::all)]

pub mod v1 {
    tonic::include_proto!("awet.v1");
}

/// The encoded file descriptor set, for gRPC server reflection.
pub const FILE_DESCRIPTOR_SET: &[u8] = tonic::include_file_descriptor_set!("awet_descriptor");

pub mod shm;

/// The status reply as the JSON object `awet status --json` prints.
pub fn status_json(s: &v1::StatusReply) -> String {
    let actors: Vec<serde_json::Value> = s
        .actors
        .iter()
        .map(|a| {
            serde_json::json!({
                "id": a.id, "transport": a.transport, "kept": a.kept, "discarded": a.discarded,
                "rejected": a.rejected, "late": a.late, "lag": a.lag, "last_seen_seconds": a.last_seen_seconds,
                "stopped": a.stopped,
            })
        })
        .collect();
    let v = serde_json::json!({
        "phase": s.phase, "task": s.task,
        "episodes_kept": s.episodes_kept, "episodes_discarded": s.episodes_discarded,
        "steps_kept": s.steps_kept, "steps_discarded": s.steps_discarded,
        "episode_budget": s.episode_budget,
        "updates": s.updates, "updates_per_second": s.updates_per_second,
        "policy_version": s.policy_version, "max_lag": s.max_lag,
        "last_eval_success": (s.last_eval_success >= 0.0).then_some(s.last_eval_success),
        "last_eval_episodes": s.last_eval_episodes,
        "a_a": s.a_a, "q_agent": s.q_agent, "q_expert": s.q_expert,
        "agent_buffer": s.agent_buffer, "expert_buffer": s.expert_buffer,
        "rejected": s.rejected, "wall_seconds": s.wall_seconds,
        "actors": actors,
    });
    serde_json::to_string(&v).unwrap_or_default()
}

