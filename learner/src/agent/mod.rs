//! The agent: TD3, DDPG or SAC with AWET's offline stage and online losses (spec §2–§4). Plain
//! TD3, DDPG and SAC are the same code with `awet.enabled = false` (no expert terms, no
//! pre-training). DDPG (`algo = "ddpg"`) uses critic 1 alone wherever TD3 takes the minimum of
//! its twins, no target smoothing and no policy delay.
//!
//! SAC (`algo = "sac"`; Haarnoja et al. 2018, "Soft Actor-Critic Algorithms and Applications")
//! has TD3's twin critics but a tanh-Gaussian policy, no target actor, the entropy bonus in its
//! target, and its actor, temperature and target critics updated every step. AWET's terms
//! replace its objectives as they replace TD3's: the critic losses are eq. 11 (or the
//! reference's) on the soft target; the actor loss is eq. 14 (or the reference's) with the
//! policy's reparameterized sample ã in the Q terms, its mean action `tanh(m)` in the
//! behaviour-cloning term, plus SAC's `α mean_{B_A} log π(ã|s)` weighted like the agent's Q term
//! (1 in the paper preset, `1e-3 (1 − C_e)` in the reference one).
//!
//! [`Agent::update`] takes one agent batch and one expert batch and returns plain numbers;
//! the loop that feeds it lives in [`crate::trainer`].

mod dense_update;
mod losses;
mod offline;
mod scale;
mod state;
mod threads;
mod update;

use awet_common::mlp::{Head, MlpPolicy};
use burn::module::Module;
use burn::optim::GradientsParams;
use burn::optim::ModuleOptimizer;
use burn::tensor::{Device, Tensor};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};

use crate::adam::FusedAdam;
use crate::awet;
use crate::buffer::{AgentBuffer, Batch, ExpertBuffer};
use crate::config::{Algo, AwacPolicy, Config, Preset, Rlfd};
use crate::fpu::FlushDenormals;
use crate::nets::{matrix, Actor, Critic};
use crate::per::{PerParams, Prioritized};

use crate::adam::ScalarAdam;

use losses::{actor_loss_share, actor_share_grads, q_min, ActorRows, CriticInputs, PolicyActions};
pub use scale::InputScale;
pub use state::{AgentState, RngState};
pub use threads::set_update_threads;
use threads::{both, update_threads};

/// What one update measured.
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize)]
pub struct UpdateMetrics {
    /// The loss each critic was trained on (DDPG has one critic: both entries are its loss).
    pub critic_loss: [f64; 2],
    /// The actor's loss, on updates that trained it.
    pub actor_loss: Option<f64>,
    /// The agent advantage used (eq. 7 or its alternative; 0 when AWET is off).
    pub a_a: f64,
    /// The raw advantage left `[0, 1]` (or its denominator was near zero).
    pub a_a_out_of_range: bool,
    /// Mean Q of the agent batch and of the expert batch (lowest-mean critic).
    pub q_agent: f64,
    pub q_expert: f64,
    /// SAC's entropy temperature after this update.
    pub alpha: Option<f64>,
    /// A loss was not finite: nothing was changed by this update.
    #[serde(skip_serializing_if = "std::ops::Not::not")]
    pub skipped: bool,
}

/// Batch sizes of one online update: agent and expert rows.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct BatchSizes {
    pub agent: usize,
    pub expert: usize,
}

/// The TD3 agent with AWET's losses.
pub struct Agent {
    cfg: Config,
    device: Device,
    plain: Device,
    obs_dim: usize,
    act_dim: usize,
    actor: Actor,
    actor_target: Actor,
    critic1: Critic,
    critic2: Critic,
    critic1_target: Critic,
    critic2_target: Critic,
    actor_opt: ModuleOptimizer,
    critic1_opt: ModuleOptimizer,
    critic2_opt: ModuleOptimizer,
    updates: u64,
    rng: ChaCha8Rng,
    noise: Vec<f32>,
    /// SAC's log α and its optimizer.
    log_alpha: f64,
    alpha_opt: ScalarAdam,
    /// The RLfD baselines' agent and demonstration rows together.
    joined: Batch,
    /// The networks' fixed input scaling (`network.obs_norm`); `None`: raw observations.
    obs_norm: Option<InputScale>,
    /// Threads an update uses (see [`set_update_threads`]).
    threads: usize,
    /// The dense update's networks and optimizers, ahead of the burn modules while it runs
    /// (`network.update = "dense"`; see [`dense_update`]).
    dense: Option<dense_update::DenseState>,
    /// DDPGfD's prioritised replay (`rlfd.prioritized`), made at the first draw.
    per: Option<Prioritized>,
}

/// The form of `cfg`'s policy: SAC's tanh-Gaussian, or AWAC's unsquashed Gaussian where
/// `rlfd.awac_policy` asks for it; deterministic for DDPG and TD3.
pub fn policy_head(cfg: &Config) -> Head {
    match (cfg.algo, cfg.rlfd.method, cfg.rlfd.awac_policy) {
        (Algo::Sac, Rlfd::Awac, AwacPolicy::Gaussian | AwacPolicy::GaussianStdParameter) => Head::Gaussian,
        (Algo::Sac, _, _) => Head::TanhGaussian,
        _ => Head::Deterministic,
    }
}

/// `batch` rows of D_A ∪ D_E split in proportion to the buffers' sizes (rounded).
fn union_split(batch: usize, agent_len: usize, expert_len: usize) -> BatchSizes {
    let n_e = (batch as f64 * expert_len as f64 / (expert_len + agent_len).max(1) as f64).round() as usize;
    BatchSizes { agent: batch - n_e, expert: n_e }
}

impl std::fmt::Debug for Agent {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Agent").field("updates", &self.updates).finish_non_exhaustive()
    }
}

impl Agent {
    pub fn new(cfg: &Config, obs_dim: usize, act_dim: usize) -> Self {
        crate::malloc::keep_freed_memory();
        let plain = Device::flex();
        let device = plain.clone().autodiff();
        let h = &cfg.network.hidden;
        // SAC's policy head gives [mean, log σ].
        let heads = if cfg.algo == Algo::Sac { 2 } else { 1 };
        // The backend's RNG is one per process: seeding it and drawing the initial weights hold
        // a lock, so agents built at once on several threads (tests, in-process services) still
        // start from their own seed's weights.
        static INIT: std::sync::Mutex<()> = std::sync::Mutex::new(());
        let (mut actor, critic1, critic2) = {
            let _init = INIT.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
            plain.seed(cfg.seed);
            (
                Actor::new(obs_dim, heads * act_dim, h, &device),
                Critic::new(obs_dim, act_dim, h, &device),
                Critic::new(obs_dim, act_dim, h, &device),
            )
        };
        if cfg.rlfd.awac_policy == AwacPolicy::GaussianStdParameter {
            actor.mlp.zero_last_weights_from(act_dim);
        }
        Agent {
            actor_target: Actor { mlp: actor.mlp.plain_copy(&plain) },
            critic1_target: Critic { mlp: critic1.mlp.plain_copy(&plain) },
            critic2_target: Critic { mlp: critic2.mlp.plain_copy(&plain) },
            actor,
            critic1,
            critic2,
            actor_opt: FusedAdam::default().init(),
            critic1_opt: FusedAdam::default().init(),
            critic2_opt: FusedAdam::default().init(),
            cfg: cfg.clone(),
            device,
            plain,
            obs_dim,
            act_dim,
            updates: 0,
            rng: ChaCha8Rng::seed_from_u64(cfg.seed ^ 0x7d3_7a26e7),
            noise: Vec::new(),
            log_alpha: cfg.online.sac_alpha.ln(),
            alpha_opt: ScalarAdam::default(),
            joined: Batch::default(),
            obs_norm: None,
            per: None,
            threads: update_threads(),
            dense: None,
        }
    }

    /// Uses `n` threads (1 or 2) for this agent's updates.
    pub fn set_threads(&mut self, n: usize) {
        self.threads = n.clamp(1, 2);
    }

    /// Twin critics: TD3 and SAC; DDPG has one critic.
    fn twin(&self) -> bool {
        self.cfg.algo != Algo::Ddpg
    }

    fn sac(&self) -> bool {
        self.cfg.algo == Algo::Sac
    }

    /// `[rlfd.per]`'s constants.
    fn per_params(&self) -> PerParams {
        let p = &self.cfg.rlfd.per;
        PerParams { alpha: p.alpha, beta: p.beta, eps: p.eps, eps_demo: p.eps_demo }
    }

    /// The policy's form ([`policy_head`]).
    fn head(&self) -> Head {
        policy_head(&self.cfg)
    }

    /// SAC's current entropy temperature α. AWAC on SAC has none (α = 0, never tuned): its
    /// actor is fitted by weighted likelihood, with no entropy term to balance a temperature.
    pub fn alpha(&self) -> f64 {
        if self.cfg.rlfd.method == Rlfd::Awac { 0.0 } else { self.log_alpha.exp() }
    }

    /// `rows × act` values from `N(0, std)` as a tensor on `device` (std 0: zeros).
    fn normal(&mut self, rows: usize, std: f64, device: &Device) -> Tensor<2> {
        self.draw_normal(rows, std);
        matrix(&self.noise, rows, self.act_dim, device)
    }

    /// `rows × act` values from `N(0, std)` into `self.noise` (std 0: zeros).
    fn draw_normal(&mut self, rows: usize, std: f64) {
        self.noise.clear();
        match Normal::new(0.0f32, std as f32) {
            Ok(normal) => self.noise.extend((0..rows * self.act_dim).map(|_| normal.sample(&mut self.rng))),
            Err(_) => self.noise.resize(rows * self.act_dim, 0.0),
        }
    }

    /// The trained policy's actions on `s` (see [`PolicyActions`]).
    fn policy_actions(&mut self, s: Tensor<2>) -> PolicyActions {
        if !self.sac() {
            let mu = self.actor.forward(s);
            return PolicyActions { q: mu.clone(), bc: mu, log_prob: None };
        }
        let rows = s.dims()[0];
        let eps = self.normal(rows, 1.0, &self.device.clone());
        let p = awet::draw(self.actor.mlp.forward(s), eps, self.act_dim, self.head());
        PolicyActions { q: p.action, bc: p.mean_action, log_prob: Some(p.log_prob) }
    }

    /// `min_i Q_φi(s, a)` for TD3, `Q_φ1(s, a)` for DDPG.
    fn q_min(&self, s: Tensor<2>, a: Tensor<2>) -> Tensor<2> {
        q_min(&self.critic1, self.twin().then_some(&self.critic2), s, a)
    }

    /// Freezes the critics for an actor step, returning the trainable ones for [`Self::thaw`]:
    /// the actor's loss needs only dQ/da, and backward would otherwise also compute the
    /// gradient of every critic weight (a third of a critic's cost per row) and throw it away.
    fn freeze_critics(&mut self) -> (Critic, Critic) {
        let live = (self.critic1.clone(), self.critic2.clone());
        self.critic1 = live.0.clone().no_grad();
        self.critic2 = live.1.clone().no_grad();
        live
    }

    fn thaw(&mut self, (c1, c2): (Critic, Critic)) {
        (self.critic1, self.critic2) = (c1, c2);
    }

    /// Updates done so far.
    pub fn updates(&self) -> u64 {
        self.updates
    }

    /// The rows of agent and expert transitions each online update takes.
    pub fn batch_sizes(&self) -> BatchSizes {
        let b = self.cfg.online.batch_size;
        match (self.cfg.awet.enabled, self.cfg.preset) {
            (false, _) => BatchSizes { agent: b, expert: 0 },
            (true, Preset::Paper) => BatchSizes { agent: b, expert: b },
            (true, Preset::Reference) => {
                let n_e = (b as f64 * self.cfg.awet.c_e).floor() as usize;
                BatchSizes { agent: (b as f64 * (1.0 - self.cfg.awet.c_e)).floor() as usize, expert: n_e }
            }
        }
    }

    /// Scales every network input by `scale` from now on (set before any training: the
    /// networks learn in the scaled inputs).
    pub fn set_input_scale(&mut self, scale: InputScale) {
        self.obs_norm = Some(scale);
    }

    /// The current policy as plain weights on raw observations (the input scaling folded into
    /// its first layer), for rollouts, evaluation and saving.
    pub fn policy(&self) -> MlpPolicy {
        let mut layers = match &self.dense {
            Some(d) => d.actor.export(),
            None => self.actor.mlp.export(),
        };
        if let (Some(norm), Some(first)) = (&self.obs_norm, layers.first_mut()) {
            *first = norm.fold(std::mem::take(first));
        }
        MlpPolicy::from_layers(layers).with_head(self.head())
    }

    fn states(&self, b: &Batch, next: bool, device: &Device) -> Tensor<2> {
        self.state_rows(if next { &b.next_obs } else { &b.obs }, 0..b.len, device)
    }

    /// Rows `r` of the observations `obs` (`obs_dim` values per row), scaled as the networks take them.
    fn state_rows(&self, obs: &[f32], r: std::ops::Range<usize>, device: &Device) -> Tensor<2> {
        let rows = &obs[r.start * self.obs_dim..r.end * self.obs_dim];
        match &self.obs_norm {
            None => matrix(rows, r.len(), self.obs_dim, device),
            Some(norm) => matrix(&norm.apply(rows), r.len(), self.obs_dim, device),
        }
    }

    /// The target actor's actions μθ'(s') on B_A's next states: the batch's first and second
    /// halves, side by side when the update has two threads (the same values with one).
    fn target_policy(&self, agent: &Batch, plain: &Device) -> Tensor<2> {
        let (n, actor) = (agent.len, &self.actor_target);
        let h = n / 2;
        if h == 0 {
            return actor.forward(self.states(agent, true, plain));
        }
        let (s1, s2) = (self.state_rows(&agent.next_obs, 0..h, plain), self.state_rows(&agent.next_obs, h..n, plain));
        let (a1, a2) = both(self.threads > 1, || actor.forward(s1), || actor.forward(s2));
        Tensor::cat(vec![a1, a2], 0)
    }

    /// Rows `ra` of B_A and `re` of B_E (with AWET) as one share of an actor step.
    fn actor_rows(&self, agent: &Batch, expert: &Batch, ra: std::ops::Range<usize>, re: std::ops::Range<usize>, q_scale: f64) -> ActorRows {
        let (dev, act, with_e) = (&self.device, self.act_dim, self.cfg.awet.enabled);
        ActorRows {
            s_a: self.state_rows(&agent.obs, ra, dev),
            expert: with_e.then(|| (self.state_rows(&expert.obs, re.clone(), dev), matrix(&expert.act[re.start * act..re.end * act], re.len(), act, dev))),
            n_a: agent.len,
            n_e: if with_e { expert.len } else { 0 },
            q_scale,
        }
    }

    /// The deterministic actor step's loss and the actor's gradients (TD3 and DDPG bases, with
    /// or without AWET), from two shares of the rows, each batch's first half and second half
    /// ([`actor_loss_share`]), side by side when the update has two threads. The shares and
    /// their sum (first + second) are the same with one thread or two.
    fn actor_step_shares(&self, agent: &Batch, expert: &Batch, q_scale: f64) -> (f64, GradientsParams) {
        let (dev, aw, preset) = (&self.device, &self.cfg.awet, self.cfg.preset);
        let (n_a, n_e) = (agent.len, if aw.enabled { expert.len } else { 0 });
        let rows = |ra, re| self.actor_rows(agent, expert, ra, re, q_scale);
        let c2 = self.twin().then_some(&self.critic2);
        let whole = || actor_share_grads(&self.actor, actor_loss_share(&self.actor, &self.critic1, c2, &rows(0..n_a, 0..n_e), aw, preset));
        let (h_a, h_e) = (n_a / 2, n_e / 2);
        if h_a == 0 || (n_e > 0 && h_e == 0) {
            return whole();
        }
        let (first, second) = (rows(0..h_a, 0..h_e), rows(h_a..n_a, h_e..n_e));
        // The second share's networks are new leaves on the same parameters, so the two
        // autodiff graphs share no node.
        let actor2 = self.actor.clone().fork(dev);
        let (c1b, c2b) = (self.critic1.clone().fork(dev), c2.map(|c| c.clone().fork(dev)));
        let one = || actor_share_grads(&self.actor, actor_loss_share(&self.actor, &self.critic1, c2, &first, aw, preset));
        let two = || actor_share_grads(&actor2, actor_loss_share(&actor2, &c1b, c2b.as_ref(), &second, aw, preset));
        let ((v1, mut g), (v2, g2)) = both(self.threads > 1, one, two);
        self.actor.mlp.add_grads(&mut g, g2);
        (v1 + v2, g)
    }

    fn actions(&self, b: &Batch, device: &Device) -> Tensor<2> {
        matrix(&b.act, b.len, self.act_dim, device)
    }

    /// Backward of `loss`, one loss over both critics (DDPG: its one critic), and one Adam step
    /// of each critic.
    fn critics_step(&mut self, loss: Tensor<1>, lr: f64) {
        let mut grads = loss.backward();
        let g1 = GradientsParams::from_module(&mut grads, &self.critic1);
        self.critic1 = self.critic1_opt.step(lr, self.critic1.take(), g1);
        if self.twin() {
            let g2 = GradientsParams::from_module(&mut grads, &self.critic2);
            self.critic2 = self.critic2_opt.step(lr, self.critic2.take(), g2);
        }
    }

    /// Both target critics' Q(s, a), side by side on two threads if `parallel`.
    fn target_qs(&self, s: Tensor<2>, a: Tensor<2>, parallel: bool) -> (Tensor<2>, Tensor<2>) {
        let (c1, c2) = (&self.critic1_target, &self.critic2_target);
        let (s2, a2) = (s.clone(), a.clone());
        both(parallel, || c1.forward(s, a), move || c2.forward(s2, a2))
    }

    /// One critic's own copy of an update's inputs (`expert`: with AWET's B_E terms).
    fn critic_inputs(&self, agent: &Batch, expert: Option<&Batch>, y: &Tensor<2>) -> CriticInputs {
        let dev = &self.device;
        CriticInputs {
            s_a: self.states(agent, false, dev),
            a_a: self.actions(agent, dev),
            y: y.clone(),
            expert: expert.map(|e| (self.states(e, false, dev), self.actions(e, dev), matrix(&e.q_e, e.len, 1, dev))),
            y_n: None,
            row_weights: None,
        }
    }

    /// One online update (spec §3): critics every call, the actor and the targets every
    /// `policy_delay` calls (every call for DDPG and SAC). `expert` is ignored (and may be
    /// empty) when AWET and the RLfD baselines are off; the baselines train on the agent rows
    /// and the demonstration rows together (the demonstrations are in their replay buffer).
    ///
    /// # Shapes
    /// `agent` and `expert` as [`Agent::sample`] fills them.
    pub fn update(&mut self, agent: &Batch, expert: &Batch) -> UpdateMetrics {
        let _ftz = FlushDenormals::new();
        if self.dense_covers() {
            return self.update_dense(agent, expert);
        }
        self.burn_current();
        if self.cfg.rlfd.method == Rlfd::None {
            return self.update_rows(agent, expert);
        }
        let mut joined = std::mem::take(&mut self.joined);
        joined.join(agent, expert);
        let m = self.update_rows(&joined, expert);
        self.joined = joined;
        m
    }

    /// Samples one update's batches: `batch_sizes` rows of D_A and D_E, or for the RLfD
    /// baselines a batch of `online.batch_size` drawn from D_A ∪ D_E in proportion to their
    /// sizes (the demonstrations are part of the replay buffer).
    /// With `rlfd.prioritized`, the batch is drawn by priority ([`crate::per`]).
    pub fn sample(&mut self, rng: &mut ChaCha8Rng, d_a: &AgentBuffer, d_e: Option<&ExpertBuffer>, batch_a: &mut Batch, batch_e: &mut Batch) {
        if let (true, Some(e)) = (self.cfg.rlfd.prioritized, d_e) {
            let params = self.per_params();
            let per = self.per.get_or_insert_with(|| Prioritized::new(params, e.len(), d_a.capacity()));
            return per.sample(rng, self.cfg.online.batch_size, d_a, e, batch_a, batch_e);
        }
        let sizes = match (self.cfg.rlfd.method, d_e) {
            (Rlfd::None, _) | (_, None) => self.batch_sizes(),
            (_, Some(e)) => union_split(self.cfg.online.batch_size, d_a.len(), e.len()),
        };
        d_a.sample_into(rng, sizes.agent, batch_a);
        match d_e {
            Some(e) => e.sample_into(rng, sizes.expert, batch_e),
            None => batch_e.len = 0,
        }
    }
}

#[cfg(test)]
mod tests;
