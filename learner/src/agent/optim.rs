//! Adam and AdamW over the variables of one `VarStore`, stepped by PyTorch's fused
//! multi-tensor kernel (`at::_fused_adamw_`, through [`crate::torch_ext`]): one pass over
//! all parameters instead of ~8 elementwise kernels per parameter (on CPU the default
//! `torch.optim.Adam` is that per-parameter loop; measured ~7x faster for 3.2M
//! parameters). The state (moments, step count) is ours, so it is checkpointed by name,
//! and the step counts live on the device so that no step reads the host (CUDA graphs
//! replay it unchanged).
//!
//! The arithmetic is PyTorch's `torch.optim.Adam` / `AdamW` (non-amsgrad):
//! `m <- b1 m + (1 - b1) g`, `v <- b2 v + (1 - b2) g^2`,
//! `p <- p - lr / (1 - b1^t) * m / (sqrt(v) / sqrt(1 - b2^t) + eps)`, and for AdamW the
//! decoupled decay `p <- p (1 - lr wd)` first.

use std::collections::HashMap;

use tch::{nn, Kind, Tensor};

use crate::torch_ext;

/// One Adam(W) optimiser over the trainable variables of one `VarStore`.
#[derive(Debug)]
pub struct Adam {
    names: Vec<String>,
    params: Vec<Tensor>,
    m: Vec<Tensor>,
    v: Vec<Tensor>,
    /// Per-parameter step counts (float scalars on the device), as the fused kernel
    /// wants them; all equal to `step` unless a parameter had no gradient.
    device_steps: Vec<Tensor>,
    step: u64,
    lr: f64,
    beta1: f64,
    beta2: f64,
    eps: f64,
    /// Decoupled weight decay (AdamW); 0 is plain Adam.
    weight_decay: f64,
    /// [`Self::zero_grad`] drops the gradients (the default) instead of zeroing them in
    /// place; CUDA graphs need gradients that stay where they are.
    grads_to_none: bool,
}

impl Adam {
    /// Adam(W) over every variable of `vs` (sorted by name), betas (0.9, 0.999), eps 1e-8.
    pub fn new(vs: &nn::VarStore, lr: f64, weight_decay: f64) -> Self {
        let mut vars: Vec<(String, Tensor)> = vs.variables().into_iter().collect();
        vars.sort_by(|a, b| a.0.cmp(&b.0));
        let m = vars.iter().map(|(_, p)| p.zeros_like()).collect();
        let v = vars.iter().map(|(_, p)| p.zeros_like()).collect();
        let device_steps =
            vars.iter().map(|(_, p)| Tensor::zeros([], (Kind::Float, p.device()))).collect();
        let (names, params) = vars.into_iter().unzip();
        Self {
            names,
            params,
            m,
            v,
            device_steps,
            step: 0,
            lr,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            weight_decay,
            grads_to_none: true,
        }
    }

    /// The parameters, in name order.
    pub fn params(&self) -> &[Tensor] {
        &self.params
    }

    /// Steps taken.
    pub fn steps(&self) -> u64 {
        self.step
    }

    /// Counts `n` steps taken by replaying a captured step (CUDA graphs), whose device
    /// step counts advanced inside the graph.
    pub fn count_replayed_steps(&mut self, n: u64) {
        self.step += n;
    }

    /// Sets the host step count only (after a capture advanced it without running).
    pub(crate) fn set_steps(&mut self, n: u64) {
        self.step = n;
    }

    /// Clears the gradients before a backward pass: drops them (PyTorch's default
    /// `set_to_none=True`: the backward then stores its gradients instead of adding them
    /// into zeroed buffers, two passes over the parameters fewer), or with
    /// [`Self::keep_gradient_buffers`] zeroes them in place.
    pub fn zero_grad(&mut self) {
        if self.grads_to_none {
            torch_ext::grads_to_none(&self.params).expect("dropping gradients");
            return;
        }
        for p in &mut self.params {
            p.zero_grad();
        }
    }

    /// From now on [`Self::zero_grad`] zeroes the gradient tensors in place, so that they
    /// keep their memory (the static buffers of a CUDA graph).
    pub fn keep_gradient_buffers(&mut self) {
        self.grads_to_none = false;
    }

    /// Global L2 norm of the gradients, as a scalar tensor (no synchronisation).
    pub fn grad_norm(&self) -> Tensor {
        torch_ext::clip_grad_norm(&self.params, 0.0).expect("gradient norm")
    }

    /// Scales the gradients so that their global norm is at most `max` (PyTorch's
    /// `clip_grad_norm_`, coefficient `max / (norm + 1e-6)` clamped at 1), computed on
    /// the device; returns the norm before clipping.
    pub fn clip_grad_norm(&mut self, max: f64) -> Tensor {
        torch_ext::clip_grad_norm(&self.params, max).expect("gradient clipping")
    }

    /// One step over the parameters that have a gradient.
    pub fn step(&mut self) {
        self.step += 1;
        let h = torch_ext::AdamHyper {
            lr: self.lr,
            betas: (self.beta1, self.beta2),
            weight_decay: self.weight_decay,
            eps: self.eps,
        };
        torch_ext::fused_adamw(&self.params, &self.m, &self.v, &self.device_steps, &h)
            .expect("fused Adam step");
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
        for s in &mut self.device_steps {
            let _ = s.fill_(step as f64);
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
