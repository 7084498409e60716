//! The three losses of iQRL as tensor functions, each beside the paper's equation.
//! Both update implementations ([`super::fast`], [`super::plain`]) compute their inputs
//! in their own way and call these; `bench/torch_update.py` writes them once more in
//! plain PyTorch, and `learner/tests/agent_oracle.rs` checks one update of ours against
//! it.
//!
//! Shapes: `B` batch, `H` horizon, `E` critics.

use tch::{Kind, Tensor};

use iqrl_common::config::LossSign;

/// Eq. (5), the latent-consistency loss, from the per-step cosine similarities:
///
/// `L_rep = s * sum_{h=0}^{H-1} gamma_rep^h * mean_b( valid_bh * cos(z_hat_{h+1}, z_bar_{h+1}) )`
///
/// with `s = +1` as printed (`LossSign::AsPrinted`) or `-1` (`NegativeCosine`: the
/// predictions are pulled towards the momentum encoder's latents). `cos: [B, H]`,
/// `valid: [B, H]` (0 after an episode's end), `weights: [H]` = `gamma_rep^h`.
/// Returns `(L_rep, mean over h of the masked batch-mean cosine)`.
pub fn consistency(
    cos: &Tensor,
    valid: &Tensor,
    weights: &Tensor,
    sign: LossSign,
) -> (Tensor, Tensor) {
    let per_h = (cos * valid).mean_dim(0, false, Kind::Float); // [H]
    let weighted = (&per_h * weights).sum(Kind::Float);
    let loss = match sign {
        LossSign::AsPrinted => weighted,
        LossSign::NegativeCosine => -weighted,
    };
    (loss, per_h.mean(Kind::Float))
}

/// The reward-prediction term of the reward-head ablation (paper Fig. 7), weighted
/// like Eq. (5): `sum_h gamma_rep^h * mean_b( valid_bh * (r_hat_bh - r_bh)^2 )`.
/// `predicted, reward, valid: [B, H]`, `weights: [H]`.
pub fn reward_prediction(
    predicted: &Tensor,
    reward: &Tensor,
    valid: &Tensor,
    weights: &Tensor,
) -> Tensor {
    let se = (predicted - reward).square() * valid;
    (se.mean_dim(0, false, Kind::Float) * weights).sum(Kind::Float)
}

/// The TD target of Eq. (6):
///
/// `y = sum_{k=0}^{n-1} gamma^k r_{t+k} + gamma^n * min_k q_bar_k(z_{t+n}, a_{t+n})`
///
/// from the replay's n-step return `[B]`, its bootstrap discount `[B]` (`gamma^n`,
/// shorter after a truncation, 0 after a terminal state) and the minimum of the target
/// critics at the smoothed target action `[B]`.
pub fn td_target(
    nstep_return: &Tensor,
    bootstrap_discount: &Tensor,
    target_min_q: &Tensor,
) -> Tensor {
    nstep_return + bootstrap_discount * target_min_q
}

/// The critic loss of Eq. (6): `L_q = sum_k mean_b (q_k(z_t, a_t) - y)^2`.
/// `q: [E, B]`, `y: [B]` (no gradient).
pub fn critic(q: &Tensor, y: &Tensor) -> Tensor {
    (q - y.unsqueeze(0)).square().mean_dim(1, false, Kind::Float).sum(Kind::Float)
}

/// The actor loss of Eq. (7): `L_pi = -mean_b q(z_t, pi(z_t))`, where `q_of_pi: [B]` is
/// the critics' combined value of the actor's action (their minimum as printed, or
/// their mean: `td3.actor_q`).
pub fn actor(q_of_pi: &Tensor) -> Tensor {
    -q_of_pi.mean(Kind::Float)
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::Device;

    fn t(v: &[f32], shape: &[i64]) -> Tensor {
        Tensor::from_slice(v).view(shape)
    }

    fn scalar(x: &Tensor) -> f64 {
        f64::try_from(x).unwrap()
    }

    /// B = 2, H = 2: per-step means (0.5 + 1) / 2 = 0.75 and (0.2 + 0 masked) / 2 = 0.1;
    /// weights 1, 0.9: sum 0.75 + 0.09 = 0.84, as printed; negated by `NegativeCosine`.
    #[test]
    fn consistency_weights_masks_and_signs() {
        let cos = t(&[0.5, 0.2, 1.0, -0.7], &[2, 2]);
        let valid = t(&[1.0, 1.0, 1.0, 0.0], &[2, 2]);
        let w = t(&[1.0, 0.9], &[2]);
        let (l, mean) = consistency(&cos, &valid, &w, LossSign::NegativeCosine);
        assert!((scalar(&l) + 0.84).abs() < 1e-6, "{}", scalar(&l));
        assert!((scalar(&mean) - 0.425).abs() < 1e-6);
        let (l, _) = consistency(&cos, &valid, &w, LossSign::AsPrinted);
        assert!((scalar(&l) - 0.84).abs() < 1e-6);
    }

    #[test]
    fn td_target_critic_and_actor_losses() {
        let y = td_target(&t(&[1.0, 2.0], &[2]), &t(&[0.99, 0.0], &[2]), &t(&[10.0, 10.0], &[2]));
        let want = [1.0 + 9.9, 2.0];
        let got: Vec<f32> = Vec::try_from(&y).unwrap();
        assert!((got[0] as f64 - want[0]).abs() < 1e-5 && (got[1] as f64 - want[1]).abs() < 1e-6);
        // Two critics: member 0 off by 1 everywhere, member 1 off by 2 on one sample.
        let q = t(&[11.9, 3.0, 10.9, 4.0], &[2, 2]);
        assert!((scalar(&critic(&q, &y)) - (1.0 + 2.0)).abs() < 1e-4);
        let a = actor(&Tensor::from_slice(&[1.0f32, 3.0]).to_device(Device::Cpu));
        assert!((scalar(&a) + 2.0).abs() < 1e-6);
    }

    #[test]
    fn reward_prediction_is_masked_and_weighted() {
        let p = t(&[1.0, 0.0, 3.0, 0.0], &[2, 2]);
        let r = t(&[0.0, 0.0, 1.0, 5.0], &[2, 2]);
        let valid = t(&[1.0, 1.0, 1.0, 0.0], &[2, 2]);
        let w = t(&[1.0, 0.5], &[2]);
        // h=0: (1 + 4) / 2 = 2.5; h=1: (0 + masked) / 2 = 0.
        assert!((scalar(&reward_prediction(&p, &r, &valid, &w)) - 2.5).abs() < 1e-6);
    }
}
