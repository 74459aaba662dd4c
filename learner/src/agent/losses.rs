//! The pieces of an update's losses: the policy's actions on a batch, one critic's passes,
//! the actor loss (eq. 14 or the reference's) over a share of the batches, and their backward
//! steps.

use burn::optim::{GradientsParams, ModuleOptimizer};
use burn::tensor::Tensor;

use crate::awet;
use crate::config::{AwetConfig, Preset};
use crate::nets::{Actor, Critic};

/// The policy's actions on a batch: ã for the Q terms, the action for behaviour cloning, and
/// SAC's `log π(ã|s)` (`None` for the deterministic policies, where both actions are μθ(s)).
pub(super) struct PolicyActions {
    pub(super) q: Tensor<2>,
    pub(super) bc: Tensor<2>,
    pub(super) log_prob: Option<Tensor<2>>,
}

/// One critic's inputs for an update: B_A's states, actions and TD target, and with AWET B_E's
/// states, actions and Monte-Carlo returns.
pub(super) struct CriticInputs {
    pub(super) s_a: Tensor<2>,
    pub(super) a_a: Tensor<2>,
    pub(super) y: Tensor<2>,
    pub(super) expert: Option<(Tensor<2>, Tensor<2>, Tensor<2>)>,
    /// DDPGfD's n-step target on B_A and the weight λ1 of its loss, added to the 1-step loss.
    pub(super) y_n: Option<(Tensor<2>, f64)>,
    /// Prioritised replay's importance-sampling weights of B_A's rows (`[rows, 1]`): the TD
    /// losses become weighted means, and the pass returns each row's TD error.
    pub(super) row_weights: Option<Tensor<2>>,
}

/// One critic's forward passes: its TD loss on B_A, its Monte-Carlo loss on B_E (with AWET)
/// and the mean Q of each batch (NaN without B_E).
#[derive(Clone)]
pub(super) struct CriticPass {
    pub(super) l_ba: Tensor<1>,
    pub(super) l_be: Option<Tensor<1>>,
    pub(super) q_mean_a: f64,
    pub(super) q_mean_e: f64,
    /// `Q(s, a) − y` per B_A row, where the inputs carry row weights.
    pub(super) td: Option<Vec<f32>>,
}

/// One share of a deterministic actor step (TD3 and DDPG bases): some rows of B_A's states and
/// of B_E's states and actions, and the full sizes of both batches.
pub(super) struct ActorRows {
    pub(super) s_a: Tensor<2>,
    pub(super) expert: Option<(Tensor<2>, Tensor<2>)>,
    pub(super) n_a: usize,
    pub(super) n_e: usize,
    /// The factor of the critic's terms ([`crate::config::QNorm::factor`]).
    pub(super) q_scale: f64,
}

/// The actor loss's share over `x`'s rows, for TD3 and DDPG with or without AWET (eq. 14 or
/// the reference's): every mean over B_A or B_E is taken as the sum over these rows divided by
/// the batch's full size, and the losses are linear in those means, so the shares of disjoint
/// rows add up to the loss on the whole batches. `c2`: the twin critic, whose minimum with
/// `c1` the paper's loss takes (`None` for DDPG).
pub(super) fn actor_loss_share(actor: &Actor, c1: &Critic, c2: Option<&Critic>, x: &ActorRows, aw: &AwetConfig, preset: Preset) -> Tensor<1> {
    let mu_a = actor.forward(x.s_a.clone());
    let Some((s_e, a_e)) = x.expert.as_ref().filter(|_| aw.enabled) else {
        return c1.forward(x.s_a.clone(), mu_a).sum().div_scalar(x.n_a as f64).neg();
    };
    let mu_e = actor.forward(s_e.clone());
    let e = ExpertActions { s: s_e.clone(), a: a_e.clone(), q: mu_e.clone(), bc: mu_e };
    awet_actor_loss(c1, c2, x.s_a.clone(), mu_a, e, (x.n_a, x.n_e), x.q_scale, aw, preset)
}

/// `min(Q_φ1(s, a), Q_φ2(s, a))` with the twin `c2`, `Q_φ1(s, a)` without (DDPG).
pub(super) fn q_min(c1: &Critic, c2: Option<&Critic>, s: Tensor<2>, a: Tensor<2>) -> Tensor<2> {
    match c2 {
        Some(c2) => c1.forward(s.clone(), a.clone()).min_pair(c2.forward(s, a)),
        None => c1.forward(s, a),
    }
}

/// B_E's rows as an AWET actor loss reads them: states `s` and actions `a`, and the policy's
/// actions on `s`: `q`, the one the critics judge, and `bc`, the one compared with `a` (both
/// μθ(s) for TD3 and DDPG; SAC's sampled action and its mean action).
pub(super) struct ExpertActions {
    pub(super) s: Tensor<2>,
    pub(super) a: Tensor<2>,
    pub(super) q: Tensor<2>,
    pub(super) bc: Tensor<2>,
}

/// AWET's actor loss, eq. 14 (paper preset: the minimum of the critics `c1`, `c2`) or the
/// reference's (critic 1 only), on some rows of B_A (states `s_a`, the policy's actions `mu_a`)
/// and of B_E (`e`). Every mean is the sum over the rows given divided by the batch's full size
/// in `(n_a, n_e)`, so on the whole batches it is the plain mean. The paper preset's critic
/// terms are multiplied by `q_scale` (1 for eq. 14 as written; `awet.q_norm`).
#[allow(clippy::too_many_arguments)]
pub(super) fn awet_actor_loss(c1: &Critic, c2: Option<&Critic>, s_a: Tensor<2>, mu_a: Tensor<2>, e: ExpertActions, (n_a, n_e): (usize, usize), q_scale: f64, aw: &AwetConfig, preset: Preset) -> Tensor<1> {
    let sq_err = (e.bc - e.a).square();
    let act_dim = sq_err.dims()[1];
    let (rows_a, rows_e) = (n_a as f64, n_e as f64);
    match preset {
        Preset::Paper => {
            let l_qa = q_min(c1, c2, s_a, mu_a).sum().mul_scalar(q_scale / rows_a);
            let l_qe = q_min(c1, c2, e.s, e.q).sum().mul_scalar(q_scale / rows_e);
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
pub(super) fn actor_share_grads(actor: &Actor, loss: Tensor<1>) -> (f64, GradientsParams) {
    let value = scalar(loss.clone());
    let mut grads = loss.backward();
    (value, GradientsParams::from_module(&mut grads, actor))
}

pub(super) fn critic_pass(critic: &Critic, x: &CriticInputs) -> CriticPass {
    let q_a = critic.forward(x.s_a.clone(), x.a_a.clone());
    let q_mean_a = scalar(q_a.clone().mean());
    let weighted = |sq: Tensor<2>| match &x.row_weights {
        Some(w) => (sq * w.clone()).mean(),
        None => sq.mean(),
    };
    let err = q_a.clone() - x.y.clone();
    let td = x.row_weights.as_ref().map(|_| err.clone().into_data().try_to_vec::<f32>().unwrap_or_default());
    let l_ba = weighted(err.square());
    let l_ba = match &x.y_n {
        Some((y_n, w)) => l_ba + weighted((q_a - y_n.clone()).square()).mul_scalar(*w),
        None => l_ba,
    };
    let (l_be, q_mean_e) = match &x.expert {
        Some((s_e, a_e, q_e)) => {
            let q = critic.forward(s_e.clone(), a_e.clone());
            let q_mean_e = scalar(q.clone().mean());
            (Some((q - q_e.clone()).square().mean()), q_mean_e)
        }
        None => (None, f64::NAN),
    };
    CriticPass { l_ba, l_be, q_mean_a, q_mean_e, td }
}

/// The critics' losses of one update: one per critic (each depends on its own critic only),
/// or the reference preset's single loss over both.
pub(super) enum CriticLosses {
    Each(Tensor<1>, Tensor<1>),
    Joint(Tensor<1>),
}

/// Backward of `loss` and one Adam step of `critic`.
pub(super) fn critic_step(critic: &mut Critic, opt: &mut ModuleOptimizer, loss: Tensor<1>, lr: f64) {
    let mut grads = loss.backward();
    let g = GradientsParams::from_module(&mut grads, &*critic);
    *critic = opt.step(lr, critic.take(), g);
}

pub(super) fn scalar(t: Tensor<1>) -> f64 {
    t.inner().into_data().try_to_vec::<f32>().map(|v| v[0] as f64).unwrap_or(f64::NAN)
}
