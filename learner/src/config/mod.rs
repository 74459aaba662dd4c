//! The learner's configuration: a TOML file (every field required and documented in
//! `deploy/configs/*.toml`), `--set key=value` overrides on dotted paths, and one validation
//! pass that names the offending field. Past [`Config::load`] the rest of the program trusts it.

use std::net::SocketAddr;
use std::path::{Path, PathBuf};

use awet_common::dtw::ThresholdVariant;
use awet_common::tasks::TaskName;
use serde::{Deserialize, Serialize};

mod forms;
use forms::{dtw_band, learner_mode, listen};

/// The base algorithm AWET wraps.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Algo {
    /// Twin critics, target policy smoothing, delayed actor updates.
    Td3,
    /// One critic, no target smoothing, the actor updated every step (`policy_delay`,
    /// `target_noise` and `target_noise_clip` are not used).
    Ddpg,
    /// Soft actor-critic: a tanh-Gaussian policy that explores by sampling itself, twin
    /// critics with the entropy bonus in the target, the temperature tuned toward an entropy of
    /// −|A|; the actor and the targets updated every step (`policy_delay`, `target_noise`,
    /// `target_noise_clip` and `exploration_sigma` are not used).
    Sac,
}

/// Which form of the losses: the paper's equations or the reference code's (spec §4).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Preset {
    Paper,
    Reference,
}

/// The agent-advantage weighting of the critic loss (spec §3, Table III).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Advantage {
    /// Eq. 7: `A_A = mean Q(B_A) / (mean Q(B_A) + mean Q(B_E))`.
    Eq7,
    /// AA off: the two critic losses weighted equally.
    None,
    /// `L_BA / (L_BA + L_BE)`.
    LossRatio,
    /// `e^{Q_A} / (e^{Q_A} + e^{Q_E})`.
    Softmax,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Config {
    pub task: TaskName,
    pub seed: u64,
    pub algo: Algo,
    pub preset: Preset,
    pub demos: DemosConfig,
    pub network: NetworkConfig,
    pub offline: OfflineConfig,
    pub online: OnlineConfig,
    pub awet: AwetConfig,
    pub rlfd: RlfdConfig,
    pub eval: EvalConfig,
    pub actors: ActorsConfig,
    pub service: ServiceConfig,
    /// Optional in the file; left out of the printed config (and so of every run's hash) while
    /// it holds the defaults.
    #[serde(default, skip_serializing_if = "CheckpointConfig::is_default")]
    pub checkpoint: CheckpointConfig,
    /// Optional in the file, like `checkpoint`.
    #[serde(default, skip_serializing_if = "TrustConfig::is_default")]
    pub trust: TrustConfig,
}

/// What the service accepts from actors beyond the run's shape (`actors.local = 0`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TrustConfig {
    /// Observations must lie within D_E's range per dimension widened by this many times that
    /// range (at least 1 in the observation's units) on each side.
    pub obs_margin: f64,
    /// A rollout's episode index may run at most this far past the actor's next one (the
    /// learner's count of what it stored and heard discarded).
    pub episode_window: u64,
    /// Seconds after an actor's last message when its session lapses and another caller may
    /// register its id (before that, only a caller holding the session key may).
    pub session_timeout_s: f64,
    /// The share of an actor's rollouts the learner replays (re-simulates from the episode's
    /// seeds and the policy version it claims) before storing them, for actors that connect
    /// from another host; a rollout whose replay differs is rejected.
    pub verify_fraction: f64,
    /// The same share for actors on this host (loopback gRPC, shared memory).
    pub verify_fraction_loopback: f64,
    /// A replayed value matches when it is within this much of the rollout's, relative to
    /// max(1, |value|) (the float32 the rollout carries; 0: bit for bit).
    pub verify_tolerance: f64,
    /// Mismatches after which an actor's session is revoked and its id refused for the run.
    pub verify_strikes: u64,
    /// At most this many policy versions are kept for replay. The learner keeps those a live
    /// actor may still claim (from the oldest version of any live actor's last stored rollout);
    /// past this cap the oldest go, and a rollout to replay with a version no longer kept is
    /// refused (not counted as a mismatch).
    pub verify_history: usize,
}

impl Default for TrustConfig {
    fn default() -> Self {
        TrustConfig {
            obs_margin: 100.0,
            episode_window: 256,
            session_timeout_s: 30.0,
            verify_fraction: 0.05,
            verify_fraction_loopback: 0.0,
            verify_tolerance: 1e-5,
            verify_strikes: 3,
            verify_history: 256,
        }
    }
}

impl TrustConfig {
    fn is_default(&self) -> bool {
        *self == TrustConfig::default()
    }
}

/// How often the learner writes a checkpoint (`checkpoints/` in the run directory).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CheckpointConfig {
    /// Kept episodes between checkpoints (one is also written at the end of the offline stage
    /// and on a requested stop).
    pub every: usize,
}

impl Default for CheckpointConfig {
    fn default() -> Self {
        CheckpointConfig { every: 50 }
    }
}

impl CheckpointConfig {
    fn is_default(&self) -> bool {
        *self == CheckpointConfig::default()
    }
}

/// The fields a resumed run may change from its checkpoint's config: none of them changes what
/// the run computes up to the checkpoint.
pub const RESUME_SAFE_FIELDS: [&str; 5] = ["online.episodes", "eval.every", "eval.episodes", "service.listen", "checkpoint.every"];

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DemosConfig {
    pub path: PathBuf,
    pub count: usize,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct NetworkConfig {
    pub hidden: Vec<usize>,
    pub lr: f64,
    pub obs_norm: ObsNorm,
    /// How the online update computes (optional; `dense`).
    #[serde(default, skip_serializing_if = "UpdatePath::is_dense")]
    pub update: UpdatePath,
}

/// The arithmetic of the online update (`network.update`). Both give the same losses and
/// gradients to float rounding (the agent's tests compare them); `dense` is faster.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum UpdatePath {
    /// The hand-written forward and backward of `learner/src/dense.rs` where it covers the
    /// update (TD3 and DDPG, plain or with AWET, without an RLfD baseline); burn otherwise.
    #[default]
    Dense,
    /// burn's autodiff for every update.
    Burn,
}

impl UpdatePath {
    fn is_dense(&self) -> bool {
        *self == UpdatePath::Dense
    }
}

/// The networks' input scaling.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ObsNorm {
    /// Raw observations.
    None,
    /// `(s − mean) / std` per observation dimension, with the mean and standard deviation of
    /// the demonstrations' observations (fixed before the offline stage; raw where there are no
    /// demonstrations). Folded into the first layer of every exported policy.
    Demos,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OfflineConfig {
    pub critic_steps: usize,
    pub actor_steps: usize,
    pub batch_size: usize,
    pub lambda1: f64,
    pub lambda2: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OnlineConfig {
    pub episodes: usize,
    pub episode_steps: usize,
    pub buffer_size: usize,
    pub batch_size: usize,
    pub gamma: f64,
    pub tau: f64,
    pub policy_delay: usize,
    pub target_noise: f64,
    pub target_noise_clip: f64,
    pub exploration_sigma: f64,
    pub updates_per_step: f64,
    /// SAC's initial entropy temperature α (tuned from there).
    pub sac_alpha: f64,
    pub time_limit: TimeLimit,
    /// What follows an expert episode's last step in its returns Q_E (optional; `eq1`).
    #[serde(default, skip_serializing_if = "QeTail::is_eq1")]
    pub q_e_tail: QeTail,
}

impl OnlineConfig {
    /// Training episodes rolled out before a run gives up (kept, discarded by ET or failed): 20
    /// per budgeted episode, so a policy that ET discards every time (the paper's loop adds no
    /// updates after a discarded episode) ends the run instead of spinning.
    pub fn max_attempts(&self) -> usize {
        20 * self.episodes
    }
}

/// How D_A stores the step at which an episode reaches its time limit T (no task has a true
/// terminal state; the observation does not hold the time).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TimeLimit {
    /// `d = 0`: TD targets bootstrap through the time limit (the infinite-horizon value).
    Bootstrap,
    /// `d = 1` on the last step: TD targets end at T, as eq. 1 ends the experts' returns Q_E,
    /// and as the authors' code (Stable-Baselines3 1.0, which stores the time limit's `done`)
    /// trains.
    Terminal,
}

/// The return after an expert episode's last step, where eq. 1 stops.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum QeTail {
    /// Nothing: `Q_E = r` at the last step (eq. 1), a return truncated at T.
    #[default]
    Eq1,
    /// The last reward held forever, `r_T / (1 − γ)` (the expert stays where it ended): the
    /// infinite-horizon return that `time_limit = "bootstrap"` trains D_A's critics toward.
    Hold,
}

impl QeTail {
    fn is_eq1(&self) -> bool {
        *self == QeTail::Eq1
    }

    /// The return after the last step of an episode with these rewards.
    pub fn after(self, rewards: &[f64], gamma: f64) -> f64 {
        match (self, rewards.last()) {
            (QeTail::Hold, Some(&r)) => r / (1.0 - gamma),
            _ => 0.0,
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AwetConfig {
    pub enabled: bool,
    pub c_clip: f64,
    pub clip: bool,
    pub c_e: f64,
    pub c_l: f64,
    pub advantage: Advantage,
    pub early_termination: bool,
    pub s_th: ThresholdVariant,
    /// The Sakoe–Chiba radius of the DTW in steps (`None`: unconstrained; `-1` in the file).
    #[serde(with = "dtw_band")]
    pub dtw_band: Option<usize>,
    /// The scale of the critic's terms in the paper preset's actor losses (optional; `none`).
    #[serde(default, skip_serializing_if = "QNorm::is_none")]
    pub q_norm: QNorm,
}

/// What the critic's terms of the paper preset's actor losses (eq. 5 and 14) are divided by.
/// Q is in units of return and behaviour cloning in squared action units, so the weight C_l
/// gives behaviour cloning depends on the task's reward scale.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum QNorm {
    /// Nothing: the equations as written.
    #[default]
    None,
    /// The batch's mean |Q| (no gradient through it), as TD3+BC (Fujimoto & Gu 2021) scales
    /// its Q term: eq. 14 on B_A and B_E, from the critic that A_A reads; eq. 5 on its B_E.
    MeanAbs,
}

impl QNorm {
    fn is_none(&self) -> bool {
        *self == QNorm::None
    }

    /// The factor of the critic's terms for a batch whose mean |Q| is `mean_abs_q`.
    pub fn factor(self, mean_abs_q: f64) -> f64 {
        match self {
            QNorm::None => 1.0,
            // Guarded against a batch whose Qs are all 0 (a reward-free start).
            QNorm::MeanAbs => 1.0 / mean_abs_q.max(1e-6),
        }
    }
}

/// The RLfD baselines of the paper's Table I that are loss changes of the same bases (used with
/// AWET off).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Rlfd {
    /// The base algorithm alone.
    None,
    /// DDPGfD (Večerík et al. 2017, "Leveraging Demonstrations for Deep Reinforcement Learning
    /// on Robotics Problems with Sparse Rewards"): the demonstrations stay in the replay buffer,
    /// and the actor loss gains a behaviour-cloning term on the demonstration rows
    /// (as in Nair et al. 2018).
    Ddpgfd,
    /// AWAC (Nair et al. 2020, "AWAC: Accelerating Online Reinforcement Learning with Offline
    /// Datasets"): the demonstrations in the replay buffer, offline pre-training on them with
    /// the same losses, and an advantage-weighted actor.
    Awac,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RlfdConfig {
    pub method: Rlfd,
    /// DDPGfD: the weight λ_BC of the behaviour-cloning term.
    pub bc_weight: f64,
    /// AWAC: the temperature λ of the advantage weights `exp(A / λ)`.
    pub awac_lambda: f64,
    /// AWAC: how the weights are formed from `A / λ` (optional; `softmax`).
    #[serde(default, skip_serializing_if = "AwacWeights::is_softmax")]
    pub awac_weights: AwacWeights,
    /// AWAC: the policy's form and the likelihood its actor loss takes (optional;
    /// `tanh_gaussian`).
    #[serde(default, skip_serializing_if = "AwacPolicy::is_tanh_gaussian")]
    pub awac_policy: AwacPolicy,
    /// DDPGfD: n of Večerík et al.'s n-step return loss, added to the 1-step loss with weight
    /// [`RlfdConfig::n_step_weight`] (optional; 1: the 1-step loss alone).
    #[serde(default = "one_step", skip_serializing_if = "is_one_step")]
    pub n_step: usize,
    /// DDPGfD: λ1, the weight of the n-step loss (optional; 1).
    #[serde(default = "unit_weight", skip_serializing_if = "is_unit_weight")]
    pub n_step_weight: f64,
    /// DDPGfD: prioritised replay over D_E ∪ D_A ([`crate::per`]) in place of uniform draws
    /// (optional; false).
    #[serde(default, skip_serializing_if = "is_false")]
    pub prioritized: bool,
    /// DDPGfD's prioritised replay's constants (optional table).
    #[serde(default, skip_serializing_if = "PerConfig::is_default")]
    pub per: PerConfig,
}

fn is_false(b: &bool) -> bool {
    !*b
}

/// `[rlfd.per]`: the constants of prioritised replay. The defaults are those of a public
/// DDPGfD implementation (medipixel's `rl_algorithms`, its LunarLander config); Večerík et al.
/// 2017 do not list theirs.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PerConfig {
    /// α: priorities enter the draw as `p^α` (0: uniform).
    pub alpha: f64,
    /// β: the importance-sampling weights' exponent (1: full correction).
    pub beta: f64,
    /// ε: added to every priority.
    pub eps: f64,
    /// ε_D: added to the demonstrations' priorities.
    pub eps_demo: f64,
}

impl Default for PerConfig {
    fn default() -> Self {
        PerConfig { alpha: 0.3, beta: 1.0, eps: 1e-6, eps_demo: 1.0 }
    }
}

impl PerConfig {
    fn is_default(&self) -> bool {
        *self == PerConfig::default()
    }
}

fn one_step() -> usize {
    1
}

fn is_one_step(n: &usize) -> bool {
    *n == 1
}

fn unit_weight() -> f64 {
    1.0
}

fn is_unit_weight(w: &f64) -> bool {
    *w == 1.0
}

/// AWAC's advantage weights from `A / λ` over a batch of `B` rows.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum AwacWeights {
    /// `B · softmax_B(A / λ)`: normalized over the batch, as the authors' code (rlkit) does.
    #[default]
    Softmax,
    /// `min(exp(A / λ), 100)`: unnormalized and clipped, as CORL's AWAC (`exp_adv_max = 100`).
    ExpClip,
}

impl AwacWeights {
    fn is_softmax(&self) -> bool {
        *self == AwacWeights::Softmax
    }
}

/// AWAC's stochastic policy (`algo = "sac"`'s network, its last layer `[m, ℓ]`).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum AwacPolicy {
    /// SAC's tanh-squashed Gaussian, `a = tanh(m + σ ε)`, log σ = ℓ in [−20, 2]; the
    /// likelihood of a stored action through `atanh` of it.
    #[default]
    TanhGaussian,
    /// The Gaussian of AWAC's reference implementations (rlkit's `GaussianPolicy`, d3rlpy's
    /// non-squashed normal policy): mean `tanh(m)`, log σ = −6 + 6 · sigmoid(ℓ); the likelihood
    /// of the stored action itself; exploration `clip(mean + σ ε, −1, 1)`. σ depends on the
    /// state here (rlkit's `std_architecture = "shared"`).
    Gaussian,
    /// [`AwacPolicy::Gaussian`] with one σ per action dimension, whatever the state, as the
    /// references learn it (CORL's `_log_std` parameter, d3rlpy's `use_std_parameter = True`,
    /// rlkit's AWAC examples' `std_architecture = "values"`): ℓ is the last layer's bias alone,
    /// the weights into ℓ held at zero, so actors and exported policies read the same network.
    GaussianStdParameter,
}

impl AwacPolicy {
    fn is_tanh_gaussian(&self) -> bool {
        *self == AwacPolicy::TanhGaussian
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EvalConfig {
    pub every: usize,
    pub episodes: usize,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ActorsConfig {
    /// `1` in the file: the environment in process; `0`: serve actor processes.
    #[serde(with = "learner_mode")]
    pub local: LearnerMode,
}

/// How the learner runs (`actors.local`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LearnerMode {
    /// `actors.local = 1`: the single-process trainer, the environment in process.
    InProcess,
    /// `actors.local = 0`: the service that actor processes join.
    Service,
}

/// The distributed service (`actors.local = 0`): where it listens, how it paces the actors, and
/// the shared-memory transport's limits.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ServiceConfig {
    #[serde(with = "listen")]
    pub listen: SocketAddr,
    pub weights_every: usize,
    pub max_ahead_steps: usize,
    pub lockstep: bool,
    pub shm: bool,
    pub shm_max_actors: usize,
    pub shm_buffer: usize,
    pub max_message_mib: usize,
    /// Seconds without a message from any actor (registration open) before the learner warns
    /// in its log; optional in the file, not printed at its default.
    #[serde(default = "default_idle_warn_s", skip_serializing_if = "is_default_idle_warn_s")]
    pub idle_warn_s: u64,
    /// The bearer token every call must carry (`learner --token-file` or `AWET_TOKEN`); never
    /// read from or written to a config file.
    #[serde(skip)]
    pub token: Secret,
    /// The learner's certificate and key, and the client CA for mTLS (`learner --tls-cert
    /// --tls-key [--tls-client-ca]`); none: plain HTTP/2. Not part of the run's config.
    #[serde(skip)]
    pub tls: Option<awet_proto::tls::ServerFiles>,
    /// Where the Prometheus endpoint listens (`learner --metrics ADDR`), in either mode; none:
    /// not served. Not part of the run's config.
    #[serde(skip)]
    pub metrics: Option<SocketAddr>,
}

fn default_idle_warn_s() -> u64 {
    60
}

fn is_default_idle_warn_s(s: &u64) -> bool {
    *s == default_idle_warn_s()
}

/// A secret given at start; its `Debug` shows only whether it is set.
#[derive(Clone, PartialEq, Eq, Default)]
pub struct Secret(pub Option<String>);

impl std::fmt::Debug for Secret {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(if self.0.is_some() { "Secret(set)" } else { "Secret(none)" })
    }
}

/// A config that cannot be used, with the file and the field named.
#[derive(Debug, thiserror::Error)]
#[error("config {}: {problem}", path.display())]
pub struct ConfigError {
    pub path: PathBuf,
    pub problem: String,
}

impl Config {
    /// Reads `path`, applies the `key=value` overrides (dotted paths into the file's tables; an
    /// unknown key is an error), parses and validates.
    pub fn load(path: &Path, overrides: &[String]) -> Result<Self, ConfigError> {
        let err = |problem: String| ConfigError { path: path.to_owned(), problem };
        let text = std::fs::read_to_string(path).map_err(|e| err(format!("cannot read: {e}")))?;
        let mut value: toml::Table = text.parse().map_err(|e| err(format!("not valid TOML: {e}")))?;
        fill_optional(&mut value);
        for o in overrides {
            apply_override(&mut value, o).map_err(err)?;
        }
        let config: Config = toml::Value::Table(value)
            .try_into()
            .map_err(|e: toml::de::Error| err(e.to_string().trim().to_owned()))?;
        config.validate().map_err(err)?;
        Ok(config)
    }

    /// The dotted fields where `self` differs from `other`, except [`RESUME_SAFE_FIELDS`].
    pub fn unsafe_changes(&self, other: &Config) -> Vec<String> {
        fn flatten(prefix: &str, v: &toml::Value, out: &mut std::collections::BTreeMap<String, toml::Value>) {
            match v {
                toml::Value::Table(t) => {
                    for (k, v) in t {
                        flatten(&if prefix.is_empty() { k.clone() } else { format!("{prefix}.{k}") }, v, out);
                    }
                }
                v => {
                    out.insert(prefix.to_owned(), v.clone());
                }
            }
        }
        let fields = |c: &Config| {
            let mut out = std::collections::BTreeMap::new();
            // `checkpoint` is serialized only when it differs from the default.
            if let Ok(v) = toml::Value::try_from(Config { checkpoint: CheckpointConfig { every: 0 }, ..c.clone() }) {
                flatten("", &v, &mut out);
            }
            out
        };
        let (a, b) = (fields(self), fields(other));
        let keys: std::collections::BTreeSet<&String> = a.keys().chain(b.keys()).collect();
        keys.into_iter().filter(|k| a.get(*k) != b.get(*k) && !RESUME_SAFE_FIELDS.contains(&k.as_str())).cloned().collect()
    }

    /// How the learner runs, as `actors.local` says.
    pub fn mode(&self) -> LearnerMode {
        self.actors.local
    }

    /// The Sakoe–Chiba radius of the DTW, if any.
    pub fn dtw_band(&self) -> Option<usize> {
        self.awet.dtw_band
    }

    /// Checks every range; the message names the field.
    pub fn validate(&self) -> Result<(), String> {
        fn check(ok: bool, field: &str, want: &str, got: impl std::fmt::Display) -> Result<(), String> {
            if ok { Ok(()) } else { Err(format!("{field} must be {want}, got {got}")) }
        }
        let (o, on, a, n) = (&self.offline, &self.online, &self.awet, &self.network);
        check(self.demos.count >= 2, "demos.count", "at least 2", self.demos.count)?;
        check(!n.hidden.is_empty() && n.hidden.iter().all(|&h| h > 0), "network.hidden", "a non-empty list of positive sizes", format!("{:?}", n.hidden))?;
        check(n.lr > 0.0 && n.lr.is_finite(), "network.lr", "positive", n.lr)?;
        check(o.batch_size > 0, "offline.batch_size", "positive", o.batch_size)?;
        check(o.lambda1 >= 0.0, "offline.lambda1", ">= 0", o.lambda1)?;
        check(o.lambda2 >= 0.0, "offline.lambda2", ">= 0", o.lambda2)?;
        check(on.episodes > 0, "online.episodes", "positive", on.episodes)?;
        check(self.checkpoint.every > 0, "checkpoint.every", "positive", self.checkpoint.every)?;
        check(self.trust.obs_margin.is_finite() && self.trust.obs_margin >= 0.0, "trust.obs_margin", "finite and >= 0", self.trust.obs_margin)?;
        check(self.trust.episode_window > 0, "trust.episode_window", "positive", self.trust.episode_window)?;
        check(self.trust.session_timeout_s.is_finite() && self.trust.session_timeout_s >= 0.0, "trust.session_timeout_s", "finite and >= 0", self.trust.session_timeout_s)?;
        let share = |v: f64| (0.0..=1.0).contains(&v);
        check(share(self.trust.verify_fraction), "trust.verify_fraction", "in [0, 1]", self.trust.verify_fraction)?;
        check(share(self.trust.verify_fraction_loopback), "trust.verify_fraction_loopback", "in [0, 1]", self.trust.verify_fraction_loopback)?;
        check(self.trust.verify_tolerance.is_finite() && self.trust.verify_tolerance >= 0.0, "trust.verify_tolerance", "finite and >= 0", self.trust.verify_tolerance)?;
        check(self.trust.verify_strikes > 0, "trust.verify_strikes", "positive", self.trust.verify_strikes)?;
        check(self.trust.verify_history > 0, "trust.verify_history", "positive", self.trust.verify_history)?;
        check(on.episode_steps >= 2 && on.episode_steps % 2 == 0, "online.episode_steps", "an even number >= 2", on.episode_steps)?;
        check(on.buffer_size > 0, "online.buffer_size", "positive", on.buffer_size)?;
        check(on.batch_size > 0 && on.batch_size <= on.buffer_size, "online.batch_size", "between 1 and online.buffer_size", on.batch_size)?;
        check(on.gamma > 0.0 && on.gamma <= 1.0, "online.gamma", "in (0, 1]", on.gamma)?;
        check(on.q_e_tail == QeTail::Eq1 || on.gamma < 1.0, "online.gamma", "under 1 with online.q_e_tail = \"hold\"", on.gamma)?;
        check(on.tau > 0.0 && on.tau <= 1.0, "online.tau", "in (0, 1]", on.tau)?;
        check(on.policy_delay >= 1, "online.policy_delay", ">= 1", on.policy_delay)?;
        check(on.target_noise >= 0.0, "online.target_noise", ">= 0", on.target_noise)?;
        check(on.target_noise_clip >= 0.0, "online.target_noise_clip", ">= 0", on.target_noise_clip)?;
        check(on.exploration_sigma >= 0.0, "online.exploration_sigma", ">= 0", on.exploration_sigma)?;
        check(on.updates_per_step > 0.0 && on.updates_per_step.is_finite(), "online.updates_per_step", "positive", on.updates_per_step)?;
        check(on.sac_alpha > 0.0 && on.sac_alpha.is_finite(), "online.sac_alpha", "positive", on.sac_alpha)?;
        check(a.c_clip > 0.0, "awet.c_clip", "positive", a.c_clip)?;
        check((0.0..=1.0).contains(&a.c_e), "awet.c_e", "in [0, 1]", a.c_e)?;
        check((0.0..=1.0).contains(&a.c_l), "awet.c_l", "in [0, 1]", a.c_l)?;
        if self.preset == Preset::Reference {
            let n_e = (on.batch_size as f64 * a.c_e).floor() as usize;
            check(n_e >= 1 && n_e < on.batch_size, "awet.c_e", "such that the reference preset's batch has both expert and agent samples", a.c_e)?;
        }
        let r = &self.rlfd;
        if r.method != Rlfd::None && self.awet.enabled {
            let name = if r.method == Rlfd::Ddpgfd { "ddpgfd" } else { "awac" };
            return Err(format!("rlfd.method = \"{name}\" is a baseline of its own: set awet.enabled = false to run it"));
        }
        check(r.bc_weight >= 0.0 && r.bc_weight.is_finite(), "rlfd.bc_weight", ">= 0", r.bc_weight)?;
        check(r.awac_lambda > 0.0 && r.awac_lambda.is_finite(), "rlfd.awac_lambda", "positive", r.awac_lambda)?;
        check((1..=on.episode_steps).contains(&r.n_step), "rlfd.n_step", "between 1 and online.episode_steps", r.n_step)?;
        check(r.n_step_weight >= 0.0 && r.n_step_weight.is_finite(), "rlfd.n_step_weight", ">= 0", r.n_step_weight)?;
        if r.awac_policy != AwacPolicy::TanhGaussian && (r.method != Rlfd::Awac || self.algo != Algo::Sac) {
            let name = toml::Value::try_from(r.awac_policy).map(|v| v.to_string()).unwrap_or_default();
            return Err(format!("rlfd.awac_policy = {name} is AWAC's policy form: it needs rlfd.method = \"awac\" and algo = \"sac\""));
        }
        if r.prioritized && (r.method != Rlfd::Ddpgfd || self.algo != Algo::Ddpg) {
            return Err("rlfd.prioritized = true is DDPGfD's prioritised replay: it needs rlfd.method = \"ddpgfd\" and algo = \"ddpg\"".into());
        }
        let per = &r.per;
        check(per.alpha >= 0.0 && per.alpha.is_finite(), "rlfd.per.alpha", ">= 0", per.alpha)?;
        check(per.beta >= 0.0 && per.beta.is_finite(), "rlfd.per.beta", ">= 0", per.beta)?;
        check(per.eps > 0.0 && per.eps.is_finite(), "rlfd.per.eps", "positive", per.eps)?;
        check(per.eps_demo >= 0.0 && per.eps_demo.is_finite(), "rlfd.per.eps_demo", ">= 0", per.eps_demo)?;
        if r.n_step > 1 && (r.method != Rlfd::Ddpgfd || self.algo != Algo::Ddpg) {
            return Err(format!("rlfd.n_step = {} is DDPGfD's n-step loss: it needs rlfd.method = \"ddpgfd\" and algo = \"ddpg\"", r.n_step));
        }
        check(self.eval.every > 0, "eval.every", "positive", self.eval.every)?;
        check(self.eval.episodes > 0, "eval.episodes", "positive", self.eval.episodes)?;
        let sv = &self.service;
        check(sv.weights_every >= 1, "service.weights_every", ">= 1", sv.weights_every)?;
        check(sv.max_ahead_steps >= on.episode_steps, "service.max_ahead_steps", "at least online.episode_steps", sv.max_ahead_steps)?;
        check(sv.shm_max_actors >= 1, "service.shm_max_actors", ">= 1", sv.shm_max_actors)?;
        check(sv.shm_buffer >= 1, "service.shm_buffer", ">= 1", sv.shm_buffer)?;
        check((1..=1024).contains(&sv.max_message_mib), "service.max_message_mib", "in [1, 1024]", sv.max_message_mib)?;
        Ok(())
    }
}

/// `a.b.c=value`: `value` is read as TOML (a number, bool, array, quoted string) or, failing
/// that, as a bare string.
/// The fields a file may leave out get their defaults first, so overrides can name them.
fn fill_optional(value: &mut toml::Table) {
    let mut put = |table: Option<&str>, key: &str, default: Option<toml::Value>| {
        let node = match table {
            Some(t) => match value.get_mut(t) {
                Some(toml::Value::Table(t)) => t,
                _ => return,
            },
            None => &mut *value,
        };
        if let Some(d) = default
            && !node.contains_key(key)
        {
            node.insert(key.to_owned(), d);
        }
    };
    put(None, "checkpoint", toml::Value::try_from(CheckpointConfig::default()).ok());
    put(None, "trust", toml::Value::try_from(TrustConfig::default()).ok());
    put(Some("service"), "idle_warn_s", Some(toml::Value::Integer(default_idle_warn_s() as i64)));
    put(Some("awet"), "q_norm", toml::Value::try_from(QNorm::default()).ok());
    put(Some("rlfd"), "awac_weights", toml::Value::try_from(AwacWeights::default()).ok());
    put(Some("rlfd"), "awac_policy", toml::Value::try_from(AwacPolicy::default()).ok());
    put(Some("rlfd"), "n_step", Some(toml::Value::Integer(1)));
    put(Some("rlfd"), "n_step_weight", Some(toml::Value::Float(1.0)));
    put(Some("rlfd"), "prioritized", Some(toml::Value::Boolean(false)));
    put(Some("rlfd"), "per", toml::Value::try_from(PerConfig::default()).ok());
    put(Some("network"), "update", toml::Value::try_from(UpdatePath::default()).ok());
}

fn apply_override(table: &mut toml::Table, spec: &str) -> Result<(), String> {
    let (key, raw) = spec.split_once('=').ok_or_else(|| format!("override '{spec}' is not key=value"))?;
    let value: toml::Value = format!("v = {raw}")
        .parse::<toml::Table>()
        .ok()
        .and_then(|mut t| t.remove("v"))
        .unwrap_or_else(|| toml::Value::String(raw.to_owned()));
    let parts: Vec<&str> = key.trim().split('.').collect();
    let mut node = table;
    for (i, part) in parts.iter().enumerate() {
        let last = i + 1 == parts.len();
        match node.get_mut(*part) {
            None => return Err(format!("override '{key}': no field '{}'", parts[..=i].join("."))),
            Some(slot) if last => {
                *slot = value;
                return Ok(());
            }
            Some(toml::Value::Table(t)) => node = t,
            Some(_) => return Err(format!("override '{key}': '{}' is not a table", parts[..=i].join("."))),
        }
    }
    Err(format!("override '{key}' names no field"))
}

#[cfg(test)]
mod tests;
