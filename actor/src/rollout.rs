//! The actor's rollout: the process loop of the train and eval roles, over a [`Link`]
//! to the learner.
//!
//! **Train**: step K environments in lockstep; before learning has started (the random
//! episodes, counted across all actors by the learner) act with `train.random_policy`
//! (uniformly at random, or the untrained actor with noise `explore.std_start`), after
//! that with the newest weights plus Gaussian noise of the learner's schedule std; cut
//! the steps into chunks of at most `chunk_steps` agent steps per env (an episode end
//! always closes a chunk) and hand them to the link, which blocks when the learner
//! holds this actor back. An env whose episode ended starts its next one at once, alone
//! (its segment in the next chunk opens with the reset observation), while the others
//! go on: Gymnasium's episodes end when the robot falls, each at its own step.
//!
//! **Eval**: every `train.eval_every_episodes` training episodes (as the learner
//! counts them) take the newest weights, run `train.eval_episodes` deterministic
//! episodes on K environments ([`iqrl_common::env::run_episodes`], as the synchronous
//! trainer and `iqrl eval` do) and report the returns, tagged with the weights version
//! and the env step it was made at; once the run is done, evaluate the final weights
//! once more and stop.

// The learner-only build (`--no-default-features`) compiles this module without the
// parts that step dm_control.
#![cfg_attr(not(feature = "python"), allow(unused_imports, dead_code))]

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

use iqrl_common::proto::{EnvSegment, EvalReport, RegisterReply, TransitionChunk};
use iqrl_common::{Config, TaskSpec};
use serde::Serialize;

use crate::client::Link;
use crate::error::{ActorError, Result};

/// What an actor did, printed as one JSON line on exit (tests read it).
#[derive(Debug, Clone, Default, Serialize)]
pub struct Summary {
    /// Id the learner gave.
    pub actor_id: u64,
    /// `train` or `eval`.
    pub role: String,
    /// Chunks the learner acknowledged.
    pub acked_chunks: u64,
    /// Transitions (agent steps x envs) in acknowledged chunks.
    pub acked_transitions: u64,
    /// Episodes finished (train: per env; eval: evaluation rounds).
    pub episodes: u64,
    /// Oldest and newest non-zero weights version acted with (0: none).
    pub first_version: u64,
    /// Newest weights version acted with.
    pub last_version: u64,
    /// Distinct weights versions loaded.
    pub versions_loaded: u64,
    /// Ingest sessions re-opened after the first.
    pub reconnects: u64,
}

/// Settings of the train loop.
#[derive(Debug, Clone)]
pub struct RolloutOptions {
    /// Agent steps per env in one chunk.
    pub chunk_steps: usize,
    /// Stop after this many env steps of this actor (0: until the learner is done).
    pub max_env_steps: u64,
}

/// A policy that can load weights and act; the train and eval loops use it.
struct Policy {
    vs: tch::nn::VarStore,
    net: iqrl_common::nets::ActingPolicy,
    version: u64,
    version_env_step: u64,
    is_final: bool,
    loaded: u64,
    /// Inference in bf16 only where this machine resolves `auto` to it (whatever the
    /// learner's `system.precision`, unless that is fp32): it pays only with fast units.
    compute: iqrl_common::precision::Compute,
    /// Whether inference runs the CPU kernels (`system.fused_kernels`, as the learner).
    kernels: bool,
}

impl Policy {
    fn new(cfg: &Config, spec: &TaskSpec) -> Self {
        let vs = tch::nn::VarStore::new(tch::Device::Cpu);
        let net = iqrl_common::nets::ActingPolicy::new(
            &vs.root(),
            cfg,
            spec.obs_dim,
            spec.action_dim,
            &spec.action_low,
            &spec.action_high,
        );
        use iqrl_common::precision::{resolve, Compute, Precision};
        let compute = match cfg.system.precision {
            Precision::Fp32 => Compute::Fp32,
            Precision::Bf16 | Precision::Auto => resolve(Precision::Auto, tch::Device::Cpu).0,
        };
        let kernels = cfg.system.fused_kernels.resolve(compute);
        Self {
            vs,
            net,
            version: 0,
            version_env_step: 0,
            is_final: false,
            loaded: 0,
            compute,
            kernels,
        }
    }

    /// Loads the newest weights if there are newer ones; returns the version in use.
    fn refresh(&mut self, link: &Link) -> Result<u64> {
        if let Some(w) = link.weights_newer_than(self.version) {
            iqrl_common::weights::decode_into(&mut self.vs, &w.bytes)?;
            self.version = w.version;
            self.version_env_step = w.version_env_step;
            self.is_final = w.is_final;
            self.loaded += 1;
            let m = link.metrics();
            m.weights_version.store(w.version, Ordering::Relaxed);
            m.weights_loaded.fetch_add(1, Ordering::Relaxed);
            tracing::debug!(version = w.version, "weights loaded");
        }
        Ok(self.version)
    }

    fn act(&self, obs: &[f32], k: usize, noise_std: f64) -> Result<Vec<f32>> {
        let t = tch::Tensor::from_slice(obs).reshape([k as i64, -1]);
        let a = iqrl_common::fused::compute_scope(self.compute, self.kernels, || {
            self.net.act(&t, noise_std)
        });
        let a = a.to_kind(tch::Kind::Float).reshape([-1]);
        Ok(Vec::<f32>::try_from(&a)?)
    }
}

fn empty_segments(k: usize) -> Vec<EnvSegment> {
    (0..k).map(|i| EnvSegment { env_index: i as u32, ..Default::default() }).collect()
}

#[cfg(feature = "python")]
fn uniform(spec: &TaskSpec, k: usize, rng: &mut impl rand::Rng) -> Vec<f32> {
    (0..k)
        .flat_map(|_| {
            spec.action_low
                .iter()
                .zip(&spec.action_high)
                .map(|(&lo, &hi)| rng.random_range(lo..=hi))
                .collect::<Vec<_>>()
        })
        .collect()
}

/// The environments the learner seeded for this actor, and an untrained policy for them.
/// Refuses environments of another shape than the learner's (a custom environment that
/// differs from the run's `[custom_env]`).
#[cfg(feature = "python")]
fn env_and_policy(cfg: &Config, reply: &RegisterReply) -> Result<(crate::env::VecEnv, Policy)> {
    let t = &cfg.train;
    let env = crate::env::VecEnv::with_seeds(&t.task, &reply.env_seeds, t.action_repeat)?;
    crate::env::check_same_shape(env.spec(), &TaskSpec::of_config(cfg)?)?;
    let policy = Policy::new(cfg, env.spec());
    Ok((env, policy))
}

/// The train role until the learner is done, `stop` is set, or `max_env_steps`.
#[cfg(feature = "python")]
pub fn train(
    link: &Link,
    reply: &RegisterReply,
    cfg: &Config,
    opts: &RolloutOptions,
    stop: &Arc<AtomicBool>,
) -> Result<Summary> {
    use iqrl_common::config::RandomPolicy;
    use rand::SeedableRng;
    let (mut env, mut policy) = env_and_policy(cfg, reply)?;
    let spec = env.spec().clone();
    let k = env.num_envs();
    let od = spec.obs_dim;
    // Random actions get their own stream, derived like the env seeds.
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(iqrl_common::env::env_seed(
        reply.run_seed,
        reply.actor_id,
        u32::MAX as u64,
    ));
    let mut sum = Summary { actor_id: reply.actor_id, role: "train".into(), ..Default::default() };
    let mut obs = env.reset()?;
    let mut segs = empty_segments(k);
    for (i, s) in segs.iter_mut().enumerate() {
        s.reset_obs = obs[i * od..(i + 1) * od].to_vec();
    }
    let (mut in_chunk, mut chunk_version, mut env_steps) = (0usize, 0u64, 0u64);
    loop {
        let c = link.counters();
        if c.done || stop.load(Ordering::SeqCst) {
            break;
        }
        if opts.max_env_steps > 0 && env_steps >= opts.max_env_steps {
            break;
        }
        let version = policy.refresh(link)?;
        let actions = if c.learning_started && version > 0 {
            chunk_version = chunk_version.max(version);
            if sum.first_version == 0 {
                sum.first_version = version;
            }
            sum.last_version = version;
            policy.act(&obs, k, c.noise_std)?
        } else if cfg.train.random_policy == RandomPolicy::InitialPolicy && version > 0 {
            // The warm-up as the authors' code does it: the untrained actor (the
            // learner's first version) with the starting exploration noise.
            policy.act(&obs, k, cfg.explore.std_start)?
        } else {
            uniform(&spec, k, &mut rng)
        };
        let b = env.step(&actions)?;
        let ad = spec.action_dim;
        for (i, s) in segs.iter_mut().enumerate() {
            s.actions.extend_from_slice(&actions[i * ad..(i + 1) * ad]);
            s.rewards.push(b.reward[i]);
            s.next_obs.extend_from_slice(&b.obs[i * od..(i + 1) * od]);
            s.terminated.push(b.terminated[i]);
            s.truncated.push(b.truncated[i]);
        }
        in_chunk += 1;
        let stepped = (k as u64) * spec.action_repeat as u64;
        env_steps += stepped;
        link.metrics().env_steps.fetch_add(stepped, Ordering::Relaxed);
        let ended: Vec<usize> = (0..k).filter(|&i| b.done(i)).collect();
        if !ended.is_empty() || in_chunk >= opts.chunk_steps {
            let segments = std::mem::replace(&mut segs, empty_segments(k));
            link.push(TransitionChunk {
                segments,
                weights_version: chunk_version,
                ..Default::default()
            })?;
            in_chunk = 0;
            chunk_version = 0;
        }
        obs = b.obs;
        if !ended.is_empty() {
            // Only the ended envs start again; the others' episodes go on (dm_control's
            // all end on the same step, so there it is all K).
            sum.episodes += ended.len() as u64;
            link.metrics().episodes.fetch_add(ended.len() as u64, Ordering::Relaxed);
            let first = env.reset_some(&ended)?;
            for (j, &i) in ended.iter().enumerate() {
                let row = &first[j * od..(j + 1) * od];
                obs[i * od..(i + 1) * od].copy_from_slice(row);
                segs[i].reset_obs = row.to_vec();
            }
        }
    }
    link.flush(Duration::from_secs(5))?;
    let (chunks, transitions) = link.acked();
    sum.acked_chunks = chunks;
    sum.acked_transitions = transitions;
    sum.versions_loaded = policy.loaded;
    sum.reconnects = link.reconnects();
    Ok(sum)
}

/// The eval role until the learner is done (after a final evaluation) or `stop`.
#[cfg(feature = "python")]
pub fn eval(
    link: &Link,
    reply: &RegisterReply,
    cfg: &Config,
    stop: &Arc<AtomicBool>,
) -> Result<Summary> {
    let (mut env, mut policy) = env_and_policy(cfg, reply)?;
    let k = env.num_envs();
    let every = cfg.train.eval_every_episodes.max(1) as u64;
    let want = cfg.train.eval_episodes.max(1) as usize;
    let mut sum = Summary { actor_id: reply.actor_id, role: "eval".into(), ..Default::default() };
    let mut next_at = 0u64;
    let mut last_version = 0u64;
    while !stop.load(Ordering::SeqCst) {
        link.check()?;
        let c = link.counters();
        policy.refresh(link)?;
        // Once the budget is spent only the final weights are worth evaluating.
        let due = if c.done { policy.is_final } else { c.episodes >= next_at };
        if !due || policy.version == 0 || policy.version == last_version {
            if policy.is_final && policy.version == last_version {
                break;
            }
            std::thread::sleep(Duration::from_millis(200));
            continue;
        }
        let mut returns = Vec::with_capacity(want);
        while returns.len() < want && !stop.load(Ordering::SeqCst) {
            let round = iqrl_common::env::run_episodes(
                &mut env,
                |obs| Ok(policy.act(obs, k, 0.0)?),
                |_, _| Ok(()),
            )
            .map_err(ActorError::Env)?;
            returns.extend(round.into_iter().take(want - returns.len()));
        }
        if returns.len() < want {
            break;
        }
        let mean = returns.iter().sum::<f64>() / returns.len() as f64;
        tracing::info!(
            version = policy.version,
            env_step = policy.version_env_step,
            return_mean = mean,
            "evaluated"
        );
        link.report_eval(EvalReport {
            actor_id: reply.actor_id,
            weights_version: policy.version,
            version_env_step: policy.version_env_step,
            episodes: c.episodes,
            returns,
            // The link adds the secret registration answered.
            ..Default::default()
        })?;
        sum.episodes += 1;
        let m = link.metrics();
        m.evaluations.fetch_add(1, Ordering::Relaxed);
        m.episodes.fetch_add(want as u64, Ordering::Relaxed);
        sum.last_version = policy.version;
        if sum.first_version == 0 {
            sum.first_version = policy.version;
        }
        last_version = policy.version;
        next_at = (c.episodes / every + 1) * every;
    }
    sum.versions_loaded = policy.loaded;
    Ok(sum)
}
