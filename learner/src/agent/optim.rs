//! Adam and AdamW written out over tensors, so that their state (moments, step count)
//! can be checkpointed by name and no step needs a host-device synchronisation
//! (tch's optimiser hides its state, and its `clip_grad_norm` reads the norm on the host).
//!
//! The arithmetic is PyTorch's `torch.optim.Adam` / `AdamW` (non-amsgrad):
//! `m <- b1 m + (1 - b1) g`, `v <- b2 v + (1 - b2) g^2`,
//! `p <- p - lr / (1 - b1^t) * m / (sqrt(v) / sqrt(1 - b2^t) + eps)`, and for AdamW the
//! decoupled decay `p <- p (1 - lr wd)` first.

use std::collections::HashMap;

use tch::{nn, Tensor};

/// One Adam(W) optimiser over the trainable variables of one `VarStore`.
#[derive(Debug)]
pub struct Adam {
    names: Vec<String>,
    params: Vec<Tensor>,
    m: Vec<Tensor>,
    v: Vec<Tensor>,
    step: u64,
    lr: f64,
    beta1: f64,
    beta2: f64,
    eps: f64,
    /// Decoupled weight decay (AdamW); 0 is plain Adam.
    weight_decay: f64,
}

impl Adam {
    /// Adam(W) over every variable of `vs` (sorted by name), betas (0.9, 0.999), eps 1e-8.
    pub fn new(vs: &nn::VarStore, lr: f64, weight_decay: f64) -> Self {
        let mut vars: Vec<(String, Tensor)> = vs.variables().into_iter().collect();
        vars.sort_by(|a, b| a.0.cmp(&b.0));
        let m = vars.iter().map(|(_, p)| p.zeros_like()).collect();
        let v = vars.iter().map(|(_, p)| p.zeros_like()).collect();
        let (names, params) = vars.into_iter().unzip();
        Self { names, params, m, v, step: 0, lr, beta1: 0.9, beta2: 0.999, eps: 1e-8, weight_decay }
    }

    /// The parameters, in name order.
    pub fn params(&self) -> &[Tensor] {
        &self.params
    }

    /// Steps taken.
    pub fn steps(&self) -> u64 {
        self.step
    }

    /// Zeroes the gradients of the parameters.
    pub fn zero_grad(&mut self) {
        for p in &mut self.params {
            p.zero_grad();
        }
    }

    /// Global L2 norm of the gradients, as a scalar tensor (no synchronisation).
    pub fn grad_norm(&self) -> Tensor {
        let norms: Vec<Tensor> = self
            .params
            .iter()
            .map(|p| p.grad())
            .filter(|g| g.defined())
            .map(|g| g.norm())
            .collect();
        if norms.is_empty() {
            return Tensor::zeros([], (tch::Kind::Float, self.params[0].device()));
        }
        Tensor::stack(&norms, 0).norm()
    }

    /// Scales the gradients so that their global norm is at most `max` (PyTorch's
    /// `clip_grad_norm_`, coefficient `max / (norm + 1e-6)` clamped at 1), computed on
    /// the device; returns the norm before clipping.
    pub fn clip_grad_norm(&mut self, max: f64) -> Tensor {
        let total = self.grad_norm();
        tch::no_grad(|| {
            let coef = ((&total + 1e-6).reciprocal() * max).clamp_max(1.0);
            for p in &self.params {
                let mut g = p.grad();
                if g.defined() {
                    let _ = g.g_mul_(&coef);
                }
            }
        });
        total
    }

    /// One step over the parameters that have a gradient.
    pub fn step(&mut self) {
        self.step += 1;
        let t = self.step as i32;
        let bc1 = 1.0 - self.beta1.powi(t);
        let bc2 = 1.0 - self.beta2.powi(t);
        let step_size = self.lr / bc1;
        let bc2_sqrt = bc2.sqrt();
        tch::no_grad(|| {
            for ((p, m), v) in self.params.iter_mut().zip(&mut self.m).zip(&mut self.v) {
                let g = p.grad();
                if !g.defined() {
                    continue;
                }
                if self.weight_decay != 0.0 {
                    let _ = p.g_mul_scalar_(1.0 - self.lr * self.weight_decay);
                }
                let _ = m.lerp_(&g, 1.0 - self.beta1);
                let _ = v.lerp_(&g.square(), 1.0 - self.beta2);
                // denom = (sqrt(v) / sqrt(bc2) + eps) / (-step_size), so that
                // p += m / denom is p -= step_size * m / (sqrt(v) / sqrt(bc2) + eps).
                let mut denom = v.sqrt();
                let _ = denom.g_div_scalar_(bc2_sqrt);
                let _ = denom.g_add_scalar_(self.eps);
                let _ = denom.g_div_scalar_(-step_size);
                let _ = p.addcdiv_(m, &denom);
            }
        });
    }

    /// The state as named tensors (`m.<name>`, `v.<name>`) plus the step count.
    pub fn state(&self) -> (Vec<(String, Tensor)>, u64) {
        let mut out = Vec::with_capacity(2 * self.names.len());
        for (n, (m, v)) in self.names.iter().zip(self.m.iter().zip(&self.v)) {
            out.push((format!("m.{n}"), m.shallow_clone()));
            out.push((format!("v.{n}"), v.shallow_clone()));
        }
        (out, self.step)
    }

    /// Restores a state written by [`Self::state`]; every moment must be present.
    pub fn load_state(
        &mut self,
        tensors: &HashMap<String, Tensor>,
        step: u64,
    ) -> Result<(), String> {
        for (n, (m, v)) in self.names.iter().zip(self.m.iter_mut().zip(self.v.iter_mut())) {
            for (key, dst) in [(format!("m.{n}"), m), (format!("v.{n}"), v)] {
                let src =
                    tensors.get(&key).ok_or_else(|| format!("optimiser state `{key}` missing"))?;
                if src.size() != dst.size() {
                    return Err(format!(
                        "optimiser state `{key}` has shape {:?}, want {:?}",
                        src.size(),
                        dst.size()
                    ));
                }
                tch::no_grad(|| dst.copy_(src));
            }
        }
        self.step = step;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::{Device, Kind};

    #[test]
    fn matches_hand_computed_first_steps() {
        // One scalar parameter, loss = p^2 / 2 so the gradient is p. After the first
        // step Adam moves by exactly lr (m/sqrt(v) = sign(g) after bias correction).
        let vs = nn::VarStore::new(Device::Cpu);
        let p = vs.root().var("p", &[1], nn::Init::Const(2.0));
        let mut opt = Adam::new(&vs, 0.1, 0.0);
        opt.zero_grad();
        (&p * &p / 2.0).sum(Kind::Float).backward();
        opt.step();
        let v = f64::try_from(p.get(0)).unwrap();
        assert!((v - 1.9).abs() < 1e-6, "{v}");
        // AdamW also shrinks by (1 - lr wd) first.
        let vs = nn::VarStore::new(Device::Cpu);
        let p = vs.root().var("p", &[1], nn::Init::Const(2.0));
        let mut opt = Adam::new(&vs, 0.1, 0.5);
        (&p * &p / 2.0).sum(Kind::Float).backward();
        opt.step();
        let v = f64::try_from(p.get(0)).unwrap();
        assert!((v - (2.0 * 0.95 - 0.1)).abs() < 1e-6, "{v}");
    }

    #[test]
    fn clip_scales_to_max_norm() {
        let vs = nn::VarStore::new(Device::Cpu);
        let p = vs.root().var("p", &[2], nn::Init::Const(0.0));
        let mut opt = Adam::new(&vs, 0.1, 0.0);
        (&p * Tensor::from_slice(&[3.0f32, 4.0])).sum(Kind::Float).backward();
        let n = f64::try_from(opt.clip_grad_norm(1.0)).unwrap();
        assert!((n - 5.0).abs() < 1e-6);
        let g = f64::try_from(p.grad().norm()).unwrap();
        assert!((g - 1.0).abs() < 1e-5, "{g}");
    }
}
