//! One online update over the algorithm (TD3, DDPG, SAC), the preset, the RLfD method and the
//! advantage: the critics' step, then (every `policy_delay` steps) the actor's and the targets'.

use burn::optim::GradientsParams;

use crate::awet;
use crate::buffer::Batch;
use crate::config::{Algo, AwacPolicy, Preset, Rlfd};
use crate::nets::matrix;

use super::losses::{awet_actor_loss, critic_pass, critic_step, scalar, CriticLosses, ExpertActions};
use super::threads::both;
use super::{Agent, UpdateMetrics};

impl Agent {
    pub(super) fn update_rows(&mut self, agent: &Batch, expert: &Batch) -> UpdateMetrics {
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
                let p = awet::draw(head, eps, self.act_dim, self.head());
                let (q1, q2) = self.target_qs(s2, p.action, parallel);
                awet::sac_target(r, done, q1, q2, p.log_prob, self.alpha(), on.gamma)
            }
        };

        // DDPGfD's n-step target (Večerík et al. 2017), where the rows carry n-step returns:
        // `R + γ^k Q'(s_{t+k}, μ'(s_{t+k}))`, `γ^k` 0 past a terminal step.
        let y_n = (self.cfg.algo == Algo::Ddpg && agent.has_n_step()).then(|| {
            let s_n = self.state_rows(&agent.next_obs_n, 0..n_a, &plain);
            let q_n = self.critic1_target.forward(s_n.clone(), self.actor_target.forward(s_n));
            (matrix(&agent.rew_n, n_a, 1, &plain) + matrix(&agent.disc_n, n_a, 1, &plain) * q_n, self.cfg.rlfd.n_step_weight)
        });

        // Each critic's forward passes, side by side if `parallel`. Every critic gets its own
        // input tensors, so the two autodiff graphs share no node and neither waits on the
        // other's lock.
        let expert_rows = aw.enabled.then_some(expert);
        let mut in1 = self.critic_inputs(agent, expert_rows, &y);
        in1.y_n = y_n;
        // Prioritised replay's weights, for the rows it drew (DDPGfD: one critic).
        in1.row_weights = self.per.as_ref().filter(|p| p.weights.len() == n_a && !twin).map(|p| matrix(&p.weights, n_a, 1, &dev));
        let in2 = twin.then(|| self.critic_inputs(agent, expert_rows, &y));
        let s_a = in1.s_a.clone();
        let (mut p1, p2) = match &in2 {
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
        let td = p1.td.take();

        let mut m = UpdateMetrics::default();
        // The critics' losses: one per critic, or the reference preset's one loss over both.
        let losses = match (&p1.l_be, &p2.l_be) {
            (Some(lbe1), Some(lbe2)) => {
                let (l_ba, l_be) = ([p1.l_ba.clone(), p2.l_ba.clone()], [lbe1.clone(), lbe2.clone()]);
                let q_means_e = [p1.q_mean_e, p2.q_mean_e];
                // A_A from the critic whose mean Q on B_A is the lowest.
                let k = if q_means_a[0] <= q_means_a[1] { 0 } else { 1 };
                (m.q_agent, m.q_expert) = (q_means_a[k], q_means_e[k]);
                let adv = awet::advantage_of(aw.advantage, m.q_agent, m.q_expert, || (scalar(l_ba[k].clone()), scalar(l_be[k].clone())));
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
        // A non-finite loss changes nothing: the update is skipped whole (counted, and the
        // networks, their optimizers and targets stay as they were).
        m.critic_loss = match losses {
            CriticLosses::Each(l1, l2) if twin => {
                let losses = [scalar(l1.clone()), scalar(l2.clone())];
                if losses.iter().all(|v| v.is_finite()) {
                    let (critic1, opt1, critic2, opt2) = (&mut self.critic1, &mut self.critic1_opt, &mut self.critic2, &mut self.critic2_opt);
                    both(parallel, || critic_step(critic1, opt1, l1, lr), || critic_step(critic2, opt2, l2, lr));
                }
                losses
            }
            CriticLosses::Each(l, _) | CriticLosses::Joint(l) => {
                let v = scalar(l.clone());
                if v.is_finite() {
                    self.critics_step(l, lr);
                }
                [v, v]
            }
        };
        self.updates += 1;
        if !m.critic_loss.iter().all(|v| v.is_finite()) {
            m.skipped = true;
            return m;
        }
        if let (Some(per), Some(td)) = (self.per.as_mut(), td) {
            per.update(&td);
        }

        let delay = if self.cfg.algo == Algo::Td3 { on.policy_delay as u64 } else { 1 };
        // `awet.q_norm`: the batches' mean |Q|, from the critic A_A reads (at the batches' own
        // actions), weighted by the batches' sizes.
        let q_scale = if aw.enabled && m.q_expert.is_finite() {
            let n_e = expert.len as f64;
            aw.q_norm.factor((n_a as f64 * m.q_agent.abs() + n_e * m.q_expert.abs()) / (n_a as f64 + n_e))
        } else {
            1.0
        };
        if self.updates % delay == 0 && !self.sac() && self.cfg.rlfd.method == Rlfd::None {
            let live = self.freeze_critics();
            let (loss, g) = self.actor_step_shares(agent, expert, q_scale);
            m.actor_loss = Some(loss);
            self.thaw(live);
            if !loss.is_finite() {
                m.skipped = true;
                return m;
            }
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
                        let w = awet::awac_weights(self.q_min(s_a.clone(), a_rows.clone()), self.q_min(s_a.clone(), pa.q), rlfd.awac_lambda, rlfd.awac_weights);
                        let log_lik = if self.sac() {
                            awet::log_prob_of(self.actor.mlp.forward(s_a), a_rows, self.act_dim, self.head())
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
                let loss = awet_actor_loss(&self.critic1, c2, s_a, pa.q, e, (agent.len, expert.len), q_scale, &aw, self.cfg.preset);
                // A stochastic policy's entropy term (SAC), weighted like the agent's Q term.
                let w_qa = match self.cfg.preset {
                    Preset::Paper => q_scale,
                    Preset::Reference => 1e-3 * (1.0 - aw.c_e),
                };
                match &log_prob {
                    Some(lp) => loss + lp.clone().mul_scalar(alpha * w_qa),
                    None => loss,
                }
            };
            let value = scalar(loss.clone());
            m.actor_loss = Some(value);
            if !value.is_finite() {
                self.thaw(live);
                m.skipped = true;
                return m;
            }
            let mut grads = loss.backward();
            self.thaw(live);
            let g = GradientsParams::from_module(&mut grads, &self.actor);
            self.actor = self.actor_opt.step(lr, self.actor.take(), g);
            if self.cfg.rlfd.awac_policy == AwacPolicy::GaussianStdParameter {
                // ℓ stays the bias alone: the step's change to the weights into it is undone.
                self.actor.mlp.zero_last_weights_from(self.act_dim);
            }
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
