//! The iQRL agent: encoder + FSQ + latent dynamics trained by the consistency loss
//! (paper Eq. 5), and TD3 on the quantised latent (Eq. 6 and 7), one update at a time as
//! in Algorithm 1.
//!
//! One update, in this order:
//! 1. representation: `L_rep` of Eq. (5) on a window `o_t..o_{t+H}`, AdamW over encoder
//!    and dynamics, gradient norm clipped, then the momentum encoder's EMA step;
//! 2. critic: `L_q` of Eq. (6) with `z = f(e_theta(o))` from the (just updated) online
//!    encoder without gradient, n-step target, target policy smoothing, Adam, then the
//!    target critics' Polyak step (`td3.critic_target_update = "every_update"`, as in
//!    Algorithm 1 and the authors' code);
//! 3. every `actor_update_freq`-th update: actor `L_pi` of Eq. (7), Adam, then the
//!    target actor's Polyak step (and the target critics' with `"with_actor"`, TD3's
//!    original delay).
//!
//! The parts:
//! - [`losses`]: Eq. (5), (6), (7) as functions;
//! - `fast`: the update as it runs (one encoder pass per role over the window, the
//!   critic ensemble batched, no host-device synchronisation), [`Agent::update_on`];
//! - `plain`: the same algorithm written straightforwardly, one pass per time step and
//!   per critic, [`Agent::update_plain_on`]; the tests compare the two, and compare
//!   ours with the plain PyTorch update of `bench/torch_update.py`;
//! - `graphed`: the fast update captured as CUDA graphs (`system.cuda_graphs`);
//! - `optim`: Adam/AdamW on PyTorch's fused kernel; `stats`: [`UpdateStats`].
//!
//! State is grouped by role: [`Online`] networks (each optimiser's `VarStore`: `rep` =
//! encoder + dynamics [+ heads], `critic`, `actor`), their [`Targets`], and the
//! [`Optimisers`]. Every network sits under its own scope name, so weights move by name.

mod fast;
mod graphed;
pub mod losses;
mod optim;
mod plain;
mod stats;
mod steps;

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use tch::nn::{self, Module};
use tch::{Device, Kind, Tensor};

use iqrl_common::config::{ActorQ, Config, ReplaySampling, TargetEncoder};
use iqrl_common::fused;
use iqrl_common::nets::{Actor, CriticEnsemble, Dynamics, Encoder, LayerInit, Mlp};
use iqrl_common::precision::{self, Compute};
use iqrl_common::weights;
use iqrl_common::TaskSpec;

pub use graphed::BatchSource;
pub use optim::Adam;
pub use stats::UpdateStats;

use crate::error::{LearnerError, Result};
use crate::replay::{Batch, DeviceReplay, ReplayBuffer};

/// Window length the replay must serve for `cfg`: `max(H, n)` (n alone without
/// representation learning).
pub fn replay_window(cfg: &Config) -> usize {
    if cfg.encoder.enabled {
        cfg.encoder.horizon.max(cfg.td3.n_step)
    } else {
        cfg.td3.n_step
    }
}

/// The representation part: dynamics and the optional ablation heads.
#[derive(Debug)]
struct Representation {
    dynamics: Dynamics,
    /// Reward prediction from `(z_h, a_h)` (ablation, paper Fig. 7).
    reward_head: Option<Mlp>,
    /// Projection applied to prediction and target before the cosine (ablation, Fig. 9).
    projection: Option<Mlp>,
}

/// The networks the optimisers train, one `VarStore` per optimiser.
#[derive(Debug)]
pub struct Online {
    /// `encoder.*`, `dynamics.*`, `reward_head.*`, `projection.*`.
    rep_vs: nn::VarStore,
    encoder: Encoder,
    /// `None` without representation learning (`encoder.enabled = false`).
    rep: Option<Representation>,
    /// `actor.*`.
    actor_vs: nn::VarStore,
    actor: Actor,
    /// `critic.*`.
    critic_vs: nn::VarStore,
    critic: CriticEnsemble,
}

/// The slowly moving copies: the momentum encoder (and projection head) by EMA, the
/// TD3 target actor and critics by Polyak steps. Never trained directly.
#[derive(Debug)]
pub struct Targets {
    /// `encoder.*` and, with the projection head, `projection.*`.
    encoder_vs: nn::VarStore,
    encoder: Encoder,
    /// EMA copy of the projection head (the authors' `_proj_tar`).
    projection: Option<Mlp>,
    actor_vs: nn::VarStore,
    actor: Actor,
    critic_vs: nn::VarStore,
    critic: CriticEnsemble,
}

/// One optimiser per online store.
#[derive(Debug)]
pub struct Optimisers {
    /// AdamW over encoder + dynamics (+ heads); `None` without representation learning.
    rep: Option<Adam>,
    critic: Adam,
    actor: Adam,
}

/// The random numbers one update uses, drawn first and in a fixed order so that both
/// update implementations see the same ones.
pub(crate) struct Draws {
    /// Standard normal `[B, act]` for target policy smoothing.
    noise: Tensor,
    /// Critics whose minimum is the TD target (`None`: all).
    target_critics: Option<Tensor>,
    /// Critics the actor's objective combines (`None`: all).
    actor_critics: Option<Tensor>,
}

/// The iQRL agent; see the module docs. `Send`, so a learner thread can own it.
#[derive(Debug)]
pub struct Agent {
    cfg: Config,
    dims: TaskSpec,
    device: Device,
    online: Online,
    targets: Targets,
    opt: Optimisers,
    /// `gamma_rep^h`, `[H]`.
    rep_weights: Tensor,
    updates: u64,
    rng: ChaCha8Rng,
    /// CUDA-graph state of [`Agent::update`] (`system.cuda_graphs`).
    graphs: graphed::Graphs,
    /// The device copy of the replay that [`Agent::update`] samples from when
    /// [`Agent::samples_on_device`] (built on first use).
    device_replay: Option<DeviceReplay>,
    /// What the linear layers compute in (`system.precision` resolved for `device`).
    compute: Compute,
    /// Whether the update runs the CPU kernels (`system.fused_kernels`).
    kernels: bool,
}

/// The projection head of the ablation (paper Fig. 9) as the authors' code builds it:
/// an MLP with the TD3 hidden sizes from the latent to `latent / 16` entries.
fn projection_head(p: &nn::Path, cfg: &Config, latent: i64) -> Mlp {
    let out = (latent / 16).max(1);
    Mlp::new(p, latent, &cfg.td3.mlp_dims, out, LayerInit::TorchDefault)
}

/// Moves every target tensor towards its online tensor by `tau`: `t <- t + tau (o - t)`,
/// in one multi-tensor op. The target store may hold a subset (by name) of the online
/// store, as the momentum encoder's holds the encoder only.
pub fn polyak(target: &nn::VarStore, online: &nn::VarStore, tau: f64) {
    let o = online.variables();
    let mut t: Vec<(String, Tensor)> = target.variables().into_iter().collect();
    t.sort_by(|a, b| a.0.cmp(&b.0));
    let (t, o): (Vec<Tensor>, Vec<Tensor>) =
        t.into_iter().map(|(n, t)| (t, o[&n].shallow_clone())).unzip();
    crate::torch_ext::foreach_lerp(&t, &o, tau).expect("Polyak step");
}

/// Copies every variable of `target` from the same-named one of `online`, then freezes it.
fn start_as_copy(target: &mut nn::VarStore, online: &nn::VarStore) {
    let o = online.variables();
    tch::no_grad(|| {
        for (n, mut t) in target.variables() {
            t.copy_(&o[&n]);
        }
    });
    target.freeze();
}

impl Online {
    fn new(cfg: &Config, dims: &TaskSpec, device: Device) -> Self {
        let (obs, act) = (dims.obs_dim as i64, dims.action_dim as i64);
        let rep_vs = nn::VarStore::new(device);
        let root = rep_vs.root();
        let encoder = Encoder::new(&(&root / "encoder"), cfg, obs);
        let latent = encoder.latent_size();
        let e = &cfg.encoder;
        let rep = e.enabled.then(|| Representation {
            dynamics: Dynamics::new(&(&root / "dynamics"), cfg, latent, act),
            reward_head: e.reward_head.then(|| {
                let dims = &e.dynamics_mlp_dims;
                Mlp::new(&(&root / "reward_head"), latent + act, dims, 1, LayerInit::TorchDefault)
            }),
            projection: e
                .projection_head
                .then(|| projection_head(&(&root / "projection"), cfg, latent)),
        });
        let (low, high) = (&dims.action_low, &dims.action_high);
        let actor_vs = nn::VarStore::new(device);
        let actor = Actor::new(&(actor_vs.root() / "actor"), cfg, latent, low, high);
        let critic_vs = nn::VarStore::new(device);
        let critic = CriticEnsemble::new(&(critic_vs.root() / "critic"), cfg, latent, act);
        Self { rep_vs, encoder, rep, actor_vs, actor, critic_vs, critic }
    }
}

impl Targets {
    /// Targets that start equal to `online`.
    fn new(cfg: &Config, dims: &TaskSpec, online: &Online, device: Device) -> Self {
        let (obs, act) = (dims.obs_dim as i64, dims.action_dim as i64);
        let latent = online.encoder.latent_size();
        let mut encoder_vs = nn::VarStore::new(device);
        let encoder = Encoder::new(&(encoder_vs.root() / "encoder"), cfg, obs);
        let projection = (cfg.encoder.enabled && cfg.encoder.projection_head)
            .then(|| projection_head(&(encoder_vs.root() / "projection"), cfg, latent));
        start_as_copy(&mut encoder_vs, &online.rep_vs);
        let (low, high) = (&dims.action_low, &dims.action_high);
        let mut actor_vs = nn::VarStore::new(device);
        let actor = Actor::new(&(actor_vs.root() / "actor"), cfg, latent, low, high);
        start_as_copy(&mut actor_vs, &online.actor_vs);
        let mut critic_vs = nn::VarStore::new(device);
        let critic = CriticEnsemble::new(&(critic_vs.root() / "critic"), cfg, latent, act);
        start_as_copy(&mut critic_vs, &online.critic_vs);
        Self { encoder_vs, encoder, projection, actor_vs, actor, critic_vs, critic }
    }
}

impl Agent {
    /// A fresh agent for `cfg` and the task `dims` on `device`. Seeds libtorch's RNG
    /// with `cfg.train.seed` first, so the same seed gives the same weights and noise.
    pub fn new(cfg: &Config, dims: &TaskSpec, device: Device) -> Result<Self> {
        cfg.validate()?;
        tch::manual_seed(cfg.train.seed as i64);
        let online = Online::new(cfg, dims, device);
        let targets = Targets::new(cfg, dims, &online, device);
        let e = &cfg.encoder;
        let opt = Optimisers {
            rep: e.enabled.then(|| Adam::new(&online.rep_vs, e.lr, e.weight_decay)),
            critic: Adam::new(&online.critic_vs, cfg.td3.lr, 0.0),
            actor: Adam::new(&online.actor_vs, cfg.td3.lr, 0.0),
        };
        let w: Vec<f32> = (0..e.horizon).map(|h| e.gamma_rep.powi(h as i32) as f32).collect();
        let (compute, why) = precision::resolve(cfg.system.precision, device);
        let kernels = cfg.system.fused_kernels.resolve(compute);
        tracing::info!(precision = compute.name(), reason = %why, kernels, "learner precision");
        Ok(Self {
            cfg: cfg.clone(),
            dims: dims.clone(),
            device,
            online,
            targets,
            opt,
            rep_weights: Tensor::from_slice(&w).to_device(device),
            updates: 0,
            rng: ChaCha8Rng::seed_from_u64(cfg.train.seed ^ 0x5eed_2e9a_1a7e_u64),
            graphs: graphed::Graphs::default(),
            device_replay: None,
            compute,
            kernels,
        })
    }

    /// What the linear layers of the update and of acting compute in.
    pub fn compute(&self) -> Compute {
        self.compute
    }

    /// Whether the update runs the fused CPU kernels (`system.fused_kernels`).
    pub fn fused_kernels(&self) -> bool {
        self.kernels
    }

    /// The run configuration.
    pub fn config(&self) -> &Config {
        &self.cfg
    }

    /// The task's sizes and bounds.
    pub fn dims(&self) -> &TaskSpec {
        &self.dims
    }

    /// Device of the networks.
    pub fn device(&self) -> Device {
        self.device
    }

    /// Updates done so far.
    pub fn updates(&self) -> u64 {
        self.updates
    }

    /// The online encoder.
    pub fn encoder(&self) -> &Encoder {
        &self.online.encoder
    }

    /// `z = f(e_theta(o))` without gradient: `[N, obs] -> [N, latent]`.
    pub fn encode(&self, obs: &Tensor) -> Tensor {
        tch::no_grad(|| self.online.encoder.forward(&obs.to_device(self.device)))
    }

    /// Actions for a `[B, obs]` tensor -> `[B, act]`; `noise_std` as in
    /// [`iqrl_common::nets::ActingPolicy::act`].
    pub fn act_tensor(&self, obs: &Tensor, noise_std: f64) -> Tensor {
        let net = &self.online;
        fused::compute_scope(self.compute, self.kernels, || {
            tch::no_grad(|| {
                let z = net.encoder.forward(&obs.to_device(self.device).to_kind(Kind::Float));
                net.actor.explore(&net.actor.forward(&z), noise_std)
            })
        })
    }

    /// Actions for `B` observations given row-major (`B * obs` floats).
    pub fn act(&self, obs: &[f32], noise_std: f64) -> Vec<f32> {
        let b = (obs.len() / self.dims.obs_dim) as i64;
        let t = Tensor::from_slice(obs).view([b, self.dims.obs_dim as i64]);
        let a = self.act_tensor(&t, noise_std).to_device(Device::Cpu);
        Vec::<f32>::try_from(a.flatten(0, -1)).expect("actions are f32")
    }

    /// The encoder and actor weights as safetensors (what actors load into their
    /// [`iqrl_common::nets::ActingPolicy`]).
    pub fn acting_weights(&self) -> Result<Vec<u8>> {
        let mut named: Vec<(String, Tensor)> = Vec::new();
        for (n, t) in self.online.rep_vs.variables() {
            if n.starts_with("encoder.") {
                named.push((n, t));
            }
        }
        named.extend(self.online.actor_vs.variables());
        named.sort_by(|a, b| a.0.cmp(&b.0));
        Ok(weights::encode_named(&named)?)
    }

    /// Every network by role, for checkpoints: `(role, store)`.
    pub fn stores(&self) -> [(&'static str, &nn::VarStore); 6] {
        [
            ("rep", &self.online.rep_vs),
            ("encoder_target", &self.targets.encoder_vs),
            ("actor", &self.online.actor_vs),
            ("actor_target", &self.targets.actor_vs),
            ("critic", &self.online.critic_vs),
            ("critic_target", &self.targets.critic_vs),
        ]
    }

    /// The optimisers by role, for checkpoints.
    pub fn optimisers_mut(&mut self) -> Vec<(&'static str, &mut Adam)> {
        let o = &mut self.opt;
        let mut v = vec![("critic", &mut o.critic), ("actor", &mut o.actor)];
        if let Some(rep) = o.rep.as_mut() {
            v.push(("rep", rep));
        }
        v
    }

    /// The sampling RNG (checkpointed so that a resumed run samples the same windows).
    pub fn rng_mut(&mut self) -> &mut ChaCha8Rng {
        &mut self.rng
    }

    /// Sets the update counter (checkpoint restore).
    pub fn set_updates(&mut self, n: u64) {
        self.updates = n;
    }

    /// Samples a batch from `replay` with the agent's RNG and moves it to the device.
    pub fn sample(&mut self, replay: &ReplayBuffer) -> Result<Batch> {
        let q = &self.cfg.td3;
        let host = replay.sample(q.batch_size, q.n_step, q.gamma, &mut self.rng)?;
        Ok(host.to_device(self.device, self.dims.obs_dim, self.dims.action_dim))
    }

    /// Whether [`Agent::update`] samples from a copy of the replay in device memory
    /// (`system.replay_sampling`; `auto`: when the update is CUDA-graphed).
    pub fn samples_on_device(&self) -> bool {
        match self.cfg.system.replay_sampling {
            ReplaySampling::Host => false,
            ReplaySampling::Device => true,
            ReplaySampling::Auto => self.uses_cuda_graphs(),
        }
    }

    /// Brings the device copy of `replay` up to date, building it first when there is
    /// none or the buffer's shape changed (a checkpoint's replay replaced it).
    fn sync_device_replay(&mut self, replay: &mut ReplayBuffer) -> Result<()> {
        let gamma = self.cfg.td3.gamma;
        if !self.device_replay.as_ref().is_some_and(|d| d.fits(replay, gamma)) {
            // New device tensors: graphs that read the old ones must be captured anew.
            self.graphs.forget_captures();
            self.device_replay = Some(DeviceReplay::new(replay, gamma, self.device));
        }
        self.device_replay.as_mut().expect("built above").sync(replay)
    }

    /// A batch sampled on the device from the last synced device replay.
    fn sample_device_replay(&self) -> Result<Batch> {
        let d = self.device_replay.as_ref().ok_or_else(|| {
            LearnerError::Replay("no device replay yet: sync_device_replay first".into())
        })?;
        d.sample(self.cfg.td3.batch_size, self.cfg.td3.n_step)
    }

    /// One update on a freshly sampled batch (replay sampling included, on the host or
    /// the device), through CUDA graphs when [`Agent::uses_cuda_graphs`].
    pub fn update(&mut self, replay: &mut ReplayBuffer) -> Result<UpdateStats> {
        let batch = if self.samples_on_device() {
            self.sync_device_replay(replay)?;
            if self.uses_cuda_graphs() {
                // The graphs sample for themselves.
                return self.update_graphed(graphed::BatchSource::DeviceReplay);
            }
            self.sample_device_replay()?
        } else {
            self.sample(replay)?
        };
        if self.uses_cuda_graphs() {
            return self.update_graphed_on(&batch);
        }
        Ok(self.update_on(&batch))
    }

    /// Whether the next update includes the actor step (every `actor_update_freq`-th).
    fn next_update_steps_actor(&self) -> bool {
        (self.updates + 1).is_multiple_of(self.cfg.td3.actor_update_freq as u64)
    }

    /// Whether an update draws critics at random (the ensemble is larger than
    /// `td3.critic_subset`); `randperm` synchronises, so graphs cannot capture it.
    fn draws_critics(&self) -> bool {
        self.online.critic.members() > self.cfg.td3.critic_subset as i64
    }

    /// For an ensemble larger than `td3.critic_subset`, the critics drawn for one use
    /// (the TD target's min, or the actor's objective), fresh each update as the authors'
    /// code (and REDQ) draws them; `None` when every critic takes part.
    fn critic_draw(&self) -> Option<Tensor> {
        let e = self.online.critic.members();
        let k = self.cfg.td3.critic_subset as i64;
        self.draws_critics()
            .then(|| Tensor::randperm(e, (Kind::Int64, self.device)).narrow(0, 0, k))
    }

    /// This update's random numbers, in a fixed order (see [`Draws`]).
    fn draws(&self, batch: &Batch) -> Draws {
        let b = batch.obs.size()[0];
        let noise = Tensor::randn([b, self.dims.action_dim as i64], (Kind::Float, self.device));
        let target_critics = self.critic_draw();
        let actor_critics = self.critic_draw();
        Draws { noise, target_critics, actor_critics }
    }

    /// The critics `draw` selects from `q: [E, B]`.
    fn drawn(q: &Tensor, draw: &Option<Tensor>) -> Tensor {
        match draw {
            Some(p) => q.index_select(0, p),
            None => q.shallow_clone(),
        }
    }

    /// The clipped double-Q of Eq. (6): the minimum over the drawn critics, `[E, B] -> [B]`.
    fn min_over(q: &Tensor, draw: &Option<Tensor>) -> Tensor {
        Self::drawn(q, draw).amin(0, false)
    }

    /// The actor's value of its action, Eq. (7): min (as printed) or mean (the authors'
    /// code) over the drawn critics, `[E, B] -> [B]`.
    fn actor_value(&self, q: &Tensor, draw: &Option<Tensor>) -> Tensor {
        let q = Self::drawn(q, draw);
        match self.cfg.td3.actor_q {
            ActorQ::Min => q.amin(0, false),
            ActorQ::Mean => q.mean_dim(0, false, Kind::Float),
        }
    }

    /// The smoothed target action `clip(pi_bar(z) + clip(eps), low, high)` (TD3).
    fn smoothed_target_action(&self, z: &Tensor, noise: &Tensor) -> Tensor {
        let q = &self.cfg.td3;
        let actor = &self.online.actor;
        let a = self.targets.actor.forward(z);
        let eps = (noise * q.policy_noise).clamp(-q.noise_clip, q.noise_clip) * &actor.scale;
        (a + eps).clamp_tensor(Some(&actor.low), Some(&actor.high))
    }

    /// The representation targets `f(e_bar(o))` (or the stop-gradient online encoder).
    fn target_encode(&self, obs: &Tensor) -> Tensor {
        tch::no_grad(|| match self.cfg.encoder.target {
            TargetEncoder::Ema => self.targets.encoder.forward(obs),
            TargetEncoder::StopGrad => self.online.encoder.forward(obs),
        })
    }

    /// The target side of the projection head: its EMA copy, or (with the stop-gradient
    /// target ablation, which has no momentum networks) the online head without gradient.
    fn project_target(&self, online: &Mlp, target: &Tensor) -> Tensor {
        tch::no_grad(|| match (&self.targets.projection, self.cfg.encoder.target) {
            (Some(ema), TargetEncoder::Ema) => ema.forward(target),
            _ => online.forward(target),
        })
    }
}

#[allow(dead_code)]
fn assert_send() {
    fn is_send<T: Send>() {}
    is_send::<Agent>();
}
