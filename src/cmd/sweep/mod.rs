//! `iqrl sweep`: tasks x seeds x a grid of config values, as ordinary `iqrl train` runs
//! in one sweep directory ([`plan`] gives the layout). Runs go N at a time on this
//! machine ([`local`]), or as a Slurm job array or a Kubernetes indexed Job
//! ([`cluster`]) whose elements each run `iqrl sweep --dir D --run-index I`.
//!
//! The first invocation stores the spec in `D/sweep.toml`; running the same command
//! again (or `iqrl sweep --dir D` alone) skips complete runs, resumes interrupted ones
//! from their latest checkpoint and starts the rest. A larger `--env-steps` continues
//! every run to the new budget; any other change of the spec is refused.

mod cluster;
mod local;
mod plan;

use std::path::PathBuf;
use std::time::Duration;

use anyhow::{bail, Context};
use clap::{Args, ValueEnum};

use plan::{parse_axis, Axis, Spec, Stage};

/// Where the runs go.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum Backend {
    /// Child processes on this machine, `--parallel` at a time.
    Local,
    /// A Slurm job array (`sbatch`), at most `--parallel` elements at a time.
    Slurm,
    /// A Kubernetes indexed Job, written to `D/k8s/job.yaml` for `kubectl apply -f`.
    K8s,
}

/// Flags of this command.
#[derive(Debug, Args)]
pub struct SweepArgs {
    /// The sweep directory (created on first use; holds sweep.toml, runs/, logs/).
    #[arg(long, value_name = "DIR")]
    dir: PathBuf,
    /// Tasks, comma-separated (e.g. cartpole-balance,reacher-easy).
    #[arg(long, value_delimiter = ',', value_name = "TASKS")]
    task: Vec<String>,
    /// Seeds, comma-separated.
    #[arg(long, value_delimiter = ',', value_name = "SEEDS")]
    seeds: Vec<u64>,
    /// A grid axis `SECTION.KEY=V1,V2,...` (repeatable; every combination is run).
    #[arg(long = "grid", value_name = "KEY=V1,V2", value_parser = parse_axis)]
    grid: Vec<Axis>,
    /// Override one key in every run (repeatable).
    #[arg(long = "set", value_name = "SECTION.KEY=VALUE")]
    set: Vec<String>,
    /// A TOML config file applied to every run.
    #[arg(long, value_name = "FILE")]
    config: Option<PathBuf>,
    /// Env-step budget of every run (needed the first time; a larger one later
    /// continues every run to it).
    #[arg(long)]
    env_steps: Option<u64>,
    /// Runs at once (local: processes; slurm and k8s: array elements or pods).
    #[arg(long, default_value_t = 1)]
    parallel: usize,
    /// Where the runs go.
    #[arg(long, value_enum, default_value_t = Backend::Local)]
    backend: Backend,
    /// Extra `sbatch` flags for `--backend slurm` (e.g. "--partition=cpu --time=4:00:00").
    /// The value is taken whole although it starts with `--` (quote it as one word).
    #[arg(long, value_name = "FLAGS", default_value = "", allow_hyphen_values = true)]
    sbatch_flags: String,
    /// Container image of `--backend k8s` (one holding the iqrl binary and its Python).
    #[arg(long, value_name = "IMAGE", default_value = "iqrl-actor:latest")]
    image: String,
    /// Print the runs and what would happen to each, and exit.
    #[arg(long)]
    dry_run: bool,
    /// Seconds between progress lines.
    #[arg(long, default_value_t = 30)]
    progress_every: u64,
    /// Log every run to Weights & Biases (`iqrl train --wandb`; README, "Weights &
    /// Biases"); stored in the sweep, so cluster elements and later invocations do too.
    #[arg(long)]
    wandb: bool,
    /// Bring only the run with this index forward, in this process (what each element of
    /// a Slurm array or Kubernetes indexed Job runs).
    #[arg(long, value_name = "I")]
    run_index: Option<usize>,
}

/// Runs the command.
pub fn run(a: SweepArgs) -> anyhow::Result<()> {
    if a.parallel == 0 {
        bail!("--parallel 0: at least one run must go at a time");
    }
    std::fs::create_dir_all(&a.dir)
        .with_context(|| format!("cannot create the sweep directory {}", a.dir.display()))?;
    let root = std::fs::canonicalize(&a.dir)?;
    let spec = spec_of(&a, &root)?;
    let runs = spec.runs(&root);
    if let Some(i) = a.run_index {
        let run = runs.get(i).with_context(|| {
            format!(
                "--run-index {i}: the sweep in {} has {} runs (0..{})",
                root.display(),
                runs.len(),
                runs.len()
            )
        })?;
        return cluster::run_one(&spec, &root, run);
    }
    let mut todo = Vec::new();
    for r in &runs {
        let stage = r.stage(spec.env_steps)?;
        if a.dry_run {
            println!("{:<9} {}", format!("{stage:?}"), r.dir.display());
        }
        if stage != Stage::Complete {
            todo.push(r.clone());
        }
    }
    println!(
        "sweep {}: {} runs ({} tasks x {} settings x {} seeds), {} complete, {} to run",
        root.display(),
        runs.len(),
        spec.tasks.len(),
        spec.points().len(),
        spec.seeds.len(),
        runs.len() - todo.len(),
        todo.len()
    );
    if a.dry_run || todo.is_empty() {
        return Ok(());
    }
    if spec.wandb && a.backend == Backend::Local {
        // Here, before any run starts (a cluster node checks its own).
        crate::wandb::check()?;
    }
    match a.backend {
        Backend::Local => {
            let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
            let opt = local::LocalOptions {
                parallel: a.parallel,
                threads: (cores / a.parallel.min(todo.len())).max(1),
                progress_every: Duration::from_secs(a.progress_every.max(1)),
            };
            local::run_all(&spec, &root, todo, &opt)
        }
        Backend::Slurm => {
            cluster::submit_slurm(&root, &indices(&runs, &todo), a.parallel, &a.sbatch_flags)
        }
        Backend::K8s => cluster::write_k8s(&root, runs.len(), a.parallel, &a.image),
    }
}

/// The indices (in the sweep's order) of the runs of `todo`.
fn indices(runs: &[plan::Planned], todo: &[plan::Planned]) -> Vec<usize> {
    runs.iter().enumerate().filter(|(_, r)| todo.contains(r)).map(|(i, _)| i).collect()
}

/// The spec from the flags, checked against (or, the first time, stored as) `sweep.toml`.
fn spec_of(a: &SweepArgs, root: &std::path::Path) -> anyhow::Result<Spec> {
    let path = root.join("sweep.toml");
    let stored = if path.is_file() { Some(Spec::load(&path)?) } else { None };
    let given = !a.task.is_empty()
        || !a.seeds.is_empty()
        || !a.grid.is_empty()
        || !a.set.is_empty()
        || a.config.is_some();
    let spec = match (&stored, given) {
        (Some(s), false) => {
            let mut s = s.clone();
            if let Some(n) = a.env_steps {
                s.env_steps = n;
            }
            s.wandb |= a.wandb;
            s
        }
        (_, true) => {
            let config = match &a.config {
                Some(c) => Some(
                    std::fs::read_to_string(c)
                        .with_context(|| format!("--config {}: cannot read it", c.display()))?,
                ),
                None => None,
            };
            let env_steps = match (a.env_steps, &stored) {
                (Some(n), _) => n,
                (None, Some(s)) => s.env_steps,
                (None, None) => bail!("give the env-step budget of every run: --env-steps N"),
            };
            Spec {
                tasks: a.task.clone(),
                seeds: a.seeds.clone(),
                env_steps,
                config,
                set: a.set.clone(),
                grid: a.grid.clone(),
                wandb: a.wandb || stored.as_ref().is_some_and(|s| s.wandb),
            }
        }
        (None, false) => bail!(
            "{} holds no sweep yet: give --task, --seeds, --env-steps (and --grid / --set) to start one",
            root.display()
        ),
    };
    if let Some(s) = &stored {
        if !s.same_sweep(&spec) {
            bail!(
                "{} holds a different sweep ({}): run `iqrl sweep --dir {}` alone to continue \
                 it, or pick another --dir for this one",
                root.display(),
                path.display(),
                root.display()
            );
        }
        if spec.env_steps < s.env_steps {
            bail!(
                "--env-steps {} is below the sweep's budget of {}; runs cannot shrink",
                spec.env_steps,
                s.env_steps
            );
        }
    }
    if a.run_index.is_none() {
        spec.validate(root)?;
        if stored.as_ref() != Some(&spec) {
            spec.store(&path)?;
        }
    }
    Ok(spec)
}
