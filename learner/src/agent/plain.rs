//! The same update written straightforwardly, to read beside the paper and to check the
//! fast one against: one encoder pass per time step, one pass per critic, the cosine
//! similarity written out, the critics left in autograd for the actor step.

use iqrl_common::fused;
use tch::nn::Module;
use tch::{Kind, Tensor};

use super::losses;
use super::{Agent, Draws, Representation, UpdateStats};
use crate::replay::Batch;

impl Agent {
    /// One update on `batch`, written plainly; same result as [`Agent::update_on`].
    pub fn update_plain_on(&mut self, batch: &Batch) -> UpdateStats {
        fused::compute_scope(self.compute, self.kernels, || self.plain_update(batch))
    }

    fn plain_update(&mut self, batch: &Batch) -> UpdateStats {
        let actor_step = self.next_update_steps_actor();
        self.updates += 1;
        let draws = self.draws(batch);

        // 1. Representation: L_rep of Eq. (5), AdamW, clip, EMA.
        let rep = self.representation_loss_plain(batch);
        let (rep_loss, rep_cosine, rep_grad_norm) = self.step_representation(rep);

        // 2. Critic: L_q of Eq. (6) on z_t = f(e(o_t)) of the updated online encoder.
        let (z, z_boot) = self.td_latents_plain(batch);
        let y = self.td_target_plain(&z_boot, batch, &draws);
        let q = self.each_critic(&z, &batch.action.select(1, 0));
        let critic_loss = losses::critic(&q, &y);
        let critic_grad_norm = self.step_critic(&critic_loss);

        // 3. Actor: L_pi of Eq. (7), every `actor_update_freq` updates.
        let actor_loss = actor_step.then(|| {
            let a = self.online.actor.forward(&z);
            let qa = self.each_critic(&z, &a);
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

    /// [`Agent::representation_loss`] written plainly.
    pub fn representation_loss_plain(&self, batch: &Batch) -> Option<(Tensor, Tensor)> {
        self.online.rep.as_ref().map(|rep| self.rep_loss_plain(rep, batch))
    }

    /// Eq. (5) step by step: for h = 0..H-1, `z_{h+1} = f(z_h + d(z_h, a_h))`,
    /// `cos(z_{h+1}, f(e_bar(o_{h+1})))`, each target encoded on its own.
    fn rep_loss_plain(&self, rep: &Representation, batch: &Batch) -> (Tensor, Tensor) {
        let e = &self.cfg.encoder;
        let mut z = self.online.encoder.forward(&batch.obs.select(1, 0));
        let (mut cosines, mut rewards) = (Vec::new(), Vec::new());
        for h in 0..e.horizon as i64 {
            let a = batch.action.select(1, h);
            let z_in = z.shallow_clone();
            z = self
                .online
                .encoder
                .quantize(&(&z + rep.dynamics.mlp.forward(&Tensor::cat(&[&z, &a], -1))));
            let target = self.target_encode(&batch.obs.select(1, h + 1));
            let (p, t) = match &rep.projection {
                Some(proj) => (proj.forward(&z), self.project_target(proj, &target)),
                None => (z.shallow_clone(), target),
            };
            let dot = (&p * &t).sum_dim_intlist(-1, false, Kind::Float);
            let norms = p.square().sum_dim_intlist(-1, false, Kind::Float).sqrt()
                * t.square().sum_dim_intlist(-1, false, Kind::Float).sqrt();
            cosines.push(dot / norms.clamp_min(1e-8));
            if let Some(head) = &rep.reward_head {
                rewards.push(head.forward(&Tensor::cat(&[&z_in, &a], -1)).squeeze_dim(-1));
            }
        }
        let h = e.horizon as i64;
        let valid = batch.valid.narrow(1, 0, h);
        let (mut loss, mean_cos) = losses::consistency(
            &Tensor::stack(&cosines, 1),
            &valid,
            &self.rep_weights,
            e.loss_sign,
        );
        if !rewards.is_empty() {
            let r = Tensor::stack(&rewards, 1);
            let reward = batch.reward.narrow(1, 0, h);
            loss += losses::reward_prediction(&r, &reward, &valid, &self.rep_weights);
        }
        (loss, mean_cos)
    }

    /// `z_t` and the bootstrap latent, each in its own encoder pass (gather by index).
    fn td_latents_plain(&self, batch: &Batch) -> (Tensor, Tensor) {
        tch::no_grad(|| {
            let s = batch.obs.size();
            let idx = batch.bootstrap_index.view([s[0], 1, 1]).expand([s[0], 1, s[2]], false);
            let o_boot = batch.obs.gather(1, &idx, false).squeeze_dim(1);
            let enc = &self.online.encoder;
            (enc.forward(&batch.obs.select(1, 0)), enc.forward(&o_boot))
        })
    }

    /// Every online critic on its own, stacked: `[E, B]`.
    fn each_critic(&self, z: &Tensor, a: &Tensor) -> Tensor {
        let c = &self.online.critic;
        let qs: Vec<Tensor> = (0..c.members()).map(|k| c.forward_member(k, z, a)).collect();
        Tensor::stack(&qs, 0)
    }

    /// `y` of Eq. (6) with the target critics one by one.
    fn td_target_plain(&self, z_boot: &Tensor, batch: &Batch, draws: &Draws) -> Tensor {
        tch::no_grad(|| {
            let a = self.smoothed_target_action(z_boot, &draws.noise);
            let c = &self.targets.critic;
            let qs: Vec<Tensor> =
                (0..c.members()).map(|k| c.forward_member(k, z_boot, &a)).collect();
            let q_min = Self::min_over(&Tensor::stack(&qs, 0), &draws.target_critics);
            losses::td_target(&batch.nstep_return, &batch.bootstrap_discount, &q_min)
        })
    }
}
