//! AWET's equations (Mohtasib et al. 2022; spec §2–§4), one function each, with no I/O, logging
//! or configuration. Tensors: `[batch, 1]` columns unless said otherwise; losses are `[1]`.

use awet_common::mlp::Head;
use burn::tensor::Tensor;

/// Monte-Carlo returns of one episode, backwards (eq. 1); `after` is the return after its last
/// step (eq. 1: 0, so that `Q_E = r` there).
///
/// ```text
/// Q_E(s_t, a_t) = r_t + γ (1 − d_t) Q_E(s_{t+1}, a_{t+1}),    Q_E = r at the last step     (1)
/// ```
pub fn mc_returns(rewards: &[f64], dones: &[bool], gamma: f64, after: f64) -> Vec<f64> {
    let mut q = vec![0.0; rewards.len()];
    let mut next = after;
    for t in (0..rewards.len()).rev() {
        q[t] = rewards[t] + gamma * (1.0 - dones[t] as u8 as f64) * next;
        next = q[t];
    }
    q
}

/// TD3's target action with clipped smoothing noise (spec §3).
///
/// ```text
/// a' = clip(μθ'(s') + clip(ε, −c, c), −1, 1),    ε ~ N(0, σ̃)
/// ```
/// # Shapes
/// `mu_next`, `noise`: `[batch, act]`
pub fn target_action(mu_next: Tensor<2>, noise: Tensor<2>, c: f64) -> Tensor<2> {
    (mu_next + noise.clamp(-c, c)).clamp(-1.0, 1.0)
}

/// TD3's clipped double-Q target (spec §3), computed without gradient.
///
/// ```text
/// y = r + γ (1 − d) min_i Q_φ'i(s', a')
/// ```
pub fn td3_target(r: Tensor<2>, done: Tensor<2>, q1_next: Tensor<2>, q2_next: Tensor<2>, gamma: f64) -> Tensor<2> {
    ddpg_target(r, done, q1_next.min_pair(q2_next), gamma)
}

/// DDPG's target with its one target critic (and `a' = μθ'(s')`, no smoothing), without gradient.
///
/// ```text
/// y = r + γ (1 − d) Q_φ'(s', a')
/// ```
pub fn ddpg_target(r: Tensor<2>, done: Tensor<2>, q_next: Tensor<2>, gamma: f64) -> Tensor<2> {
    let not_done = done.neg().add_scalar(1.0);
    (r + not_done.mul(q_next).mul_scalar(gamma)).detach()
}

/// The agent advantage of one update, with its diagnostics.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AgentAdvantage {
    /// The weight used, in `[0, 1]`.
    pub value: f64,
    /// The ratio before guarding and clamping.
    pub raw: f64,
    /// The raw ratio was outside `[0, 1]`, or its denominator was near 0.
    pub out_of_range: bool,
}

/// Denominators smaller than this (in absolute value) give `A_A = 0.5`.
pub const ADVANTAGE_EPS: f64 = 1e-8;

/// Agent advantage (eq. 7) from the batch means of the critic with the lowest mean Q, as plain
/// numbers (no gradient flows through it).
///
/// ```text
/// A_A = mean_{B_A} Q(s, a) / (mean_{B_A} Q(s, a) + mean_{B_E} Q(s, a))                        (7)
/// ```
/// The paper assumes all rewards share one sign (here all are ≤ 0). A denominator within
/// [`ADVANTAGE_EPS`] of 0 gives 0.5; a ratio outside `[0, 1]` is clamped and flagged.
pub fn agent_advantage(q_agent: f64, q_expert: f64) -> AgentAdvantage {
    ratio(q_agent, q_agent + q_expert)
}

/// The Table III alternative: the agent's share of the two TD losses, `L_BA / (L_BA + L_BE)`.
pub fn agent_advantage_loss_ratio(l_ba: f64, l_be: f64) -> AgentAdvantage {
    ratio(l_ba, l_ba + l_be)
}

/// The Table III alternative: a softmax of the mean Qs, `e^{Q_A} / (e^{Q_A} + e^{Q_E})`.
pub fn agent_advantage_softmax(q_agent: f64, q_expert: f64) -> AgentAdvantage {
    // Shifted by the larger mean, so neither exponential overflows.
    let m = q_agent.max(q_expert);
    ratio((q_agent - m).exp(), (q_agent - m).exp() + (q_expert - m).exp())
}

/// The agent advantage `kind` of one update (`None` for `awet.advantage = "none"`), from the
/// mean Qs of the critic with the lowest mean Q on B_A; `losses` gives that critic's L_BA and
/// L_BE, asked for only by the loss ratio.
pub fn advantage_of(kind: crate::config::Advantage, q_agent: f64, q_expert: f64, losses: impl FnOnce() -> (f64, f64)) -> Option<AgentAdvantage> {
    use crate::config::Advantage;
    match kind {
        Advantage::Eq7 => Some(agent_advantage(q_agent, q_expert)),
        Advantage::LossRatio => {
            let (l_ba, l_be) = losses();
            Some(agent_advantage_loss_ratio(l_ba, l_be))
        }
        Advantage::Softmax => Some(agent_advantage_softmax(q_agent, q_expert)),
        Advantage::None => None,
    }
}

fn ratio(num: f64, den: f64) -> AgentAdvantage {
    if !num.is_finite() || !den.is_finite() || den.abs() < ADVANTAGE_EPS {
        return AgentAdvantage { value: 0.5, raw: f64::NAN, out_of_range: true };
    }
    let raw = num / den;
    AgentAdvantage { value: raw.clamp(0.0, 1.0), raw, out_of_range: !(0.0..=1.0).contains(&raw) }
}

/// A loss clipped to `[lo, hi]`: its value is clamped and its gradient is zero outside.
pub fn clip_loss(loss: Tensor<1>, lo: f64, hi: f64) -> Tensor<1> {
    loss.clamp(lo, hi)
}

/// The paper's critic loss for one critic (eq. 11), from its TD loss on B_A (eq. 8) and its
/// Monte-Carlo loss on B_E (eq. 10).
///
/// ```text
/// L_φi = A_A · clip(L_BA,i, −C_clip, C_clip) + (1 − A_A) · L_BE,i                            (11)
/// AA off:     clip(L_BA,i) + L_BE,i;        C_clip off: no clip
/// ```
pub fn critic_loss_paper(l_ba: Tensor<1>, l_be: Tensor<1>, a_a: Option<f64>, c_clip: Option<f64>) -> Tensor<1> {
    let l_ba = match c_clip {
        Some(c) => clip_loss(l_ba, -c, c),
        None => l_ba,
    };
    match a_a {
        Some(w) => l_ba.mul_scalar(w) + l_be.mul_scalar(1.0 - w),
        None => l_ba + l_be,
    }
}

/// The reference code's critic loss (spec §4), from the TD and Monte-Carlo losses summed over
/// both critics.
///
/// ```text
/// L = A_A (1 − C_e) clip(Σ_i MSE_i(B_A), 0, C_clip) + (1 − A_A) C_e Σ_i MSE_i(B_E)
/// AA off: (1 − C_e) clip(L_A) + C_e L_E
/// ```
pub fn critic_loss_reference(l_a: Tensor<1>, l_e: Tensor<1>, a_a: Option<f64>, c_e: f64, c_clip: Option<f64>) -> Tensor<1> {
    let l_a = match c_clip {
        Some(c) => clip_loss(l_a, 0.0, c),
        None => l_a,
    };
    let (wa, we) = match a_a {
        Some(w) => (w * (1.0 - c_e), (1.0 - w) * c_e),
        None => (1.0 - c_e, c_e),
    };
    l_a.mul_scalar(wa) + l_e.mul_scalar(we)
}

/// The paper's actor loss (eq. 14).
///
/// ```text
/// L_θ = −(1 − C_l) L_QE + C_l L_BC − L_QA                                                     (14)
/// L_QA = mean_{B_A} min_i Q_φi(s, μθ(s)),  L_QE = mean_{B_E} min_i Q_φi(s, μθ(s)),
/// L_BC = mean_{B_E} ‖μθ(s) − a‖²
/// ```
pub fn actor_loss_paper(l_qa: Tensor<1>, l_qe: Tensor<1>, l_bc: Tensor<1>, c_l: f64) -> Tensor<1> {
    l_qe.mul_scalar(-(1.0 - c_l)) + l_bc.mul_scalar(c_l) - l_qa
}

/// The reference code's actor loss (spec §4), with critic 1 only.
///
/// ```text
/// L = 1e-3 (1 − C_e) (−mean Q1(s_a, μ(s_a))) + C_e (1e-3 (−mean Q1(s_e, μ(s_e))) + MSE(μ(s_e), a_e) / N_e)
/// ```
/// `mse_e` averages over batch and action dimensions.
pub fn actor_loss_reference(q1_agent: Tensor<1>, q1_expert: Tensor<1>, mse_e: Tensor<1>, c_e: f64, n_e: usize) -> Tensor<1> {
    q1_agent.mul_scalar(-1e-3 * (1.0 - c_e)) + (q1_expert.mul_scalar(-1e-3) + mse_e.div_scalar(n_e as f64)).mul_scalar(c_e)
}

/// Critic pre-training (eq. 2) for one critic.
///
/// ```text
/// L_φi = mean_{B_E} (Q_φi(s, a) − Q_E(s, a))² + λ1 · L2(φi)                                   (2)
/// ```
pub fn critic_pretrain_loss(mse: Tensor<1>, l2: Tensor<1>, lambda1: f64) -> Tensor<1> {
    mse + l2.mul_scalar(lambda1)
}

/// Actor pre-training (eq. 4, 5).
///
/// ```text
/// L_θ = −(1 − C_l) L_Q + C_l L_BC + λ2 · L2(θ),   L_Q = mean_{B_E} min_i Q_φi(s, μθ(s))        (5)
/// ```
pub fn actor_pretrain_loss_paper(l_q: Tensor<1>, l_bc: Tensor<1>, l2: Tensor<1>, c_l: f64, lambda2: f64) -> Tensor<1> {
    l_q.mul_scalar(-(1.0 - c_l)) + l_bc.mul_scalar(c_l) + l2.mul_scalar(lambda2)
}

/// The reference code's actor pre-training: `1e-3 (−mean Q1(s, μ(s))) + MSE(μ(s), a) / 100`
/// (`C_l` and the L2 term have no effect there).
pub fn actor_pretrain_loss_reference(q1: Tensor<1>, mse: Tensor<1>) -> Tensor<1> {
    q1.mul_scalar(-1e-3) + mse.div_scalar(100.0)
}

/// A Gaussian policy's draw on a batch: SAC's tanh-Gaussian (Haarnoja et al. 2018, "Soft
/// Actor-Critic Algorithms and Applications", appendix C) or the unsquashed Gaussian of AWAC's
/// reference implementations ([`Head`]).
#[derive(Debug, Clone)]
pub struct PolicyDraw {
    /// `a = tanh(m + σ ε)` or `clip(tanh(m) + σ ε, −1, 1)`, `[batch, act]`: reparameterized,
    /// so gradients reach `m` and `σ`.
    pub action: Tensor<2>,
    /// `log π(a|s)`, `[batch, 1]`.
    pub log_prob: Tensor<2>,
    /// The deterministic action `tanh(m)`, `[batch, act]`.
    pub mean_action: Tensor<2>,
}

/// The policy's last layer `[m, log σ]` (`[batch, 2 act]`) and standard normal `eps`
/// (`[batch, act]`) give:
///
/// ```text
/// u = m + σ ε,   a = tanh(u),   log σ clamped to [−20, 2]
/// log π(a|s) = Σ_j [ −ε_j²/2 − log σ_j − ½ log 2π − log(1 − a_j² + 10⁻⁶) ]
/// ```
pub fn tanh_gaussian(head: Tensor<2>, eps: Tensor<2>, act: usize) -> PolicyDraw {
    let (mean, log_std) = mean_log_std(head, act);
    let action = (mean.clone() + log_std.clone().exp() * eps.clone()).tanh();
    PolicyDraw { log_prob: squashed_log_density(eps, log_std, action.clone()), action, mean_action: mean.tanh() }
}

/// The unsquashed Gaussian's `[mean, log σ]` from the last layer `[m, ℓ]`: `tanh(m)` and
/// [`awet_common::mlp::gaussian_log_std`]`(ℓ)`.
fn unsquashed_mean_log_std(head: Tensor<2>, act: usize) -> (Tensor<2>, Tensor<2>) {
    let (lo, hi) = awet_common::mlp::GAUSSIAN_LOG_STD_RANGE;
    let log_std = burn::tensor::activation::sigmoid(head.clone().narrow(1, act, act)).mul_scalar(hi - lo).add_scalar(lo);
    (head.narrow(1, 0, act).tanh(), log_std)
}

/// `Σ_j [log N(ε_j; 0, 1) − log σ_j]`: the density of `mean + σ ε`.
fn gaussian_log_density(eps: Tensor<2>, log_std: Tensor<2>) -> Tensor<2> {
    (eps.square().mul_scalar(-0.5) - log_std).sub_scalar(0.5 * (2.0 * std::f64::consts::PI).ln()).sum_dim(1)
}

/// The unsquashed Gaussian ([`Head::Gaussian`]) on a batch:
///
/// ```text
/// μ = tanh(m),   log σ = −6 + 6 · sigmoid(ℓ),   a = clip(μ + σ ε, −1, 1)
/// log π = Σ_j [ −ε_j²/2 − log σ_j − ½ log 2π ]   (the density of the draw before the clip)
/// ```
pub fn gaussian(head: Tensor<2>, eps: Tensor<2>, act: usize) -> PolicyDraw {
    let (mean, log_std) = unsquashed_mean_log_std(head, act);
    let action = (mean.clone() + log_std.clone().exp() * eps.clone()).clamp(-1.0, 1.0);
    PolicyDraw { log_prob: gaussian_log_density(eps, log_std), action, mean_action: mean }
}

/// `log π(a|s)` of given actions under the unsquashed Gaussian: of `a` itself, no `atanh`.
pub fn gaussian_log_prob(head: Tensor<2>, a: Tensor<2>, act: usize) -> Tensor<2> {
    let (mean, log_std) = unsquashed_mean_log_std(head, act);
    let eps = (a - mean) / log_std.clone().exp();
    gaussian_log_density(eps, log_std)
}

/// A draw of the stochastic policy `form` ([`Head::TanhGaussian`] or [`Head::Gaussian`]).
pub fn draw(head: Tensor<2>, eps: Tensor<2>, act: usize, form: Head) -> PolicyDraw {
    match form {
        Head::Gaussian => gaussian(head, eps, act),
        _ => tanh_gaussian(head, eps, act),
    }
}

/// `log π(a|s)` of given actions under the stochastic policy `form`.
pub fn log_prob_of(head: Tensor<2>, a: Tensor<2>, act: usize, form: Head) -> Tensor<2> {
    match form {
        Head::Gaussian => gaussian_log_prob(head, a, act),
        _ => tanh_gaussian_log_prob(head, a, act),
    }
}

/// The policy head's `[mean, log σ]` halves, log σ clamped to [`awet_common::mlp::LOG_STD_RANGE`].
fn mean_log_std(head: Tensor<2>, act: usize) -> (Tensor<2>, Tensor<2>) {
    let (lo, hi) = awet_common::mlp::LOG_STD_RANGE;
    (head.clone().narrow(1, 0, act), head.narrow(1, act, act).clamp(lo, hi))
}

/// `Σ_j [log N(ε_j; 0, 1) − log σ_j − log(1 − a_j² + 10⁻⁶)]`: the density of `a = tanh(m + σ ε)`.
fn squashed_log_density(eps: Tensor<2>, log_std: Tensor<2>, a: Tensor<2>) -> Tensor<2> {
    let gauss = (eps.square().mul_scalar(-0.5) - log_std).sub_scalar(0.5 * (2.0 * std::f64::consts::PI).ln());
    let squash = a.square().neg().add_scalar(1.0 + 1e-6).log();
    (gauss - squash).sum_dim(1)
}

/// `log π(a|s)` of given actions `a` (`[batch, act]`, in (−1, 1)) under the tanh-Gaussian policy
/// whose last layer is `head`: `u = atanh(a)` (a clamped to ±(1 − 10⁻⁶)), then the density of
/// [`tanh_gaussian`] at `ε = (u − m) / σ`.
pub fn tanh_gaussian_log_prob(head: Tensor<2>, a: Tensor<2>, act: usize) -> Tensor<2> {
    let (mean, log_std) = mean_log_std(head, act);
    let a = a.clamp(-1.0 + 1e-6, 1.0 - 1e-6);
    // atanh(a) = ½ ln((1 + a) / (1 − a))
    let u = (a.clone().add_scalar(1.0) / a.clone().neg().add_scalar(1.0)).log().mul_scalar(0.5);
    let eps = (u - mean) / log_std.clone().exp();
    squashed_log_density(eps, log_std, a)
}

/// The largest weight of AWAC's clipped form (CORL's `exp_adv_max`).
pub const AWAC_EXP_MAX: f64 = 100.0;

/// AWAC's advantage weights (Nair et al. 2020, eq. 8), without gradient: normalized over the
/// batch as in the authors' code, or CORL's clipped exponential:
///
/// ```text
/// A(s, a) = Q(s, a) − Q(s, ã),  ã from π(s);     w = B · softmax_B(A / λ)   or   min(exp(A / λ), 100)
/// ```
pub fn awac_weights(q: Tensor<2>, q_pi: Tensor<2>, lambda: f64, form: crate::config::AwacWeights) -> Tensor<2> {
    let adv = (q - q_pi).detach().div_scalar(lambda);
    let rows = adv.dims()[0] as f64;
    match form {
        crate::config::AwacWeights::Softmax => burn::tensor::activation::softmax(adv, 0).mul_scalar(rows).detach(),
        crate::config::AwacWeights::ExpClip => adv.clamp_max(AWAC_EXP_MAX.ln()).exp().detach(),
    }
}

/// AWAC's actor loss, `−mean_B(w · log π(a|s))`, from the weights and the log-likelihood of the
/// batch's actions (for a deterministic policy, `−‖μθ(s) − a‖²`: a Gaussian of fixed variance,
/// up to scale and constant).
pub fn awac_actor_loss(weights: Tensor<2>, log_lik: Tensor<2>) -> Tensor<1> {
    (weights * log_lik).mean().neg()
}

/// SAC's soft target, without gradient (`a' ~ π(·|s')` from the current policy).
///
/// ```text
/// y = r + γ (1 − d) (min_i Q_φ'i(s', a') − α log π(a'|s'))
/// ```
pub fn sac_target(r: Tensor<2>, done: Tensor<2>, q1_next: Tensor<2>, q2_next: Tensor<2>, log_prob_next: Tensor<2>, alpha: f64, gamma: f64) -> Tensor<2> {
    ddpg_target(r, done, q1_next.min_pair(q2_next) - log_prob_next.mul_scalar(alpha), gamma)
}

/// SAC's actor loss, `mean (α log π(ã|s) − min_i Q_φi(s, ã))`, from its two means.
pub fn sac_actor_loss(q: Tensor<1>, log_prob: Tensor<1>, alpha: f64) -> Tensor<1> {
    log_prob.mul_scalar(alpha) - q
}

/// The gradient of SAC's temperature loss `J = −mean(log α · (log π + H̄))` with respect to
/// `log α` (`H̄` the target entropy, −|A|): `−(mean log π + H̄)`.
pub fn temperature_gradient(mean_log_prob: f64, target_entropy: f64) -> f64 {
    -(mean_log_prob + target_entropy)
}

/// Polyak averaging of one target parameter (spec §3).
///
/// ```text
/// φ' ← (1 − τ) φ' + τ φ
/// ```
pub fn polyak<const D: usize>(target: Tensor<D>, source: Tensor<D>, tau: f64) -> Tensor<D> {
    target.mul_scalar(1.0 - tau) + source.mul_scalar(tau)
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::{Device, TensorData};

    fn col(v: &[f32], d: &Device) -> Tensor<2> {
        Tensor::from_data(TensorData::new(v.to_vec(), [v.len(), 1]), d)
    }
    fn scalar(t: Tensor<1>) -> f64 {
        t.into_data().try_to_vec::<f32>().map(|v| v[0] as f64).unwrap_or(f64::NAN)
    }
    fn values(t: Tensor<2>) -> Vec<f32> {
        t.into_data().try_to_vec::<f32>().unwrap_or_default()
    }

    /// Eq. 1 by hand, γ = 0.5: rewards [−1, −2, −4] give [−1 − 0.5·4, −2 − 0.5·4, −4] with the
    /// middle step's return −4; a `done` stops the bootstrap.
    #[test]
    fn monte_carlo_returns() {
        assert_eq!(mc_returns(&[-1.0, -2.0, -4.0], &[false; 3], 0.5, 0.0), vec![-3.0, -4.0, -4.0]);
        // `online.q_e_tail = "hold"`: the last reward held forever, worth −4 / (1 − 0.5) = −8
        // after the last step.
        let hold = crate::config::QeTail::Hold.after(&[-1.0, -2.0, -4.0], 0.5);
        assert_eq!(hold, -8.0);
        assert_eq!(mc_returns(&[-1.0, -2.0, -4.0], &[false; 3], 0.5, hold), vec![-4.0, -6.0, -8.0]);
        assert_eq!(crate::config::QeTail::Eq1.after(&[-1.0, -2.0, -4.0], 0.5), 0.0);
        assert_eq!(mc_returns(&[-1.0, -2.0, -4.0], &[false, true, false], 0.5, 0.0), vec![-2.0, -2.0, -4.0]);
    }

    /// SAC's policy by hand: m = 0.5, σ = 0.5, ε = 1 give u = 1, a = tanh 1 and
    /// log π = −½ − ln ½ − ½ ln 2π − ln(1 − tanh² 1 + 10⁻⁶); a log σ of 5 is clamped to 2.
    #[test]
    fn tanh_gaussian_by_hand() {
        let d = Device::flex();
        let head = Tensor::from_data(TensorData::new(vec![0.5f32, 0.5f32.ln(), 0.0, 5.0], [2, 2]), &d);
        let p = tanh_gaussian(head, col(&[1.0, 1.0], &d), 1);
        let t1 = 1f64.tanh();
        let lp0 = -0.5 - 0.5f64.ln() - 0.5 * (2.0 * std::f64::consts::PI).ln() - (1.0 - t1 * t1 + 1e-6).ln();
        let (a, lp, m) = (values(p.action), values(p.log_prob), values(p.mean_action));
        assert!((a[0] as f64 - t1).abs() < 1e-6 && (lp[0] as f64 - lp0).abs() < 1e-5, "{a:?} {lp:?}");
        let t2 = (2f64.exp()).tanh();
        assert!((a[1] as f64 - t2).abs() < 1e-6, "σ = e² after the clamp: {a:?}");
        assert!((m[0] as f64 - 0.5f64.tanh()).abs() < 1e-6 && m[1] == 0.0);
    }

    /// SAC's soft target: the entropy bonus −α log π joins the minimum of the target critics;
    /// the temperature's gradient is positive (α shrinks) when the entropy exceeds its target.
    #[test]
    fn sac_target_and_temperature_by_hand() {
        let d = Device::flex();
        let y = sac_target(col(&[-1.0, -1.0], &d), col(&[0.0, 1.0], &d), col(&[-2.0, -3.0], &d), col(&[-4.0, -1.0], &d), col(&[-1.0, 5.0], &d), 0.5, 0.5);
        assert_eq!(values(y), vec![-1.0 + 0.5 * (-4.0 + 0.5), -1.0]);
        // Entropy −mean log π = 3 above the target −2: d J / d log α = −(−3 − 2) = 5 > 0.
        assert_eq!(temperature_gradient(-3.0, -2.0), 5.0);
        let loss = sac_actor_loss(Tensor::from_data(TensorData::new(vec![-4.0f32], [1]), &d), Tensor::from_data(TensorData::new(vec![-2.0f32], [1]), &d), 0.1);
        assert!((scalar(loss) - (0.1 * -2.0 + 4.0)).abs() < 1e-6);
    }

    /// The log-likelihood of given actions equals the sampled one at the same ε, and AWAC's
    /// weights are B · softmax(A / λ): advantages 0 and ln 3 with λ = 1 give 0.5 and 1.5.
    #[test]
    fn awac_pieces_by_hand() {
        let d = Device::flex();
        let head = Tensor::from_data(TensorData::new(vec![0.3f32, -0.7, -1.2, 0.4], [2, 2]), &d);
        let p = tanh_gaussian(head.clone(), col(&[0.8, -1.1], &d), 1);
        let again = values(tanh_gaussian_log_prob(head, p.action, 1));
        for (x, y) in again.iter().zip(values(p.log_prob)) {
            assert!((x - y).abs() < 1e-3, "{again:?} vs {y}");
        }
        let w = values(awac_weights(col(&[1.0, 1.0 + 3f32.ln()], &d), col(&[1.0, 1.0], &d), 1.0, crate::config::AwacWeights::Softmax));
        assert!((w[0] - 0.5).abs() < 1e-5 && (w[1] - 1.5).abs() < 1e-5, "{w:?}");
        // The clipped form: exp(A / λ) itself, at most 100 (A / λ = 10 gives 100, not e^10).
        let w = values(awac_weights(col(&[1.0 + 2f32.ln(), 11.0, 0.0], &d), col(&[1.0, 1.0, 1.0], &d), 1.0, crate::config::AwacWeights::ExpClip));
        assert!((w[0] - 2.0).abs() < 1e-5 && (w[1] - 100.0).abs() < 1e-3 && (w[2] - (-1f32).exp()).abs() < 1e-6, "{w:?}");
        // The unsquashed Gaussian: m = 0.5, ℓ = 0 (log σ = −3), ε = 1 give a = tanh ½ + e⁻³ and
        // log π = −½ + 3 − ½ ln 2π, the same from the action; a draw past 1 is clipped, not squashed.
        let g = Tensor::from_data(TensorData::new(vec![0.5f32, 0.0, 0.0, 1e3], [2, 2]), &d);
        let p = draw(g.clone(), col(&[1.0, 2.0], &d), 1, Head::Gaussian);
        let lp0 = -0.5 + 3.0 - 0.5 * (2.0 * std::f64::consts::PI).ln();
        let (a, lp, m) = (values(p.action), values(p.log_prob), values(p.mean_action));
        assert!((a[0] as f64 - (0.5f64.tanh() + (-3f64).exp())).abs() < 1e-6 && (lp[0] as f64 - lp0).abs() < 1e-5, "{a:?} {lp:?}");
        assert!(a[1] == 1.0 && m[1] == 0.0, "σ = 1, ε = 2: 2 clipped to 1: {a:?}");
        let again = values(log_prob_of(g.narrow(0, 0, 1), col(&[a[0]], &d), 1, Head::Gaussian));
        assert!((again[0] - lp[0]).abs() < 1e-4, "{again:?} vs {lp:?}");
        let l = awac_actor_loss(col(&[0.5, 1.5], &d), col(&[-2.0, -4.0], &d));
        assert!((scalar(l) - 3.5).abs() < 1e-6);
    }

    /// The TD3 target: min of the two target critics, not bootstrapped where done, and the
    /// smoothing noise clipped at c before the action is clipped to [−1, 1].
    #[test]
    fn td3_target_by_hand() {
        let d = Device::flex();
        let y = td3_target(col(&[-1.0, -1.0], &d), col(&[0.0, 1.0], &d), col(&[-2.0, -3.0], &d), col(&[-4.0, -1.0], &d), 0.5);
        assert_eq!(values(y), vec![-1.0 + 0.5 * -4.0, -1.0]);
        let a = target_action(col(&[0.9, 0.0, -0.2], &d), col(&[0.3, -2.0, 0.1], &d), 0.5);
        assert_eq!(values(a), vec![1.0, -0.5, -0.1]);
    }

    /// DDPG's target: the one target critic, not bootstrapped where done.
    #[test]
    fn ddpg_target_by_hand() {
        let d = Device::flex();
        let y = ddpg_target(col(&[-1.0, -1.0], &d), col(&[0.0, 1.0], &d), col(&[-2.0, -3.0], &d), 0.5);
        assert_eq!(values(y), vec![-1.0 + 0.5 * -2.0, -1.0]);
    }

    /// Eq. 7 on hand values, its guard near a zero denominator and the out-of-range flag.
    #[test]
    fn agent_advantage_and_guard() {
        let a = agent_advantage(-30.0, -10.0);
        assert!((a.value - 0.75).abs() < 1e-12 && !a.out_of_range);
        let g = agent_advantage(1e-10, -1e-10);
        assert_eq!((g.value, g.out_of_range), (0.5, true));
        let o = agent_advantage(-3.0, 1.0);
        assert_eq!((o.value, o.out_of_range), (1.0, true));
        assert!((agent_advantage_loss_ratio(1.0, 3.0).value - 0.25).abs() < 1e-12);
        assert!((agent_advantage_softmax(0.0, 0.0).value - 0.5).abs() < 1e-12);
        assert!((agent_advantage_softmax(-1000.0, -1001.0).value - 1.0 / (1.0 + (-1f64).exp())).abs() < 1e-12);
    }

    /// The clipped TD loss has zero gradient once it exceeds C_clip, and gradient 1 below.
    #[test]
    fn clipped_loss_gradient() {
        let d = Device::flex().autodiff();
        for (value, want) in [(5.0f32, 0.0f32), (0.5, 1.0)] {
            let x = Tensor::<1>::from_data(TensorData::new(vec![value], [1]), &d).require_grad();
            let loss = critic_loss_paper(x.clone(), x.clone().mul_scalar(0.0), None, Some(1.0));
            let grads = loss.backward();
            let g = x.grad(&grads).map(|g| g.into_data().try_to_vec::<f32>().unwrap_or_default());
            assert_eq!(g, Some(vec![want]), "value {value}");
        }
    }

    /// Eq. 11 and the reference critic loss on hand numbers.
    #[test]
    fn critic_losses_by_hand() {
        let d = Device::flex();
        let t = |v: f32| Tensor::<1>::from_data(TensorData::new(vec![v], [1]), &d);
        assert!((scalar(critic_loss_paper(t(4.0), t(2.0), Some(0.25), Some(3.0))) - (0.25 * 3.0 + 0.75 * 2.0)).abs() < 1e-6);
        assert!((scalar(critic_loss_paper(t(4.0), t(2.0), None, None)) - 6.0).abs() < 1e-6);
        let r = critic_loss_reference(t(4.0), t(2.0), Some(0.5), 0.4, Some(3.0));
        assert!((scalar(r) - (0.5 * 0.6 * 3.0 + 0.5 * 0.4 * 2.0)).abs() < 1e-6);
        assert!((scalar(critic_loss_reference(t(4.0), t(2.0), None, 0.4, None)) - (0.6 * 4.0 + 0.4 * 2.0)).abs() < 1e-6);
    }

    /// Eq. 14, the reference actor loss and both pre-training losses on hand numbers.
    #[test]
    fn actor_losses_by_hand() {
        let d = Device::flex();
        let t = |v: f32| Tensor::<1>::from_data(TensorData::new(vec![v], [1]), &d);
        let p = actor_loss_paper(t(-10.0), t(-4.0), t(0.5), 0.8);
        assert!((scalar(p) - (-(0.2) * -4.0 + 0.8 * 0.5 + 10.0)).abs() < 1e-5);
        let r = actor_loss_reference(t(-10.0), t(-4.0), t(0.5), 0.4, 40);
        assert!((scalar(r) - (1e-3 * 0.6 * 10.0 + 0.4 * (1e-3 * 4.0 + 0.5 / 40.0))).abs() < 1e-6);
        let pre = actor_pretrain_loss_paper(t(-4.0), t(0.5), t(2.0), 0.9, 0.005);
        assert!((scalar(pre) - (0.1 * 4.0 + 0.9 * 0.5 + 0.01)).abs() < 1e-6);
        let pre_r = actor_pretrain_loss_reference(t(-4.0), t(0.5));
        assert!((scalar(pre_r) - (4e-3 + 0.005)).abs() < 1e-7);
        let c = critic_pretrain_loss(t(1.5), t(2.0), 0.005);
        assert!((scalar(c) - 1.51).abs() < 1e-6);
    }

    /// Polyak averaging: τ = 0.25 moves a quarter of the way.
    #[test]
    fn polyak_by_hand() {
        let d = Device::flex();
        let p = polyak(col(&[0.0, 4.0], &d), col(&[4.0, 0.0], &d), 0.25);
        assert_eq!(values(p), vec![1.0, 3.0]);
    }
}
