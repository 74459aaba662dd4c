//! What both learners report: `report.json`'s summary of a run, and the per-episode means of
//! the update metrics in `metrics.jsonl`.

use awet_common::eval::EvalReport;
use serde::Serialize;

use crate::agent::UpdateMetrics;
use crate::config::Config;

/// Whether a run ended with its budget spent or was stopped on request (a stopped run's
/// evaluation fields are zero: it had no final evaluation; `--resume` continues it).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Status {
    Done,
    Interrupted,
}

/// The run's summary, written as `report.json`.
#[derive(Debug, Clone, Serialize)]
pub struct Report {
    pub status: Status,
    pub task: String,
    pub preset: String,
    pub awet: bool,
    pub seed: u64,
    /// Final §7 evaluation.
    pub success_rate: f64,
    pub mean_return: f64,
    pub mean_final_distance: f64,
    pub eval_episodes: usize,
    /// Kept episodes (the budget), discarded ones, and failed ones (simulator errors).
    pub episodes: usize,
    pub discarded: usize,
    pub failed: usize,
    pub updates: u64,
    pub s_th: Option<f64>,
    pub offline_seconds: f64,
    pub wall_seconds: f64,
    /// Kept episodes at the first evaluation that reached the final success rate's level of
    /// 95% (None if none did).
    pub first_episode_at_95: Option<usize>,
    /// The best of the run's evaluations (the one after the offline stage, the periodic ones
    /// and the final one) and the kept episodes it came at, the first on ties; the final
    /// evaluation stays the run's result.
    pub best_success_rate: Option<f64>,
    pub best_at_episode: Option<usize>,
    /// A service run resumed from a checkpoint: episode indices its actors ran after that
    /// checkpoint whose data the resumed learner does not have.
    #[serde(skip_serializing_if = "is_zero_u64")]
    pub lost_after_checkpoint: u64,
    /// The commit the learner was built from ([`crate::BUILD_COMMIT`]).
    pub commit: &'static str,
    /// Where the single-process trainer's time went (`awet bench train` reads it).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub timing: Option<Timing>,
}

/// Seconds per phase of a single-process run, and what they did, for the process that
/// finished the run (a resumed run counts from its resumption).
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct Timing {
    /// The offline stage (demonstrations, D_E, pre-training).
    pub offline_s: f64,
    /// Rollouts: environment steps and the policy's actions, without the ET check.
    pub rollout_s: f64,
    /// The half-episode DTW checks.
    pub dtw_s: f64,
    /// Sampling the batches and the updates.
    pub update_s: f64,
    /// The §7 evaluations (after the offline stage, periodic and final).
    pub eval_s: f64,
    /// Taking checkpoints (their writing runs on its own thread).
    pub checkpoint_s: f64,
    /// Environment steps of the rollouts (discarded episodes included) and updates done.
    pub env_steps: u64,
    pub updates: u64,
}

impl Report {
    /// The run's identity and final evaluation; counts and times start at zero.
    pub fn from_eval(cfg: &Config, fin: &EvalReport) -> Self {
        Report {
            status: Status::Done,
            task: cfg.task.to_string(),
            preset: format!("{:?}", cfg.preset).to_lowercase(),
            awet: cfg.awet.enabled,
            seed: cfg.seed,
            success_rate: fin.success_rate,
            mean_return: fin.mean_return,
            mean_final_distance: fin.mean_final_distance,
            eval_episodes: fin.episodes,
            episodes: 0,
            discarded: 0,
            failed: 0,
            updates: 0,
            s_th: None,
            offline_seconds: 0.0,
            wall_seconds: 0.0,
            first_episode_at_95: None,
            best_success_rate: None,
            best_at_episode: None,
            lost_after_checkpoint: 0,
            commit: crate::BUILD_COMMIT,
            timing: None,
        }
    }
}

/// Means of one episode's update metrics.
#[derive(Debug, Clone, Default, serde::Serialize, serde::Deserialize)]
pub(crate) struct Summary {
    n: usize,
    n_actor: usize,
    a_a: f64,
    out_of_range: usize,
    critic: [f64; 2],
    actor: f64,
    q_agent: f64,
    q_expert: f64,
    alpha: Option<f64>,
    skipped: usize,
}

/// The means a [`Summary`] gives (`None` for an episode without updates).
#[derive(Debug, Default, Serialize)]
pub(crate) struct Means {
    pub a_a: Option<f64>,
    pub a_a_out_of_range: usize,
    pub critic_loss: Option<[f64; 2]>,
    pub actor_loss: Option<f64>,
    pub q_agent: Option<f64>,
    pub q_expert: Option<f64>,
    /// SAC's entropy temperature after the episode's last update.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub alpha: Option<f64>,
    /// Updates skipped for a non-finite loss (left out of the means above).
    #[serde(skip_serializing_if = "is_zero")]
    pub skipped_updates: usize,
}

fn is_zero(n: &usize) -> bool {
    *n == 0
}

impl Summary {
    pub(crate) fn add(&mut self, m: &UpdateMetrics) {
        if m.skipped {
            self.skipped += 1;
            return;
        }
        self.n += 1;
        self.a_a += m.a_a;
        self.out_of_range += m.a_a_out_of_range as usize;
        self.critic[0] += m.critic_loss[0];
        self.critic[1] += m.critic_loss[1];
        self.q_agent += m.q_agent;
        self.q_expert += m.q_expert;
        if let Some(a) = m.actor_loss {
            self.n_actor += 1;
            self.actor += a;
        }
        self.alpha = m.alpha.or(self.alpha);
    }

    pub(crate) fn means(&self) -> Means {
        if self.n == 0 {
            return Means { skipped_updates: self.skipped, ..Means::default() };
        }
        let n = self.n as f64;
        Means {
            a_a: Some(self.a_a / n),
            a_a_out_of_range: self.out_of_range,
            critic_loss: Some([self.critic[0] / n, self.critic[1] / n]),
            actor_loss: (self.n_actor > 0).then(|| self.actor / self.n_actor as f64),
            q_agent: Some(self.q_agent / n),
            q_expert: Some(self.q_expert / n),
            alpha: self.alpha,
            skipped_updates: self.skipped,
        }
    }
}

fn is_zero_u64(n: &u64) -> bool {
    *n == 0
}
