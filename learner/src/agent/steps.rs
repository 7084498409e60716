//! The optimiser and target-network steps of one update, in Algorithm 1's order. Both
//! update implementations compute their losses their own way and hand them here.

use tch::Tensor;

use iqrl_common::config::{CriticTargetUpdate, TargetEncoder};

use super::{polyak, Agent};

impl Agent {
    /// Step 1's parameter update: AdamW on `L_rep` over encoder + dynamics with the
    /// gradient norm clipped at `encoder.grad_clip`, then the momentum encoder's (and
    /// projection head's) EMA step. Takes `(L_rep, mean cosine)`, `None` without
    /// representation learning; returns them detached with the gradient norm before
    /// clipping (zeros without representation learning).
    pub(super) fn step_representation(
        &mut self,
        rep: Option<(Tensor, Tensor)>,
    ) -> (Tensor, Tensor, Tensor) {
        let Some((loss, cos)) = rep else {
            let zero = || Tensor::zeros([], (tch::Kind::Float, self.device));
            return (zero(), zero(), zero());
        };
        let opt = self.opt.rep.as_mut().expect("a representation has its optimiser");
        opt.zero_grad();
        loss.backward();
        let grad_norm = opt.clip_grad_norm(self.cfg.encoder.grad_clip);
        opt.step();
        if self.cfg.encoder.target == TargetEncoder::Ema {
            polyak(&self.targets.encoder_vs, &self.online.rep_vs, self.cfg.encoder.tau);
        }
        (loss.detach(), cos.detach(), grad_norm)
    }

    /// Step 2's parameter update: Adam on `L_q`, then the target critics' Polyak step
    /// when they move every update. Returns the critics' gradient norm.
    pub(super) fn step_critic(&mut self, loss: &Tensor) -> Tensor {
        self.opt.critic.zero_grad();
        loss.backward();
        let grad_norm = self.opt.critic.grad_norm();
        self.opt.critic.step();
        if self.cfg.td3.critic_target_update == CriticTargetUpdate::EveryUpdate {
            polyak(&self.targets.critic_vs, &self.online.critic_vs, self.cfg.td3.tau);
        }
        grad_norm
    }

    /// Step 3's parameter update: Adam on `L_pi`, then the target actor's Polyak step
    /// (and the target critics' when they move with the actor). Afterwards the critics'
    /// weights require gradients again, whether or not the caller took them out of
    /// autograd for this step.
    pub(super) fn step_actor(&mut self, loss: &Tensor) {
        self.opt.actor.zero_grad();
        loss.backward();
        set_requires_grad(self.opt.critic.params(), true);
        self.opt.actor.step();
        let tau = self.cfg.td3.tau;
        polyak(&self.targets.actor_vs, &self.online.actor_vs, tau);
        if self.cfg.td3.critic_target_update == CriticTargetUpdate::WithActor {
            polyak(&self.targets.critic_vs, &self.online.critic_vs, tau);
        }
    }
}

/// Turns autograd on or off for `params`.
pub(super) fn set_requires_grad(params: &[Tensor], on: bool) {
    for p in params {
        let _ = p.set_requires_grad(on);
    }
}
