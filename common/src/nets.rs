//! The networks of iQRL (paper Appendix B): MLP blocks, the encoder with FSQ, the latent
//! dynamics, the actor, the critic ensemble, and [`ActingPolicy`] (encoder + actor, what
//! an actor process runs).
//!
//! Every hidden layer is Linear -> LayerNorm -> Mish, the last layer a plain Linear; the
//! LayerNorm -> Mish part is [`crate::fused::norm_mish`] (one kernel each way on CPU).
//! Parameter names are the struct fields' paths, e.g. `encoder.0.linear.weight`,
//! `encoder.1.weight`, `actor.2.bias`, `critic.0.weight` (tch joins path parts with `.`).
//! The encoder and the critics are initialised as `encoder.init` and `td3.critic_init`
//! say: with PyTorch's default (the default: what the authors' code ends up with, since
//! its `orthogonal_init` is given a parameter iterator, not modules, and changes nothing)
//! or orthogonally (gain 1, zero bias: the paper, Section 3, initialises the encoder so
//! that the latent has full rank at the start). The other networks always use PyTorch's
//! default `nn.Linear` initialisation (uniform in +-1/sqrt(fan_in)).
//!
//! Every matrix product goes through [`crate::precision`], so that inside a bf16
//! [`crate::precision::scope`] the linear layers compute in bfloat16 and return float32
//! (a hidden layer's product goes to the fused block in bf16, which reads it as it is).

use tch::nn::{self, Module};
use tch::{Kind, Tensor};

use crate::config::{Config, Init};
use crate::fsq::Fsq;
use crate::fused;
use crate::precision;

/// LayerNorm's epsilon (PyTorch's default, as the authors' `nn.LayerNorm`); the
/// seed-batched networks use the same.
pub const LN_EPS: f64 = 1e-5;

/// How the weights of a layer are initialised (the config's [`Init`]).
pub type LayerInit = Init;

fn linear(p: &nn::Path, inp: i64, out: i64, init: LayerInit) -> nn::Linear {
    let bound = 1.0 / (inp as f64).sqrt();
    let cfg = match init {
        LayerInit::Orthogonal => nn::LinearConfig {
            ws_init: nn::Init::Orthogonal { gain: 1.0 },
            bs_init: Some(nn::Init::Const(0.0)),
            bias: true,
        },
        LayerInit::TorchDefault => nn::LinearConfig {
            ws_init: nn::Init::Uniform { lo: -bound, up: bound },
            bs_init: Some(nn::Init::Uniform { lo: -bound, up: bound }),
            bias: true,
        },
    };
    nn::linear(p, inp, out, cfg)
}

/// Linear -> LayerNorm -> Mish. `[.., in] -> [.., out]`.
#[derive(Debug)]
pub struct NormedLinear {
    /// `linear.weight [out, in]`, `linear.bias [out]`.
    pub linear: nn::Linear,
    /// `norm.weight [out]`, `norm.bias [out]`.
    pub norm: nn::LayerNorm,
}

impl NormedLinear {
    /// A block under `p`.
    pub fn new(p: &nn::Path, inp: i64, out: i64, init: LayerInit) -> Self {
        Self {
            linear: linear(&(p / "linear"), inp, out, init),
            norm: nn::layer_norm(p / "norm", vec![out], Default::default()),
        }
    }
}

/// A linear layer applied in the current compute kind.
fn dense(l: &nn::Linear, x: &Tensor) -> Tensor {
    precision::linear(x, &l.ws, l.bs.as_ref())
}

impl Module for NormedLinear {
    fn forward(&self, x: &Tensor) -> Tensor {
        let (w, b) = (self.norm.ws.as_ref(), self.norm.bs.as_ref());
        // The product stays bf16 under bf16: the fused block reads it as it is.
        fused::norm_mish(
            &precision::linear_native(x, &self.linear.ws, self.linear.bs.as_ref()),
            w.expect("affine LayerNorm"),
            b.expect("affine LayerNorm"),
            LN_EPS,
        )
    }
}

/// An MLP: hidden [`NormedLinear`] blocks `0..k`, then a plain Linear `k`.
#[derive(Debug)]
pub struct Mlp {
    /// Hidden blocks, paths `0`, `1`, ...
    pub hidden: Vec<NormedLinear>,
    /// Output layer, path `k` (the number of hidden blocks).
    pub out: nn::Linear,
}

impl Mlp {
    /// `[.., inp] -> [.., out]` with hidden sizes `dims`.
    pub fn new(p: &nn::Path, inp: i64, dims: &[i64], out: i64, init: LayerInit) -> Self {
        let mut hidden = Vec::with_capacity(dims.len());
        let mut last = inp;
        for (i, &d) in dims.iter().enumerate() {
            hidden.push(NormedLinear::new(&(p / i), last, d, init));
            last = d;
        }
        let out = linear(&(p / dims.len()), last, out, init);
        Self { hidden, out }
    }
}

impl Module for Mlp {
    fn forward(&self, x: &Tensor) -> Tensor {
        let mut h = x.shallow_clone();
        for b in &self.hidden {
            h = b.forward(&h);
        }
        dense(&self.out, &h)
    }
}

/// The encoder `z = f(e_theta(o))`: `[.., obs] -> [.., latent]`.
///
/// `encoder.enabled = false` makes it the identity (plain TD3 on observations);
/// `encoder.quantize = false` drops FSQ (the no-quantisation ablation).
#[derive(Debug)]
pub struct Encoder {
    /// The MLP `[obs] -> hidden -> [d * c]`; `None` when representation learning is off.
    pub mlp: Option<Mlp>,
    /// FSQ applied to the MLP's output; `None` without quantisation.
    pub fsq: Option<Fsq>,
    latent: i64,
}

impl Encoder {
    /// The encoder of `cfg` under `p` for observations of `obs_dim`.
    pub fn new(p: &nn::Path, cfg: &Config, obs_dim: i64) -> Self {
        let e = &cfg.encoder;
        if !e.enabled {
            return Self { mlp: None, fsq: None, latent: obs_dim };
        }
        let latent = cfg.latent_size();
        let mlp = Mlp::new(p, obs_dim, &e.mlp_dims, latent, e.init);
        let fsq = e.quantize.then(|| Fsq::new(&e.fsq_levels, p.device()));
        Self { mlp: Some(mlp), fsq, latent }
    }

    /// Size of the latent `z` (d x c with FSQ, d without; obs_dim when the encoder is off).
    pub fn latent_size(&self) -> i64 {
        self.latent
    }

    /// Applies the quantiser `f` (identity without FSQ).
    pub fn quantize(&self, x: &Tensor) -> Tensor {
        match &self.fsq {
            Some(f) => f.quantize(x),
            None => x.shallow_clone(),
        }
    }
}

impl Module for Encoder {
    fn forward(&self, obs: &Tensor) -> Tensor {
        match &self.mlp {
            Some(m) => self.quantize(&m.forward(obs)),
            None => obs.shallow_clone(),
        }
    }
}

/// The latent dynamics `d_phi`: `z_next = f(z + d_phi(z, a))`.
#[derive(Debug)]
pub struct Dynamics {
    /// The MLP `[latent + act] -> hidden -> [latent]`.
    pub mlp: Mlp,
}

impl Dynamics {
    /// Dynamics under `p`.
    pub fn new(p: &nn::Path, cfg: &Config, latent: i64, action_dim: i64) -> Self {
        let dims = &cfg.encoder.dynamics_mlp_dims;
        Self { mlp: Mlp::new(p, latent + action_dim, dims, latent, LayerInit::TorchDefault) }
    }

    /// The residual before quantisation, `z + d_phi(z, a)`: `[B, latent], [B, act] ->
    /// [B, latent]`; the caller applies `f` (the encoder's quantiser).
    pub fn residual(&self, z: &Tensor, a: &Tensor) -> Tensor {
        z + self.mlp.forward(&Tensor::cat(&[z, a], -1))
    }
}

/// The deterministic actor `pi_eta`: `[.., latent] -> [.., act]` inside the bounds.
#[derive(Debug)]
pub struct Actor {
    /// The MLP `[latent] -> hidden -> [act]`.
    pub mlp: Mlp,
    /// `(high - low) / 2`, `[act]`.
    pub scale: Tensor,
    /// `(high + low) / 2`, `[act]`.
    pub center: Tensor,
    /// `low`, `[act]`.
    pub low: Tensor,
    /// `high`, `[act]`.
    pub high: Tensor,
}

impl Actor {
    /// An actor under `p` for action bounds `low..high`.
    pub fn new(
        p: &nn::Path,
        cfg: &Config,
        latent: i64,
        action_low: &[f32],
        action_high: &[f32],
    ) -> Self {
        let dev = p.device();
        let low = Tensor::from_slice(action_low).to_device(dev);
        let high = Tensor::from_slice(action_high).to_device(dev);
        let act = action_low.len() as i64;
        Self {
            mlp: Mlp::new(p, latent, &cfg.td3.mlp_dims, act, LayerInit::TorchDefault),
            scale: (&high - &low) / 2.0,
            center: (&high + &low) / 2.0,
            low,
            high,
        }
    }

    /// Adds Gaussian noise of std `noise_std x scale`, clipped to the bounds.
    /// Always clamps, so that rounding never puts a deterministic action out of bounds.
    pub fn explore(&self, a: &Tensor, noise_std: f64) -> Tensor {
        let a = if noise_std > 0.0 {
            a + a.randn_like() * noise_std * &self.scale
        } else {
            a.shallow_clone()
        };
        a.clamp_tensor(Some(&self.low), Some(&self.high))
    }
}

impl Module for Actor {
    fn forward(&self, z: &Tensor) -> Tensor {
        self.mlp.forward(z).tanh() * &self.scale + &self.center
    }
}

/// `E` linear layers applied in one batched matmul: weights `[E, in, out]`, bias
/// `[E, 1, out]`. `[E, B, in] -> [E, B, out]`.
#[derive(Debug)]
pub struct EnsembleLinear {
    /// `weight [E, in, out]`.
    pub weight: Tensor,
    /// `bias [E, 1, out]`.
    pub bias: Tensor,
}

impl EnsembleLinear {
    /// `e` layers initialised as `init` says, each member as its own `nn.Linear` would
    /// be: orthogonal `[out, in]` matrices with zero bias, or PyTorch's default.
    pub fn new(p: &nn::Path, e: i64, inp: i64, out: i64, init: Init) -> Self {
        let dev = p.device();
        match init {
            Init::Orthogonal => {
                let w: Vec<Tensor> = (0..e)
                    .map(|_| nn::init(nn::Init::Orthogonal { gain: 1.0 }, &[out, inp], dev).tr())
                    .collect();
                let weight = p.var_copy("weight", &Tensor::stack(&w, 0));
                let bias = p.zeros("bias", &[e, 1, out]);
                Self { weight, bias }
            }
            Init::TorchDefault => {
                let bound = 1.0 / (inp as f64).sqrt();
                let u = nn::Init::Uniform { lo: -bound, up: bound };
                let weight = p.var("weight", &[e, inp, out], u);
                let bias = p.var("bias", &[e, 1, out], u);
                Self { weight, bias }
            }
        }
    }

    /// `[E, B, in] -> [E, B, out]` in one `baddbmm`.
    pub fn forward(&self, x: &Tensor) -> Tensor {
        precision::baddbmm(&self.bias, x, &self.weight)
    }

    /// [`Self::forward`] with the result in the compute kind (bf16 under bf16), for a
    /// following [`fused::norm_mish`].
    fn forward_native(&self, x: &Tensor) -> Tensor {
        precision::baddbmm_native(&self.bias, x, &self.weight)
    }

    /// The layer applied to `cat([x1, x2], -1)` without building the concatenation: the
    /// weight's rows are split, `b + x1 W[.., :n1, ..] + x2 W[.., n1:, ..]`, so autograd
    /// computes no gradient for an input that does not need one (the latent in TD3's
    /// actor step). `[B, n1], [B, n2] -> [E, B, out]`, float32.
    pub fn forward_split(&self, x1: &Tensor, x2: &Tensor) -> Tensor {
        self.forward_split_native(x1, x2).to_kind(Kind::Float)
    }

    /// [`Self::forward_split`] with the result in the compute kind, for a following
    /// [`fused::norm_mish`] (the inner product is the outer one's bias, so it stays in
    /// the compute kind too).
    fn forward_split_native(&self, x1: &Tensor, x2: &Tensor) -> Tensor {
        let e = self.weight.size()[0];
        let (b, n1, n2) = (x1.size()[0], x1.size()[1], x2.size()[1]);
        let w1 = self.weight.narrow(1, 0, n1);
        let w2 = self.weight.narrow(1, n1, n2);
        let x1 = x1.unsqueeze(0).expand([e, b, n1], false);
        let x2 = x2.unsqueeze(0).expand([e, b, n2], false);
        precision::baddbmm_native(&precision::baddbmm_native(&self.bias, &x1, &w1), &x2, &w2)
    }

    /// Member `k` alone, `[B, in] -> [B, out]` (the straightforward reference path).
    pub fn forward_member(&self, k: i64, x: &Tensor) -> Tensor {
        precision::linear(x, &self.weight.get(k).tr(), Some(&self.bias.get(k).squeeze_dim(0)))
    }
}

/// [`EnsembleLinear`] -> per-member LayerNorm -> Mish. `[E, B, in] -> [E, B, out]`.
#[derive(Debug)]
pub struct EnsembleNormedLinear {
    /// `linear.weight [E, in, out]`, `linear.bias [E, 1, out]`.
    pub linear: EnsembleLinear,
    /// `norm.weight [E, 1, out]`.
    pub norm_weight: Tensor,
    /// `norm.bias [E, 1, out]`.
    pub norm_bias: Tensor,
}

impl EnsembleNormedLinear {
    /// A block of `e` members under `p`.
    pub fn new(p: &nn::Path, e: i64, inp: i64, out: i64, init: Init) -> Self {
        let n = p / "norm";
        Self {
            linear: EnsembleLinear::new(&(p / "linear"), e, inp, out, init),
            norm_weight: n.ones("weight", &[e, 1, out]),
            norm_bias: n.zeros("bias", &[e, 1, out]),
        }
    }

    fn forward(&self, x: &Tensor) -> Tensor {
        self.norm_mish(self.linear.forward_native(x))
    }

    /// LayerNorm (per member) then Mish of a linear output `[E, B, out]`.
    fn norm_mish(&self, h: Tensor) -> Tensor {
        fused::norm_mish(&h, &self.norm_weight, &self.norm_bias, LN_EPS)
    }

    fn forward_member(&self, k: i64, x: &Tensor) -> Tensor {
        let h = self.linear.forward_member(k, x);
        let w = self.norm_weight.get(k).squeeze_dim(0);
        let b = self.norm_bias.get(k).squeeze_dim(0);
        fused::norm_mish(&h, &w, &b, LN_EPS)
    }
}

/// The critic ensemble `q_psi_k(z, a)`, `k = 1..E`, evaluated as one batched module.
/// `[B, latent], [B, act] -> [E, B]`.
#[derive(Debug)]
pub struct CriticEnsemble {
    /// Hidden blocks, paths `0`, `1`, ...
    pub hidden: Vec<EnsembleNormedLinear>,
    /// Output layer `[E, hidden, 1]`, path `k`.
    pub out: EnsembleLinear,
    members: i64,
}

impl CriticEnsemble {
    /// `cfg.td3.num_critics` critics under `p`.
    pub fn new(p: &nn::Path, cfg: &Config, latent: i64, action_dim: i64) -> Self {
        let e = cfg.td3.num_critics as i64;
        let mut last = latent + action_dim;
        let mut hidden = Vec::new();
        for (i, &d) in cfg.td3.mlp_dims.iter().enumerate() {
            hidden.push(EnsembleNormedLinear::new(&(p / i), e, last, d, cfg.td3.critic_init));
            last = d;
        }
        let out =
            EnsembleLinear::new(&(p / cfg.td3.mlp_dims.len()), e, last, 1, cfg.td3.critic_init);
        Self { hidden, out, members: e }
    }

    /// Number of critics `E`.
    pub fn members(&self) -> i64 {
        self.members
    }

    /// All critics at once: `[B, latent], [B, act] -> [E, B]`. The first layer takes
    /// `z` and `a` apart ([`EnsembleLinear::forward_split`]), so no gradient is computed
    /// for `z` when it does not need one.
    ///
    /// The output layer runs in float32 under bf16 as well ([`critic_output_fp32`]).
    pub fn forward(&self, z: &Tensor, a: &Tensor) -> Tensor {
        let Some((first, rest)) = self.hidden.split_first() else {
            return critic_output_fp32(|| self.out.forward_split(z, a)).squeeze_dim(-1);
        };
        let mut h = first.norm_mish(first.linear.forward_split_native(z, a));
        for b in rest {
            h = b.forward(&h);
        }
        critic_output_fp32(|| self.out.forward(&h.to_kind(Kind::Float))).squeeze_dim(-1)
    }

    /// Critic `k` alone: `[B, latent], [B, act] -> [B]` (the reference path).
    pub fn forward_member(&self, k: i64, z: &Tensor, a: &Tensor) -> Tensor {
        let mut h = Tensor::cat(&[z, a], -1);
        for b in &self.hidden {
            h = b.forward_member(k, &h);
        }
        critic_output_fp32(|| self.out.forward_member(k, &h.to_kind(Kind::Float))).squeeze_dim(-1)
    }
}

/// Runs a critic's output layer in float32 whatever the compute kind. A bf16 result has 8
/// significant bits, so a value Q is rounded to a step of `2^(floor(log2 Q) - 7)`: 0.5 for
/// Q in [64, 128) and 1.0 in [128, 256). Walker-walk's Q grows past 100 within 100k env
/// steps while its TD errors are about 0.5-0.9 (RMS), so in bf16 the rounding of Q and
/// of the target's Q would be a large part of every TD error. The layer has one output
/// per critic, so float32 costs nothing measurable; the hidden layers stay in bf16.
pub fn critic_output_fp32(f: impl FnOnce() -> Tensor) -> Tensor {
    precision::scope(precision::Compute::Fp32, f)
}

/// What an actor process runs: the encoder and the actor. Parameters live under
/// `encoder.*` and `actor.*` of the path it is built on.
#[derive(Debug)]
pub struct ActingPolicy {
    /// `z = f(e(o))`.
    pub encoder: Encoder,
    /// `a = pi(z)`.
    pub actor: Actor,
}

impl ActingPolicy {
    /// Builds both networks under `p / "encoder"` and `p / "actor"`.
    pub fn new(
        p: &nn::Path,
        cfg: &Config,
        obs_dim: usize,
        action_dim: usize,
        action_low: &[f32],
        action_high: &[f32],
    ) -> Self {
        assert_eq!(action_low.len(), action_dim, "action_low has the wrong length");
        assert_eq!(action_high.len(), action_dim, "action_high has the wrong length");
        let encoder = Encoder::new(&(p / "encoder"), cfg, obs_dim as i64);
        let actor = Actor::new(&(p / "actor"), cfg, encoder.latent_size(), action_low, action_high);
        Self { encoder, actor }
    }

    /// Actions for `obs: [B, obs]` -> `[B, act]` within the bounds; `noise_std` 0 is the
    /// deterministic policy, otherwise Gaussian noise of std `noise_std x scale`, clipped.
    pub fn act(&self, obs: &Tensor, noise_std: f64) -> Tensor {
        tch::no_grad(|| {
            let obs = obs.to_kind(Kind::Float);
            let a = self.actor.forward(&self.encoder.forward(&obs));
            self.actor.explore(&a, noise_std)
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cfg() -> Config {
        let mut c = Config::default();
        c.encoder.latent_dim = 16;
        c.td3.mlp_dims = vec![32, 32];
        c.encoder.dynamics_mlp_dims = vec![32];
        c.encoder.mlp_dims = vec![32];
        c
    }

    #[test]
    fn acting_policy_names_and_bounds() {
        let vs = nn::VarStore::new(tch::Device::Cpu);
        let low = [-2.0f32, 0.0];
        let high = [2.0f32, 1.0];
        let pi = ActingPolicy::new(&vs.root(), &cfg(), 5, 2, &low, &high);
        let mut names: Vec<String> = vs.variables().into_keys().collect();
        names.sort();
        assert!(names.iter().all(|n| n.starts_with("encoder.") || n.starts_with("actor.")));
        assert!(names.contains(&"encoder.0.linear.weight".to_string()), "{names:?}");
        assert!(names.contains(&"encoder.1.weight".to_string()), "{names:?}");
        assert!(names.contains(&"actor.2.bias".to_string()), "{names:?}");
        let obs = Tensor::randn([64, 5], (Kind::Float, tch::Device::Cpu)) * 10.0;
        let a = pi.act(&obs, 5.0);
        assert_eq!(a.size(), vec![64, 2]);
        let lo: Vec<f32> = Vec::try_from(a.amin(0, false)).unwrap();
        let hi: Vec<f32> = Vec::try_from(a.amax(0, false)).unwrap();
        assert!(lo[0] >= -2.0 && lo[1] >= 0.0 && hi[0] <= 2.0 && hi[1] <= 1.0, "{lo:?} {hi:?}");
    }

    #[test]
    fn ensemble_equals_members() {
        let vs = nn::VarStore::new(tch::Device::Cpu);
        let q = CriticEnsemble::new(&(vs.root() / "critic"), &cfg(), 10, 3);
        let z = Tensor::randn([7, 10], (Kind::Float, tch::Device::Cpu));
        let a = Tensor::randn([7, 3], (Kind::Float, tch::Device::Cpu));
        let all = q.forward(&z, &a);
        for k in 0..2 {
            let one = q.forward_member(k, &z, &a);
            let d = f64::try_from((all.get(k) - one).abs().max()).unwrap();
            assert!(d < 1e-5, "member {k}: {d}");
        }
    }

    /// Under bf16 the critics' values near 100 keep float32's absolute precision (a bf16
    /// output would round them to steps of 0.5), while the hidden layers still run in bf16
    /// (the values are not float32's exactly). Both the batched and the reference path.
    #[test]
    fn bf16_critics_keep_large_values_to_float32_precision() {
        use crate::precision::{scope, Compute};
        let vs = nn::VarStore::new(tch::Device::Cpu);
        let q = CriticEnsemble::new(&(vs.root() / "critic"), &cfg(), 10, 3);
        tch::no_grad(|| {
            let mut b = q.out.bias.shallow_clone();
            let _ = b.fill_(100.0);
        });
        let z = Tensor::randn([256, 10], (Kind::Float, tch::Device::Cpu));
        let a = Tensor::randn([256, 3], (Kind::Float, tch::Device::Cpu));
        let gap = |x: &Tensor, y: &Tensor| f64::try_from((x - y).abs().max()).unwrap();
        let full = q.forward(&z, &a);
        let half = scope(Compute::Bf16, || q.forward(&z, &a));
        assert_eq!(half.kind(), Kind::Float);
        let d = gap(&half, &full);
        assert!(d > 0.0 && d < 0.05, "bf16 critics differ from float32 by {d}");
        for k in 0..2 {
            let one = scope(Compute::Bf16, || q.forward_member(k, &z, &a));
            let d = gap(&one, &full.get(k));
            assert!(d > 0.0 && d < 0.05, "bf16 critic {k} differs from float32 by {d}");
        }
    }
}
