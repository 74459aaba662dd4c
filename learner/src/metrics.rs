//! The learner's Prometheus endpoint (`learner --metrics ADDR`): what the run is doing, in the
//! text exposition format, for Prometheus or any scraper.
//!
//! The values are the ones the gRPC status query gives (the service's one owner of state
//! publishes them; the single-process trainer records them after each episode), recorded into
//! a `metrics` recorder of this learner's own (not the process-wide one) and served by
//! `metrics-exporter-prometheus`'s HTTP listener, which answers a GET on any path. Metrics
//! (all prefixed `awet_`):
//!
//! | name | kind | labels |
//! |---|---|---|
//! | `phase` | gauge, 1 for the current phase, 0 for the others | `phase` |
//! | `updates_total`, `updates_per_second` | counter, gauge | |
//! | `episodes_total` | counter | `outcome` = kept, discarded |
//! | `rollouts_total` | counter, per actor (service) | `actor`, `outcome` = kept, discarded, rejected, late |
//! | `rejected_messages_total`, `replayed_total`, `replay_mismatches_total` | counter | |
//! | `policy_version`, `max_policy_lag`, `actor_policy_lag` | gauge | `actor` on the last |
//! | `agent_buffer_transitions`, `expert_buffer_transitions` | gauge (D_A, D_E) | |
//! | `critic_loss`, `actor_loss` | gauge, the last update's | `critic` = 1, 2 on the first |
//! | `q_mean` | gauge, the last update's mean Q | `batch` = agent, expert |
//! | `advantage_weight` | gauge, A_A of the last update | |
//! | `eval_success_rate`, `eval_episodes_kept` | gauge, the newest evaluation | |
//! | `checkpoint_age_seconds` | gauge, since the newest checkpoint | |
//! | `wall_seconds` | gauge | |

use std::net::SocketAddr;
use std::sync::Mutex;

use awet_common::protocol::Status;
use metrics::{counter, describe_counter, describe_gauge, gauge, with_local_recorder};
use metrics_exporter_prometheus::{PrometheusBuilder, PrometheusHandle, PrometheusRecorder};

use crate::agent::UpdateMetrics;
use crate::error::TrainError;

/// The phases the learner goes through (`Phase::name`).
const PHASES: [&str; 5] = ["pretrain-critic", "pretrain-actor", "online", "done", "stopped"];

/// One actor's counters.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ActorSample {
    pub id: u32,
    pub kept: u64,
    pub discarded: u64,
    pub rejected: u64,
    pub late: u64,
    pub lag: u64,
}

/// What one recording sets.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Sample {
    pub phase: String,
    pub updates: u64,
    pub updates_per_second: f64,
    pub episodes_kept: u64,
    pub episodes_discarded: u64,
    pub rejected: u64,
    pub replayed: u64,
    pub replay_mismatches: u64,
    pub policy_version: u64,
    pub max_lag: u64,
    pub agent_buffer: u64,
    pub expert_buffer: u64,
    pub last: UpdateMetrics,
    pub eval: Option<(f64, u64)>,
    pub checkpoint_age_seconds: Option<f64>,
    pub wall_seconds: f64,
    pub actors: Vec<ActorSample>,
}

impl Sample {
    /// The service's status, the last update's metrics and the checkpoint's age.
    pub fn from_status(s: &Status, last: &UpdateMetrics, checkpoint_age_seconds: Option<f64>) -> Sample {
        Sample {
            phase: s.phase.clone(),
            updates: s.updates,
            updates_per_second: s.updates_per_second,
            episodes_kept: s.episodes_kept,
            episodes_discarded: s.episodes_discarded,
            rejected: s.rejected,
            replayed: s.replayed,
            replay_mismatches: s.replay_mismatches,
            policy_version: s.policy_version,
            max_lag: s.max_lag,
            agent_buffer: s.agent_buffer,
            expert_buffer: s.expert_buffer,
            last: *last,
            eval: s.last_eval_success.map(|r| (r, s.last_eval_episodes)),
            checkpoint_age_seconds,
            wall_seconds: s.wall_seconds,
            actors: s
                .actors
                .iter()
                .map(|a| ActorSample { id: a.id, kept: a.kept, discarded: a.discarded, rejected: a.rejected, late: a.late, lag: a.lag })
                .collect(),
        }
    }
}

/// A served recorder.
pub struct Exporter {
    recorder: PrometheusRecorder,
    handle: PrometheusHandle,
    pub addr: SocketAddr,
    /// The phase recorded last (its gauge goes to 0 when another starts).
    phase: Mutex<String>,
}

impl std::fmt::Debug for Exporter {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Exporter").field("addr", &self.addr).finish_non_exhaustive()
    }
}

impl Exporter {
    /// Serves the endpoint on `addr` (port 0: a free one, see [`Exporter::addr`]) from
    /// `runtime`.
    pub fn serve(addr: SocketAddr, runtime: &tokio::runtime::Handle) -> Result<Exporter, TrainError> {
        let fail = |e: String| TrainError::Listen(format!("--metrics {addr}"), e);
        let addr = match addr.port() {
            0 => std::net::TcpListener::bind(addr).and_then(|l| l.local_addr()).map_err(|e| fail(e.to_string()))?,
            _ => addr,
        };
        let _guard = runtime.enter();
        let (recorder, serve) = PrometheusBuilder::new().with_http_listener(addr).build().map_err(|e| fail(e.to_string()))?;
        runtime.spawn(async move {
            if let Err(e) = serve.await {
                tracing::warn!("the metrics endpoint stopped: {e:?}");
            }
        });
        let handle = recorder.handle();
        let exporter = Exporter { recorder, handle, addr, phase: Mutex::new(String::new()) };
        exporter.describe();
        Ok(exporter)
    }

    /// The exposition text as a scrape would get it now.
    pub fn render(&self) -> String {
        self.handle.render()
    }

    fn describe(&self) {
        with_local_recorder(&self.recorder, || {
            describe_gauge!("awet_phase", "1 for the learner's current phase, 0 for the others");
            describe_counter!("awet_updates_total", "gradient updates made (offline and online)");
            describe_gauge!("awet_updates_per_second", "updates per second over the last seconds (service)");
            describe_counter!("awet_episodes_total", "episodes stored in D_A (kept) or dropped by early termination (discarded)");
            describe_counter!("awet_rollouts_total", "rollouts per actor: kept, discarded, rejected at the edge, late");
            describe_counter!("awet_rejected_messages_total", "messages the edge refused");
            describe_counter!("awet_replayed_total", "rollouts replayed to verify them");
            describe_counter!("awet_replay_mismatches_total", "replayed rollouts that differed from what was sent");
            describe_gauge!("awet_policy_version", "the newest policy version published");
            describe_gauge!("awet_max_policy_lag", "the largest lag (versions) of a stored rollout's policy");
            describe_gauge!("awet_actor_policy_lag", "the lag (versions) of an actor's last stored rollout");
            describe_gauge!("awet_agent_buffer_transitions", "transitions in D_A");
            describe_gauge!("awet_expert_buffer_transitions", "transitions in D_E");
            describe_gauge!("awet_critic_loss", "the last update's loss of each critic");
            describe_gauge!("awet_actor_loss", "the last actor update's loss");
            describe_gauge!("awet_q_mean", "the last update's mean Q of the agent batch B_A and the expert batch B_E");
            describe_gauge!("awet_advantage_weight", "A_A, the agent advantage weight of the last update");
            describe_gauge!("awet_eval_success_rate", "the newest evaluation's success rate (spec section 7)");
            describe_gauge!("awet_eval_episodes_kept", "kept episodes at the newest evaluation");
            describe_gauge!("awet_checkpoint_age_seconds", "seconds since the newest checkpoint");
            describe_gauge!("awet_wall_seconds", "seconds since the run started");
        });
    }

    /// Sets every metric from `s`.
    pub fn record(&self, s: &Sample) {
        with_local_recorder(&self.recorder, || {
            let mut phase = self.phase.lock().unwrap_or_else(|p| p.into_inner());
            if *phase != s.phase {
                for p in PHASES.iter().copied().chain(std::iter::once(s.phase.as_str())) {
                    gauge!("awet_phase", "phase" => p.to_owned()).set(if p == s.phase { 1.0 } else { 0.0 });
                }
                *phase = s.phase.clone();
            }
            counter!("awet_updates_total").absolute(s.updates);
            gauge!("awet_updates_per_second").set(s.updates_per_second);
            counter!("awet_episodes_total", "outcome" => "kept").absolute(s.episodes_kept);
            counter!("awet_episodes_total", "outcome" => "discarded").absolute(s.episodes_discarded);
            counter!("awet_rejected_messages_total").absolute(s.rejected);
            counter!("awet_replayed_total").absolute(s.replayed);
            counter!("awet_replay_mismatches_total").absolute(s.replay_mismatches);
            gauge!("awet_policy_version").set(s.policy_version as f64);
            gauge!("awet_max_policy_lag").set(s.max_lag as f64);
            gauge!("awet_agent_buffer_transitions").set(s.agent_buffer as f64);
            gauge!("awet_expert_buffer_transitions").set(s.expert_buffer as f64);
            for (i, l) in s.last.critic_loss.iter().enumerate() {
                gauge!("awet_critic_loss", "critic" => (i + 1).to_string()).set(*l);
            }
            if let Some(l) = s.last.actor_loss {
                gauge!("awet_actor_loss").set(l);
            }
            gauge!("awet_q_mean", "batch" => "agent").set(s.last.q_agent);
            gauge!("awet_q_mean", "batch" => "expert").set(s.last.q_expert);
            gauge!("awet_advantage_weight").set(s.last.a_a);
            if let Some((rate, kept)) = s.eval {
                gauge!("awet_eval_success_rate").set(rate);
                gauge!("awet_eval_episodes_kept").set(kept as f64);
            }
            if let Some(age) = s.checkpoint_age_seconds {
                gauge!("awet_checkpoint_age_seconds").set(age);
            }
            gauge!("awet_wall_seconds").set(s.wall_seconds);
            for a in &s.actors {
                let id = a.id.to_string();
                for (outcome, v) in [("kept", a.kept), ("discarded", a.discarded), ("rejected", a.rejected), ("late", a.late)] {
                    counter!("awet_rollouts_total", "actor" => id.clone(), "outcome" => outcome).absolute(v);
                }
                gauge!("awet_actor_policy_lag", "actor" => id).set(a.lag as f64);
            }
        });
    }
}

/// An endpoint with a runtime of its own, for the single-process trainer (which has none), and
/// what it needs to fill a [`Sample`] between episodes.
#[derive(Debug)]
pub struct Served {
    pub exporter: Exporter,
    _runtime: tokio::runtime::Runtime,
    /// Updates and wall seconds at the previous recording (for the update rate).
    previous: (u64, f64),
    pub eval: Option<(f64, u64)>,
    pub checkpoint_at: Option<std::time::Instant>,
}

impl Served {
    /// Serves `addr` from a one-thread runtime of its own.
    pub fn start(addr: SocketAddr) -> Result<Served, TrainError> {
        let runtime = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(1)
            .thread_name("metrics")
            .enable_all()
            .build()
            .map_err(|e| TrainError::Listen(format!("--metrics {addr}"), e.to_string()))?;
        let exporter = Exporter::serve(addr, runtime.handle())?;
        tracing::info!("metrics (Prometheus) on http://{}/metrics", exporter.addr);
        Ok(Served { exporter, _runtime: runtime, previous: (0, 0.0), eval: None, checkpoint_at: None })
    }

    /// Records `s`, with the update rate since the previous recording, the newest evaluation
    /// and the checkpoint's age filled in.
    pub fn record(&mut self, mut s: Sample) {
        let (updates, wall) = self.previous;
        if s.wall_seconds > wall && s.updates >= updates {
            s.updates_per_second = (s.updates - updates) as f64 / (s.wall_seconds - wall);
        }
        self.previous = (s.updates, s.wall_seconds);
        s.eval = s.eval.or(self.eval);
        s.checkpoint_age_seconds = self.checkpoint_at.map(|t| t.elapsed().as_secs_f64());
        self.exporter.record(&s);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A recorded sample renders as Prometheus text with its values, labels and help lines;
    /// the previous phase's gauge drops to 0.
    #[test]
    fn a_sample_renders_as_exposition_text() {
        let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(1).enable_all().build().expect("runtime");
        let e = Exporter::serve("127.0.0.1:0".parse().expect("addr"), rt.handle()).expect("serve");
        assert_ne!(e.addr.port(), 0);
        let mut s = Sample { phase: "pretrain-critic".into(), updates: 7, ..Sample::default() };
        e.record(&s);
        s.phase = "online".into();
        s.updates = 12;
        s.actors = vec![ActorSample { id: 3, kept: 5, rejected: 2, lag: 1, ..ActorSample::default() }];
        s.eval = Some((0.75, 40));
        e.record(&s);
        let text = e.render();
        for line in [
            "awet_updates_total 12",
            "awet_phase{phase=\"online\"} 1",
            "awet_phase{phase=\"pretrain-critic\"} 0",
            "awet_rollouts_total{actor=\"3\",outcome=\"rejected\"} 2",
            "awet_eval_success_rate 0.75",
            "# HELP awet_episodes_total",
        ] {
            assert!(text.lines().any(|l| l.starts_with(line)), "no '{line}' in:\n{text}");
        }
    }
}
