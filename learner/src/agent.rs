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

use awet_common::mlp::MlpPolicy;
use burn::module::Module;
use burn::optim::GradientsParams;
use burn::optim::ModuleOptimizer;
use burn::tensor::{Device, Tensor};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};

use crate::adam::FusedAdam;
use crate::awet::{self, AgentAdvantage};
use crate::buffer::{AgentBuffer, Batch, ExpertBuffer};
use crate::config::{Advantage, Algo, AwetConfig, Config, Preset, Rlfd};
use crate::fpu::FlushDenormals;
use crate::nets::{matrix, Actor, Critic};

/// What one update measured.
#[derive(Debug, Clone, Copy, Default, serde::Serialize)]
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
}

/// `(s − mean) / scale` per observation dimension, applied to every network input.
#[derive(Debug, Clone, PartialEq)]
pub struct InputScale {
    pub mean: Vec<f32>,
    pub scale: Vec<f32>,
}

impl InputScale {
    /// Mean and standard deviation of each dimension of `rows` (`dim` values per row); a
    /// dimension that does not vary keeps scale 1.
    pub fn fit<'a>(rows: impl Iterator<Item = &'a [f64]>, dim: usize) -> Self {
        let (mut n, mut sum, mut sq) = (0usize, vec![0.0f64; dim], vec![0.0f64; dim]);
        for row in rows {
            n += 1;
            for (i, &v) in row.iter().enumerate().take(dim) {
                sum[i] += v;
                sq[i] += v * v;
            }
        }
        let n = n.max(1) as f64;
        let mean: Vec<f64> = sum.iter().map(|s| s / n).collect();
        let scale = sq.iter().zip(&mean).map(|(q, m)| (q / n - m * m).max(0.0).sqrt()).map(|sd| if sd > 1e-6 { sd as f32 } else { 1.0 });
        InputScale { mean: mean.iter().map(|&m| m as f32).collect(), scale: scale.collect() }
    }

    /// The rows scaled.
    fn apply(&self, rows: &[f32]) -> Vec<f32> {
        let d = self.mean.len();
        rows.iter().enumerate().map(|(k, v)| (v - self.mean[k % d]) / self.scale[k % d]).collect()
    }

    /// A first layer (`[in, out]` weight, bias) that takes raw observations and computes what
    /// `layer` computes on scaled ones: `W' = W / scale` by input row, `b' = b − Σ_i W'_i mean_i`.
    fn fold(&self, (shape, mut w, mut b): (Vec<usize>, Vec<f32>, Vec<f32>)) -> (Vec<usize>, Vec<f32>, Vec<f32>) {
        let out = shape.get(1).copied().unwrap_or(0);
        for (i, (m, sc)) in self.mean.iter().zip(&self.scale).enumerate() {
            for j in 0..out {
                w[i * out + j] /= sc;
                b[j] -= w[i * out + j] * m;
            }
        }
        (shape, w, b)
    }
}

/// Adam on one scalar (SAC's log α), with PyTorch's defaults (β = 0.9, 0.999; ε = 1e-8).
#[derive(Debug, Clone, Copy, Default)]
struct ScalarAdam {
    m: f64,
    v: f64,
    t: i32,
}

impl ScalarAdam {
    /// The step to subtract for gradient `g`.
    fn step(&mut self, lr: f64, g: f64) -> f64 {
        self.t += 1;
        self.m = 0.9 * self.m + 0.1 * g;
        self.v = 0.999 * self.v + 0.001 * g * g;
        let (m, v) = (self.m / (1.0 - 0.9f64.powi(self.t)), self.v / (1.0 - 0.999f64.powi(self.t)));
        lr * m / (v.sqrt() + 1e-8)
    }
}

/// `batch` rows of D_A ∪ D_E split in proportion to the buffers' sizes (rounded).
fn union_split(batch: usize, agent_len: usize, expert_len: usize) -> BatchSizes {
    let n_e = (batch as f64 * expert_len as f64 / (expert_len + agent_len).max(1) as f64).round() as usize;
    BatchSizes { agent: batch - n_e, expert: n_e }
}

/// The policy's actions on a batch: ã for the Q terms, the action for behaviour cloning, and
/// SAC's `log π(ã|s)` (`None` for the deterministic policies, where both actions are μθ(s)).
struct PolicyActions {
    q: Tensor<2>,
    bc: Tensor<2>,
    log_prob: Option<Tensor<2>>,
}

/// One critic's inputs for an update: B_A's states, actions and TD target, and with AWET B_E's
/// states, actions and Monte-Carlo returns.
struct CriticInputs {
    s_a: Tensor<2>,
    a_a: Tensor<2>,
    y: Tensor<2>,
    expert: Option<(Tensor<2>, Tensor<2>, Tensor<2>)>,
}

/// One critic's forward passes: its TD loss on B_A, its Monte-Carlo loss on B_E (with AWET)
/// and the mean Q of each batch (NaN without B_E).
#[derive(Clone)]
struct CriticPass {
    l_ba: Tensor<1>,
    l_be: Option<Tensor<1>>,
    q_mean_a: f64,
    q_mean_e: f64,
}

/// One share of a deterministic actor step (TD3 and DDPG bases): some rows of B_A's states and
/// of B_E's states and actions, and the full sizes of both batches.
struct ActorRows {
    s_a: Tensor<2>,
    expert: Option<(Tensor<2>, Tensor<2>)>,
    n_a: usize,
    n_e: usize,
}

/// The actor loss's share over `x`'s rows, for TD3 and DDPG with or without AWET (eq. 14 or
/// the reference's): every mean over B_A or B_E is taken as the sum over these rows divided by
/// the batch's full size, and the losses are linear in those means, so the shares of disjoint
/// rows add up to the loss on the whole batches. `c2`: the twin critic, whose minimum with
/// `c1` the paper's loss takes (`None` for DDPG).
fn actor_loss_share(actor: &Actor, c1: &Critic, c2: Option<&Critic>, x: &ActorRows, aw: &AwetConfig, preset: Preset) -> Tensor<1> {
    let mu_a = actor.forward(x.s_a.clone());
    let Some((s_e, a_e)) = x.expert.as_ref().filter(|_| aw.enabled) else {
        return c1.forward(x.s_a.clone(), mu_a).sum().div_scalar(x.n_a as f64).neg();
    };
    let mu_e = actor.forward(s_e.clone());
    let e = ExpertActions { s: s_e.clone(), a: a_e.clone(), q: mu_e.clone(), bc: mu_e };
    awet_actor_loss(c1, c2, x.s_a.clone(), mu_a, e, (x.n_a, x.n_e), aw, preset)
}

/// `min(Q_φ1(s, a), Q_φ2(s, a))` with the twin `c2`, `Q_φ1(s, a)` without (DDPG).
fn q_min(c1: &Critic, c2: Option<&Critic>, s: Tensor<2>, a: Tensor<2>) -> Tensor<2> {
    match c2 {
        Some(c2) => c1.forward(s.clone(), a.clone()).min_pair(c2.forward(s, a)),
        None => c1.forward(s, a),
    }
}

/// B_E's rows as an AWET actor loss reads them: states `s` and actions `a`, and the policy's
/// actions on `s`: `q`, the one the critics judge, and `bc`, the one compared with `a` (both
/// μθ(s) for TD3 and DDPG; SAC's sampled action and its mean action).
struct ExpertActions {
    s: Tensor<2>,
    a: Tensor<2>,
    q: Tensor<2>,
    bc: Tensor<2>,
}

/// AWET's actor loss, eq. 14 (paper preset: the minimum of the critics `c1`, `c2`) or the
/// reference's (critic 1 only), on some rows of B_A (states `s_a`, the policy's actions `mu_a`)
/// and of B_E (`e`). Every mean is the sum over the rows given divided by the batch's full size
/// in `(n_a, n_e)`, so on the whole batches it is the plain mean.
#[allow(clippy::too_many_arguments)]
fn awet_actor_loss(c1: &Critic, c2: Option<&Critic>, s_a: Tensor<2>, mu_a: Tensor<2>, e: ExpertActions, (n_a, n_e): (usize, usize), aw: &AwetConfig, preset: Preset) -> Tensor<1> {
    let sq_err = (e.bc - e.a).square();
    let act_dim = sq_err.dims()[1];
    let (rows_a, rows_e) = (n_a as f64, n_e as f64);
    match preset {
        Preset::Paper => {
            let l_qa = q_min(c1, c2, s_a, mu_a).sum().div_scalar(rows_a);
            let l_qe = q_min(c1, c2, e.s, e.q).sum().div_scalar(rows_e);
            let l_bc = sq_err.sum().div_scalar(rows_e);
            awet::actor_loss_paper(l_qa, l_qe, l_bc, aw.c_l)
        }
        Preset::Reference => {
            let q1_a = c1.forward(s_a, mu_a).sum().div_scalar(rows_a);
            let q1_e = c1.forward(e.s, e.q).sum().div_scalar(rows_e);
            let mse = sq_err.sum().div_scalar(rows_e * act_dim as f64);
            awet::actor_loss_reference(q1_a, q1_e, mse, aw.c_e, n_e)
        }
    }
}

/// Backward of one actor-loss share: the loss's value and the actor's gradients.
fn actor_share_grads(actor: &Actor, loss: Tensor<1>) -> (f64, GradientsParams) {
    let value = scalar(loss.clone());
    let mut grads = loss.backward();
    (value, GradientsParams::from_module(&mut grads, actor))
}

fn critic_pass(critic: &Critic, x: &CriticInputs) -> CriticPass {
    let q_a = critic.forward(x.s_a.clone(), x.a_a.clone());
    let q_mean_a = scalar(q_a.clone().mean());
    let l_ba = (q_a - x.y.clone()).square().mean();
    let (l_be, q_mean_e) = match &x.expert {
        Some((s_e, a_e, q_e)) => {
            let q = critic.forward(s_e.clone(), a_e.clone());
            let q_mean_e = scalar(q.clone().mean());
            (Some((q - q_e.clone()).square().mean()), q_mean_e)
        }
        None => (None, f64::NAN),
    };
    CriticPass { l_ba, l_be, q_mean_a, q_mean_e }
}

/// The critics' losses of one update: one per critic (each depends on its own critic only),
/// or the reference preset's single loss over both.
enum CriticLosses {
    Each(Tensor<1>, Tensor<1>),
    Joint(Tensor<1>),
}

/// Backward of `loss` and one Adam step of `critic`.
fn critic_step(critic: &mut Critic, opt: &mut ModuleOptimizer, loss: Tensor<1>, lr: f64) {
    let mut grads = loss.backward();
    let g = GradientsParams::from_module(&mut grads, &*critic);
    *critic = opt.step(lr, critic.take(), g);
}

/// Runs `side` on the update helper thread and `main` on this one, and returns both results
/// (a panic on the helper goes on here). The helper is one thread kept for the whole process
/// (starting a thread per call cost about 50 µs, three times per update); it flushes subnormals
/// as the update's own thread does ([`FlushDenormals`]), so both compute alike.
fn side_by_side<A, B: Send>(side: impl FnOnce() -> B + Send, main: impl FnOnce() -> A) -> (A, B) {
    let mut out = None;
    let a = helper().in_place_scope(|sc| {
        let out = &mut out;
        sc.spawn(move |_| {
            let _ftz = FlushDenormals::new();
            *out = Some(side());
        });
        main()
    });
    // The scope returns once the spawned job has run; it re-raises the job's panic instead.
    (a, out.expect("the helper ran the job"))
}

/// Runs `first` and `second` side by side when `two_threads` ([`side_by_side`], `second` on the
/// helper), or in turn, `first` first; the results are the same either way.
fn both<A, B: Send>(two_threads: bool, first: impl FnOnce() -> A, second: impl FnOnce() -> B + Send) -> (A, B) {
    if two_threads {
        side_by_side(second, first)
    } else {
        let a = first();
        (a, second())
    }
}

/// The one helper thread of [`side_by_side`], started on first use.
fn helper() -> &'static rayon::ThreadPool {
    static HELPER: std::sync::OnceLock<rayon::ThreadPool> = std::sync::OnceLock::new();
    HELPER.get_or_init(|| {
        rayon::ThreadPoolBuilder::new()
            .num_threads(1)
            .thread_name(|_| "awet-update-helper".into())
            .build()
            .unwrap_or_else(|e| panic!("cannot start the update helper thread: {e}"))
    })
}

/// Threads an update may use (1 or 2): on two, the twin critics' forward and backward passes,
/// and the two halves of the target actor's pass and of the actor step, run side by side.
/// Results do not depend on it: each critic's and each half's arithmetic is the same.
static UPDATE_THREADS: std::sync::atomic::AtomicUsize = std::sync::atomic::AtomicUsize::new(0);

/// Sets the threads each agent built from now on uses for its updates (clamped to 1..=2);
/// until set, 2 where the machine has at least 2 cores.
pub fn set_update_threads(n: usize) {
    UPDATE_THREADS.store(n.clamp(1, 2), std::sync::atomic::Ordering::Relaxed);
}

fn update_threads() -> usize {
    match UPDATE_THREADS.load(std::sync::atomic::Ordering::Relaxed) {
        0 => std::thread::available_parallelism().map_or(1, |n| n.get().min(2)),
        n => n,
    }
}

impl std::fmt::Debug for Agent {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Agent").field("updates", &self.updates).finish_non_exhaustive()
    }
}

fn scalar(t: Tensor<1>) -> f64 {
    t.inner().into_data().try_to_vec::<f32>().map(|v| v[0] as f64).unwrap_or(f64::NAN)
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
        let (actor, critic1, critic2) = {
            let _init = INIT.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
            plain.seed(cfg.seed);
            (
                Actor::new(obs_dim, heads * act_dim, h, &device),
                Critic::new(obs_dim, act_dim, h, &device),
                Critic::new(obs_dim, act_dim, h, &device),
            )
        };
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
            threads: update_threads(),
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

    /// SAC's current entropy temperature α. AWAC on SAC has none (α = 0, never tuned): its
    /// actor is fitted by weighted likelihood, with no entropy term to balance a temperature.
    pub fn alpha(&self) -> f64 {
        if self.cfg.rlfd.method == Rlfd::Awac { 0.0 } else { self.log_alpha.exp() }
    }

    /// `rows × act` values from `N(0, std)` as a tensor on `device` (std 0: zeros).
    fn normal(&mut self, rows: usize, std: f64, device: &Device) -> Tensor<2> {
        self.noise.clear();
        match Normal::new(0.0f32, std as f32) {
            Ok(normal) => self.noise.extend((0..rows * self.act_dim).map(|_| normal.sample(&mut self.rng))),
            Err(_) => self.noise.resize(rows * self.act_dim, 0.0),
        }
        matrix(&self.noise, rows, self.act_dim, device)
    }

    /// The trained policy's actions on `s` (see [`PolicyActions`]).
    fn policy_actions(&mut self, s: Tensor<2>) -> PolicyActions {
        if !self.sac() {
            let mu = self.actor.forward(s);
            return PolicyActions { q: mu.clone(), bc: mu, log_prob: None };
        }
        let rows = s.dims()[0];
        let eps = self.normal(rows, 1.0, &self.device.clone());
        let p = awet::tanh_gaussian(self.actor.mlp.forward(s), eps, self.act_dim);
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
        let mut layers = self.actor.mlp.export();
        if let (Some(norm), Some(first)) = (&self.obs_norm, layers.first_mut()) {
            *first = norm.fold(std::mem::take(first));
        }
        let policy = MlpPolicy::from_layers(layers);
        if self.sac() { policy.into_gaussian() } else { policy }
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
    fn actor_rows(&self, agent: &Batch, expert: &Batch, ra: std::ops::Range<usize>, re: std::ops::Range<usize>) -> ActorRows {
        let (dev, act, with_e) = (&self.device, self.act_dim, self.cfg.awet.enabled);
        ActorRows {
            s_a: self.state_rows(&agent.obs, ra, dev),
            expert: with_e.then(|| (self.state_rows(&expert.obs, re.clone(), dev), matrix(&expert.act[re.start * act..re.end * act], re.len(), act, dev))),
            n_a: agent.len,
            n_e: if with_e { expert.len } else { 0 },
        }
    }

    /// The deterministic actor step's loss and the actor's gradients (TD3 and DDPG bases, with
    /// or without AWET), from two shares of the rows, each batch's first half and second half
    /// ([`actor_loss_share`]), side by side when the update has two threads. The shares and
    /// their sum (first + second) are the same with one thread or two.
    fn actor_step_shares(&self, agent: &Batch, expert: &Batch) -> (f64, GradientsParams) {
        let (dev, aw, preset) = (&self.device, &self.cfg.awet, self.cfg.preset);
        let (n_a, n_e) = (agent.len, if aw.enabled { expert.len } else { 0 });
        let rows = |ra, re| self.actor_rows(agent, expert, ra, re);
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
        }
    }

    /// Critic pre-training (eq. 2) on D_E for `steps` steps; then the targets copy the critics.
    /// Returns the last step's losses.
    pub fn pretrain_critics(&mut self, expert: &ExpertBuffer, steps: usize, rng: &mut ChaCha8Rng, mut progress: impl FnMut(usize)) -> [f64; 2] {
        let _ftz = FlushDenormals::new();
        let (n, lr, lambda1) = (self.cfg.offline.batch_size, self.cfg.network.lr, self.cfg.offline.lambda1);
        let mut batch = Batch::default();
        let mut last = [f64::NAN; 2];
        for step in 0..steps {
            expert.sample_into(rng, n, &mut batch);
            let (s, a) = (self.states(&batch, false, &self.device), self.actions(&batch, &self.device));
            let q_e = matrix(&batch.q_e, n, 1, &self.device);
            let l1 = awet::critic_pretrain_loss(
                (self.critic1.forward(s.clone(), a.clone()) - q_e.clone()).square().mean(),
                self.critic1.mlp.l2(),
                lambda1,
            );
            let twin = self.twin();
            let l2 = if twin {
                awet::critic_pretrain_loss((self.critic2.forward(s, a) - q_e).square().mean(), self.critic2.mlp.l2(), lambda1)
            } else {
                l1.clone()
            };
            self.critics_step(if twin { l1.clone() + l2.clone() } else { l1.clone() }, lr);
            if step + 1 == steps {
                last = [scalar(l1), scalar(l2)];
            }
            progress(step + 1);
        }
        self.critic1_target = Critic { mlp: self.critic1.mlp.plain_copy(&self.plain) };
        self.critic2_target = Critic { mlp: self.critic2.mlp.plain_copy(&self.plain) };
        last
    }

    /// Actor pre-training (eq. 5, or the reference's form) on D_E; then the target copies the
    /// actor. Returns the last step's loss.
    pub fn pretrain_actor(&mut self, expert: &ExpertBuffer, steps: usize, rng: &mut ChaCha8Rng, mut progress: impl FnMut(usize)) -> f64 {
        let _ftz = FlushDenormals::new();
        let (n, lr) = (self.cfg.offline.batch_size, self.cfg.network.lr);
        let (c_l, lambda2) = (self.cfg.awet.c_l, self.cfg.offline.lambda2);
        let mut batch = Batch::default();
        let mut last = f64::NAN;
        let live = self.freeze_critics();
        for step in 0..steps {
            expert.sample_into(rng, n, &mut batch);
            let (s, a) = (self.states(&batch, false, &self.device), self.actions(&batch, &self.device));
            let pa = self.policy_actions(s.clone());
            let loss = match self.cfg.preset {
                Preset::Paper => {
                    let q = self.q_min(s, pa.q);
                    let l_bc = (pa.bc - a).square().sum_dim(1).mean();
                    awet::actor_pretrain_loss_paper(q.mean(), l_bc, self.actor.mlp.l2(), c_l, lambda2)
                }
                Preset::Reference => {
                    let q1 = self.critic1.forward(s, pa.q).mean();
                    awet::actor_pretrain_loss_reference(q1, (pa.bc - a).square().mean())
                }
            };
            let mut grads = loss.backward();
            let g = GradientsParams::from_module(&mut grads, &self.actor);
            self.actor = self.actor_opt.step(lr, self.actor.take(), g);
            if step + 1 == steps {
                last = scalar(loss);
            }
            progress(step + 1);
        }
        self.thaw(live);
        self.actor_target = Actor { mlp: self.actor.mlp.plain_copy(&self.plain) };
        last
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
    pub fn sample(&self, rng: &mut ChaCha8Rng, d_a: &AgentBuffer, d_e: Option<&ExpertBuffer>, batch_a: &mut Batch, batch_e: &mut Batch) {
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

    /// AWAC's offline stage: `steps` updates of its own losses on batches of `n` demonstration
    /// transitions; the online updates then count from 0 again.
    pub fn pretrain_awac(&mut self, expert: &ExpertBuffer, steps: usize, n: usize, rng: &mut ChaCha8Rng, mut progress: impl FnMut(usize)) -> UpdateMetrics {
        let (empty, mut batch) = (Batch::default(), Batch::default());
        let mut last = UpdateMetrics::default();
        for step in 0..steps {
            expert.sample_into(rng, n, &mut batch);
            last = self.update(&empty, &batch);
            progress(step + 1);
        }
        self.updates = 0;
        last
    }

    fn update_rows(&mut self, agent: &Batch, expert: &Batch) -> UpdateMetrics {
        let on = self.cfg.online.clone();
        let aw = self.cfg.awet.clone();
        let (dev, plain) = (self.device.clone(), self.plain.clone());
        let n_a = agent.len;
        let twin = self.twin();
        // The critics on two threads where each critic's loss is its own: TD3 and SAC, plain or
        // with eq. 11. The reference preset's one loss over both critics trains them in one
        // backward pass; side by side target critics alone cost it more than they saved
        // (measured 2026-12-16, when the second thread was started per call).
        let parallel = twin && self.threads > 1 && !(aw.enabled && self.cfg.preset == Preset::Reference);

        // The target on B_A, on the plain device: no graph.
        let s2 = self.states(agent, true, &plain);
        let (r, done) = (matrix(&agent.rew, n_a, 1, &plain), matrix(&agent.done, n_a, 1, &plain));
        let y = match self.cfg.algo {
            Algo::Td3 => {
                let noise = self.normal(n_a, on.target_noise, &plain);
                let a2 = awet::target_action(self.target_policy(agent, &plain), noise, on.target_noise_clip);
                let (q1, q2) = self.target_qs(s2, a2, parallel);
                awet::td3_target(r, done, q1, q2, on.gamma)
            }
            Algo::Ddpg => {
                let a2 = self.target_policy(agent, &plain);
                awet::ddpg_target(r, done, self.critic1_target.forward(s2, a2), on.gamma)
            }
            Algo::Sac => {
                // a' ~ π(·|s') from the current policy (SAC has no target actor), with no graph.
                let eps = self.normal(n_a, 1.0, &plain);
                let head = self.actor.mlp.plain_copy(&plain).forward(s2.clone());
                let p = awet::tanh_gaussian(head, eps, self.act_dim);
                let (q1, q2) = self.target_qs(s2, p.action, parallel);
                awet::sac_target(r, done, q1, q2, p.log_prob, self.alpha(), on.gamma)
            }
        };

        // Each critic's forward passes, side by side if `parallel`. Every critic gets its own
        // input tensors, so the two autodiff graphs share no node and neither waits on the
        // other's lock.
        let expert_rows = aw.enabled.then_some(expert);
        let in1 = self.critic_inputs(agent, expert_rows, &y);
        let in2 = twin.then(|| self.critic_inputs(agent, expert_rows, &y));
        let s_a = in1.s_a.clone();
        let (p1, p2) = match &in2 {
            Some(in2) => {
                let (critic1, critic2) = (&self.critic1, &self.critic2);
                both(parallel, || critic_pass(critic1, &in1), || critic_pass(critic2, in2))
            }
            // DDPG's one critic stands in both places; its loss is counted once below.
            None => {
                let p1 = critic_pass(&self.critic1, &in1);
                (p1.clone(), p1)
            }
        };
        let q_means_a = [p1.q_mean_a, p2.q_mean_a];

        let mut m = UpdateMetrics::default();
        // The critics' losses: one per critic, or the reference preset's one loss over both.
        let losses = match (&p1.l_be, &p2.l_be) {
            (Some(lbe1), Some(lbe2)) => {
                let (l_ba, l_be) = ([p1.l_ba.clone(), p2.l_ba.clone()], [lbe1.clone(), lbe2.clone()]);
                let q_means_e = [p1.q_mean_e, p2.q_mean_e];
                // A_A from the critic whose mean Q on B_A is the lowest.
                let k = if q_means_a[0] <= q_means_a[1] { 0 } else { 1 };
                (m.q_agent, m.q_expert) = (q_means_a[k], q_means_e[k]);
                let adv: Option<AgentAdvantage> = match aw.advantage {
                    Advantage::Eq7 => Some(awet::agent_advantage(m.q_agent, m.q_expert)),
                    Advantage::LossRatio => Some(awet::agent_advantage_loss_ratio(scalar(l_ba[k].clone()), scalar(l_be[k].clone()))),
                    Advantage::Softmax => Some(awet::agent_advantage_softmax(m.q_agent, m.q_expert)),
                    Advantage::None => None,
                };
                if let Some(a) = adv {
                    (m.a_a, m.a_a_out_of_range) = (a.value, a.out_of_range);
                }
                let w = adv.map(|a| a.value);
                let c_clip = aw.clip.then_some(aw.c_clip);
                let [lba1, lba2] = l_ba;
                let [lbe1, lbe2] = l_be;
                match self.cfg.preset {
                    Preset::Paper => CriticLosses::Each(awet::critic_loss_paper(lba1, lbe1, w, c_clip), awet::critic_loss_paper(lba2, lbe2, w, c_clip)),
                    Preset::Reference => {
                        // Summed over the critics: two for TD3, one for DDPG.
                        let (l_a, l_e) = if twin { (lba1 + lba2, lbe1 + lbe2) } else { (lba1, lbe1) };
                        CriticLosses::Joint(awet::critic_loss_reference(l_a, l_e, w, aw.c_e, c_clip))
                    }
                }
            }
            _ => {
                m.q_agent = q_means_a[0].min(q_means_a[1]);
                CriticLosses::Each(p1.l_ba, p2.l_ba)
            }
        };
        let lr = self.cfg.network.lr;
        m.critic_loss = match losses {
            CriticLosses::Each(l1, l2) if twin => {
                let losses = [scalar(l1.clone()), scalar(l2.clone())];
                let (critic1, opt1, critic2, opt2) = (&mut self.critic1, &mut self.critic1_opt, &mut self.critic2, &mut self.critic2_opt);
                both(parallel, || critic_step(critic1, opt1, l1, lr), || critic_step(critic2, opt2, l2, lr));
                losses
            }
            CriticLosses::Each(l, _) | CriticLosses::Joint(l) => {
                let v = scalar(l.clone());
                self.critics_step(l, lr);
                [v, v]
            }
        };
        self.updates += 1;

        let delay = if self.cfg.algo == Algo::Td3 { on.policy_delay as u64 } else { 1 };
        if self.updates % delay == 0 && !self.sac() && self.cfg.rlfd.method == Rlfd::None {
            let live = self.freeze_critics();
            let (loss, g) = self.actor_step_shares(agent, expert);
            m.actor_loss = Some(loss);
            self.thaw(live);
            self.actor = self.actor_opt.step(lr, self.actor.take(), g);
            self.soft_update_targets(on.tau);
        } else if self.updates % delay == 0 {
            let live = self.freeze_critics();
            let alpha = self.alpha();
            let pa = self.policy_actions(s_a.clone());
            let log_prob = pa.log_prob.map(|l| l.mean());
            let loss = if !aw.enabled {
                let rlfd = self.cfg.rlfd.clone();
                let base = match (rlfd.method, &log_prob) {
                    (Rlfd::Awac, _) => {
                        // Every row's own action, demonstrations included, weighted by its advantage.
                        let a_rows = self.actions(agent, &dev);
                        let w = awet::awac_weights(self.q_min(s_a.clone(), a_rows.clone()), self.q_min(s_a.clone(), pa.q), rlfd.awac_lambda);
                        let log_lik = if self.sac() {
                            awet::tanh_gaussian_log_prob(self.actor.mlp.forward(s_a), a_rows, self.act_dim)
                        } else {
                            (pa.bc - a_rows).square().sum_dim(1).neg()
                        };
                        awet::awac_actor_loss(w, log_lik)
                    }
                    (_, Some(lp)) => awet::sac_actor_loss(self.q_min(s_a, pa.q).mean(), lp.clone(), alpha),
                    (_, None) => self.critic1.forward(s_a, pa.q).mean().neg(),
                };
                if rlfd.method == Rlfd::Ddpgfd && expert.len > 0 {
                    // DDPGfD's behaviour cloning on the demonstration rows.
                    let (s_e, a_e) = (self.states(expert, false, &dev), self.actions(expert, &dev));
                    let pe = self.policy_actions(s_e);
                    base + (pe.bc - a_e).square().sum_dim(1).mean().mul_scalar(rlfd.bc_weight)
                } else {
                    base
                }
            } else {
                let (s_e, a_e) = (self.states(expert, false, &dev), self.actions(expert, &dev));
                let pe = self.policy_actions(s_e.clone());
                let e = ExpertActions { s: s_e, a: a_e, q: pe.q, bc: pe.bc };
                let c2 = self.twin().then_some(&self.critic2);
                let loss = awet_actor_loss(&self.critic1, c2, s_a, pa.q, e, (agent.len, expert.len), &aw, self.cfg.preset);
                // A stochastic policy's entropy term (SAC), weighted like the agent's Q term.
                let w_qa = match self.cfg.preset {
                    Preset::Paper => 1.0,
                    Preset::Reference => 1e-3 * (1.0 - aw.c_e),
                };
                match &log_prob {
                    Some(lp) => loss + lp.clone().mul_scalar(alpha * w_qa),
                    None => loss,
                }
            };
            m.actor_loss = Some(scalar(loss.clone()));
            let mut grads = loss.backward();
            self.thaw(live);
            let g = GradientsParams::from_module(&mut grads, &self.actor);
            self.actor = self.actor_opt.step(lr, self.actor.take(), g);
            if let Some(lp) = log_prob.filter(|_| self.cfg.rlfd.method != Rlfd::Awac) {
                let g = awet::temperature_gradient(scalar(lp), -(self.act_dim as f64));
                self.log_alpha -= self.alpha_opt.step(lr, g);
                m.alpha = Some(self.alpha());
            }

            self.soft_update_targets(on.tau);
        }
        m
    }

    /// Polyak averaging of every target network (SAC has no target actor).
    fn soft_update_targets(&mut self, tau: f64) {
        if !self.sac() {
            self.actor_target.mlp.soft_update(&self.actor.mlp, tau);
        }
        self.critic1_target.mlp.soft_update(&self.critic1.mlp, tau);
        if self.twin() {
            self.critic2_target.mlp.soft_update(&self.critic2.mlp, tau);
        }
    }
}

#[cfg(test)]
mod tests {
    use std::path::Path;

    use rand::Rng;

    use super::*;

    fn agent(algo: &str) -> Agent {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../deploy/configs/reacher.toml");
        let o = [format!("algo=\"{algo}\""), "network.hidden=[16, 16]".to_owned()];
        let cfg = Config::load(&path, &o).unwrap_or_else(|e| panic!("{e}"));
        Agent::new(&cfg, 10, 2)
    }

    fn batch(rng: &mut impl Rng, n: usize) -> Batch {
        let mut v = |k: usize| (0..k).map(|_| rng.random_range(-1.0f32..1.0)).collect::<Vec<_>>();
        Batch { len: n, obs: v(n * 10), act: v(n * 2), rew: v(n), next_obs: v(n * 10), done: vec![0.0; n], q_e: v(n) }
    }

    #[test]
    fn input_scale_fits_the_rows_and_folds_into_the_exported_policy() {
        let rows = [[1.0, 5.0, -2.0], [3.0, 5.0, 0.0], [2.0, 5.0, 2.0]];
        let scale = InputScale::fit(rows.iter().map(|r| &r[..]), 3);
        assert_eq!(scale.mean, vec![2.0, 5.0, 0.0]);
        // Population std; the constant dimension keeps scale 1.
        let want = [(2.0f32 / 3.0).sqrt(), 1.0, (8.0f32 / 3.0).sqrt()];
        assert!(scale.scale.iter().zip(want).all(|(s, w)| (s - w).abs() < 1e-6), "{:?}", scale.scale);

        let mut a = agent("td3");
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let b = batch(&mut rng, 5);
        let mean: Vec<f32> = (0..10).map(|i| 0.3 * i as f32 - 1.0).collect();
        let std: Vec<f32> = (0..10).map(|i| 0.05 + 0.4 * i as f32).collect();
        a.set_input_scale(InputScale { mean: mean.clone(), scale: std.clone() });
        let scaled: Vec<f32> = b.obs.iter().enumerate().map(|(k, v)| (v - mean[k % 10]) / std[k % 10]).collect();
        let net = a.actor.forward(matrix(&scaled, 5, 10, &a.device)).inner().into_data().try_to_vec::<f32>().expect("f32");
        let mut policy = a.policy();
        for (row, want) in b.obs.chunks(10).zip(net.chunks(2)) {
            let raw: Vec<f64> = row.iter().map(|&v| v as f64).collect();
            let mut got = [0.0; 2];
            policy.forward(&raw, &mut got);
            assert!(got.iter().zip(want).all(|(g, &w)| (g - w as f64).abs() < 1e-4), "{got:?} against {want:?}");
        }
    }

    fn run(algo: &str) -> (Vec<bool>, bool, [f64; 2]) {
        let mut a = agent(algo);
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let sizes = a.batch_sizes();
        let before = a.critic2.mlp.export();
        let mut actor_steps = Vec::new();
        let mut last = UpdateMetrics::default();
        for _ in 0..4 {
            last = a.update(&batch(&mut rng, sizes.agent), &batch(&mut rng, sizes.expert));
            actor_steps.push(last.actor_loss.is_some());
        }
        (actor_steps, a.critic2.mlp.export() != before, last.critic_loss)
    }

    /// DDPG: the actor on every update, critic 2 never trained, one loss reported twice; TD3:
    /// the actor every `policy_delay` (2) updates and both critics trained.
    #[test]
    fn ddpg_has_one_critic_and_no_policy_delay() {
        let (actor, critic2_moved, loss) = run("ddpg");
        assert_eq!(actor, vec![true; 4]);
        assert!(!critic2_moved);
        assert_eq!(loss[0], loss[1]);
        let (actor, critic2_moved, loss) = run("td3");
        assert_eq!(actor, vec![false, true, false, true]);
        assert!(critic2_moved);
        assert_ne!(loss[0], loss[1]);
    }

    /// The twin critics trained on two threads give the numbers of one thread, bit for bit:
    /// every update's metrics and the policy after them, for each base and preset.
    #[test]
    fn two_update_threads_give_the_numbers_of_one() {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../deploy/configs/reacher.toml");
        let settings: [&[&str]; 5] = [
            &["awet.enabled=false"],
            &["preset=\"paper\""],
            &["preset=\"reference\""],
            &["algo=\"sac\""],
            &["algo=\"ddpg\""],
        ];
        for setting in settings {
            let run = |threads: usize| {
                let o: Vec<String> = setting.iter().map(|s| s.to_string()).chain(["network.hidden=[16, 16]".to_owned()]).collect();
                let mut a = Agent::new(&Config::load(&path, &o).unwrap_or_else(|e| panic!("{e}")), 10, 2);
                a.set_threads(threads);
                let mut rng = ChaCha8Rng::seed_from_u64(3);
                let sizes = a.batch_sizes();
                let metrics: Vec<String> = (0..6)
                    .map(|_| {
                        let (b_a, b_e) = (batch(&mut rng, sizes.agent), batch(&mut rng, sizes.expert));
                        format!("{:?}", a.update(&b_a, &b_e))
                    })
                    .collect();
                (metrics, a.policy().layers.iter().map(|l| (l.weight.clone(), l.bias.clone())).collect::<Vec<_>>())
            };
            let (one, two) = (run(1), run(2));
            assert_ne!(one.0[0], one.0[5], "{setting:?}: the updates train");
            assert_eq!(one, two, "{setting:?}");
        }
    }

    /// The two shares of a deterministic actor step (first and second halves of each batch, odd
    /// sizes included) give the loss and the gradients of the whole batches, for plain TD3,
    /// AWET-TD3 with either preset and AWET-DDPG.
    #[test]
    fn actor_step_shares_add_up_to_the_whole_batches() {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../deploy/configs/reacher.toml");
        let settings: [&[&str]; 4] = [&["awet.enabled=false"], &["preset=\"paper\""], &["preset=\"reference\""], &["algo=\"ddpg\""]];
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        for setting in settings {
            let o: Vec<String> = setting.iter().map(|s| s.to_string()).chain(["network.hidden=[16, 16]".to_owned()]).collect();
            let a = Agent::new(&Config::load(&path, &o).unwrap_or_else(|e| panic!("{e}")), 10, 2);
            let (b_a, b_e) = (batch(&mut rng, 7), batch(&mut rng, 5));
            let n_e = if a.cfg.awet.enabled { 5 } else { 0 };
            let c2 = a.twin().then_some(&a.critic2);
            let whole = actor_loss_share(&a.actor, &a.critic1, c2, &a.actor_rows(&b_a, &b_e, 0..7, 0..n_e), &a.cfg.awet, a.cfg.preset);
            let (whole_loss, whole_grads) = actor_share_grads(&a.actor, whole);
            let (loss, grads) = a.actor_step_shares(&b_a, &b_e);
            assert!((loss - whole_loss).abs() <= 1e-5 * whole_loss.abs().max(1.0), "{setting:?}: {loss} vs {whole_loss}");
            let (g, w) = (a.actor.mlp.flat_grads(&grads), a.actor.mlp.flat_grads(&whole_grads));
            assert_eq!(g.len(), w.len());
            let scale = w.iter().fold(0.0f32, |m, v| m.max(v.abs()));
            assert!(scale > 0.0, "{setting:?}: the actor has a gradient");
            for (x, y) in g.iter().zip(&w) {
                assert!((x - y).abs() <= 1e-5 * scale, "{setting:?}: {x} vs {y}");
            }
        }
    }

    /// SAC: twin critics, the actor every update, a Gaussian head of twice the action size
    /// whose exported policy is Gaussian, and a temperature that moves from its initial 1.0.
    #[test]
    fn sac_updates_actor_every_step_and_tunes_alpha() {
        let (actor, critic2_moved, loss) = run("sac");
        assert_eq!(actor, vec![true; 4]);
        assert!(critic2_moved);
        assert_ne!(loss[0], loss[1]);
        let mut a = agent("sac");
        let p = a.policy();
        assert!(p.gaussian && p.act_dim() == 2 && p.layers.last().map(|l| l.output) == Some(4));
        let mut rng = ChaCha8Rng::seed_from_u64(2);
        let sizes = a.batch_sizes();
        let m = a.update(&batch(&mut rng, sizes.agent), &batch(&mut rng, sizes.expert));
        let alpha = m.alpha.expect("SAC reports α");
        assert!(alpha.is_finite() && alpha != 1.0, "{alpha}");
        assert_eq!(alpha, a.alpha());
    }

    /// The baselines' batch from D_A ∪ D_E: 5000 demonstrations beside 50 agent transitions give
    /// 99 demonstration rows of 100, beside 45 000 give 10.
    #[test]
    fn union_batches_follow_buffer_sizes() {
        assert_eq!(union_split(100, 50, 5000), BatchSizes { agent: 1, expert: 99 });
        assert_eq!(union_split(100, 45_000, 5000), BatchSizes { agent: 90, expert: 10 });
        assert_eq!(union_split(100, 0, 5000), BatchSizes { agent: 0, expert: 100 });
    }

    fn rlfd_agent(method: &str, extra: &str) -> Agent {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../deploy/configs/reacher.toml");
        let o = ["algo=\"ddpg\"".to_owned(), "awet.enabled=false".into(), format!("rlfd.method=\"{method}\""), "network.hidden=[16, 16]".into(), extra.to_owned()];
        Agent::new(&Config::load(&path, &o).unwrap_or_else(|e| panic!("{e}")), 10, 2)
    }

    /// DDPGfD's actor loss is DDPG's plus λ_BC times the BC term: with λ_BC = 0 it is DDPG's on
    /// the joined rows; AWAC trains the actor on every update with a finite loss.
    #[test]
    fn rlfd_losses() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let (b_a, b_e) = (batch(&mut rng, 60), batch(&mut rng, 40));
        let l0 = rlfd_agent("ddpgfd", "rlfd.bc_weight=0.0").update(&b_a, &b_e).actor_loss.expect("actor");
        let l1 = rlfd_agent("ddpgfd", "rlfd.bc_weight=1.0").update(&b_a, &b_e).actor_loss.expect("actor");
        assert!(l1 > l0, "the BC term adds a positive amount: {l1} vs {l0}");
        let mut joined = Batch::default();
        joined.join(&b_a, &b_e);
        let plain = rlfd_agent("none", "seed=0").update(&joined, &Batch::default()).actor_loss.expect("actor");
        assert!((plain - l0).abs() < 1e-6, "{plain} vs {l0}");
        let mut awac = rlfd_agent("awac", "seed=0");
        for _ in 0..3 {
            let m = awac.update(&b_a, &b_e);
            assert!(m.actor_loss.is_some_and(f64::is_finite), "{m:?}");
        }
        // On SAC, AWAC has no temperature: α stays 0 and is not tuned.
        let mut awac_sac = rlfd_agent("awac", "algo=\"sac\"");
        let m = awac_sac.update(&b_a, &b_e);
        assert!(m.actor_loss.is_some_and(f64::is_finite) && m.alpha.is_none() && awac_sac.alpha() == 0.0, "{m:?}");
    }

    /// Freezing the critics for an actor step computes no critic gradient and leaves the
    /// actor's gradient as it was (compared through one plain SGD step from the same weights).
    #[test]
    fn frozen_critics_keep_the_actor_gradient() {
        use burn::optim::SgdConfig;
        let mut a = agent("td3");
        let b = batch(&mut ChaCha8Rng::seed_from_u64(4), 20);
        let s = a.states(&b, false, &a.device.clone());
        let loss = |a: &Agent| a.critic1.forward(s.clone(), a.actor.forward(s.clone())).mean();
        let sgd_step = |a: &Agent, grads: GradientsParams| SgdConfig::new().init().step(0.1, a.actor.clone(), grads).mlp.export();
        let mut g = loss(&a).backward();
        let (live_actor, live_critic) = (GradientsParams::from_module(&mut g, &a.actor), GradientsParams::from_module(&mut g, &a.critic1));
        let kept = a.freeze_critics();
        let mut g = loss(&a).backward();
        let (frozen_actor, frozen_critic) = (GradientsParams::from_module(&mut g, &a.actor), GradientsParams::from_module(&mut g, &a.critic1));
        assert!(!live_critic.is_empty() && frozen_critic.is_empty(), "{} vs {}", live_critic.len(), frozen_critic.len());
        let (w_live, w_frozen) = (sgd_step(&a, live_actor), sgd_step(&a, frozen_actor));
        a.thaw(kept);
        assert_eq!(w_live, w_frozen);
        assert_ne!(w_live, a.actor.mlp.export(), "the step moved the actor");
        let mut g = loss(&a).backward();
        assert!(!GradientsParams::from_module(&mut g, &a.critic1).is_empty(), "thawed critics train again");
    }

    /// Adam on a scalar: the first step is lr · sign(g) (bias-corrected m/√v = g/|g|).
    #[test]
    fn scalar_adam_first_step() {
        let mut opt = ScalarAdam::default();
        assert!((opt.step(1e-3, 5.0) - 1e-3).abs() < 1e-9);
        assert!((ScalarAdam::default().step(1e-3, -0.2) + 1e-3).abs() < 1e-9);
    }
}
