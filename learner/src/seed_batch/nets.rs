//! The iQRL networks of `S` seeds as one network with a leading seed dimension: every
//! layer is one batched product (`baddbmm`) over the seeds. The parameters are the
//! single-seed networks' parameters stacked, under the same names (`encoder.0.linear.weight`
//! is `[S, out, in]` here, `[out, in]` in one agent), so seed `k` of a stacked store is
//! exactly agent `k`'s store ([`stack_stores`], [`super::SeedBatch::write_back`]).
//!
//! Shapes: `S` seeds, `N` rows per seed, `E` critics.

use std::collections::HashMap;

use tch::nn;
use tch::{Kind, Tensor};

use iqrl_common::fsq::Fsq;
use iqrl_common::fused;
use iqrl_common::nets::{critic_output_fp32, LN_EPS};
use iqrl_common::precision;

/// A store holding every variable of `stores` (all built by the same code, so with the
/// same names and shapes) stacked on a new leading dimension, in the order given.
pub fn stack_stores(stores: &[&nn::VarStore], device: tch::Device) -> nn::VarStore {
    let vs = nn::VarStore::new(device);
    let vars: Vec<HashMap<String, Tensor>> = stores.iter().map(|s| s.variables()).collect();
    let mut names: Vec<&String> = vars[0].keys().collect();
    names.sort();
    for name in names {
        let parts: Vec<&str> = name.split('.').collect();
        let (leaf, dirs) = parts.split_last().expect("variable names are not empty");
        let mut p = vs.root();
        for d in dirs {
            p = p / *d;
        }
        let members: Vec<Tensor> = vars.iter().map(|v| v[name].detach()).collect();
        let stacked = tch::no_grad(|| Tensor::stack(&members, 0));
        let _ = p.var_copy(leaf, &stacked);
    }
    vs
}

/// The stacked variables of a store by name.
pub struct Vars(HashMap<String, Tensor>);

impl Vars {
    /// The variables of `vs`.
    pub fn of(vs: &nn::VarStore) -> Self {
        Self(vs.variables())
    }

    fn get(&self, name: &str) -> Tensor {
        self.0
            .get(name)
            .unwrap_or_else(|| panic!("stacked store has no variable `{name}`"))
            .shallow_clone()
    }
}

/// A linear layer per seed: `weight [S, out, in]`, `bias [S, out]`. `[S, N, in] -> [S, N, out]`.
pub struct Linear {
    weight: Tensor,
    bias: Tensor,
}

impl Linear {
    fn new(v: &Vars, p: &str) -> Self {
        Self { weight: v.get(&format!("{p}.weight")), bias: v.get(&format!("{p}.bias")) }
    }

    fn forward(&self, x: &Tensor) -> Tensor {
        self.forward_native(x).to_kind(Kind::Float)
    }

    /// The product left in the compute kind (bf16 under bf16) for a following
    /// [`norm_mish`], which reads bf16 itself.
    fn forward_native(&self, x: &Tensor) -> Tensor {
        precision::baddbmm_native(&self.bias.unsqueeze(1), x, &self.weight.transpose(1, 2))
    }
}

/// Linear -> LayerNorm (each seed's own affine) -> Mish.
pub struct NormedLinear {
    linear: Linear,
    norm_weight: Tensor,
    norm_bias: Tensor,
}

impl NormedLinear {
    fn new(v: &Vars, p: &str) -> Self {
        Self {
            linear: Linear::new(v, &format!("{p}.linear")),
            norm_weight: v.get(&format!("{p}.norm.weight")),
            norm_bias: v.get(&format!("{p}.norm.bias")),
        }
    }

    fn forward(&self, x: &Tensor) -> Tensor {
        norm_mish(
            self.linear.forward_native(x),
            &self.norm_weight.unsqueeze(1),
            &self.norm_bias.unsqueeze(1),
        )
    }
}

/// LayerNorm over the last dimension with affine `w`, `b` (broadcast), then Mish.
/// (One fused kernel on CPU, `iqrl_common::fused`.)
fn norm_mish(h: Tensor, w: &Tensor, b: &Tensor) -> Tensor {
    fused::norm_mish(&h, w, b, LN_EPS)
}

/// An MLP per seed: hidden blocks `p.0 .. p.{k-1}`, output layer `p.k`.
pub struct Mlp {
    hidden: Vec<NormedLinear>,
    out: Linear,
}

impl Mlp {
    /// The MLP under `p` with `hidden` hidden blocks.
    pub fn new(v: &Vars, p: &str, hidden: usize) -> Self {
        Self {
            hidden: (0..hidden).map(|i| NormedLinear::new(v, &format!("{p}.{i}"))).collect(),
            out: Linear::new(v, &format!("{p}.{hidden}")),
        }
    }

    /// `[S, N, in] -> [S, N, out]`.
    pub fn forward(&self, x: &Tensor) -> Tensor {
        let mut h = x.shallow_clone();
        for b in &self.hidden {
            h = b.forward(&h);
        }
        self.out.forward(&h)
    }
}

/// The encoder `z = f(e(o))` per seed: `[S, N, obs] -> [S, N, latent]`; the identity
/// without representation learning (plain TD3 on observations, as one agent's).
pub struct Encoder {
    /// `None` with `encoder.enabled = false`.
    pub mlp: Option<Mlp>,
    pub fsq: Option<Fsq>,
}

impl Encoder {
    /// `f`, the identity without FSQ.
    pub fn quantize(&self, x: &Tensor) -> Tensor {
        match &self.fsq {
            Some(f) => f.quantize(x),
            None => x.shallow_clone(),
        }
    }

    pub fn forward(&self, obs: &Tensor) -> Tensor {
        match &self.mlp {
            Some(m) => self.quantize(&m.forward(obs)),
            None => obs.shallow_clone(),
        }
    }
}

/// The actor per seed: `[S, N, latent] -> [S, N, act]` inside the bounds.
pub struct Actor {
    pub mlp: Mlp,
    /// `(high - low) / 2`, `center`, `low`, `high`: `[act]`, the same for every seed.
    pub scale: Tensor,
    pub center: Tensor,
    pub low: Tensor,
    pub high: Tensor,
}

impl Actor {
    pub fn forward(&self, z: &Tensor) -> Tensor {
        self.mlp.forward(z).tanh() * &self.scale + &self.center
    }
}

/// The critic ensembles of all seeds: `weight [S, E, in, out]`, `bias [S, E, 1, out]`,
/// computed as `S * E` members of one batched product. `[S, B, latent], [S, B, act] ->
/// [S, E, B]`.
pub struct Critic {
    /// The hidden layers, then the output layer (no norm).
    layers: Vec<CriticLayer>,
}

/// One layer of the stacked critics.
struct CriticLayer {
    weight: Tensor,
    bias: Tensor,
    /// LayerNorm's `(weight, bias)`, `[S, E, 1, out]` each; `None` for the output layer.
    norm: Option<(Tensor, Tensor)>,
}

impl Critic {
    /// The critics under `p` with `hidden` hidden blocks.
    pub fn new(v: &Vars, p: &str, hidden: usize) -> Self {
        let mut layers: Vec<CriticLayer> = (0..hidden)
            .map(|i| CriticLayer {
                weight: v.get(&format!("{p}.{i}.linear.weight")),
                bias: v.get(&format!("{p}.{i}.linear.bias")),
                norm: Some((
                    v.get(&format!("{p}.{i}.norm.weight")),
                    v.get(&format!("{p}.{i}.norm.bias")),
                )),
            })
            .collect();
        layers.push(CriticLayer {
            weight: v.get(&format!("{p}.{hidden}.weight")),
            bias: v.get(&format!("{p}.{hidden}.bias")),
            norm: None,
        });
        Self { layers }
    }

    /// All critics of all seeds: `[S, B, latent], [S, B, act] -> [S, E, B]`.
    pub fn forward(&self, z: &Tensor, a: &Tensor) -> Tensor {
        let w0 = self.layers[0].weight.size();
        let (s, e) = (w0[0], w0[1]);
        let b = z.size()[1];
        let x = Tensor::cat(&[z, a], -1); // [S, B, in]
        let inp = x.size()[2];
        let mut h = x.unsqueeze(1).expand([s, e, b, inp], false).reshape([s * e, b, inp]);
        for l in &self.layers {
            let (i, o) = (l.weight.size()[2], l.weight.size()[3]);
            let flat = |t: &Tensor| t.reshape([s * e, 1, o]);
            let w = l.weight.reshape([s * e, i, o]);
            h = match &l.norm {
                Some((nw, nb)) => norm_mish(
                    precision::baddbmm_native(&flat(&l.bias), &h, &w),
                    &flat(nw),
                    &flat(nb),
                ),
                // In float32 under bf16 too, as one agent's (`critic_output_fp32`).
                None => critic_output_fp32(|| {
                    precision::baddbmm(&flat(&l.bias), &h.to_kind(Kind::Float), &w)
                }),
            };
        }
        h.view([s, e, b])
    }
}

/// Scales every seed's gradients of `params` (each `[S, ...]`) so that that seed's global
/// norm is at most `max` (PyTorch's `clip_grad_norm_` per seed: coefficient `max / (norm
/// + 1e-6)` clamped at 1); `max` 0 only measures. Returns the norms before clipping, `[S]`.
pub fn clip_grad_norm_per_seed(params: &[Tensor], max: f64) -> Tensor {
    let grads: Vec<Tensor> = params.iter().map(|p| p.grad()).filter(|g| g.defined()).collect();
    let s = params[0].size()[0];
    let sq: Vec<Tensor> = grads
        .iter()
        .map(|g| g.reshape([s, -1]).square().sum_dim_intlist(1, false, Kind::Float))
        .collect();
    let norm = Tensor::stack(&sq, 0).sum_dim_intlist(0, false, Kind::Float).sqrt();
    if max > 0.0 {
        let coef = (max / (&norm + 1e-6)).clamp_max(1.0);
        tch::no_grad(|| {
            for g in &grads {
                let mut shape = vec![s];
                shape.extend(std::iter::repeat_n(1, g.dim() - 1));
                let mut g = g.shallow_clone();
                let _ = g.g_mul_(&coef.view(shape.as_slice()));
            }
        });
    }
    norm
}
