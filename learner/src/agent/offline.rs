//! The agent's offline stage: critic pre-training (eq. 2), actor pre-training (eq. 5 or the
//! reference's), and AWAC's offline updates.

use std::ops::ControlFlow;

use burn::optim::GradientsParams;
use rand_chacha::ChaCha8Rng;

use crate::awet;
use crate::buffer::{Batch, ExpertBuffer};
use crate::config::{Preset, QNorm};
use crate::fpu::FlushDenormals;
use crate::nets::{matrix, Actor, Critic};

use super::losses::scalar;
use super::{Agent, UpdateMetrics};

impl Agent {
    /// Critic pre-training (eq. 2) on D_E for `steps` steps; then the targets copy the critics.
    /// Returns the last step's losses. `progress` hears each step done; `Break` stops early.
    pub fn pretrain_critics(&mut self, expert: &ExpertBuffer, steps: usize, rng: &mut ChaCha8Rng, mut progress: impl FnMut(usize) -> ControlFlow<()>) -> [f64; 2] {
        self.burn_current();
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
            if progress(step + 1).is_break() {
                break;
            }
        }
        self.critic1_target = Critic { mlp: self.critic1.mlp.plain_copy(&self.plain) };
        self.critic2_target = Critic { mlp: self.critic2.mlp.plain_copy(&self.plain) };
        last
    }

    /// Actor pre-training (eq. 5, or the reference's form) on D_E; then the target copies the
    /// actor. Returns the last step's loss. `progress` as for [`Agent::pretrain_critics`].
    pub fn pretrain_actor(&mut self, expert: &ExpertBuffer, steps: usize, rng: &mut ChaCha8Rng, mut progress: impl FnMut(usize) -> ControlFlow<()>) -> f64 {
        self.burn_current();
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
                    // The batch's mean |Q| is read back only where `awet.q_norm` uses it.
                    let q_scale = match self.cfg.awet.q_norm {
                        QNorm::None => 1.0,
                        norm => norm.factor(scalar(q.clone().abs().mean())),
                    };
                    let l_bc = (pa.bc - a).square().sum_dim(1).mean();
                    awet::actor_pretrain_loss_paper(q.mean().mul_scalar(q_scale), l_bc, self.actor.mlp.l2(), c_l, lambda2)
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
            if progress(step + 1).is_break() {
                break;
            }
        }
        self.thaw(live);
        self.actor_target = Actor { mlp: self.actor.mlp.plain_copy(&self.plain) };
        last
    }

    /// AWAC's offline stage: `steps` updates of its own losses on batches of `n` demonstration
    /// transitions; the online updates then count from 0 again.
    pub fn pretrain_awac(&mut self, expert: &ExpertBuffer, steps: usize, n: usize, rng: &mut ChaCha8Rng, mut progress: impl FnMut(usize) -> ControlFlow<()>) -> UpdateMetrics {
        self.burn_current();
        let (empty, mut batch) = (Batch::default(), Batch::default());
        let mut last = UpdateMetrics::default();
        for step in 0..steps {
            expert.sample_into(rng, n, &mut batch);
            last = self.update(&empty, &batch);
            if progress(step + 1).is_break() {
                break;
            }
        }
        self.updates = 0;
        last
    }
}
