//! The update as it runs: one target-encoder pass over the whole window, one online
//! encoder pass for both TD latents, the critic ensemble as one batched module, the
//! critics out of autograd in the actor step, and no host-device synchronisation.

use iqrl_common::fused;
use tch::nn::Module;
use tch::{Kind, Tensor};

use super::losses;
use super::steps::set_requires_grad;
use super::{Agent, Draws, Representation, UpdateStats};
use crate::replay::Batch;

impl Agent {
    /// One update on `batch`.
    pub fn update_on(&mut self, batch: &Batch) -> UpdateStats {
        let actor_step = self.next_update_steps_actor();
        fused::compute_scope(self.compute, self.kernels, || self.fast_update(batch, actor_step))
    }

    /// `(L_rep, mean cosine)` of Eq. (5) on `batch` with the current weights, no step;
    /// `None` without representation learning.
    pub fn representation_loss(&self, batch: &Batch) -> Option<(Tensor, Tensor)> {
        let rep = self.online.rep.as_ref()?;
        Some(fused::compute_scope(self.compute, self.kernels, || self.rep_loss_fast(rep, batch)))
    }

    /// The update; `actor_step` says whether this is an actor update (the CUDA graphs
    /// capture both kinds).
    pub(super) fn fast_update(&mut self, batch: &Batch, actor_step: bool) -> UpdateStats {
        self.updates += 1;
        let draws = self.draws(batch);

        // 1. Representation, Eq. (5).
        let rep = self.representation_loss(batch);
        let (rep_loss, rep_cosine, rep_grad_norm) = self.step_representation(rep);

        // 2. Critic, Eq. (6), on latents of the updated online encoder (no gradient).
        let (z, z_boot) = self.td_latents(batch);
        let y = self.td_target(&z_boot, batch, &draws);
        let q = self.online.critic.forward(&z, &batch.action.select(1, 0));
        let critic_loss = losses::critic(&q, &y);
        let critic_grad_norm = self.step_critic(&critic_loss);

        // 3. Actor, Eq. (7), every `actor_update_freq` updates.
        let actor_loss = actor_step.then(|| {
            let a = self.online.actor.forward(&z);
            // The critics are constants of L_pi: without `requires_grad` on their
            // weights, backward skips their weight gradients (which the plain version
            // computes and the next critic step drops).
            set_requires_grad(self.opt.critic.params(), false);
            let qa = self.online.critic.forward(&z, &a);
            let loss = losses::actor(&self.actor_value(&qa, &draws.actor_critics));
            self.step_actor(&loss);
            loss.detach()
        });
        UpdateStats::of_update(
            self.updates,
            [rep_loss, rep_cosine, rep_grad_norm],
            critic_loss.detach(),
            actor_loss,
            &q.detach(),
            &y,
            critic_grad_norm,
        )
    }

    /// `(L_rep, mean cosine)` of Eq. (5): the latent rollout `z_{h+1} = f(z_h + d(z_h,
    /// a_h))` from `z_0 = f(e(o_0))`, against one target-encoder pass over `o_1..o_H`.
    fn rep_loss_fast(&self, rep: &Representation, batch: &Batch) -> (Tensor, Tensor) {
        let e = &self.cfg.encoder;
        let h = e.horizon as i64;
        let s = batch.obs.size();
        let (b, od) = (s[0], s[2]);
        let z0 = self.online.encoder.forward(&batch.obs.select(1, 0));
        let d = z0.size()[1];
        let target =
            self.target_encode(&batch.obs.narrow(1, 1, h).reshape([b * h, od])).view([b, h, d]);
        let mut z = z0;
        let mut inputs = Vec::with_capacity(h as usize);
        let mut preds = Vec::with_capacity(h as usize);
        for i in 0..h {
            inputs.push(z.shallow_clone());
            let next = rep.dynamics.residual(&z, &batch.action.select(1, i));
            z = self.online.encoder.quantize(&next);
            preds.push(z.shallow_clone());
        }
        let pred = Tensor::stack(&preds, 1);
        let (p, t) = match &rep.projection {
            Some(proj) => (proj.forward(&pred), self.project_target(proj, &target)),
            None => (pred, target),
        };
        let valid = batch.valid.narrow(1, 0, h);
        let cos = Tensor::cosine_similarity(&p, &t, -1, 1e-8); // [B, H]
        let (mut loss, mean_cos) =
            losses::consistency(&cos, &valid, &self.rep_weights, e.loss_sign);
        if let Some(head) = &rep.reward_head {
            let x = Tensor::cat(&[Tensor::stack(&inputs, 1), batch.action.narrow(1, 0, h)], -1);
            let r = head.forward(&x).squeeze_dim(-1);
            let reward = batch.reward.narrow(1, 0, h);
            loss += losses::reward_prediction(&r, &reward, &valid, &self.rep_weights);
        }
        (loss, mean_cos)
    }

    /// `z_t` and the bootstrap latent `z_{t+k}` from the online encoder, no gradient,
    /// in one encoder pass over `2B` observations.
    fn td_latents(&self, batch: &Batch) -> (Tensor, Tensor) {
        let s = batch.obs.size();
        let (b, l1) = (s[0], s[1]);
        let flat = batch.obs.flatten(0, 1);
        let rows = Tensor::arange(b, (Kind::Int64, self.device)) * l1;
        let idx = Tensor::cat(&[&rows, &(&rows + &batch.bootstrap_index)], 0);
        let z = tch::no_grad(|| self.online.encoder.forward(&flat.index_select(0, &idx)));
        let parts = z.split(b, 0);
        (parts[0].shallow_clone(), parts[1].shallow_clone())
    }

    /// `y` of Eq. (6), the target critics batched.
    fn td_target(&self, z_boot: &Tensor, batch: &Batch, draws: &Draws) -> Tensor {
        tch::no_grad(|| {
            let a = self.smoothed_target_action(z_boot, &draws.noise);
            let q = self.targets.critic.forward(z_boot, &a);
            let q_min = Self::min_over(&q, &draws.target_critics);
            losses::td_target(&batch.nstep_return, &batch.bootstrap_discount, &q_min)
        })
    }
}
