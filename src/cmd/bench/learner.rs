//! `iqrl bench learner`: updates/s of the iQRL update at the paper configuration
//! (replay sampling included), and at dog-run's sizes.
//!
//! The replay is filled with synthetic episodes of the task's sizes (random
//! observations, actions and rewards: the arithmetic of an update does not depend on
//! the values), then `--updates` updates are timed after `--warmup` untimed ones.

use std::time::Instant;

use clap::Args;
use iqrl_common::config::Config;
use iqrl_learner::agent::{replay_window, Agent, AgentDims};
use iqrl_learner::replay::ReplayBuffer;
use rand::{Rng, SeedableRng};

use super::super::ConfigFlags;

/// Flags of this command.
#[derive(Debug, Args)]
pub struct BenchLearnerArgs {
    #[command(flatten)]
    config: ConfigFlags,
    /// cpu, cuda, cuda:N or auto.
    #[arg(long, default_value = "cpu")]
    device: String,
    /// Timed updates per configuration.
    #[arg(long, default_value_t = 50)]
    updates: u64,
    /// Untimed updates first (allocator and kernel warm-up).
    #[arg(long, default_value_t = 5)]
    warmup: u64,
    /// Only the given task's sizes (skip the dog-run sizes).
    #[arg(long)]
    only_task: bool,
}

/// Observation and action sizes of the tasks benchmarked (REFERENCE.md section 4).
fn sizes(task: &str) -> Option<(usize, usize)> {
    let domain = task.split('-').next()?;
    Some(match domain {
        "walker" => (24, 6),
        "dog" => (223, 38),
        "humanoid" => (67, 21),
        "cheetah" => (17, 6),
        "quadruped" => (78, 12),
        "cartpole" => (5, 1),
        "hopper" => (15, 4),
        "acrobot" => (6, 1),
        "reacher" => (6, 2),
        "fish" => (24, 5),
        _ => return None,
    })
}

/// Runs the command.
pub fn run(a: BenchLearnerArgs) -> anyhow::Result<()> {
    let task = a.config.task.clone().unwrap_or_else(|| "walker-walk".into());
    let mut tasks = vec![task.clone()];
    if !a.only_task && !task.starts_with("dog") {
        tasks.push("dog-run".into());
    }
    println!("threads: {}", tch::get_num_threads());
    for t in tasks {
        let mut flags = a.config.clone();
        flags.task = Some(t.clone());
        let extra = [iqrl_common::config::Override {
            key: "system.device".into(),
            value: toml::Value::String(a.device.clone()),
        }];
        let cfg = flags.resolve(&extra)?;
        let (obs, act) = sizes(&t).ok_or_else(|| {
            anyhow::anyhow!("bench learner knows the sizes of walker, dog, humanoid, cheetah, quadruped, cartpole, hopper, acrobot, reacher, fish; not `{t}`")
        })?;
        let ups = bench_one(&cfg, obs, act, a.warmup, a.updates)?;
        println!(
            "task {t}: obs {obs} act {act} latent {}x{} batch {} horizon {} critics {} device {}: {ups:.2} updates/s",
            cfg.encoder.latent_dim,
            cfg.encoder.fsq_levels.len(),
            cfg.td3.batch_size,
            cfg.encoder.horizon,
            cfg.td3.num_critics,
            a.device
        );
    }
    Ok(())
}

fn bench_one(cfg: &Config, obs: usize, act: usize, warmup: u64, n: u64) -> anyhow::Result<f64> {
    let dims = AgentDims {
        obs_dim: obs,
        action_dim: act,
        action_low: vec![-1.0; act],
        action_high: vec![1.0; act],
    };
    let device = iqrl_learner::train::device_of(cfg);
    let mut agent = Agent::new(cfg, &dims, device)?;
    let mut replay =
        ReplayBuffer::new(cfg.td3.buffer_size.min(100_000), obs, act, replay_window(cfg));
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
    let mut o: Vec<f32> = (0..obs).map(|_| rng.random_range(-1.0..1.0)).collect();
    for ep in 0..20u64 {
        replay.begin_episode(0, &o)?;
        for t in 0..500 {
            let a: Vec<f32> = (0..act).map(|_| rng.random_range(-1.0..1.0)).collect();
            o = (0..obs).map(|_| rng.random_range(-1.0..1.0)).collect();
            replay.push(0, &a, rng.random_range(0.0..1.0), &o, false, t == 499)?;
        }
        let _ = ep;
    }
    let sync = |s: &iqrl_learner::agent::UpdateStats| {
        let _ = f64::try_from(&s.critic_loss);
    };
    for _ in 0..warmup {
        sync(&agent.update(&replay)?);
    }
    let start = Instant::now();
    let mut last = None;
    for _ in 0..n {
        last = Some(agent.update(&replay)?);
    }
    if let Some(s) = &last {
        sync(s);
    }
    Ok(n as f64 / start.elapsed().as_secs_f64())
}
