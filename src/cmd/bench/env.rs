//! `iqrl bench env`: agent steps/s through the actor layer ([`VecEnv`]) next to a plain
//! Python loop of the same environments (`bench/env_plain.py` for dm_control,
//! `bench/env_plain_gym.py` for Gymnasium and custom Gymnasium-style environments, run by
//! the venv's Python as a child process) on the same task, seeds, K and fixed action
//! pattern, in the same run. An env whose episode ends is reset on its own, on both
//! sides.
//!
//! The fixed policy is a deterministic pattern in the action bounds (no network), so
//! the ratio measures what the Rust layer adds to stepping. Rounds alternate between
//! the two sides; the best round of each (the least disturbed by other processes on
//! a shared machine) gives the ratio, and the medians are printed beside it. Both sides also print a reward
//! checksum, which must agree (they step the same episodes).

use std::path::PathBuf;
use std::time::Instant;

use anyhow::Context;
use clap::Args;
use iqrl_actor::env::VecEnv;
use iqrl_common::env::env_seeds;
use iqrl_common::tasks::Source;

/// Golden-ratio step of the action pattern (same constant as bench/action_pattern.py).
const GOLDEN: f64 = 0.618_033_988_749_894_9;

/// Flags of this command.
#[derive(Debug, Args)]
pub struct BenchEnvArgs {
    /// Task as `domain-task`, `gym:<Id>` or `py:MODULE:FUNCTION`.
    #[arg(long, default_value = "walker-walk")]
    task: String,
    /// Environments stepped together (K).
    #[arg(long, default_value_t = 1)]
    envs: usize,
    /// Batch steps per round (each is K agent steps).
    #[arg(long, default_value_t = 1000)]
    steps: usize,
    /// Env steps per agent step.
    #[arg(long, default_value_t = 2)]
    action_repeat: u32,
    /// Alternating rounds of each side; the best of each gives the ratio.
    #[arg(long, default_value_t = 5)]
    rounds: usize,
    /// Run seed the env seeds derive from.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Print one JSON object instead of text.
    #[arg(long)]
    json: bool,
}

/// One timed round.
struct Round {
    agent_steps_per_s: f64,
    checksum: f64,
}

/// Runs the command.
pub fn run(a: BenchEnvArgs) -> anyhow::Result<()> {
    anyhow::ensure!(
        a.envs >= 1 && a.steps >= 1 && a.rounds >= 1,
        "--envs, --steps, --rounds must be >= 1"
    );
    let task = iqrl_common::tasks::find(&a.task)?;
    let seeds = env_seeds(a.seed, 0, a.envs);
    let mut env = VecEnv::with_seeds(&task.name, &seeds, a.action_repeat)?;
    let spec = env.spec().clone();
    let (script, first) = match task.source {
        Source::DmControl => ("bench/env_plain.py", task.domain.clone()),
        Source::Gym => ("bench/env_plain_gym.py", "gym".to_string()),
        Source::Python => ("bench/env_plain_gym.py", "py".to_string()),
    };
    let script = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join(script);
    let python = iqrl_actor::env::venv_dir().join("bin/python");
    let join = |v: &[f32]| v.iter().map(f32::to_string).collect::<Vec<_>>().join(",");
    let seeds_arg = seeds.iter().map(u64::to_string).collect::<Vec<_>>().join(",");
    let plain_args = [
        first,
        task.task.clone(),
        seeds_arg,
        a.action_repeat.to_string(),
        a.steps.to_string(),
        join(&spec.action_low),
        join(&spec.action_high),
    ];
    let (mut ours, mut plain) = (Vec::new(), Vec::new());
    for round in 0..a.rounds {
        plain.push(plain_round(&python, &script, &plain_args)?);
        ours.push(actor_round(&mut env, a.steps)?);
        tracing::info!(
            round,
            actor = ours[round].agent_steps_per_s,
            plain = plain[round].agent_steps_per_s,
            "bench env round"
        );
    }
    let (o, p) = (best(&ours), best(&plain));
    let (om, pm) = (median(&ours), median(&plain));
    let (oc, pc) = (ours[0].checksum, plain[0].checksum);
    let agree = (oc - pc).abs() <= 1e-6 * oc.abs().max(1.0);
    if a.json {
        let j = serde_json::json!({
            "task": task.name, "envs": a.envs, "steps": a.steps, "action_repeat": a.action_repeat,
            "rounds": a.rounds, "actor_agent_steps_per_s": o, "plain_agent_steps_per_s": p,
            "ratio": o / p, "actor_median_agent_steps_per_s": om,
            "plain_median_agent_steps_per_s": pm, "ratio_of_medians": om / pm, "checksum_actor": oc, "checksum_plain": pc, "checksums_agree": agree,
        });
        println!("{j}");
    } else {
        println!(
            "{} K={} repeat={} steps={}x{} rounds={}",
            task.name, a.envs, a.action_repeat, a.steps, a.envs, a.rounds
        );
        println!(
            "actor layer (VecEnv): {o:>10.1} agent steps/s  ({:.1} env steps/s)",
            o * f64::from(a.action_repeat)
        );
        println!(
            "plain Python loop:    {p:>10.1} agent steps/s  ({:.1} env steps/s)",
            p * f64::from(a.action_repeat)
        );
        println!(
            "ratio actor/plain:    {:>10.3}  (best rounds; medians {om:.1} / {pm:.1} = {:.3})",
            o / p,
            om / pm
        );
        println!(
            "reward checksums:     {oc:.6} / {pc:.6} ({})",
            if agree { "agree" } else { "DIFFER" }
        );
    }
    anyhow::ensure!(agree, "the two loops stepped different episodes (checksums {oc} vs {pc})");
    Ok(())
}

/// The action batch of batch step `t` (K x action_dim, row-major).
fn pattern(t: usize, k: usize, low: &[f32], high: &[f32], out: &mut Vec<f32>) {
    let a = low.len();
    out.clear();
    for j in 0..k * a {
        let frac = (((t * k * a + j) as f64) * GOLDEN) % 1.0;
        let (lo, hi) = (f64::from(low[j % a]), f64::from(high[j % a]));
        out.push(((lo + (hi - lo) * frac) as f32).clamp(low[j % a], high[j % a]));
    }
}

/// N batch steps through [`VecEnv`], resets included (the episode ends are timed too).
fn actor_round(env: &mut VecEnv, steps: usize) -> anyhow::Result<Round> {
    let (k, low, high) =
        (env.num_envs(), env.spec().action_low.clone(), env.spec().action_high.clone());
    let mut act = Vec::with_capacity(k * low.len());
    env.reset()?;
    let mut checksum = 0.0;
    let start = Instant::now();
    for t in 0..steps {
        pattern(t, k, &low, &high, &mut act);
        let b = env.step(&act)?;
        checksum += b.reward.iter().map(|&r| f64::from(r)).sum::<f64>();
        let ended: Vec<usize> = (0..k).filter(|&i| b.done(i)).collect();
        if !ended.is_empty() {
            env.reset_some(&ended)?;
        }
    }
    let secs = start.elapsed().as_secs_f64();
    Ok(Round { agent_steps_per_s: (steps * k) as f64 / secs, checksum })
}

/// One run of bench/env_plain.py.
fn plain_round(python: &PathBuf, script: &PathBuf, args: &[String]) -> anyhow::Result<Round> {
    let out = std::process::Command::new(python)
        .arg(script)
        .args(args)
        .output()
        .with_context(|| format!("running {} (scripts/setup creates it)", python.display()))?;
    anyhow::ensure!(
        out.status.success(),
        "{}: {}",
        script.display(),
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value =
        serde_json::from_slice(&out.stdout).context("env_plain.py output")?;
    let num = |k: &str| v[k].as_f64().with_context(|| format!("env_plain.py: no `{k}`"));
    Ok(Round {
        agent_steps_per_s: num("agent_steps")? / num("elapsed_s")?,
        checksum: num("checksum")?,
    })
}

fn best(r: &[Round]) -> f64 {
    r.iter().map(|x| x.agent_steps_per_s).fold(0.0, f64::max)
}

fn median(r: &[Round]) -> f64 {
    let mut v: Vec<f64> = r.iter().map(|x| x.agent_steps_per_s).collect();
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}
