//! Several seeds in one learner: seed `k` of a [`SeedBatch`] takes the same updates as
//! agent `k` trained alone (statistics and every weight and optimiser moment, to float
//! tolerance), and settings the batch does not support are refused by name.

mod support;

use std::collections::HashMap;

use iqrl_common::config::{ActorQ, Config, CriticTargetUpdate, LossSign, Precision, TargetEncoder};
use iqrl_learner::agent::Agent;
use iqrl_learner::seed_batch::{SeedBatch, SeedDraws};
use support::{dims, lock, replay, small_cfg};
use tch::{Device, Kind, Tensor};

fn with_seed(cfg: &Config, seed: u64) -> Config {
    let mut c = cfg.clone();
    c.train.seed = seed;
    c
}

/// Every tensor of an agent by `role/name`: weights of every store and Adam moments.
fn state(agent: &mut Agent) -> HashMap<String, Tensor> {
    let mut out = HashMap::new();
    for (role, vs) in agent.stores() {
        for (n, t) in vs.variables() {
            out.insert(format!("{role}/{n}"), t.detach().copy());
        }
    }
    for (role, opt) in agent.optimisers_mut() {
        for (n, t) in opt.state().0 {
            out.insert(format!("{role}-opt/{n}"), t.copy());
        }
    }
    out
}

fn max_abs_diff(a: &Tensor, b: &Tensor) -> f64 {
    f64::try_from((a - b).abs().max()).unwrap()
}

/// `updates` updates of seeds `seeds` alone and as one batch, from the same weights and
/// batches and the same smoothing noise: statistics to `1e-4` relative, weights and
/// moments to `atol`.
fn batch_equals_singles(cfg: &Config, seeds: &[u64], updates: usize, atol: f64) {
    let _guard = lock();
    let r = replay(cfg);
    let mut singles: Vec<Agent> = seeds
        .iter()
        .map(|&s| Agent::new(&with_seed(cfg, s), &dims(), Device::Cpu).unwrap())
        .collect();
    let mut members: Vec<Agent> = seeds
        .iter()
        .map(|&s| Agent::new(&with_seed(cfg, s), &dims(), Device::Cpu).unwrap())
        .collect();
    let mut batch = SeedBatch::from_agents(&mut members.iter_mut().collect::<Vec<_>>()).unwrap();
    assert_eq!(batch.seeds(), seeds.len());
    for step in 0..updates {
        let mut batches = Vec::new();
        let mut draws = Vec::new();
        let mut single_stats = Vec::new();
        for (k, single) in singles.iter_mut().enumerate() {
            // Each seed samples with its own generator: the member agent's is the
            // single agent's, so both see the same windows.
            let b = members[k].sample(&r).unwrap();
            let own = single.sample(&r).unwrap();
            assert_eq!(max_abs_diff(&b.obs, &own.obs), 0.0, "seed {k} sampled other windows");
            let draw_seed = 1000 * step as i64 + k as i64;
            tch::manual_seed(draw_seed);
            single_stats.push(single.update_on(&own).values());
            // The same generator state: the batch draws what the single agent drew
            // (noise, then any critic subsets), in its order.
            tch::manual_seed(draw_seed);
            draws.push(batch.draw(&b));
            batches.push(b);
        }
        let stats = batch.update_with_draws(&batches, &SeedDraws::stack(&draws));
        for (k, (got, want)) in stats.iter().zip(&single_stats).enumerate() {
            for ((name, x), (_, y)) in got.values().iter().zip(want) {
                if x.is_nan() && y.is_nan() {
                    continue;
                }
                let tol = 1e-4 * (1.0 + x.abs().max(y.abs()));
                assert!(
                    (x - y).abs() <= tol,
                    "update {step} seed {k}: {name} batched {x} alone {y}"
                );
            }
        }
    }
    let mut first: Option<HashMap<String, Tensor>> = None;
    for (k, single) in singles.iter_mut().enumerate() {
        batch.write_back(k, &mut members[k]).unwrap();
        assert_eq!(members[k].updates(), single.updates());
        let (got, want) = (state(&mut members[k]), state(single));
        assert_eq!(got.len(), want.len());
        for (name, w) in &want {
            let d = max_abs_diff(&got[name], w);
            assert!(d <= atol, "seed {k}: {name} differs by {d} after {updates} updates");
        }
        // The seeds are different agents (their own initialisation and batches).
        match &first {
            None => first = Some(want),
            Some(f) => {
                let n = "actor/actor.0.linear.weight";
                assert!(max_abs_diff(&f[n], &want[n]) > 1e-3, "seeds {k} and 0 share weights");
            }
        }
    }
}

#[test]
fn seed_k_of_a_batch_takes_the_updates_of_seed_k_alone() {
    // Four updates: two with the actor step (every second), AdamW's decay on.
    let mut cfg = small_cfg();
    cfg.encoder.weight_decay = 0.01;
    batch_equals_singles(&cfg, &[1, 2, 3], 4, 1e-4);
}

/// A clipping threshold below the gradients' norms, so that each seed's own norm
/// decides its scale (one norm over all seeds would scale them alike).
#[test]
fn each_seed_clips_its_own_gradient_norm() {
    let mut cfg = small_cfg();
    cfg.encoder.grad_clip = 0.05;
    batch_equals_singles(&cfg, &[4, 5], 3, 1e-4);
}

#[test]
fn the_batch_follows_the_settings_that_shape_the_update() {
    let mut cfg = small_cfg();
    cfg.encoder.quantize = false;
    cfg.encoder.loss_sign = LossSign::NegativeCosine;
    cfg.td3.n_step = 3;
    cfg.td3.actor_q = ActorQ::Mean;
    cfg.td3.critic_target_update = CriticTargetUpdate::WithActor;
    batch_equals_singles(&cfg, &[7, 8], 4, 1e-4);
}

/// The newest authors' ensemble: 5 critics, the target's min over a random 2 and the
/// actor's mean over another random 2, drawn afresh per seed and update.
#[test]
fn each_seed_draws_its_own_critic_subsets() {
    let mut cfg = small_cfg();
    cfg.td3.num_critics = 5;
    cfg.td3.critic_subset = 2;
    cfg.td3.actor_q = ActorQ::Mean;
    batch_equals_singles(&cfg, &[9, 10], 4, 1e-4);
}

/// The reward-prediction term (Fig. 9's ablation) and the projection head with its
/// EMA copy (the authors' fish settings), together.
#[test]
fn the_reward_and_projection_heads_train_per_seed() {
    let mut cfg = small_cfg();
    cfg.encoder.reward_head = true;
    cfg.encoder.projection_head = true;
    batch_equals_singles(&cfg, &[13, 14], 4, 1e-4);
}

/// The projection head under the stop-gradient target: the online head on both sides.
#[test]
fn the_projection_head_under_the_stop_gradient_target() {
    let mut cfg = small_cfg();
    cfg.encoder.projection_head = true;
    cfg.encoder.target = TargetEncoder::StopGrad;
    batch_equals_singles(&cfg, &[15, 16], 3, 1e-4);
}

/// Fig. 8's ablation: the online encoder under stop-gradient as the target, no EMA.
#[test]
fn the_stop_gradient_target_is_the_online_encoder() {
    let mut cfg = small_cfg();
    cfg.encoder.target = TargetEncoder::StopGrad;
    batch_equals_singles(&cfg, &[11, 12], 3, 1e-4);
}

/// The paper's TD3 baseline (`encoder.enabled = false`): the critic and actor on the
/// observations, no representation step, with n-step returns as the baseline's presets
/// may use.
#[test]
fn plain_td3_seeds_train_like_agents_alone() {
    let mut cfg = small_cfg();
    cfg.encoder.enabled = false;
    cfg.td3.n_step = 3;
    batch_equals_singles(&cfg, &[17, 18, 19], 4, 1e-4);
}

/// `system.precision = "bf16"` in the batch: from the same agents, batches and draws
/// the batched updates follow the float32 batch's to bf16's precision, are not its
/// arithmetic (the products run in bf16), and every weight and moment stays float32.
#[test]
fn a_bf16_batch_tracks_the_float32_batch() {
    let _guard = lock();
    let cfg = small_cfg();
    let r = replay(&cfg);
    let mut half_cfg = cfg.clone();
    half_cfg.system.precision = Precision::Bf16;
    let build = |c: &Config| -> Vec<Agent> {
        [1, 2]
            .iter()
            .map(|&s| Agent::new(&with_seed(c, s), &dims(), Device::Cpu).unwrap())
            .collect()
    };
    let (mut full_agents, mut half_agents) = (build(&cfg), build(&half_cfg));
    let mut full = SeedBatch::from_agents(&mut full_agents.iter_mut().collect::<Vec<_>>()).unwrap();
    let mut half = SeedBatch::from_agents(&mut half_agents.iter_mut().collect::<Vec<_>>()).unwrap();
    let mut differs = false;
    for step in 0..3 {
        let batches: Vec<_> = full_agents.iter_mut().map(|a| a.sample(&r).unwrap()).collect();
        tch::manual_seed(200 + step);
        let draws: Vec<SeedDraws> = batches.iter().map(|b| full.draw(b)).collect();
        let draws = SeedDraws::stack(&draws);
        let a = full.update_with_draws(&batches, &draws);
        let b = half.update_with_draws(&batches, &draws);
        for (k, (x, y)) in a.iter().zip(&b).enumerate() {
            for ((name, x), (_, y)) in x.values().iter().zip(y.values()) {
                if !["rep_loss", "critic_loss", "q_mean"].contains(name) {
                    continue;
                }
                let tol = 0.05 * (0.1 + x.abs().max(y.abs()));
                assert!((x - y).abs() <= tol, "update {step} seed {k}: {name} fp32 {x} bf16 {y}");
                differs |= *x != y;
            }
        }
    }
    assert!(differs, "bf16 gave exactly the float32 statistics: the products did not run in bf16");
    for (k, agent) in half_agents.iter_mut().enumerate() {
        half.write_back(k, agent).unwrap();
        for (role, vs) in agent.stores() {
            for (n, t) in vs.variables() {
                assert_eq!(t.kind(), Kind::Float, "seed {k}: {role} {n}");
            }
        }
    }
}

#[test]
fn unsupported_settings_and_mismatched_agents_are_refused_by_name() {
    let _guard = lock();
    let mut cfg = small_cfg();
    cfg.system.cuda_graphs = true;
    let mut agents: Vec<Agent> = [1, 2]
        .iter()
        .map(|&s| Agent::new(&with_seed(&cfg, s), &dims(), Device::Cpu).unwrap())
        .collect();
    let err = SeedBatch::from_agents(&mut agents.iter_mut().collect::<Vec<_>>())
        .err()
        .expect("refused")
        .to_string();
    assert!(err.contains("system.cuda_graphs = true"), "{err}");

    let cfg = small_cfg();
    let mut other = cfg.clone();
    other.td3.lr = 1e-3;
    let mut agents = [
        Agent::new(&with_seed(&cfg, 1), &dims(), Device::Cpu).unwrap(),
        Agent::new(&with_seed(&other, 2), &dims(), Device::Cpu).unwrap(),
    ];
    let err = SeedBatch::from_agents(&mut agents.iter_mut().collect::<Vec<_>>())
        .err()
        .expect("refused")
        .to_string();
    assert!(err.contains("seed 2") && err.contains("more than its seed"), "{err}");
    assert!(SeedBatch::from_agents(&mut []).is_err());
}
