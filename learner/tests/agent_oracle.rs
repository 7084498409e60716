//! One update of ours against an independent implementation: the plain PyTorch update
//! of `bench/torch_update.py` (written to the paper's equations with `torch.nn`,
//! `torch.optim.AdamW`/`Adam` and `clip_grad_norm_`), run by the venv's Python. From
//! identical weights, batches and smoothing noise, two updates (the second with the
//! actor step) give the same three losses and the same parameters of every network,
//! online and target, to 1e-5; under both signs of Eq. (5) (`encoder.loss_sign`).

mod support;

use std::path::PathBuf;
use std::process::Command;

use iqrl_common::config::{Config, LossSign};
use iqrl_learner::agent::Agent;
use iqrl_learner::replay::Batch;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use support::{dims, lock, replay, small_cfg};
use tch::{Device, Kind, Tensor};

fn python() -> PathBuf {
    let p = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../.venv/bin/python");
    assert!(p.exists(), "{} missing: run scripts/setup --test", p.display());
    p
}

fn script() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../bench/torch_update.py")
}

/// The noise the agent draws first in update `u` (it is the first random op after
/// the seed is set), drawn the same way here for the oracle.
fn noise_of_update(u: i64, b: i64, act: i64) -> Tensor {
    tch::manual_seed(1000 + u);
    Tensor::randn([b, act], (Kind::Float, Device::Cpu))
}

fn max_abs_diff(a: &Tensor, b: &Tensor) -> f64 {
    f64::try_from((a - b).abs().max()).unwrap()
}

#[test]
fn two_updates_equal_the_plain_pytorch_update() {
    let _guard = lock();
    let cfg = small_cfg();
    assert_eq!(cfg.encoder.loss_sign, LossSign::AsPrinted, "the default sign");
    two_updates_equal_the_oracle(cfg);
}

#[test]
fn two_updates_equal_the_plain_pytorch_update_under_the_negative_cosine() {
    let _guard = lock();
    let mut cfg = small_cfg();
    cfg.encoder.loss_sign = LossSign::NegativeCosine;
    two_updates_equal_the_oracle(cfg);
}

fn two_updates_equal_the_oracle(mut cfg: Config) {
    // The oracle's shapes: encoder [enc], dynamics, actor and critics [hidden].
    cfg.encoder.latent_dim = 16;
    cfg.encoder.mlp_dims = vec![32];
    cfg.encoder.dynamics_mlp_dims = vec![48, 48];
    cfg.td3.mlp_dims = vec![48, 48];
    cfg.td3.batch_size = 16;
    let d = dims();
    let (b, act) = (cfg.td3.batch_size as i64, d.action_dim as i64);
    let mut agent = Agent::new(&cfg, &d, Device::Cpu).unwrap();

    let mut named: Vec<(String, Tensor)> = Vec::new();
    for (role, vs) in agent.stores() {
        for (n, t) in vs.variables() {
            named.push((format!("{role}/{n}"), t.detach().copy()));
        }
    }
    let before: std::collections::HashMap<String, Tensor> =
        named.iter().map(|(n, t)| (n.clone(), t.copy())).collect();
    // Windows from a replay whose episodes end by truncation and by termination.
    let r = replay(&cfg);
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let batches: Vec<Batch> = (0..2)
        .map(|_| {
            let host = r.sample(cfg.td3.batch_size, cfg.td3.n_step, cfg.td3.gamma, &mut rng);
            host.unwrap().to_device(Device::Cpu, d.obs_dim, d.action_dim)
        })
        .collect();
    let has_end = batches.iter().any(|x| f64::try_from(x.valid.min()).unwrap() == 0.0);
    assert!(has_end, "the batches should hold windows that cross an episode's end");
    for (u, x) in batches.iter().enumerate() {
        let fields = [
            ("obs", &x.obs),
            ("action", &x.action),
            ("valid", &x.valid),
            ("nstep_return", &x.nstep_return),
            ("bootstrap_discount", &x.bootstrap_discount),
        ];
        for (k, t) in fields {
            named.push((format!("batch{u}/{k}"), t.copy()));
        }
        named.push((format!("batch{u}/bootstrap_index"), x.bootstrap_index.to_kind(Kind::Float)));
        named.push((format!("batch{u}/noise"), noise_of_update(u as i64, b, act)));
    }
    let dir = tempfile::tempdir().unwrap();
    let spec = serde_json::json!({
        "obs": d.obs_dim, "act": d.action_dim, "latent": cfg.encoder.latent_dim,
        "levels": cfg.encoder.fsq_levels, "horizon": cfg.encoder.horizon,
        "n_step": cfg.td3.n_step, "enc_hidden": cfg.encoder.mlp_dims,
        "hidden": cfg.td3.mlp_dims, "low": d.action_low, "high": d.action_high,
        "updates": batches.len(), "loss_sign": cfg.encoder.loss_sign,
    });
    std::fs::write(dir.path().join("spec.json"), spec.to_string()).unwrap();
    let bytes = iqrl_common::weights::encode_named(&named).unwrap();
    std::fs::write(dir.path().join("in.safetensors"), bytes).unwrap();
    let out = Command::new(python())
        .arg(script())
        .arg("--oracle")
        .arg(dir.path())
        .arg("--threads")
        .arg("1")
        .output()
        .unwrap();
    assert!(out.status.success(), "oracle failed: {}", String::from_utf8_lossy(&out.stderr));

    // Ours, on the same batches with the same noise.
    let mut ours = Vec::new();
    for (u, x) in batches.iter().enumerate() {
        tch::manual_seed(1000 + u as i64);
        ours.push(agent.update_on(x).values());
    }
    let theirs =
        iqrl_common::weights::decode(&std::fs::read(dir.path().join("out.safetensors")).unwrap())
            .unwrap();
    for (u, stats) in ours.iter().enumerate() {
        for (our_name, their_name) in
            [("rep_loss", "rep"), ("critic_loss", "critic"), ("actor_loss", "actor")]
        {
            let x = stats.iter().find(|(n, _)| *n == our_name).unwrap().1;
            let Some(t) = theirs.get(&format!("loss/{their_name}{u}")) else {
                assert!(x.is_nan(), "update {u}: we made an actor step, the oracle did not");
                continue;
            };
            let y = f64::try_from(t.get(0)).unwrap();
            assert!((x - y).abs() <= 1e-5 * (1.0 + y.abs()), "update {u}: {our_name} {x} vs {y}");
        }
    }
    let mut compared = 0;
    for (role, vs) in agent.stores() {
        for (n, t) in vs.variables() {
            let key = format!("{role}/{n}");
            let want = theirs.get(&key).unwrap_or_else(|| panic!("the oracle has no {key}"));
            let diff = max_abs_diff(&t, want);
            assert!(diff < 1e-5, "{key}: ours and the oracle's differ by {diff} after two updates");
            // The steps themselves, relative to their size: a weight decay of 0.01 at
            // lr 1e-4 moves a weight by 1e-6, below the absolute tolerance above, but by
            // 1% of its Adam step.
            let (ours_step, their_step) = (&t - &before[&key], want - &before[&key]);
            let scale = f64::try_from(their_step.abs().max()).unwrap();
            let off = max_abs_diff(&ours_step, &their_step);
            assert!(
                off <= 1e-3 * scale + 1e-7,
                "{key}: our step differs from the oracle's by {off} (its largest entry {scale})"
            );
            compared += 1;
        }
    }
    // Encoder (4 tensors + last 2), dynamics, actor, critics: every store was compared.
    assert!(compared > 40, "only {compared} tensors compared");
}
