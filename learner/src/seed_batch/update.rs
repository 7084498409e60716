//! The update of `agent::fast` over a leading seed dimension: the same three steps in
//! Algorithm 1's order, each loss computed per seed (`[S]`) and summed for backward.

use tch::{nn, Device, Kind, Tensor};

use iqrl_common::config::{ActorQ, Config, CriticTargetUpdate, LossSign, TargetEncoder};
use iqrl_common::fsq::Fsq;
use iqrl_common::fused;
use iqrl_common::TaskSpec;

use super::nets::{clip_grad_norm_per_seed, Actor, Critic, Encoder, Mlp, Vars};
use super::SeedBatch;
use crate::agent::{polyak, UpdateStats};
use crate::replay::Batch;

/// The stacked networks, read from the stacked stores (online, then targets).
pub(super) struct Nets {
    /// The identity without representation learning.
    encoder: Encoder,
    /// `None` without representation learning (`encoder.enabled = false`), as are the
    /// heads.
    dynamics: Option<Mlp>,
    /// The reward head `[z, a] -> r` (`encoder.reward_head`).
    reward_head: Option<Mlp>,
    /// The projection head and its EMA copy (`encoder.projection_head`, Fig. 9).
    projection: Option<Mlp>,
    target_projection: Option<Mlp>,
    actor: Actor,
    critic: Critic,
    target_encoder: Encoder,
    target_actor: Actor,
    target_critic: Critic,
}

impl Nets {
    /// `stores` in the order of [`super::ROLES`].
    pub(super) fn new(
        cfg: &Config,
        dims: &TaskSpec,
        stores: &[nn::VarStore],
        fsq: Option<Fsq>,
        device: Device,
    ) -> Self {
        let (enc_h, dyn_h, mlp_h) = (
            cfg.encoder.mlp_dims.len(),
            cfg.encoder.dynamics_mlp_dims.len(),
            cfg.td3.mlp_dims.len(),
        );
        let v: Vec<Vars> = stores.iter().map(Vars::of).collect();
        let e = &cfg.encoder;
        let rep = e.enabled;
        let mlp = |v: &Vars, p: &str, hidden: usize| rep.then(|| Mlp::new(v, p, hidden));
        let low = Tensor::from_slice(&dims.action_low).to_device(device);
        let high = Tensor::from_slice(&dims.action_high).to_device(device);
        let actor = |v: &Vars| Actor {
            mlp: Mlp::new(v, "actor", mlp_h),
            scale: (&high - &low) / 2.0,
            center: (&high + &low) / 2.0,
            low: low.shallow_clone(),
            high: high.shallow_clone(),
        };
        Self {
            encoder: Encoder { mlp: mlp(&v[0], "encoder", enc_h), fsq: fsq.clone() },
            dynamics: mlp(&v[0], "dynamics", dyn_h),
            target_encoder: Encoder { mlp: mlp(&v[1], "encoder", enc_h), fsq },
            actor: actor(&v[2]),
            target_actor: actor(&v[3]),
            critic: Critic::new(&v[4], "critic", mlp_h),
            target_critic: Critic::new(&v[5], "critic", mlp_h),
            reward_head: (rep && e.reward_head).then(|| Mlp::new(&v[0], "reward_head", dyn_h)),
            projection: (rep && e.projection_head).then(|| Mlp::new(&v[0], "projection", mlp_h)),
            target_projection: (rep && e.projection_head)
                .then(|| Mlp::new(&v[1], "projection", mlp_h)),
        }
    }
}

/// The seeds' batches stacked: every field `[S, ...]`.
fn stack(batches: &[Batch]) -> Batch {
    let st = |f: fn(&Batch) -> &Tensor| {
        Tensor::stack(&batches.iter().map(|b| f(b).shallow_clone()).collect::<Vec<_>>(), 0)
    };
    Batch {
        obs: st(|b| &b.obs),
        action: st(|b| &b.action),
        reward: st(|b| &b.reward),
        valid: st(|b| &b.valid),
        nstep_return: st(|b| &b.nstep_return),
        bootstrap_discount: st(|b| &b.bootstrap_discount),
        bootstrap_index: st(|b| &b.bootstrap_index),
    }
}

/// The random numbers of one batched update, each seed's row what that seed's agent
/// draws alone, in its order ([`SeedBatch::draw`]): the smoothing noise, then (for an
/// ensemble larger than `td3.critic_subset`) the critics of the TD target's min and
/// those of the actor's objective.
pub struct SeedDraws {
    /// Standard normal `[S, B, act]`.
    pub noise: Tensor,
    /// Indices of the critics drawn for the target, `[S, subset]`.
    pub target_critics: Option<Tensor>,
    /// Indices of the critics drawn for the actor, `[S, subset]`.
    pub actor_critics: Option<Tensor>,
}

impl SeedDraws {
    /// The seeds' draws stacked, seed `k`'s from `draws[k]` ([`SeedBatch::draw`]).
    pub fn stack(draws: &[SeedDraws]) -> Self {
        let st = |f: fn(&SeedDraws) -> Option<&Tensor>| {
            let rows: Option<Vec<Tensor>> =
                draws.iter().map(|d| f(d).map(Tensor::shallow_clone)).collect();
            rows.map(|r| Tensor::stack(&r, 0))
        };
        Self {
            noise: st(|d| Some(&d.noise)).expect("every draw has noise"),
            target_critics: st(|d| d.target_critics.as_ref()),
            actor_critics: st(|d| d.actor_critics.as_ref()),
        }
    }
}

/// The critics `draw` (`[S, k]`) selects from `q: [S, E, B]`: `[S, k, B]`.
fn drawn(q: &Tensor, draw: &Option<Tensor>) -> Tensor {
    match draw {
        Some(idx) => {
            let sz = q.size();
            let k = idx.size()[1];
            q.gather(1, &idx.unsqueeze(-1).expand([sz[0], k, sz[2]], false), false)
        }
        None => q.shallow_clone(),
    }
}

impl SeedBatch {
    /// One update of every seed, seed `k` on `batches[k]`, with fresh draws from
    /// libtorch's generator. Returns each seed's statistics.
    pub fn update_on(&mut self, batches: &[Batch]) -> Vec<UpdateStats> {
        assert_eq!(batches.len(), self.seeds, "one batch per seed");
        let draws: Vec<SeedDraws> = batches.iter().map(|b| self.draw(b)).collect();
        self.update_with_draws(batches, &SeedDraws::stack(&draws))
    }

    /// One seed's draws for an update on `batch` (rows `[B, act]` and `[subset]`), from
    /// libtorch's current generator in the single-seed agent's order: with that seed's
    /// generator installed, exactly what its agent draws.
    pub fn draw(&self, batch: &Batch) -> SeedDraws {
        let (b, act) = (batch.action.size()[0], batch.action.size()[2]);
        let noise = Tensor::randn([b, act], (Kind::Float, self.device));
        let e = self.cfg.td3.num_critics as i64;
        let k = self.cfg.td3.critic_subset as i64;
        let subset =
            || (e > k).then(|| Tensor::randperm(e, (Kind::Int64, self.device)).narrow(0, 0, k));
        let target_critics = subset();
        let actor_critics = subset();
        SeedDraws { noise, target_critics, actor_critics }
    }

    /// [`Self::update_on`] with given smoothing noise `[S, B, act]` and every critic in
    /// the min (an ensemble of `td3.critic_subset` critics at most).
    pub fn update_with_noise(&mut self, batches: &[Batch], noise: &Tensor) -> Vec<UpdateStats> {
        let d =
            SeedDraws { noise: noise.shallow_clone(), target_critics: None, actor_critics: None };
        self.update_with_draws(batches, &d)
    }

    /// [`Self::update_on`] with given draws (stacked, [`SeedDraws::stack`]).
    pub fn update_with_draws(&mut self, batches: &[Batch], draws: &SeedDraws) -> Vec<UpdateStats> {
        let batch = stack(batches);
        let actor_step = (self.updates + 1).is_multiple_of(self.cfg.td3.actor_update_freq as u64);
        fused::compute_scope(self.compute, self.kernels, || {
            self.update_stacked(&batch, draws, actor_step)
        })
    }

    fn update_stacked(
        &mut self,
        batch: &Batch,
        draws: &SeedDraws,
        actor_step: bool,
    ) -> Vec<UpdateStats> {
        let noise = &draws.noise;
        self.updates += 1;
        let (e, q) = (self.cfg.encoder.clone(), self.cfg.td3.clone());

        // 1. Representation, Eq. (5), per seed (zeros without representation learning,
        // as one agent's statistics).
        let rep = self.rep_opt.is_some().then(|| self.rep_loss(batch));
        let (rep_loss, rep_cos, rep_gn) = match (rep, self.rep_opt.as_mut()) {
            (Some((loss, cos)), Some(opt)) => {
                opt.zero_grad();
                loss.sum(Kind::Float).backward();
                let gn = clip_grad_norm_per_seed(opt.params(), e.grad_clip);
                opt.step();
                if e.target == TargetEncoder::Ema {
                    polyak(&self.stores[1], &self.stores[0], e.tau);
                }
                (loss, cos, gn)
            }
            _ => {
                let zero = || Tensor::zeros([self.seeds as i64], (Kind::Float, self.device));
                (zero(), zero(), zero())
            }
        };

        // 2. Critic, Eq. (6), on latents of the updated online encoder (no gradient).
        let (z, z_boot) = self.td_latents(batch);
        let y = tch::no_grad(|| {
            let n = &self.nets;
            let a = n.target_actor.forward(&z_boot);
            let scale = &n.actor.scale;
            let eps = (noise * q.policy_noise).clamp(-q.noise_clip, q.noise_clip) * scale;
            let a = (a + eps).clamp_tensor(Some(&n.actor.low), Some(&n.actor.high));
            let q = n.target_critic.forward(&z_boot, &a); // [S, E, B]
            let q_min = drawn(&q, &draws.target_critics).amin(1, false); // [S, B]
            &batch.nstep_return + &batch.bootstrap_discount * q_min
        });
        let qv = self.nets.critic.forward(&z, &batch.action.select(2, 0)); // [S, E, B]
        let critic_loss = (&qv - y.unsqueeze(1))
            .square()
            .mean_dim(2, false, Kind::Float)
            .sum_dim_intlist(1, false, Kind::Float);
        self.critic_opt.zero_grad();
        critic_loss.sum(Kind::Float).backward();
        let critic_gn = clip_grad_norm_per_seed(self.critic_opt.params(), 0.0);
        self.critic_opt.step();
        if q.critic_target_update == CriticTargetUpdate::EveryUpdate {
            polyak(&self.stores[5], &self.stores[4], q.tau);
        }

        // 3. Actor, Eq. (7), every `actor_update_freq` updates; the critics are
        // constants of L_pi, so their weights leave autograd for this step.
        let actor_loss = actor_step.then(|| {
            let a = self.nets.actor.forward(&z);
            set_requires_grad(self.critic_opt.params(), false);
            let qa = drawn(&self.nets.critic.forward(&z, &a), &draws.actor_critics);
            let value = match q.actor_q {
                ActorQ::Min => qa.amin(1, false),
                ActorQ::Mean => qa.mean_dim(1, false, Kind::Float),
            };
            let loss = -value.mean_dim(1, false, Kind::Float); // [S]
            self.actor_opt.zero_grad();
            loss.sum(Kind::Float).backward();
            set_requires_grad(self.critic_opt.params(), true);
            self.actor_opt.step();
            polyak(&self.stores[3], &self.stores[2], q.tau);
            if q.critic_target_update == CriticTargetUpdate::WithActor {
                polyak(&self.stores[5], &self.stores[4], q.tau);
            }
            loss.detach()
        });

        let (qv, rep_loss) = (qv.detach(), rep_loss.detach());
        let critic_loss = critic_loss.detach();
        (0..self.seeds as i64)
            .map(|k| {
                UpdateStats::of_update(
                    self.updates,
                    [rep_loss.get(k), rep_cos.get(k), rep_gn.get(k)],
                    critic_loss.get(k),
                    actor_loss.as_ref().map(|l| l.get(k)),
                    &qv.get(k),
                    &y.get(k),
                    critic_gn.get(k),
                )
            })
            .collect()
    }

    /// `(L_rep, mean cosine)` of Eq. (5) per seed, `[S]` each: the latent rollout
    /// `z_{h+1} = f(z_h + d(z_h, a_h))` against one target-encoder pass over `o_1..o_H`.
    fn rep_loss(&self, batch: &Batch) -> (Tensor, Tensor) {
        let n = &self.nets;
        let dynamics = n.dynamics.as_ref().expect("representation learning has dynamics");
        let h = self.cfg.encoder.horizon as i64;
        let sz = batch.obs.size();
        let (s, b, od) = (sz[0], sz[1], sz[3]);
        let z0 = n.encoder.forward(&batch.obs.select(2, 0)); // [S, B, D]
        let d = z0.size()[2];
        // The momentum encoder, or the online one under stop-gradient (Fig. 8's ablation).
        let target_encoder = match self.cfg.encoder.target {
            TargetEncoder::Ema => &n.target_encoder,
            TargetEncoder::StopGrad => &n.encoder,
        };
        let target = tch::no_grad(|| {
            target_encoder.forward(&batch.obs.narrow(2, 1, h).reshape([s, b * h, od]))
        })
        .view([s, b, h, d]);
        let mut z = z0;
        let mut inputs = Vec::with_capacity(h as usize);
        let mut preds = Vec::with_capacity(h as usize);
        for i in 0..h {
            inputs.push(z.shallow_clone());
            let x = Tensor::cat(&[&z, &batch.action.select(2, i)], -1);
            z = n.encoder.quantize(&(&z + dynamics.forward(&x)));
            preds.push(z.shallow_clone());
        }
        let pred = Tensor::stack(&preds, 2); // [S, B, H, D]
                                             // `[S, B, H, in] -> [S, B, H, out]` through a per-seed MLP.
        let per_step = |m: &Mlp, x: &Tensor| {
            let out = m.forward(&x.reshape([s, b * h, -1]));
            let o = out.size()[2];
            out.view([s, b, h, o])
        };
        let (p, t) = match (&n.projection, &n.target_projection) {
            (Some(proj), Some(ema)) => {
                // The EMA copy, or the online head without gradient (stop-gradient target).
                let t = tch::no_grad(|| match self.cfg.encoder.target {
                    TargetEncoder::Ema => per_step(ema, &target),
                    TargetEncoder::StopGrad => per_step(proj, &target),
                });
                (per_step(proj, &pred), t)
            }
            _ => (pred, target),
        };
        let cos = Tensor::cosine_similarity(&p, &t, -1, 1e-8); // [S, B, H]
        let valid = batch.valid.narrow(2, 0, h);
        let per_h = (cos * &valid).mean_dim(1, false, Kind::Float); // [S, H]
        let weighted = (&per_h * &self.rep_weights).sum_dim_intlist(1, false, Kind::Float);
        let mut loss = match self.cfg.encoder.loss_sign {
            LossSign::AsPrinted => weighted,
            LossSign::NegativeCosine => -weighted,
        };
        if let Some(head) = &n.reward_head {
            // The reward-prediction term of the ablation: (r_hat(z_h, a_h) - r_h)^2.
            let x = Tensor::cat(&[Tensor::stack(&inputs, 2), batch.action.narrow(2, 0, h)], -1);
            let r = per_step(head, &x).squeeze_dim(-1); // [S, B, H]
            let se = (r - batch.reward.narrow(2, 0, h)).square() * &valid;
            let per_h = se.mean_dim(1, false, Kind::Float); // [S, H]
            loss += (per_h * &self.rep_weights).sum_dim_intlist(1, false, Kind::Float);
        }
        (loss, per_h.mean_dim(1, false, Kind::Float).detach())
    }

    /// `z_t` and the bootstrap latent `z_{t+k}` per seed from the online encoder, no
    /// gradient, in one encoder pass over `2B` observations per seed.
    fn td_latents(&self, batch: &Batch) -> (Tensor, Tensor) {
        let sz = batch.obs.size();
        let (s, b, od) = (sz[0], sz[1], sz[3]);
        let idx = batch.bootstrap_index.view([s, b, 1, 1]).expand([s, b, 1, od], false);
        let boot = batch.obs.gather(2, &idx, false).squeeze_dim(2);
        let both = Tensor::cat(&[batch.obs.select(2, 0), boot], 1);
        let z = tch::no_grad(|| self.nets.encoder.forward(&both));
        (z.narrow(1, 0, b), z.narrow(1, b, b))
    }
}

fn set_requires_grad(params: &[Tensor], on: bool) {
    for p in params {
        let _ = p.set_requires_grad(on);
    }
}
