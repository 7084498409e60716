//! The iQRL agent: encoder + FSQ + latent dynamics trained by the consistency loss
//! (paper Eq. 5), and TD3 on the quantised latent (Eq. 6 and 7), one update at a time as
//! in Algorithm 1.
//!
//! One update, in this order:
//! 1. representation: `L_rep` of Eq. (5) on a window `o_t..o_{t+H}`, AdamW over encoder
//!    and dynamics, gradient norm clipped, then the momentum encoder's EMA step;
//! 2. critic: `L_q` of Eq. (6) with `z = f(e_theta(o))` from the (just updated) online
//!    encoder without gradient, n-step target, target policy smoothing, Adam;
//! 3. every `actor_update_freq`-th update: actor `L_pi` of Eq. (7), Adam, then Polyak
//!    steps of the target actor and critics (TD3's delayed target update).
//!
//! Networks sit in one `VarStore` per optimiser (`rep`: encoder + dynamics [+ heads];
//! `critic`; `actor`) and one per target, each under its own scope name, so weights move
//! by name. [`Agent::update_on`] is the optimised update (one encoder pass per role over
//! the window, the critic ensemble batched, no host-device synchronisation);
//! [`Agent::update_reference_on`] is the same algorithm written straightforwardly (one
//! pass per time step and per critic) that the tests compare it with.

mod graphed;
mod optim;
mod reference;

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use tch::nn::{self, Module};
use tch::{Device, Kind, Tensor};

use iqrl_common::config::{Config, LossSign, ReplaySampling, TargetEncoder};
use iqrl_common::nets::{Actor, CriticEnsemble, Dynamics, Encoder, LayerInit, Mlp};
use iqrl_common::weights;
use iqrl_common::TaskSpec;

pub use graphed::BatchSource;
pub use optim::Adam;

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

/// Statistics of one update, as device scalars: reading them (see
/// [`UpdateStats::values`]) is the only synchronisation, done when logging.
#[derive(Debug)]
pub struct UpdateStats {
    /// Updates done so far, this one included.
    pub updates: u64,
    /// `L_rep` (Eq. 5, with the configured sign; 0 without representation learning).
    pub rep_loss: Tensor,
    /// Mean over the horizon of the (masked) cosine similarity between prediction and
    /// target, whatever the sign.
    pub rep_cosine: Tensor,
    /// `L_q` (Eq. 6).
    pub critic_loss: Tensor,
    /// `L_pi` (Eq. 7) when the actor was updated in this update.
    pub actor_loss: Option<Tensor>,
    /// Mean, std, min, max of `q_psi_k(z_t, a_t)` over critics and batch.
    pub q: [Tensor; 4],
    /// Mean TD target `y`.
    pub target_mean: Tensor,
    /// Gradient norm of encoder + dynamics before clipping.
    pub rep_grad_norm: Tensor,
    /// Gradient norm of the critics.
    pub critic_grad_norm: Tensor,
}

impl UpdateStats {
    /// The same statistics tensors (no copy).
    pub fn shallow_clone(&self) -> Self {
        let c = |t: &Tensor| t.shallow_clone();
        Self {
            updates: self.updates,
            rep_loss: c(&self.rep_loss),
            rep_cosine: c(&self.rep_cosine),
            critic_loss: c(&self.critic_loss),
            actor_loss: self.actor_loss.as_ref().map(c),
            q: [c(&self.q[0]), c(&self.q[1]), c(&self.q[2]), c(&self.q[3])],
            target_mean: c(&self.target_mean),
            rep_grad_norm: c(&self.rep_grad_norm),
            critic_grad_norm: c(&self.critic_grad_norm),
        }
    }

    /// The names of [`Self::values`] with NaN (for rows written before any update).
    pub fn nan_values() -> Vec<(&'static str, f64)> {
        [
            "rep_loss",
            "rep_cosine",
            "critic_loss",
            "q_mean",
            "q_std",
            "q_min",
            "q_max",
            "target_mean",
            "rep_grad_norm",
            "critic_grad_norm",
            "actor_loss",
        ]
        .into_iter()
        .map(|n| (n, f64::NAN))
        .collect()
    }

    /// Named host values, read in one device-to-host copy (the one synchronisation).
    pub fn values(&self) -> Vec<(&'static str, f64)> {
        let nan = Tensor::full([], f64::NAN, (Kind::Float, self.rep_loss.device()));
        let scalars = [
            ("rep_loss", &self.rep_loss),
            ("rep_cosine", &self.rep_cosine),
            ("critic_loss", &self.critic_loss),
            ("q_mean", &self.q[0]),
            ("q_std", &self.q[1]),
            ("q_min", &self.q[2]),
            ("q_max", &self.q[3]),
            ("target_mean", &self.target_mean),
            ("rep_grad_norm", &self.rep_grad_norm),
            ("critic_grad_norm", &self.critic_grad_norm),
            ("actor_loss", self.actor_loss.as_ref().unwrap_or(&nan)),
        ];
        let all: Vec<Tensor> = scalars.iter().map(|(_, t)| t.to_kind(Kind::Float)).collect();
        let host = Vec::<f32>::try_from(Tensor::stack(&all, 0).to_device(Device::Cpu))
            .unwrap_or_else(|_| vec![f32::NAN; scalars.len()]);
        scalars.iter().zip(host).map(|((n, _), v)| (*n, v as f64)).collect()
    }
}

/// The representation part: encoder, dynamics and the optional ablation heads.
#[derive(Debug)]
struct Representation {
    dynamics: Dynamics,
    /// Reward prediction from `(z_h, a_h)` (ablation, paper Fig. 7).
    reward_head: Option<Mlp>,
    /// Projection applied to prediction and target before the cosine (ablation, Fig. 9).
    projection: Option<Mlp>,
}

/// The iQRL agent; see the module docs. `Send`, so a learner thread can own it.
#[derive(Debug)]
pub struct Agent {
    cfg: Config,
    dims: TaskSpec,
    device: Device,
    rep_vs: nn::VarStore,
    encoder: Encoder,
    rep: Option<Representation>,
    enc_target_vs: nn::VarStore,
    encoder_target: Encoder,
    actor_vs: nn::VarStore,
    actor: Actor,
    actor_target_vs: nn::VarStore,
    actor_target: Actor,
    critic_vs: nn::VarStore,
    critic: CriticEnsemble,
    critic_target_vs: nn::VarStore,
    critic_target: CriticEnsemble,
    rep_opt: Option<Adam>,
    critic_opt: Adam,
    actor_opt: Adam,
    /// `gamma_rep^h`, `[H]`.
    rep_weights: Tensor,
    updates: u64,
    rng: ChaCha8Rng,
    /// CUDA-graph state of [`Agent::update`] (`system.cuda_graphs`).
    graphs: graphed::Graphs,
    /// The device copy of the replay that [`Agent::update`] samples from when
    /// [`Agent::samples_on_device`] (built on first use).
    device_replay: Option<DeviceReplay>,
}

fn pairs(target: &nn::VarStore, online: &nn::VarStore) -> Vec<(Tensor, Tensor)> {
    let t = target.variables();
    let o = online.variables();
    let mut names: Vec<&String> = o.keys().collect();
    names.sort();
    names.into_iter().map(|n| (t[n].shallow_clone(), o[n].shallow_clone())).collect()
}

/// Moves every target tensor towards its online tensor by `tau`: `t <- t + tau (o - t)`,
/// in one multi-tensor op.
pub fn polyak(target: &nn::VarStore, online: &nn::VarStore, tau: f64) {
    let (t, o): (Vec<Tensor>, Vec<Tensor>) = pairs(target, online).into_iter().unzip();
    crate::torch_ext::foreach_lerp(&t, &o, tau).expect("Polyak step");
}

fn hard_copy(target: &mut nn::VarStore, online: &nn::VarStore) {
    target.copy(online).expect("target networks have the online networks' structure");
}

impl Agent {
    /// A fresh agent for `cfg` and the task `dims` on `device`. Seeds libtorch's RNG
    /// with `cfg.train.seed` first, so the same seed gives the same weights and noise.
    pub fn new(cfg: &Config, dims: &TaskSpec, device: Device) -> Result<Self> {
        cfg.validate()?;
        tch::manual_seed(cfg.train.seed as i64);
        let (obs, act) = (dims.obs_dim as i64, dims.action_dim as i64);
        let rep_vs = nn::VarStore::new(device);
        let encoder = Encoder::new(&(rep_vs.root() / "encoder"), cfg, obs);
        let latent = encoder.latent_size();
        let rep = cfg.encoder.enabled.then(|| {
            let e = &cfg.encoder;
            let root = rep_vs.root();
            Representation {
                dynamics: Dynamics::new(&(&root / "dynamics"), cfg, latent, act),
                reward_head: e.reward_head.then(|| {
                    let dims = &e.dynamics_mlp_dims;
                    Mlp::new(
                        &(&root / "reward_head"),
                        latent + act,
                        dims,
                        1,
                        LayerInit::TorchDefault,
                    )
                }),
                projection: e.projection_head.then(|| {
                    let dims = &e.dynamics_mlp_dims[..1.min(e.dynamics_mlp_dims.len())];
                    Mlp::new(&(&root / "projection"), latent, dims, latent, LayerInit::TorchDefault)
                }),
            }
        });
        let mut enc_target_vs = nn::VarStore::new(device);
        let encoder_target = Encoder::new(&(enc_target_vs.root() / "encoder"), cfg, obs);
        if cfg.encoder.enabled {
            // The target store holds the encoder only; copy it by name.
            let online = rep_vs.variables();
            tch::no_grad(|| {
                for (n, mut t) in enc_target_vs.variables() {
                    t.copy_(&online[&n]);
                }
            });
            enc_target_vs.freeze();
        }
        let (low, high) = (&dims.action_low, &dims.action_high);
        let actor_vs = nn::VarStore::new(device);
        let actor = Actor::new(&(actor_vs.root() / "actor"), cfg, latent, low, high);
        let mut actor_target_vs = nn::VarStore::new(device);
        let actor_target = Actor::new(&(actor_target_vs.root() / "actor"), cfg, latent, low, high);
        hard_copy(&mut actor_target_vs, &actor_vs);
        actor_target_vs.freeze();
        let critic_vs = nn::VarStore::new(device);
        let critic = CriticEnsemble::new(&(critic_vs.root() / "critic"), cfg, latent, act);
        let mut critic_target_vs = nn::VarStore::new(device);
        let critic_target =
            CriticEnsemble::new(&(critic_target_vs.root() / "critic"), cfg, latent, act);
        hard_copy(&mut critic_target_vs, &critic_vs);
        critic_target_vs.freeze();

        let e = &cfg.encoder;
        let rep_opt = cfg.encoder.enabled.then(|| Adam::new(&rep_vs, e.lr, e.weight_decay));
        let critic_opt = Adam::new(&critic_vs, cfg.td3.lr, 0.0);
        let actor_opt = Adam::new(&actor_vs, cfg.td3.lr, 0.0);
        let w: Vec<f32> = (0..e.horizon).map(|h| e.gamma_rep.powi(h as i32) as f32).collect();
        Ok(Self {
            cfg: cfg.clone(),
            dims: dims.clone(),
            device,
            rep_vs,
            encoder,
            rep,
            enc_target_vs,
            encoder_target,
            actor_vs,
            actor,
            actor_target_vs,
            actor_target,
            critic_vs,
            critic,
            critic_target_vs,
            critic_target,
            rep_opt,
            critic_opt,
            actor_opt,
            rep_weights: Tensor::from_slice(&w).to_device(device),
            updates: 0,
            rng: ChaCha8Rng::seed_from_u64(cfg.train.seed ^ 0x5eed_2e9a_1a7e_u64),
            graphs: graphed::Graphs::default(),
            device_replay: None,
        })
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
        &self.encoder
    }

    /// `z = f(e_theta(o))` without gradient: `[N, obs] -> [N, latent]`.
    pub fn encode(&self, obs: &Tensor) -> Tensor {
        tch::no_grad(|| self.encoder.forward(&obs.to_device(self.device)))
    }

    /// Actions for a `[B, obs]` tensor -> `[B, act]`; `noise_std` as in
    /// [`iqrl_common::nets::ActingPolicy::act`].
    pub fn act_tensor(&self, obs: &Tensor, noise_std: f64) -> Tensor {
        tch::no_grad(|| {
            let z = self.encoder.forward(&obs.to_device(self.device).to_kind(Kind::Float));
            self.actor.explore(&self.actor.forward(&z), noise_std)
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
        for (n, t) in self.rep_vs.variables() {
            if n.starts_with("encoder.") {
                named.push((n, t));
            }
        }
        named.extend(self.actor_vs.variables());
        named.sort_by(|a, b| a.0.cmp(&b.0));
        Ok(weights::encode_named(&named)?)
    }

    /// Every network by role, for checkpoints: `(role, store)`.
    pub fn stores(&self) -> [(&'static str, &nn::VarStore); 6] {
        [
            ("rep", &self.rep_vs),
            ("encoder_target", &self.enc_target_vs),
            ("actor", &self.actor_vs),
            ("actor_target", &self.actor_target_vs),
            ("critic", &self.critic_vs),
            ("critic_target", &self.critic_target_vs),
        ]
    }

    /// The optimisers by role, for checkpoints.
    pub fn optimisers_mut(&mut self) -> Vec<(&'static str, &mut Adam)> {
        let mut v = vec![("critic", &mut self.critic_opt), ("actor", &mut self.actor_opt)];
        if let Some(o) = self.rep_opt.as_mut() {
            v.push(("rep", o));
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
        let host = replay.sample(
            self.cfg.td3.batch_size,
            self.cfg.td3.n_step,
            self.cfg.td3.gamma,
            &mut self.rng,
        )?;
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

    /// One optimised update on `batch`.
    pub fn update_on(&mut self, batch: &Batch) -> UpdateStats {
        let actor_step = self.next_update_steps_actor();
        self.update_impl(batch, false, actor_step)
    }

    /// The same update written straightforwardly (reference for the tests).
    pub fn update_reference_on(&mut self, batch: &Batch) -> UpdateStats {
        let actor_step = self.next_update_steps_actor();
        self.update_impl(batch, true, actor_step)
    }

    /// Whether the next update includes the actor step (every `actor_update_freq`-th).
    fn next_update_steps_actor(&self) -> bool {
        (self.updates + 1).is_multiple_of(self.cfg.td3.actor_update_freq as u64)
    }

    /// `(L_rep, mean cosine)` of Eq. (5) on `batch` with the current weights, no step
    /// (optimised path, or the straightforward one); `None` without an encoder.
    pub fn representation_loss(&self, batch: &Batch, reference: bool) -> Option<(Tensor, Tensor)> {
        let rep = self.rep.as_ref()?;
        Some(if reference {
            self.rep_loss_reference(rep, batch)
        } else {
            self.rep_loss(rep, batch)
        })
    }

    /// For `E > 2` critics, the two whose minimum is the target (drawn per update, as
    /// REDQ does); `None` for two critics (the paper's TD3).
    fn target_pair(&self) -> Option<Tensor> {
        let e = self.critic.members();
        (e > 2).then(|| Tensor::randperm(e, (Kind::Int64, self.device)).narrow(0, 0, 2))
    }

    fn min_over_pair(q: &Tensor, pair: &Option<Tensor>) -> Tensor {
        match pair {
            Some(p) => q.index_select(0, p).amin(0, false),
            None => q.amin(0, false),
        }
    }

    /// The representation targets `f(e_bar(o))` (or the stop-gradient online encoder).
    fn target_encode(&self, obs: &Tensor) -> Tensor {
        tch::no_grad(|| match self.cfg.encoder.target {
            TargetEncoder::Ema => self.encoder_target.forward(obs),
            TargetEncoder::StopGrad => self.encoder.forward(obs),
        })
    }

    /// `L_rep`, Eq. (5), optimised: one target-encoder pass over `o_{t+1..t+H}`.
    /// Returns (loss, mean cosine).
    fn rep_loss(&self, rep: &Representation, batch: &Batch) -> (Tensor, Tensor) {
        let e = &self.cfg.encoder;
        let h = e.horizon as i64;
        let s = batch.obs.size();
        let (b, od) = (s[0], s[2]);
        let z0 = self.encoder.forward(&batch.obs.select(1, 0));
        let d = z0.size()[1];
        let target =
            self.target_encode(&batch.obs.narrow(1, 1, h).reshape([b * h, od])).view([b, h, d]);
        let mut z = z0;
        let mut inputs = Vec::with_capacity(h as usize);
        let mut preds = Vec::with_capacity(h as usize);
        for i in 0..h {
            inputs.push(z.shallow_clone());
            z = self.encoder.quantize(&rep.dynamics.residual(&z, &batch.action.select(1, i)));
            preds.push(z.shallow_clone());
        }
        let pred = Tensor::stack(&preds, 1);
        let (p, t) = match &rep.projection {
            Some(proj) => (proj.forward(&pred), tch::no_grad(|| proj.forward(&target))),
            None => (pred, target),
        };
        let valid = batch.valid.narrow(1, 0, h);
        let cos = Tensor::cosine_similarity(&p, &t, -1, 1e-8) * &valid; // [B, H]
        let per_h = cos.mean_dim(0, false, Kind::Float); // [H]
        let weighted = (&per_h * &self.rep_weights).sum(Kind::Float);
        let mut loss = match e.loss_sign {
            LossSign::AsPrinted => weighted,
            LossSign::NegativeCosine => -weighted,
        };
        if let Some(head) = &rep.reward_head {
            let zin = Tensor::stack(&inputs, 1);
            let x = Tensor::cat(&[zin, batch.action.narrow(1, 0, h)], -1);
            let r = head.forward(&x).squeeze_dim(-1);
            let se = (r - batch.reward.narrow(1, 0, h)).square() * &valid;
            loss += (se.mean_dim(0, false, Kind::Float) * &self.rep_weights).sum(Kind::Float);
        }
        (loss, per_h.mean(Kind::Float))
    }

    /// `z_t` and the bootstrap latent `z_{t+k}` from the online encoder, no gradient,
    /// in one encoder pass over `2B` observations.
    fn td_latents(&self, batch: &Batch) -> (Tensor, Tensor) {
        let s = batch.obs.size();
        let (b, l1) = (s[0], s[1]);
        let flat = batch.obs.flatten(0, 1);
        let rows = Tensor::arange(b, (Kind::Int64, self.device)) * l1;
        let idx = Tensor::cat(&[&rows, &(&rows + &batch.bootstrap_index)], 0);
        let z = tch::no_grad(|| self.encoder.forward(&flat.index_select(0, &idx)));
        let parts = z.split(b, 0);
        (parts[0].shallow_clone(), parts[1].shallow_clone())
    }

    /// The smoothed target action `clip(pi_bar(z) + clip(eps), low, high)` (TD3).
    fn smoothed_target_action(&self, z: &Tensor, noise: &Tensor) -> Tensor {
        let q = &self.cfg.td3;
        let a = self.actor_target.forward(z);
        let eps = (noise * q.policy_noise).clamp(-q.noise_clip, q.noise_clip) * &self.actor.scale;
        (a + eps).clamp_tensor(Some(&self.actor.low), Some(&self.actor.high))
    }

    /// `y` of Eq. (6): n-step return + discount x min of the target critics.
    fn td_target(
        &self,
        z_boot: &Tensor,
        batch: &Batch,
        noise: &Tensor,
        pair: &Option<Tensor>,
    ) -> Tensor {
        tch::no_grad(|| {
            let a = self.smoothed_target_action(z_boot, noise);
            let q = Self::min_over_pair(&self.critic_target.forward(z_boot, &a), pair);
            &batch.nstep_return + &batch.bootstrap_discount * q
        })
    }

    fn update_impl(&mut self, batch: &Batch, reference: bool, actor_step: bool) -> UpdateStats {
        self.updates += 1;
        let b = batch.obs.size()[0];
        // Random draws first, in a fixed order, so both paths see the same numbers.
        let noise = Tensor::randn([b, self.dims.action_dim as i64], (Kind::Float, self.device));
        let pair = self.target_pair();
        let zero = || Tensor::zeros([], (Kind::Float, self.device));

        // 1. Representation, Eq. (5).
        let (rep_loss, rep_cosine, rep_grad_norm) = match &self.rep {
            Some(rep) => {
                let (loss, cos) = if reference {
                    self.rep_loss_reference(rep, batch)
                } else {
                    self.rep_loss(rep, batch)
                };
                let opt = self.rep_opt.as_mut().expect("rep optimiser exists with rep");
                opt.zero_grad();
                loss.backward();
                let gn = opt.clip_grad_norm(self.cfg.encoder.grad_clip);
                opt.step();
                if self.cfg.encoder.target == TargetEncoder::Ema {
                    polyak_prefix(&self.enc_target_vs, &self.rep_vs, self.cfg.encoder.tau);
                }
                (loss.detach(), cos.detach(), gn)
            }
            None => (zero(), zero(), zero()),
        };

        // 2. Critic, Eq. (6), on latents of the updated online encoder (no gradient).
        let (z, z_boot) =
            if reference { self.td_latents_reference(batch) } else { self.td_latents(batch) };
        let a0 = batch.action.select(1, 0);
        let (y, q) = if reference {
            let y = self.td_target_reference(&z_boot, batch, &noise, &pair);
            (y, self.critic_reference(&z, &a0))
        } else {
            (self.td_target(&z_boot, batch, &noise, &pair), self.critic.forward(&z, &a0))
        };
        let critic_loss =
            (&q - y.unsqueeze(0)).square().mean_dim(1, false, Kind::Float).sum(Kind::Float);
        self.critic_opt.zero_grad();
        critic_loss.backward();
        let critic_grad_norm = self.critic_opt.grad_norm();
        self.critic_opt.step();
        let qd = q.detach();
        let q_stats = [qd.mean(Kind::Float), qd.std(true), qd.min(), qd.max()];

        // 3. Actor, Eq. (7), every `actor_update_freq` updates; then the TD3 targets.
        let actor_loss = actor_step.then(|| {
            let a = self.actor.forward(&z);
            // The critics are constants of L_pi: without `requires_grad` on their
            // weights, backward skips their weight gradients (which the straight
            // version computes and the next critic step zeroes).
            let frozen = !reference;
            if frozen {
                set_requires_grad(self.critic_opt.params(), false);
            }
            let qa =
                if reference { self.critic_reference(&z, &a) } else { self.critic.forward(&z, &a) };
            let loss = -Self::min_over_pair(&qa, &pair).mean(Kind::Float);
            self.actor_opt.zero_grad();
            loss.backward();
            if frozen {
                set_requires_grad(self.critic_opt.params(), true);
            }
            self.actor_opt.step();
            let tau = self.cfg.td3.tau;
            polyak(&self.actor_target_vs, &self.actor_vs, tau);
            polyak(&self.critic_target_vs, &self.critic_vs, tau);
            loss.detach()
        });
        UpdateStats {
            updates: self.updates,
            rep_loss,
            rep_cosine,
            critic_loss: critic_loss.detach(),
            actor_loss,
            q: q_stats,
            target_mean: y.mean(Kind::Float),
            rep_grad_norm,
            critic_grad_norm,
        }
    }
}

fn set_requires_grad(params: &[Tensor], on: bool) {
    for p in params {
        let _ = p.set_requires_grad(on);
    }
}

/// [`polyak`] for a target store that holds a subset (by name) of the online store.
fn polyak_prefix(target: &nn::VarStore, online: &nn::VarStore, tau: f64) {
    let o = online.variables();
    let (t, o): (Vec<Tensor>, Vec<Tensor>) =
        target.variables().into_iter().map(|(n, t)| (t, o[&n].shallow_clone())).unzip();
    crate::torch_ext::foreach_lerp(&t, &o, tau).expect("EMA step");
}

#[allow(dead_code)]
fn assert_send() {
    fn is_send<T: Send>() {}
    is_send::<Agent>();
}
