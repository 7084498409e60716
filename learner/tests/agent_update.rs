//! The update step: the fast implementation equals the plain one (losses to 1e-5), EMA
//! moves the momentum encoder by exactly tau, the actor updates every second step (and
//! logged statistics carry its latest loss between), the consistency loss ignores what
//! follows an episode's end, the latent has full rank at initialisation with FSQ, and the
//! agent's weights round-trip a checkpoint.

mod support;

use iqrl_common::config::{
    ActorQ, Config, CriticTargetUpdate, FusedKernels, Init, LossSign, Precision,
};
use iqrl_common::precision::Compute;
use iqrl_learner::agent::{polyak, Agent};
use iqrl_learner::diagnostics::latent_diagnostics;
use iqrl_learner::replay::{Batch, ReplayBuffer};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use support::{cuda_cfg, dims, lock, replay, small_cfg};
use tch::{nn, Device, Kind, Tensor};

fn values(stats: &iqrl_learner::agent::UpdateStats) -> Vec<(&'static str, f64)> {
    stats.values()
}

fn same_updates(cfg: &Config) {
    same_updates_on(cfg, Device::Cpu, 1e-5);
}

/// Four updates of the fast and the plain implementation from the same weights and
/// batches on `device` give the same losses and statistics to `tol` (relative).
fn same_updates_on(cfg: &Config, device: Device, tol: f64) {
    let r = replay(cfg);
    let mut fast = Agent::new(cfg, &dims(), device).unwrap();
    let mut slow = Agent::new(cfg, &dims(), device).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    for step in 0..4 {
        let host = r.sample(cfg.td3.batch_size, cfg.td3.n_step, cfg.td3.gamma, &mut rng).unwrap();
        let batch = host.to_device(device, 7, 3);
        tch::manual_seed(100 + step);
        let a = values(&fast.update_on(&batch));
        tch::manual_seed(100 + step);
        let b = values(&slow.update_plain_on(&batch));
        for ((name, x), (_, y)) in a.iter().zip(&b) {
            if x.is_nan() && y.is_nan() {
                continue;
            }
            assert!(x.is_finite() == y.is_finite(), "update {step}: {name} {x} vs {y}");
            let tol = tol * (1.0 + x.abs().max(y.abs()));
            assert!((x - y).abs() <= tol, "update {step}: {name} fast {x} vs plain {y}");
        }
    }
}

#[test]
fn fast_update_equals_plain_update_paper_config() {
    let _guard = lock();
    same_updates(&small_cfg());
}

/// The CUDA path: on a GPU the optimised update runs on the device and agrees with the
/// plain update there.
#[test]
#[ignore = "needs a CUDA device; bench/gpu.sh runs it (--include-ignored)"]
fn cuda_update_equals_plain_update_on_cuda() {
    let cfg = cuda_cfg();
    let _guard = lock();
    // cuBLAS may reorder sums between the two paths: a looser tolerance than on CPU.
    same_updates_on(&cfg, Device::Cuda(0), 1e-4);
}

/// CUDA graphs: on a GPU, updates replayed from the captured graphs (after the eager
/// warm-up, both phases of TD3's delayed actor step) give the same statistics and
/// weights as eager updates.
#[test]
#[ignore = "needs a CUDA device; bench/gpu.sh runs it (--include-ignored)"]
fn cuda_graph_updates_equal_eager_updates_on_cuda() {
    let mut cfg = cuda_cfg();
    let _guard = lock();
    cfg.system.cuda_graphs = true;
    // Target-policy noise off: graphs and eager draw from the generator at different
    // offsets, and the comparison is of the arithmetic.
    cfg.td3.policy_noise = 0.0;
    let device = Device::Cuda(0);
    let r = replay(&cfg);
    let mut graphed = Agent::new(&cfg, &dims(), device).unwrap();
    let mut eager = Agent::new(&cfg, &dims(), device).unwrap();
    assert!(graphed.uses_cuda_graphs());
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    for step in 0..10 {
        let host = r.sample(cfg.td3.batch_size, cfg.td3.n_step, cfg.td3.gamma, &mut rng).unwrap();
        let batch = host.to_device(device, 7, 3);
        let a = values(&graphed.update_graphed_on(&batch).unwrap());
        let b = values(&eager.update_on(&batch));
        for ((name, x), (_, y)) in a.iter().zip(&b) {
            if x.is_nan() && y.is_nan() {
                continue;
            }
            let tol = 1e-4 * (1.0 + x.abs().max(y.abs()));
            assert!((x - y).abs() <= tol, "update {step}: {name} graphed {x} vs eager {y}");
        }
    }
    assert_eq!(graphed.updates(), 10);
    for role in ["rep", "critic", "actor", "critic_target"] {
        for ((n, x), (_, y)) in
            snapshot(store(&graphed, role)).iter().zip(snapshot(store(&eager, role)))
        {
            let d = f64::try_from((x - &y).abs().max()).unwrap();
            assert!(d < 1e-4, "{role} {n}: graphed and eager weights differ by {d}");
        }
    }
}

/// `system.precision = "bf16"`: from the same weights and batches the updates follow the
/// float32 ones to bf16's precision, they are not the float32 arithmetic (the products
/// really run in bf16), and every weight, target and optimiser moment stays float32.
fn bf16_updates_track_float32(device: Device) {
    let mut cfg = small_cfg();
    cfg.system.device = if device == Device::Cpu { "cpu".into() } else { "cuda".into() };
    let r = replay(&cfg);
    let mut full = Agent::new(&cfg, &dims(), device).unwrap();
    cfg.system.precision = Precision::Bf16;
    let mut half = Agent::new(&cfg, &dims(), device).unwrap();
    assert_eq!(half.compute(), Compute::Bf16);
    assert_eq!(full.compute(), Compute::Fp32);
    // Acting runs in the agent's precision too: float32 actions, close to float32's
    // from the same weights, and not the same numbers.
    let obs = Tensor::randn([5, 7], (Kind::Float, device));
    let act = half.act_tensor(&obs, 0.0);
    assert_eq!(act.kind(), Kind::Float);
    let gap = f64::try_from((act - full.act_tensor(&obs, 0.0)).abs().max()).unwrap();
    assert!(gap > 0.0 && gap < 0.05, "bf16 and fp32 actions differ by {gap}");
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let mut differs = false;
    for step in 0..4 {
        let host = r.sample(cfg.td3.batch_size, cfg.td3.n_step, cfg.td3.gamma, &mut rng).unwrap();
        let batch = host.to_device(device, 7, 3);
        tch::manual_seed(100 + step);
        let a = values(&full.update_on(&batch));
        tch::manual_seed(100 + step);
        let b = values(&half.update_on(&batch));
        for ((name, x), (_, y)) in a.iter().zip(&b) {
            if !["rep_loss", "rep_cosine", "critic_loss", "actor_loss", "q_mean"].contains(name)
                || (x.is_nan() && y.is_nan())
            {
                continue;
            }
            // 8 bits of mantissa in every product, over a few updates.
            let tol = 0.05 * (0.1 + x.abs().max(y.abs()));
            assert!((x - y).abs() <= tol, "update {step}: {name} fp32 {x} vs bf16 {y}");
            differs |= x != y;
        }
    }
    assert!(differs, "bf16 gave exactly the float32 statistics: the products did not run in bf16");
    for (role, vs) in half.stores() {
        for (n, t) in vs.variables() {
            assert_eq!(t.kind(), Kind::Float, "{role} {n}");
        }
    }
    for (role, opt) in half.optimisers_mut() {
        for (n, t) in opt.state().0 {
            assert_eq!(t.kind(), Kind::Float, "{role} {n}");
        }
    }
}

/// `system.fused_kernels`: the CPU kernels (LayerNorm/Mish and FSQ) give the composed
/// ops' updates to float tolerance, and they really run (the weights are not bit for bit
/// the composed ones). They are off by default in either precision; `auto` turns them on
/// under bf16 only.
#[test]
fn fused_kernels_update_like_the_composed_ops() {
    let _guard = lock();
    let mut cfg = small_cfg();
    let r = replay(&cfg);
    assert!(!Agent::new(&cfg, &dims(), Device::Cpu).unwrap().fused_kernels(), "default, fp32");
    cfg.system.precision = Precision::Bf16;
    assert!(!Agent::new(&cfg, &dims(), Device::Cpu).unwrap().fused_kernels(), "default, bf16");
    cfg.system.precision = Precision::Fp32;
    cfg.system.fused_kernels = FusedKernels::Off;
    let mut composed = Agent::new(&cfg, &dims(), Device::Cpu).unwrap();
    cfg.system.fused_kernels = FusedKernels::On;
    let mut kernels = Agent::new(&cfg, &dims(), Device::Cpu).unwrap();
    assert!(kernels.fused_kernels() && !composed.fused_kernels());
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    for step in 0..4 {
        let host = r.sample(cfg.td3.batch_size, cfg.td3.n_step, cfg.td3.gamma, &mut rng).unwrap();
        let batch = host.to_device(Device::Cpu, 7, 3);
        tch::manual_seed(100 + step);
        let a = values(&composed.update_on(&batch));
        tch::manual_seed(100 + step);
        let b = values(&kernels.update_on(&batch));
        for ((name, x), (_, y)) in a.iter().zip(&b) {
            if x.is_nan() && y.is_nan() {
                continue;
            }
            let tol = 1e-4 * (1.0 + x.abs().max(y.abs()));
            assert!((x - y).abs() <= tol, "update {step}: {name} composed {x} vs kernels {y}");
        }
    }
    let mut differs = false;
    for ((role, a), (_, b)) in composed.stores().into_iter().zip(kernels.stores()) {
        let b = b.variables();
        for (n, x) in a.variables() {
            let d = f64::try_from((&x - &b[&n]).abs().max()).unwrap();
            assert!(d < 1e-4, "{role} {n}: composed and kernel weights differ by {d}");
            differs |= d > 0.0;
        }
    }
    assert!(differs, "bit-identical weights: the kernels did not run");
    cfg.system.fused_kernels = FusedKernels::Auto;
    assert!(!Agent::new(&cfg, &dims(), Device::Cpu).unwrap().fused_kernels(), "auto, fp32");
    cfg.system.precision = Precision::Bf16;
    assert!(Agent::new(&cfg, &dims(), Device::Cpu).unwrap().fused_kernels(), "auto, bf16");
}

#[test]
fn bf16_updates_track_float32_on_cpu() {
    let _guard = lock();
    bf16_updates_track_float32(Device::Cpu);
}

#[test]
#[ignore = "needs a CUDA device; bench/gpu.sh runs it (--include-ignored)"]
fn bf16_updates_track_float32_on_cuda() {
    let _ = cuda_cfg();
    let _guard = lock();
    bf16_updates_track_float32(Device::Cuda(0));
}

#[test]
fn fast_update_equals_plain_update_ablations() {
    let _guard = lock();
    let mut c = small_cfg();
    c.td3.n_step = 3;
    c.td3.num_critics = 3;
    c.encoder.loss_sign = LossSign::NegativeCosine;
    c.encoder.reward_head = true;
    c.encoder.projection_head = true;
    c.td3.actor_q = ActorQ::Mean;
    same_updates(&c);
    let mut c = small_cfg();
    c.td3.critic_target_update = CriticTargetUpdate::WithActor;
    c.encoder.init = Init::TorchDefault;
    c.td3.critic_init = Init::TorchDefault;
    c.td3.gamma = 1.0;
    same_updates(&c);
    let mut c = small_cfg();
    c.encoder.quantize = false;
    c.encoder.fsq_levels = vec![8, 6, 5];
    same_updates(&c);
    let mut c = small_cfg();
    c.encoder.enabled = false;
    same_updates(&c);
}

fn snapshot(vs: &nn::VarStore) -> Vec<(String, Tensor)> {
    let mut v: Vec<(String, Tensor)> =
        vs.variables().into_iter().map(|(n, t)| (n, t.detach().copy())).collect();
    v.sort_by(|a, b| a.0.cmp(&b.0));
    v
}

fn store<'a>(a: &'a Agent, role: &str) -> &'a nn::VarStore {
    a.stores().into_iter().find(|(r, _)| *r == role).unwrap().1
}

#[test]
fn polyak_moves_target_by_exactly_tau() {
    let _guard = lock();
    let online = nn::VarStore::new(Device::Cpu);
    let target = nn::VarStore::new(Device::Cpu);
    let o = online.root().randn_standard("w", &[5]);
    let t = target.root().randn_standard("w", &[5]);
    let before = t.copy();
    polyak(&target, &online, 0.25);
    let want = &before + (&o - &before) * 0.25;
    assert!(f64::try_from((t - want).abs().max()).unwrap() < 1e-7);
}

#[test]
fn momentum_encoder_moves_by_tau_each_update() {
    let _guard = lock();
    let cfg = small_cfg();
    let mut r = replay(&cfg);
    let mut a = Agent::new(&cfg, &dims(), Device::Cpu).unwrap();
    let tau = cfg.encoder.tau;
    for _ in 0..2 {
        let target_before = snapshot(store(&a, "encoder_target"));
        a.update(&mut r).unwrap();
        let online_after = store(&a, "rep").variables();
        let target_after = store(&a, "encoder_target").variables();
        let mut moved = false;
        for (n, before) in target_before {
            let want = &before + (&online_after[&n] - &before) * tau;
            let err = f64::try_from((&target_after[&n] - &want).abs().max()).unwrap();
            assert!(err < 1e-7, "{n}: target is {err} away from (1 - tau) target + tau online");
            moved |= f64::try_from((&target_after[&n] - &before).abs().max()).unwrap() > 0.0;
        }
        assert!(moved, "the momentum encoder did not move");
    }
}

/// The actor and its target move every second update; the target critics every update
/// (Algorithm 1, the default) or with the actor (`critic_target_update = "with_actor"`).
#[test]
fn actor_every_second_step_and_critic_targets_as_configured() {
    let _guard = lock();
    for rule in [CriticTargetUpdate::EveryUpdate, CriticTargetUpdate::WithActor] {
        let mut cfg = small_cfg();
        cfg.td3.critic_target_update = rule;
        assert_eq!(cfg.td3.actor_update_freq, 2);
        let mut r = replay(&cfg);
        let mut a = Agent::new(&cfg, &dims(), Device::Cpu).unwrap();
        for step in 1..=4u64 {
            let actor = snapshot(store(&a, "actor"));
            let actor_target = snapshot(store(&a, "actor_target"));
            let critic_target = snapshot(store(&a, "critic_target"));
            let critic = snapshot(store(&a, "critic"));
            let s = a.update(&mut r).unwrap();
            let changed = |before: &[(String, Tensor)], role: &str| {
                let now = store(&a, role).variables();
                before.iter().any(|(n, t)| !t.equal(&now[n]))
            };
            let even = step % 2 == 0;
            assert_eq!(s.actor_loss.is_some(), even, "update {step}");
            assert_eq!(changed(&actor, "actor"), even, "actor at update {step}");
            assert_eq!(changed(&actor_target, "actor_target"), even, "actor target at {step}");
            let critic_target_moves = even || rule == CriticTargetUpdate::EveryUpdate;
            assert_eq!(
                changed(&critic_target, "critic_target"),
                critic_target_moves,
                "critic target at update {step} under {rule:?}"
            );
            assert!(changed(&critic, "critic"), "the critic updates every step ({step})");
        }
    }
}

/// Logged statistics between actor steps carry the latest actor step's `L_pi`, so eval
/// rows (taken after whatever update came last) have no NaN actor loss once the actor
/// has stepped; before the first actor step it stays NaN.
#[test]
fn statistics_between_actor_steps_carry_the_latest_actor_loss() {
    let _guard = lock();
    let cfg = small_cfg();
    let mut r = replay(&cfg);
    let mut a = Agent::new(&cfg, &dims(), Device::Cpu).unwrap();
    let actor_loss = |s: &iqrl_learner::agent::UpdateStats| {
        s.values().into_iter().find(|(n, _)| *n == "actor_loss").unwrap().1
    };
    let first = a.update(&mut r).unwrap().carrying_actor_loss(None);
    assert!(actor_loss(&first).is_nan(), "no actor step yet");
    let second = a.update(&mut r).unwrap().carrying_actor_loss(Some(&first));
    let third = a.update(&mut r).unwrap();
    assert!(third.actor_loss.is_none(), "update 3 makes no actor step");
    let third = third.carrying_actor_loss(Some(&second));
    assert!(actor_loss(&second).is_finite());
    assert_eq!(actor_loss(&third), actor_loss(&second));
    let fourth = a.update(&mut r).unwrap().carrying_actor_loss(Some(&third));
    assert_ne!(actor_loss(&fourth), actor_loss(&second), "update 4 reports its own");
}

#[test]
fn consistency_loss_ignores_observations_after_the_end() {
    let _guard = lock();
    let cfg = small_cfg();
    let a = Agent::new(&cfg, &dims(), Device::Cpu).unwrap();
    let (b, l) = (16i64, cfg.encoder.horizon as i64);
    let obs = Tensor::randn([b, l + 1, 7], (Kind::Float, Device::Cpu));
    let action = Tensor::randn([b, l, 3], (Kind::Float, Device::Cpu)).clamp(-1.0, 1.0);
    // Every episode ends after transition 1: steps 2.. are masked.
    let valid = Tensor::ones([b, l], (Kind::Float, Device::Cpu));
    let _ = valid.narrow(1, 2, l - 2).fill_(0.0);
    let mk = |obs: Tensor, action: Tensor| Batch {
        obs,
        action,
        reward: Tensor::zeros([b, l], (Kind::Float, Device::Cpu)),
        valid: valid.shallow_clone(),
        nstep_return: Tensor::zeros([b], (Kind::Float, Device::Cpu)),
        bootstrap_discount: Tensor::zeros([b], (Kind::Float, Device::Cpu)),
        bootstrap_index: Tensor::ones([b], (Kind::Int64, Device::Cpu)),
    };
    let base = mk(obs.copy(), action.copy());
    let (l0, _) = a.representation_loss(&base).unwrap();
    // Garbage after the end (observations 3.., actions 2..) changes nothing ...
    let obs2 = obs.copy();
    let _ = obs2.narrow(1, 3, l - 2).fill_(123.0);
    let act2 = action.copy();
    let _ = act2.narrow(1, 2, l - 2).fill_(0.7);
    let (l1, _) = a.representation_loss(&mk(obs2, act2)).unwrap();
    assert!(f64::try_from((&l0 - &l1).abs()).unwrap() < 1e-6);
    // ... but inside the horizon it does (the test can fail).
    let obs3 = obs.copy();
    let _ = obs3.narrow(1, 2, 1).fill_(5.0);
    let (l2, _) = a.representation_loss(&mk(obs3, action.copy())).unwrap();
    assert!(f64::try_from((&l0 - &l2).abs()).unwrap() > 1e-4);
    // With the default sign (as printed) the loss is the weighted mean cosine:
    // two valid steps, weights 1 and 0.9, each cosine in [-1, 1].
    let v = f64::try_from(&l0).unwrap();
    assert!(v.abs() <= 1.9 + 1e-6, "{v}");
}

#[test]
fn fsq_latent_has_full_rank_at_initialisation() {
    let _guard = lock();
    let mut cfg = small_cfg();
    // Section 3's claim is about the orthogonal initialisation.
    cfg.encoder.init = Init::Orthogonal;
    cfg.encoder.latent_dim = 128; // 256 latent entries
    let a = Agent::new(&cfg, &dims(), Device::Cpu).unwrap();
    let obs = Tensor::randn([1024, 7], (Kind::Float, Device::Cpu));
    let d = latent_diagnostics(&a.encode(&obs), a.encoder().fsq.as_ref());
    assert_eq!(d.full_rank, 256);
    assert_eq!(d.rank[2], 256, "rank at t = 1e-3 (relative): {:?}", d);
    assert_eq!(d.rank_abs[0], 256, "rank above 1e-1 (absolute): {:?}", d);
    let (mean, lo, hi) = d.active_codebook_pct.unwrap();
    assert!(lo > 0.0 && hi <= 100.0 && mean >= lo && mean <= hi);
}

fn agent_after_three_updates(cfg: &Config, r: &mut ReplayBuffer) -> Agent {
    let mut a = Agent::new(cfg, &dims(), Device::Cpu).unwrap();
    for _ in 0..3 {
        a.update(r).unwrap();
    }
    a
}

/// A resumed agent continues libtorch's noise stream: its next update (smoothing noise
/// and all) equals the next update of the agent that wrote the checkpoint.
#[test]
fn resumed_agent_continues_the_noise_stream() {
    let _guard = lock();
    let cfg = small_cfg();
    let mut r = replay(&cfg);
    let mut a = agent_after_three_updates(&cfg, &mut r);
    let dir = tempfile::tempdir().unwrap();
    let path = iqrl_learner::checkpoint::save(dir.path(), &mut a, &serde_json::json!({}), None, 0)
        .unwrap();
    let sa: Vec<_> = (0..2).map(|_| a.update(&mut r).unwrap().values()).collect();
    // A new agent reseeds libtorch's generator; loading must bring the saved state back.
    let mut b = Agent::new(&cfg, &dims(), Device::Cpu).unwrap();
    iqrl_learner::checkpoint::load(&path, &mut b).unwrap();
    let sb: Vec<_> = (0..2).map(|_| b.update(&mut r).unwrap().values()).collect();
    assert_eq!(format!("{sa:?}"), format!("{sb:?}"));
    // And the noise does matter: without the restore the updates differ.
    let mut c = Agent::new(&cfg, &dims(), Device::Cpu).unwrap();
    iqrl_learner::checkpoint::load(&path, &mut c).unwrap();
    tch::manual_seed(12345);
    let sc = c.update(&mut r).unwrap().values();
    assert_ne!(format!("{:?}", sa[0]), format!("{sc:?}"));
}

#[test]
fn checkpoint_round_trip_restores_networks_and_optimisers() {
    let _guard = lock();
    let cfg = small_cfg();
    let mut r = replay(&cfg);
    let mut a = agent_after_three_updates(&cfg, &mut r);
    let dir = tempfile::tempdir().unwrap();
    let extra = serde_json::json!({"env_step": 42});
    let path = iqrl_learner::checkpoint::save(dir.path(), &mut a, &extra, Some(&r), 0).unwrap();
    assert_eq!(iqrl_learner::checkpoint::latest(dir.path()).unwrap().unwrap(), path);
    let mut b = Agent::new(&cfg, &dims(), Device::Cpu).unwrap();
    let (back, rb) = iqrl_learner::checkpoint::load(&path, &mut b).unwrap();
    assert_eq!(back, extra);
    assert_eq!(b.updates(), 3);
    assert!(rb.is_some());
    for ((role, va), (_, vb)) in a.stores().into_iter().zip(b.stores()) {
        let (x, y) = (va.variables(), vb.variables());
        for (n, t) in x {
            assert!(t.equal(&y[&n]), "{role}/{n}");
        }
    }
    // Same next update: the optimiser moments and the sampling RNG came back too.
    tch::manual_seed(9);
    let sa = a.update(&mut r).unwrap().values();
    tch::manual_seed(9);
    let sb = b.update(&mut r).unwrap().values();
    assert_eq!(format!("{sa:?}"), format!("{sb:?}"));
    // Acting weights load into an actor-side ActingPolicy by name.
    let mut vs = nn::VarStore::new(Device::Cpu);
    let d = dims();
    let pi =
        iqrl_common::nets::ActingPolicy::new(&vs.root(), &cfg, 7, 3, &d.action_low, &d.action_high);
    iqrl_common::weights::decode_into(&mut vs, &a.acting_weights().unwrap()).unwrap();
    let obs = Tensor::randn([5, 7], (Kind::Float, Device::Cpu));
    assert!(pi.act(&obs, 0.0).allclose(&a.act_tensor(&obs, 0.0), 1e-6, 1e-6, false));
}

#[test]
fn checkpoints_at_one_update_count_get_their_own_names_and_the_newest_k_are_kept() {
    let _guard = lock();
    let cfg = small_cfg();
    let r = replay(&cfg);
    let mut a = Agent::new(&cfg, &dims(), Device::Cpu).unwrap();
    let dir = tempfile::tempdir().unwrap();
    // Before learning starts every checkpoint is at update 0.
    let paths: Vec<_> = (0..3)
        .map(|i| {
            let extra = serde_json::json!({ "i": i });
            iqrl_learner::checkpoint::save(dir.path(), &mut a, &extra, Some(&r), 2).unwrap()
        })
        .collect();
    let names: Vec<_> = paths.iter().map(|p| p.file_name().unwrap().to_owned()).collect();
    assert_eq!(names, ["ckpt-0000000000", "ckpt-0000000000-2", "ckpt-0000000000-3"]);
    assert!(!paths[0].exists(), "keep = 2");
    assert!(!paths[1].join("replay.bin").exists() && paths[2].join("replay.bin").is_file());
    let latest = iqrl_learner::checkpoint::latest(dir.path()).unwrap().unwrap();
    assert_eq!(latest, paths[2]);
    let mut b = Agent::new(&cfg, &dims(), Device::Cpu).unwrap();
    let (extra, rb) = iqrl_learner::checkpoint::load(&latest, &mut b).unwrap();
    assert_eq!((extra, rb.is_some()), (serde_json::json!({ "i": 2 }), true));
    let (extra, rb) = iqrl_learner::checkpoint::load(&paths[1], &mut b).unwrap();
    assert_eq!((extra, rb.is_none()), (serde_json::json!({ "i": 1 }), true));
}
