//! The straightforward reference of the update's losses: one encoder pass per time
//! step, one pass per critic, cosine similarity written out. It exists so that a test
//! can check the optimised path against it on the same batch and weights.

use tch::nn::Module;
use tch::{Kind, Tensor};

use iqrl_common::config::LossSign;

use super::{Agent, Representation};
use crate::replay::Batch;

impl Agent {
    /// `L_rep`, Eq. (5), step by step: for h = 0..H-1,
    /// `gamma^h * mean_b(valid * cos(f(z_h + d(z_h, a_h)), f(e_bar(o_{h+1}))))`.
    pub(super) fn rep_loss_reference(
        &self,
        rep: &Representation,
        batch: &Batch,
    ) -> (Tensor, Tensor) {
        let e = &self.cfg.encoder;
        let mut z = self.encoder.forward(&batch.obs.select(1, 0));
        let mut total = Tensor::zeros([], (Kind::Float, self.device));
        let mut cos_sum = Tensor::zeros([], (Kind::Float, self.device));
        for h in 0..e.horizon as i64 {
            let a = batch.action.select(1, h);
            let valid = batch.valid.select(1, h);
            let z_in = z.shallow_clone();
            z = self.encoder.quantize(&rep.dynamics.residual(&z, &a));
            let target = self.target_encode(&batch.obs.select(1, h + 1));
            let (p, t) = match &rep.projection {
                Some(proj) => (proj.forward(&z), tch::no_grad(|| proj.forward(&target))),
                None => (z.shallow_clone(), target),
            };
            let dot = (&p * &t).sum_dim_intlist(-1, false, Kind::Float);
            let norms = p.square().sum_dim_intlist(-1, false, Kind::Float).sqrt()
                * t.square().sum_dim_intlist(-1, false, Kind::Float).sqrt();
            let cos = (dot / norms.clamp_min(1e-8) * &valid).mean(Kind::Float);
            let w = e.gamma_rep.powi(h as i32);
            total = match e.loss_sign {
                LossSign::AsPrinted => total + &cos * w,
                LossSign::NegativeCosine => total - &cos * w,
            };
            if let Some(head) = &rep.reward_head {
                let r = head.forward(&Tensor::cat(&[&z_in, &a], -1)).squeeze_dim(-1);
                let se = (r - batch.reward.select(1, h)).square() * &valid;
                total += se.mean(Kind::Float) * w;
            }
            cos_sum += cos;
        }
        (total, cos_sum / e.horizon as f64)
    }

    /// `z_t` and the bootstrap latent, each in its own encoder pass (gather by index).
    pub(super) fn td_latents_reference(&self, batch: &Batch) -> (Tensor, Tensor) {
        tch::no_grad(|| {
            let s = batch.obs.size();
            let idx = batch.bootstrap_index.view([s[0], 1, 1]).expand([s[0], 1, s[2]], false);
            let o_boot = batch.obs.gather(1, &idx, false).squeeze_dim(1);
            (self.encoder.forward(&batch.obs.select(1, 0)), self.encoder.forward(&o_boot))
        })
    }

    /// Every critic on its own, stacked: `[E, B]`.
    pub(super) fn critic_reference(&self, z: &Tensor, a: &Tensor) -> Tensor {
        let qs: Vec<Tensor> =
            (0..self.critic.members()).map(|k| self.critic.forward_member(k, z, a)).collect();
        Tensor::stack(&qs, 0)
    }

    /// `y` of Eq. (6) with the target critics one by one.
    pub(super) fn td_target_reference(
        &self,
        z_boot: &Tensor,
        batch: &Batch,
        noise: &Tensor,
        pair: &Option<Tensor>,
    ) -> Tensor {
        tch::no_grad(|| {
            let a = self.smoothed_target_action(z_boot, noise);
            let qs: Vec<Tensor> = (0..self.critic_target.members())
                .map(|k| self.critic_target.forward_member(k, z_boot, &a))
                .collect();
            let q = Self::min_over_pair(&Tensor::stack(&qs, 0), pair);
            &batch.nstep_return + &batch.bootstrap_discount * q
        })
    }
}
