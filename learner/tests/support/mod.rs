//! What the agent tests share: small networks, a synthetic replay, the lock on
//! libtorch's global generator, and the CUDA skip.

#![allow(dead_code)] // each test binary uses its own part

use iqrl_common::config::Config;
use iqrl_common::TaskSpec;
use iqrl_learner::agent::replay_window;
use iqrl_learner::replay::ReplayBuffer;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// libtorch's RNG is global and the tests of this file run on parallel threads: each
/// test holds this lock so that agents built "with the same seed" really get the same
/// weights and noise.
pub static TORCH_RNG: std::sync::Mutex<()> = std::sync::Mutex::new(());

pub fn lock() -> std::sync::MutexGuard<'static, ()> {
    TORCH_RNG.lock().unwrap_or_else(|e| e.into_inner())
}

pub fn small_cfg() -> Config {
    let mut c = Config::default();
    c.encoder.latent_dim = 32;
    c.encoder.mlp_dims = vec![64];
    c.encoder.dynamics_mlp_dims = vec![64, 64];
    c.td3.mlp_dims = vec![64, 64];
    c.td3.batch_size = 32;
    c
}

/// A made-up task: 7 observations, 3 actions with uneven bounds.
pub fn dims() -> TaskSpec {
    TaskSpec::from_layout(
        "synthetic",
        vec![("obs".into(), vec![7])],
        (vec![-1.0, -2.0, 0.0], vec![1.0, 2.0, 1.0]),
        Some(100),
        2,
    )
    .unwrap()
}

/// A replay with a few synthetic episodes of 50 steps (some ending early by termination).
pub fn replay(cfg: &Config) -> ReplayBuffer {
    let d = dims();
    let mut r = ReplayBuffer::new(10_000, d.obs_dim, d.action_dim, replay_window(cfg));
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    for ep in 0..6u64 {
        let mut o: Vec<f32> = (0..d.obs_dim).map(|_| rng.random_range(-1.0..1.0)).collect();
        r.begin_episode(ep % 2, &o).unwrap();
        let len = if ep == 3 { 20 } else { 50 };
        for t in 0..len {
            let a: Vec<f32> = (0..d.action_dim).map(|_| rng.random_range(-1.0..1.0)).collect();
            o = (0..d.obs_dim).map(|_| rng.random_range(-1.0..1.0)).collect();
            let end = t + 1 == len;
            r.push(ep % 2, &a, rng.random_range(0.0..1.0), &o, end && ep == 3, end && ep != 3)
                .unwrap();
        }
    }
    r
}

/// CUDA device 0, for a test that is run only where one is present (ignored by default,
/// `--include-ignored` on a GPU machine): without one it fails instead of passing.
pub fn cuda_device() -> tch::Device {
    assert!(
        tch::Cuda::is_available(),
        "this test needs a CUDA device and libtorch sees none (tch::Cuda::is_available() is false)"
    );
    tch::Device::Cuda(0)
}

/// The small config on CUDA; fails without a CUDA device (the CUDA tests are ignored
/// tests, run where a GPU is).
pub fn cuda_cfg() -> Config {
    cuda_device();
    let mut cfg = small_cfg();
    cfg.system.device = "cuda".into();
    cfg
}
