//! The online update of TD3 and DDPG, plain or with AWET (either preset), on the hand-written
//! networks of [`crate::dense`] (`network.update = "dense"`, the default): the same losses,
//! gradients and Adam steps as [`Agent::update_rows`] computes with burn's autodiff, as one
//! gradient per network output row driven back through each MLP.
//!
//! Every loss of these updates is a sum over rows of terms in the networks' outputs, so each
//! backward starts from a per-row gradient written here by hand:
//!
//! - a critic's loss (eq. 11 or the reference's): `w_A · 2 (Q − y) / N_A` on B_A's rows,
//!   `w_E · 2 (Q − Q_E) / N_E` on B_E's, where `w_A` is 0 when the clip is active; B_A's and
//!   B_E's rows go through the critic as one pass;
//! - the actor's loss (eq. 14 or the reference's): the coefficient of each row's Q (on the
//!   critic the row's minimum comes from), taken back through that critic to its action input,
//!   plus the behaviour-cloning term's gradient, then through `tanh` and the actor.
//!
//! On two threads: the target's rows in halves, the twin critics side by side (their forward
//! passes, then their backward passes and Adam steps: the advantage and the reference's clip
//! need both critics' losses first), and the actor step's rows in halves, their gradients
//! summed. The arithmetic per row does not depend on the thread count. Where the update is
//! not covered (SAC, the RLfD baselines), [`Agent::update_rows`] runs on burn.

use crate::adam::FusedAdam;
use crate::awet;
use crate::buffer::Batch;
use crate::config::{Algo, Preset, Rlfd, UpdatePath};
use crate::dense::{DenseMlp, Grads, Trace};

use super::threads::both;
use super::{Agent, InputScale, UpdateMetrics};

/// One network's Adam moments and step count per parameter (0: not stepped yet).
#[derive(Debug, Clone, PartialEq)]
pub(super) struct Moments {
    pub(super) m: Grads,
    pub(super) v: Grads,
    /// Per layer: the weight's and the bias's step counts.
    pub(super) time: Vec<(usize, usize)>,
}

impl Moments {
    pub(super) fn zeros(net: &DenseMlp) -> Self {
        Moments { m: Grads::zeros_like(net), v: Grads::zeros_like(net), time: vec![(0, 0); net.layers.len()] }
    }

    fn step(&mut self, net: &mut DenseMlp, g: &Grads, lr: f64) {
        let adam = FusedAdam::default();
        for (i, layer) in net.layers.iter_mut().enumerate() {
            let (tw, tb) = &mut self.time[i];
            *tw += 1;
            *tb += 1;
            adam.step_slices(lr, *tw, &mut layer.w, &g.layers[i].0, &mut self.m.layers[i].0, &mut self.v.layers[i].0);
            adam.step_slices(lr, *tb, &mut layer.b, &g.layers[i].1, &mut self.m.layers[i].1, &mut self.v.layers[i].1);
        }
    }
}

/// The six networks and the three optimizers' moments while the dense update runs: the
/// agent's current state (its burn modules are brought up to date from it when read, see
/// `Agent::burn_current`).
#[derive(Debug)]
pub(super) struct DenseState {
    pub(super) actor: DenseMlp,
    pub(super) actor_target: DenseMlp,
    pub(super) critics: [DenseMlp; 2],
    pub(super) critic_targets: [DenseMlp; 2],
    pub(super) actor_opt: Moments,
    pub(super) critic_opts: [Moments; 2],
    /// One scratch space per thread.
    work: [Work; 2],
    /// The TD target `y` of B_A's rows.
    y: Vec<f32>,
}

impl DenseState {
    pub(super) fn new(actor: DenseMlp, actor_target: DenseMlp, critics: [DenseMlp; 2], critic_targets: [DenseMlp; 2], actor_opt: Moments, critic_opts: [Moments; 2]) -> Self {
        DenseState { actor, actor_target, critics, critic_targets, actor_opt, critic_opts, work: Default::default(), y: Vec::new() }
    }
}

/// One thread's buffers, kept from one update to the next.
#[derive(Debug, Default)]
struct Work {
    actor: Trace,
    critic: [Trace; 2],
    q: Vec<f32>,
    d_out: Vec<f32>,
    d_act: Vec<f32>,
    d_mu: Vec<f32>,
    mu: Vec<f32>,
    second: Vec<bool>,
    actor_grads: Grads,
    critic_grads: Grads,
}

/// The part of an update a thread needs to read: sizes, hyper-parameters and the batches.
struct Ctx<'a> {
    obs: usize,
    act: usize,
    twin: bool,
    td3: bool,
    gamma: f32,
    noise_clip: f32,
    norm: Option<&'a InputScale>,
    agent: &'a Batch,
    expert: &'a Batch,
    /// Expert rows in the critics' and the actor's passes (0 without AWET).
    n_e: usize,
}

impl Ctx<'_> {
    /// Row `r` of `obs` as the networks take it, into `dst`.
    fn state(&self, obs: &[f32], r: usize, dst: &mut [f32]) {
        let src = &obs[r * self.obs..(r + 1) * self.obs];
        match self.norm {
            None => dst.copy_from_slice(src),
            Some(n) => dst.iter_mut().zip(src).zip(n.mean.iter().zip(&n.scale)).for_each(|((d, v), (m, s))| *d = (v - m) / s),
        }
    }

    /// Fills a critic input `[s | a]` with B_A's rows `ra` then B_E's rows `re` (states and the
    /// batches' own actions).
    fn critic_input(&self, t: &mut Trace, net: &DenseMlp, ra: std::ops::Range<usize>, re: std::ops::Range<usize>) {
        let (o, a) = (self.obs, self.act);
        let rows = ra.len() + re.len();
        let x = t.input(net, rows);
        let sources = ra.map(|r| (self.agent, r)).chain(re.map(|r| (self.expert, r)));
        for (row, (b, r)) in x.chunks_exact_mut(o + a).zip(sources) {
            self.state(&b.obs, r, &mut row[..o]);
            row[o..].copy_from_slice(&b.act[r * a..(r + 1) * a]);
        }
    }
}

/// The target's rows `rows` of B_A: `y = r + γ (1 − d) min_i Q_φ'i(s', a')` (DDPG: critic 1's
/// target alone), `a'` the target actor's action with TD3's clipped noise.
fn target_rows(c: &Ctx, actor_target: &DenseMlp, critic_targets: &[DenseMlp; 2], w: &mut Work, rows: std::ops::Range<usize>, noise: &[f32], y: &mut [f32]) {
    let (o, a, n) = (c.obs, c.act, rows.len());
    if n == 0 {
        return;
    }
    let x = w.actor.input(actor_target, n);
    for (dst, r) in x.chunks_exact_mut(o).zip(rows.clone()) {
        c.state(&c.agent.next_obs, r, dst);
    }
    actor_target.forward(&mut w.actor);
    let critic_in = w.critic[0].input(&critic_targets[0], n);
    for (k, (row, r)) in critic_in.chunks_exact_mut(o + a).zip(rows.clone()).enumerate() {
        c.state(&c.agent.next_obs, r, &mut row[..o]);
        let head = &w.actor.output()[k * a..(k + 1) * a];
        for (j, dst) in row[o..].iter_mut().enumerate() {
            let mu = head[j].tanh();
            *dst = if c.td3 {
                let eps = noise[r * a + j].clamp(-c.noise_clip, c.noise_clip);
                (mu + eps).clamp(-1.0, 1.0)
            } else {
                mu
            };
        }
    }
    critic_targets[0].forward(&mut w.critic[0]);
    w.q.clear();
    w.q.extend_from_slice(w.critic[0].output());
    if c.twin {
        // The second target critic reads the same inputs.
        let [t0, t1] = &mut w.critic;
        t1.input(&critic_targets[1], n).copy_from_slice(t0.input(&critic_targets[0], n));
        critic_targets[1].forward(t1);
        w.q.iter_mut().zip(t1.output()).for_each(|(q1, &q2)| *q1 = q1.min(q2));
    }
    for ((y, &q), r) in y.iter_mut().zip(&w.q).zip(rows) {
        let (rew, done) = (c.agent.rew[r], c.agent.done[r]);
        // burn's order: r + ((1 − d) · q) · γ.
        *y = rew + ((1.0 - done) * q) * c.gamma;
    }
}

/// One critic's forward pass over B_A's rows then B_E's (trace kept for its backward).
#[derive(Debug, Clone, Copy)]
struct CriticStats {
    q_mean_a: f64,
    q_mean_e: f64,
    l_ba: f64,
    l_be: f64,
}

fn critic_forward(c: &Ctx, net: &DenseMlp, w: &mut Work, y: &[f32]) -> CriticStats {
    let (n_a, n_e) = (c.agent.len, c.n_e);
    let t = &mut w.critic[0];
    c.critic_input(t, net, 0..n_a, 0..n_e);
    net.forward(t);
    let q = t.output();
    let (qa, qe) = q.split_at(n_a);
    let mean = |v: &mut dyn Iterator<Item = f64>, n: usize| v.sum::<f64>() / n as f64;
    // Squares in f32, as burn's: one that overflows makes the loss infinite.
    let sq = |q: f32, y: f32| ((q - y) * (q - y)) as f64;
    let l_ba = mean(&mut qa.iter().zip(y).map(|(&q, &y)| sq(q, y)), n_a);
    let (l_be, q_mean_e) = if n_e > 0 {
        (mean(&mut qe.iter().zip(&c.expert.q_e).map(|(&q, &g)| sq(q, g)), n_e), mean(&mut qe.iter().map(|&q| q as f64), n_e))
    } else {
        (f64::NAN, f64::NAN)
    };
    // As f32, as burn's losses are: an overflow reads as infinite.
    let f = |v: f64| v as f32 as f64;
    CriticStats { q_mean_a: f(mean(&mut qa.iter().map(|&q| q as f64), n_a)), q_mean_e: f(q_mean_e), l_ba: f(l_ba), l_be: f(l_be) }
}

/// Backward of one critic's loss `w_a · L_BA + w_e · L_BE` from its last forward pass, and
/// its Adam step.
fn critic_backward(c: &Ctx, net: &mut DenseMlp, opt: &mut Moments, w: &mut Work, y: &[f32], (w_a, w_e): (f64, f64), lr: f64) {
    let (n_a, n_e) = (c.agent.len, c.n_e);
    let Work { critic, d_out, critic_grads, .. } = w;
    let t = &mut critic[0];
    d_out.clear();
    let (ka, ke) = ((2.0 * w_a / n_a as f64) as f32, if n_e > 0 { (2.0 * w_e / n_e as f64) as f32 } else { 0.0 });
    let q = t.output();
    d_out.extend(q[..n_a].iter().zip(y).map(|(&q, &y)| ka * (q - y)));
    d_out.extend(q[n_a..].iter().zip(&c.expert.q_e).map(|(&q, &g)| ke * (q - g)));
    if critic_grads.layers.is_empty() {
        *critic_grads = Grads::zeros_like(net);
    }
    net.backward(t, d_out, Some(critic_grads), None);
    opt.step(net, critic_grads, lr);
}

/// The actor loss's coefficients (see [`actor_share`]).
#[derive(Debug, Clone, Copy)]
struct ActorTerms {
    /// Of each B_A row's Q, and each B_E row's.
    q_a: f32,
    q_e: f32,
    /// Of each B_E row's squared action error.
    bc: f32,
    /// The Q terms take the minimum of the twin critics (paper preset, TD3) or critic 1's.
    min_of_twins: bool,
}

/// One share of the actor step: B_A's rows `ra` and B_E's rows `re`. Writes the actor's
/// gradients of the loss's share into `w.actor_grads` and returns the share's value.
fn actor_share(c: &Ctx, actor_net: &DenseMlp, critic_nets: &[DenseMlp; 2], w: &mut Work, ra: std::ops::Range<usize>, re: std::ops::Range<usize>, k: ActorTerms) -> f64 {
    let (o, a) = (c.obs, c.act);
    let (na, ne) = (ra.len(), re.len());
    let rows = na + ne;
    let Work { actor, critic, q, d_out, d_act, d_mu, mu, second, actor_grads, .. } = w;
    if actor_grads.layers.is_empty() {
        *actor_grads = Grads::zeros_like(actor_net);
    }
    if rows == 0 {
        actor_grads.layers.iter_mut().for_each(|(w, b)| {
            w.fill(0.0);
            b.fill(0.0);
        });
        return 0.0;
    }
    // Row k of the share: B_A's rows `ra`, then B_E's rows `re`.
    let source = |k: usize| if k < na { (c.agent, ra.start + k) } else { (c.expert, re.start + k - na) };
    for (k, dst) in actor.input(actor_net, rows).chunks_exact_mut(o).enumerate() {
        let (b, r) = source(k);
        c.state(&b.obs, r, dst);
    }
    actor_net.forward(actor);
    mu.clear();
    mu.extend(actor.output().iter().map(|h| h.tanh()));
    let critics = if k.min_of_twins { 2 } else { 1 };
    for (i, t) in critic.iter_mut().enumerate().take(critics) {
        let states = actor.filled_input();
        let x = t.input(&critic_nets[i], rows);
        for (row, (state, m)) in x.chunks_exact_mut(o + a).zip(states.chunks_exact(o).zip(mu.chunks_exact(a))) {
            row[..o].copy_from_slice(state);
            row[o..].copy_from_slice(m);
        }
        critic_nets[i].forward(t);
    }
    // Each row's Q (the minimum of the twins where the loss takes it) and its coefficient.
    let coef = |row: usize| if row < na { k.q_a } else { k.q_e };
    q.clear();
    q.extend_from_slice(critic[0].output());
    second.clear();
    second.resize(rows, false);
    if critics == 2 {
        for ((q1, &q2), f) in q.iter_mut().zip(critic[1].output()).zip(second.iter_mut()) {
            if q2 < *q1 {
                *q1 = q2;
                *f = true;
            }
        }
    }
    let mut loss: f64 = q.iter().enumerate().map(|(row, &qv)| (coef(row) * qv) as f64).sum();
    d_mu.clear();
    d_mu.resize(rows * a, 0.0);
    for (i, t) in critic.iter_mut().enumerate().take(critics) {
        d_out.clear();
        d_out.extend((0..rows).map(|row| if second[row] == (i == 1) { coef(row) } else { 0.0 }));
        d_act.resize(rows * a, 0.0);
        critic_nets[i].backward(t, d_out, None, Some((o..o + a, d_act)));
        d_mu.iter_mut().zip(d_act.iter()).for_each(|(d, g)| *d += g);
    }
    // Behaviour cloning on B_E's rows: bc · ‖μ − a‖².
    for k_row in na..rows {
        let (b, r) = source(k_row);
        for j in 0..a {
            let e = mu[k_row * a + j] - b.act[r * a + j];
            loss += (k.bc * e * e) as f64;
            d_mu[k_row * a + j] += k.bc * 2.0 * e;
        }
    }
    // Through tanh: d head = d μ · (1 − μ²).
    d_mu.iter_mut().zip(mu.iter()).for_each(|(d, m)| *d *= 1.0 - m * m);
    actor_net.backward(actor, d_mu, Some(actor_grads), None);
    loss
}

impl Agent {
    /// Whether this agent's updates run on the dense networks.
    pub(super) fn dense_covers(&self) -> bool {
        self.cfg.network.update == UpdatePath::Dense && matches!(self.cfg.algo, Algo::Td3 | Algo::Ddpg) && self.cfg.rlfd.method == Rlfd::None
    }

    /// One online update on the dense networks: what [`Agent::update_rows`] does for TD3 and
    /// DDPG with or without AWET.
    pub(super) fn update_dense(&mut self, agent: &Batch, expert: &Batch) -> UpdateMetrics {
        let mut d = match self.dense.take() {
            Some(d) => d,
            None => self.dense_from_burn(),
        };
        let m = self.dense_step(&mut d, agent, expert);
        self.dense = Some(d);
        m
    }

    fn dense_step(&mut self, d: &mut DenseState, agent: &Batch, expert: &Batch) -> UpdateMetrics {
        let on = self.cfg.online.clone();
        let aw = self.cfg.awet.clone();
        let twin = self.twin();
        let td3 = self.cfg.algo == Algo::Td3;
        let n_a = agent.len;
        let parallel = self.threads > 1;
        // The target smoothing noise, drawn as the burn path draws it.
        if td3 {
            self.draw_normal(n_a, on.target_noise);
        }
        let noise = std::mem::take(&mut self.noise);
        let c = Ctx {
            obs: self.obs_dim,
            act: self.act_dim,
            twin,
            td3,
            gamma: on.gamma as f32,
            noise_clip: on.target_noise_clip as f32,
            norm: self.obs_norm.as_ref(),
            agent,
            expert,
            n_e: if aw.enabled { expert.len } else { 0 },
        };

        // The target, in halves of B_A's rows.
        let mut y = std::mem::take(&mut d.y);
        y.resize(n_a, 0.0);
        {
            let h = n_a / 2;
            let (y1, y2) = y.split_at_mut(h);
            let [w1, w2] = &mut d.work;
            let (actor, critics) = (&d.actor_target, &d.critic_targets);
            both(parallel, || target_rows(&c, actor, critics, w1, 0..h, &noise, y1), || target_rows(&c, actor, critics, w2, h..n_a, &noise, y2));
        }
        self.noise = noise;

        // Each critic's forward pass (critic i on thread i).
        let stats = {
            let [c1, c2] = &d.critics;
            let [w1, w2] = &mut d.work;
            let y = &y;
            if twin {
                let (a, b) = both(parallel, || critic_forward(&c, c1, w1, y), || critic_forward(&c, c2, w2, y));
                [a, b]
            } else {
                let a = critic_forward(&c, c1, w1, y);
                [a, a]
            }
        };

        let mut m = UpdateMetrics::default();
        let q_means_a = [stats[0].q_mean_a, stats[1].q_mean_a];
        // Each critic's loss value and the weights of its L_BA and L_BE.
        let (losses, weights): ([f64; 2], [(f64, f64); 2]) = if aw.enabled {
            let k = if q_means_a[0] <= q_means_a[1] { 0 } else { 1 };
            (m.q_agent, m.q_expert) = (stats[k].q_mean_a, stats[k].q_mean_e);
            let adv = awet::advantage_of(aw.advantage, m.q_agent, m.q_expert, || (stats[k].l_ba, stats[k].l_be));
            if let Some(a) = adv {
                (m.a_a, m.a_a_out_of_range) = (a.value, a.out_of_range);
            }
            let w = adv.map(|a| a.value);
            let c_clip = aw.clip.then_some(aw.c_clip);
            match self.cfg.preset {
                Preset::Paper => {
                    let (wa, we) = w.map_or((1.0, 1.0), |w| (w, 1.0 - w));
                    let one = |s: &CriticStats| {
                        let (l_ba, live) = clip(s.l_ba, c_clip.map(|c| (-c, c)));
                        ((wa as f32 * l_ba as f32 + we as f32 * s.l_be as f32) as f64, (if live { wa } else { 0.0 }, we))
                    };
                    let (a, b) = (one(&stats[0]), one(&stats[1]));
                    ([a.0, b.0], [a.1, b.1])
                }
                Preset::Reference => {
                    let (wa, we) = match w {
                        Some(w) => (w * (1.0 - aw.c_e), (1.0 - w) * aw.c_e),
                        None => (1.0 - aw.c_e, aw.c_e),
                    };
                    let (sum_a, sum_e) = if twin { (stats[0].l_ba + stats[1].l_ba, stats[0].l_be + stats[1].l_be) } else { (stats[0].l_ba, stats[0].l_be) };
                    let (l_a, live) = clip(sum_a, c_clip.map(|c| (0.0, c)));
                    let v = (wa as f32 * l_a as f32 + we as f32 * sum_e as f32) as f64;
                    let wts = (if live { wa } else { 0.0 }, we);
                    ([v, v], [wts, wts])
                }
            }
        } else {
            m.q_agent = q_means_a[0].min(q_means_a[1]);
            let l = [stats[0].l_ba, stats[1].l_ba];
            (if twin { l } else { [l[0], l[0]] }, [(1.0, 0.0), (1.0, 0.0)])
        };
        let lr = self.cfg.network.lr;
        m.critic_loss = losses;
        if losses.iter().all(|v| v.is_finite()) {
            let [c1, c2] = &mut d.critics;
            let [o1, o2] = &mut d.critic_opts;
            let [w1, w2] = &mut d.work;
            let (c, y) = (&c, &y);
            if twin {
                both(parallel, || critic_backward(c, c1, o1, w1, y, weights[0], lr), || critic_backward(c, c2, o2, w2, y, weights[1], lr));
            } else {
                critic_backward(c, c1, o1, w1, y, weights[0], lr);
            }
        }
        d.y = y;
        self.updates += 1;
        if !m.critic_loss.iter().all(|v| v.is_finite()) {
            m.skipped = true;
            return m;
        }

        let delay = if td3 { on.policy_delay as u64 } else { 1 };
        if !self.updates.is_multiple_of(delay) {
            return m;
        }
        let q_scale = if aw.enabled && m.q_expert.is_finite() {
            let n_e = expert.len as f64;
            aw.q_norm.factor((n_a as f64 * m.q_agent.abs() + n_e * m.q_expert.abs()) / (n_a as f64 + n_e))
        } else {
            1.0
        };
        let n_e = c.n_e;
        let terms = match (aw.enabled, self.cfg.preset) {
            (false, _) => ActorTerms { q_a: (-1.0 / n_a as f64) as f32, q_e: 0.0, bc: 0.0, min_of_twins: false },
            (true, Preset::Paper) => ActorTerms {
                q_a: (-q_scale / n_a as f64) as f32,
                q_e: (-(1.0 - aw.c_l) * q_scale / n_e as f64) as f32,
                bc: (aw.c_l / n_e as f64) as f32,
                min_of_twins: twin,
            },
            (true, Preset::Reference) => ActorTerms {
                q_a: (-1e-3 * (1.0 - aw.c_e) / n_a as f64) as f32,
                q_e: (-1e-3 * aw.c_e / n_e as f64) as f32,
                bc: (aw.c_e / (n_e * self.act_dim) as f64 / n_e as f64) as f32,
                min_of_twins: false,
            },
        };
        let (h_a, h_e) = (n_a / 2, n_e / 2);
        let (v1, v2) = {
            let [w1, w2] = &mut d.work;
            let (actor, critics) = (&d.actor, &d.critics);
            both(parallel, || actor_share(&c, actor, critics, w1, 0..h_a, 0..h_e, terms), || actor_share(&c, actor, critics, w2, h_a..n_a, h_e..n_e, terms))
        };
        let loss = ((v1 + v2) as f32) as f64;
        m.actor_loss = Some(loss);
        if !loss.is_finite() {
            m.skipped = true;
            return m;
        }
        {
            let [w1, w2] = &mut d.work;
            w1.actor_grads.add(&w2.actor_grads);
        }
        let tau = on.tau;
        let DenseState { actor, actor_target, critics, critic_targets, actor_opt, work, .. } = d;
        let g = &work[0].actor_grads;
        let [ct1, ct2] = critic_targets;
        let [c1, c2] = &*critics;
        both(
            parallel,
            || {
                actor_opt.step(actor, g, lr);
                polyak(actor_target, actor, tau);
            },
            || {
                polyak(ct1, c1, tau);
                if twin {
                    polyak(ct2, c2, tau);
                }
            },
        );
        m
    }
}

/// `(clamped value, whether the gradient passes)` of a loss clipped to `bounds`.
fn clip(v: f64, bounds: Option<(f64, f64)>) -> (f64, bool) {
    match bounds {
        Some((lo, hi)) => (v.clamp(lo, hi), (lo..=hi).contains(&v)),
        None => (v, true),
    }
}

/// `φ' ← (1 − τ) φ' + τ φ`, in burn's order and precision (`t · (1 − τ) + s · τ` in f32).
fn polyak(target: &mut DenseMlp, source: &DenseMlp, tau: f64) {
    let (keep, take) = ((1.0 - tau) as f32, tau as f32);
    for (t, s) in target.layers.iter_mut().zip(&source.layers) {
        t.w.iter_mut().zip(&s.w).for_each(|(t, s)| *t = *t * keep + *s * take);
        t.b.iter_mut().zip(&s.b).for_each(|(t, s)| *t = *t * keep + *s * take);
    }
}
