//! `iqrl bench seeds`: total agent updates/s of `S` seeds trained by one batched update
//! ([`iqrl_learner::seed_batch`]) against `S` single-seed processes sharing the same
//! cores and against one single-seed process, measured side by side in one run.
//!
//! Each seed has its own synthetic replay of the task's sizes (as `iqrl bench learner`:
//! one new transition before each update, host sampling included). Per round, in turn:
//! `--updates` batched updates of all seeds; as many updates of one agent alone; and `S`
//! child processes of `iqrl bench learner --only-task` started together, each with
//! `max(1, threads / S)` libtorch threads, whose timed rates are summed. The ratios are of
//! the best rounds and of the medians.

use std::process::{Command, Stdio};
use std::time::Instant;

use anyhow::{bail, Context};
use clap::Args;
use iqrl_common::config::Config;
use iqrl_common::TaskSpec;
use iqrl_learner::seed_batch::SeedBatch;

use iqrl_learner::replay::ReplayBuffer;

use super::super::ConfigFlags;
use super::learner::{best, median, Arrivals, Ours};

/// Flags of this command.
#[derive(Debug, Args)]
pub struct BenchSeedsArgs {
    #[command(flatten)]
    config: ConfigFlags,
    /// cpu, cuda, cuda:N or auto.
    #[arg(long, default_value = "cpu")]
    device: String,
    /// Seeds trained together (and single-seed processes beside them).
    #[arg(long, default_value_t = 4)]
    seeds: usize,
    /// Timed updates per round (each of them one update of every seed).
    #[arg(long, default_value_t = 20)]
    updates: u64,
    /// Untimed updates first.
    #[arg(long, default_value_t = 3)]
    warmup: u64,
    /// Timed rounds.
    #[arg(long, default_value_t = 2)]
    rounds: usize,
}

/// Runs the command.
pub fn run(a: BenchSeedsArgs) -> anyhow::Result<()> {
    if a.seeds < 1 {
        bail!("--seeds must be at least 1");
    }
    let task = a.config.task.clone().unwrap_or_else(|| "walker-walk".into());
    let cfg = super::config_on(&a.config, &task, &a.device)?;
    if let Some(why) = iqrl_learner::seed_batch::unsupported(&cfg) {
        bail!("{why}");
    }
    if cfg.system.torch_threads > 0 {
        tch::set_num_threads(cfg.system.torch_threads);
    }
    let threads = tch::get_num_threads();
    let spec = TaskSpec::of(&task, cfg.train.action_repeat)?;
    let s = a.seeds;
    println!(
        "task {task}: obs {} act {} latent {}x{} batch {} seeds {s} threads {threads} device {}",
        spec.obs_dim,
        spec.action_dim,
        cfg.encoder.latent_dim,
        cfg.encoder.fsq_levels.len(),
        cfg.td3.batch_size,
        a.device
    );
    let (mut agents, mut members) = (Vec::with_capacity(s), Vec::with_capacity(s));
    for k in 0..s {
        let Ours { agent, replay, arrivals } = Ours::new(&with_seed(&cfg, k as u64 + 1), &spec)?;
        agents.push(agent);
        members.push((replay, arrivals));
    }
    let mut batch = SeedBatch::from_agents(&mut agents.iter_mut().collect::<Vec<_>>())?;
    let mut one = Ours::new(&with_seed(&cfg, 1), &spec)?;
    batched_updates(&mut batch, &mut agents, &mut members, a.warmup)?;
    one.run(a.warmup)?;
    let (mut b_rates, mut one_rates, mut proc_rates) = (Vec::new(), Vec::new(), Vec::new());
    for round in 1..=a.rounds {
        let start = Instant::now();
        batched_updates(&mut batch, &mut agents, &mut members, a.updates)?;
        let b = (s as u64 * a.updates) as f64 / start.elapsed().as_secs_f64();
        let o = one.timed(a.updates)?;
        let p = processes(&a, &task, s, threads)?;
        println!(
            "round {round}: batched agent_updates_per_s={b:.2} one_process={o:.2} {s}_processes={p:.2}"
        );
        b_rates.push(b);
        one_rates.push(o);
        proc_rates.push(p);
    }
    println!(
        "result {task} seeds {s}: batched agent_updates_per_s={:.2} (median {:.2}); one seed {:.2} \
         (median {:.2}); {s} processes {:.2} (median {:.2}); ratio_vs_processes best={:.3} \
         median={:.3}; ratio_vs_one best={:.3} median={:.3}",
        best(&b_rates),
        median(&b_rates),
        best(&one_rates),
        median(&one_rates),
        best(&proc_rates),
        median(&proc_rates),
        best(&b_rates) / best(&proc_rates),
        median(&b_rates) / median(&proc_rates),
        best(&b_rates) / best(&one_rates),
        median(&b_rates) / median(&one_rates),
    );
    Ok(())
}

fn with_seed(cfg: &Config, seed: u64) -> Config {
    let mut c = cfg.clone();
    c.train.seed = seed;
    c
}

/// `n` updates of the batch: each seed receives one transition and samples its batch
/// with its own generator, then one batched update; waits for the device at the end.
fn batched_updates(
    batch: &mut SeedBatch,
    agents: &mut [iqrl_learner::agent::Agent],
    members: &mut [(ReplayBuffer, Arrivals)],
    n: u64,
) -> anyhow::Result<()> {
    let mut last = Vec::new();
    for _ in 0..n {
        let mut batches = Vec::with_capacity(agents.len());
        for (agent, (replay, arrivals)) in agents.iter_mut().zip(members.iter_mut()) {
            arrivals.push(replay)?;
            batches.push(agent.sample(replay)?);
        }
        last = batch.update_on(&batches);
    }
    if let Some(s) = last.first() {
        let _ = f64::try_from(&s.critic_loss);
    }
    Ok(())
}

/// `s` single-seed `iqrl bench learner` processes started together; the sum of their
/// timed rates.
fn processes(a: &BenchSeedsArgs, task: &str, s: usize, threads: i32) -> anyhow::Result<f64> {
    let exe = std::env::current_exe().context("locating the iqrl binary")?;
    let each = (threads as usize / s).max(1);
    let mut children = Vec::with_capacity(s);
    for k in 0..s {
        let mut cmd = Command::new(&exe);
        cmd.args(["bench", "learner", "--only-task", "--task", task, "--device", &a.device])
            .args(["--updates", &a.updates.to_string(), "--warmup", &a.warmup.to_string()])
            .args(["--rounds", "1", "--set", &format!("system.torch_threads={each}")])
            .args(["--set", &format!("train.seed={}", k + 1)]);
        if let Some(c) = &a.config.config {
            cmd.arg("--config").arg(c);
        }
        for o in &a.config.set {
            if o.key != "system.torch_threads" {
                cmd.args(["--set", &format!("{}={}", o.key, o.value)]);
            }
        }
        children
            .push(cmd.stdout(Stdio::piped()).spawn().context("starting a single-seed process")?);
    }
    let mut total = 0.0;
    for c in children {
        let out = c.wait_with_output().context("waiting for a single-seed process")?;
        let text = String::from_utf8_lossy(&out.stdout);
        if !out.status.success() {
            bail!("a single-seed process failed ({}): {text}", out.status);
        }
        let rate = text
            .lines()
            .find(|l| l.starts_with("result "))
            .and_then(|l| l.split_whitespace().find_map(|w| w.strip_prefix("updates_per_s=")))
            .and_then(|v| v.parse::<f64>().ok())
            .ok_or_else(|| anyhow::anyhow!("no result line from a single-seed process: {text}"))?;
        total += rate;
    }
    Ok(total)
}
