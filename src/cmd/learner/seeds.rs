//! `iqrl learner --seeds 1,2,3`: one learner service per seed in one process, each on
//! its own port with its own run directory `s<seed>/`, replay and actors, their updates
//! batched over the seeds ([`iqrl_learner::service::backend::SeedEngine`]). `iqrl
//! learner --resume GROUP_DIR` continues the group.

use std::net::SocketAddr;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context};
use iqrl_common::config::Config;
use iqrl_common::rundir::{group_seed_dirs, RunDir};
use iqrl_common::TaskSpec;
use iqrl_learner::service::backend::{AgentBackend, SeedBackend, SeedEngine};
use iqrl_learner::service::{self, GroupMember, Settings};

use super::{bind_metrics, security, with_resume_overrides, LearnerArgs};

/// Runs `iqrl learner` for a group of seeds (new with `--seeds`, or `--resume`d).
pub fn run(a: &LearnerArgs) -> anyhow::Result<()> {
    if a.wandb {
        crate::wandb::check()?;
    }
    // Bound first, so that a taken port fails before anything else happens: seed k's
    // metrics and health-only ports are the flags' ports + k, as its gRPC port is.
    let seeds_given = match &a.resume {
        Some(group) => group_seed_dirs(group).len(),
        None => a.seeds.len(),
    };
    let mut per_seed_ports = Vec::new();
    for k in 0..seeds_given {
        let metrics = bind_metrics(a.metrics_listen.as_deref().map(|m| seed_addr(*m, k)))?;
        let security = security(a, a.health_listen.map(|h| seed_addr(h, k)))?;
        per_seed_ports.push((metrics, security));
    }
    let flags = a.overrides()?;
    let (group, members) = match &a.resume {
        Some(group) => {
            let mut members = Vec::new();
            for dir in group_seed_dirs(group) {
                let run = RunDir::open(&dir)?;
                let cfg = with_resume_overrides(run.read_config()?, &flags)?;
                members.push((cfg, run));
            }
            (group.clone(), members)
        }
        None => new_group(a, &flags)?,
    };
    let resumed = a.resume.is_some();
    let cfgs: Vec<&Config> = members.iter().map(|m| &m.0).collect();
    let spec = TaskSpec::of_config(cfgs[0])?;
    let seeds: Vec<u64> = cfgs.iter().map(|c| c.train.seed).collect();

    let mut backends = Vec::new();
    let mut states = Vec::new();
    for (cfg, run) in &members {
        let (b, st) = AgentBackend::open(cfg, &spec, run, resumed)
            .with_context(|| format!("opening {}", run.root().display()))?;
        backends.push(b);
        states.push(st);
    }
    let engine = SeedEngine::new(&mut SeedBackend::agents(&mut backends))?;
    // One W&B run per seed, grouped by the group's directory.
    let sidecars = match a.wandb {
        true => members
            .iter()
            .map(|(_, run)| crate::wandb::Sidecar::start(run))
            .collect::<anyhow::Result<Vec<_>>>()?,
        false => Vec::new(),
    };
    tracing::info!(group = %group.display(), ?seeds, task = %spec.task, resumed, "learner of several seeds starting");

    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build()?;
    let outcomes = rt.block_on(async {
        let mut signals =
            super::super::signals::StopSignals::install().context("installing SIGINT/SIGTERM")?;
        let stop = async {
            let name = signals.recv().await;
            tracing::info!(signal = name, "checkpointing and stopping");
        };
        let mut group_members: Vec<GroupMember<SeedBackend>> = Vec::new();
        let mut lines = String::new();
        let parts = members.into_iter().zip(backends).zip(states).zip(per_seed_ports);
        for (k, ((((cfg, run), backend), state), (metrics, security))) in parts.enumerate() {
            let addr = seed_addr(a.listen, k);
            let listener = tokio::net::TcpListener::bind(addr)
                .await
                .with_context(|| format!("binding {addr} for seed {}", cfg.train.seed))?;
            let bound = listener.local_addr()?;
            tracing::info!(seed = cfg.train.seed, addr = %bound, run = %run.root().display(), "listening");
            lines.push_str(&format!("{} {bound}\n", cfg.train.seed));
            let mut settings = Settings::from_config(&cfg, spec.clone(), Some(run), security);
            settings.metrics = metrics.map(std::sync::Arc::new);
            let beat = settings.learner_loop.heartbeat.clone();
            let backend = SeedBackend::new(backend, k, engine.clone(), beat);
            group_members.push((listener, settings, backend, state));
        }
        if let Some(f) = &a.addr_file {
            let tmp = f.with_extension("tmp");
            std::fs::write(&tmp, &lines).and_then(|_| std::fs::rename(&tmp, f))?;
        }
        anyhow::Ok(service::run_group(group_members, stop).await)
    })?;
    rt.shutdown_timeout(std::time::Duration::from_secs(2));
    let mut failed = Vec::new();
    for (seed, outcome) in seeds.iter().zip(outcomes) {
        match outcome {
            Ok(st) => println!(
                "seed {seed}: stopped at env_step {} after {} updates",
                st.env_steps, st.updates
            ),
            Err(e) => {
                println!("seed {seed}: failed: {e:#}");
                failed.push(format!("seed {seed}: {e:#}"));
            }
        }
    }
    println!("GROUP_DIR {}", group.display());
    for s in sidecars {
        s.finish(failed.is_empty());
    }
    if !failed.is_empty() {
        bail!("{}", failed.join("; "));
    }
    Ok(())
}

/// Seed `k`'s address: the --listen port + k (every seed on a free port with port 0).
fn seed_addr(listen: SocketAddr, k: usize) -> SocketAddr {
    let mut a = listen;
    if a.port() != 0 {
        a.set_port(a.port() + k as u16);
    }
    a
}

/// The configs and fresh run directories of a new group.
fn new_group(
    a: &LearnerArgs,
    flags: &[iqrl_common::config::Override],
) -> anyhow::Result<(PathBuf, Vec<(Config, RunDir)>)> {
    let mut seen = std::collections::BTreeSet::new();
    if let Some(s) = a.seeds.iter().find(|s| !seen.insert(**s)) {
        bail!("--seeds lists seed {s} twice; give each seed once");
    }
    let base = a.cfg.resolve(flags)?;
    if let Some(why) = iqrl_learner::seed_batch::unsupported(&base) {
        bail!("--seeds: {why}");
    }
    if a.listen.port() != 0 && a.listen.port() as usize + a.seeds.len() > 65536 {
        bail!("--listen {}: the seeds' ports (port + k) pass 65535", a.listen);
    }
    let group = match &a.run_dir {
        Some(d) => d.clone(),
        None => {
            RunDir::fresh_group_path(Path::new(&base.system.runs_dir), &base.train.task, &a.seeds)
        }
    };
    if group.join("config.toml").exists() || !group_seed_dirs(&group).is_empty() {
        bail!("{} already holds runs; pick another --run-dir or remove it", group.display());
    }
    let mut members = Vec::new();
    for &seed in &a.seeds {
        let mut cfg = base.clone();
        cfg.train.seed = seed;
        let run = RunDir::create(&cfg, Some(&group.join(format!("s{seed}"))))?;
        members.push((cfg, run));
    }
    Ok((group, members))
}
