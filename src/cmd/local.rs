//! `iqrl local`: a learner, N train actors and one evaluator as child processes of
//! this binary on loopback; prints progress; stops them all cleanly at the end (the
//! learner reports the budget spent and the final evaluation) or on Ctrl-C (SIGTERM to
//! every child: the learner writes its final checkpoint).
//!
//! With no flags it trains [`DEFAULT_TASK`] for [`DEFAULT_ENV_STEPS`] env steps with
//! [`DEFAULT_QUICK_SETS`], chosen so that the eval return rises clearly on a 2-core CPU
//! (README, "Distributed mode", gives the time; `tests/distributed_parity.rs` asserts the
//! rise). The run directory is `runs/<task>-local-<YYYYmmdd-HHMMSS>/` (UTC) unless
//! `--run-dir` names one.
//!
//! With `--seeds 1,2,3` the learner serves the seeds in one process (`iqrl learner
//! --seeds`, updates batched over the seeds), each seed on its own port with its own
//! `--actors` train actors and evaluator, and the run directory is a group directory
//! holding `s<seed>/` (default `runs/<task>-local-seeds1-2-3-<time>/`).
//!
//! `--resume DIR` continues a run or group stopped before its budget (Ctrl-C, a
//! crash, a machine gone): the learner resumes from its latest checkpoint and journal
//! (`iqrl learner --resume`), and new actors and evaluators join it.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::Context;
use clap::Args;

/// Task of a bare `iqrl local`.
pub const DEFAULT_TASK: &str = "cartpole-balance";
/// Env-step budget of a bare `iqrl local` (with [`DEFAULT_TASK`]).
pub const DEFAULT_ENV_STEPS: u64 = 40_000;
/// Settings of a bare `iqrl local`: smaller networks than the paper's so the 2-core
/// CPU does the update budget in time (`--task` without these flags runs the paper's).
pub const DEFAULT_QUICK_SETS: &[&str] = &[
    "td3.mlp_dims=[128, 128]",
    "encoder.dynamics_mlp_dims=[128, 128]",
    "encoder.mlp_dims=[128]",
    "encoder.latent_dim=32",
    "td3.batch_size=128",
    "train.random_episodes=2",
    "explore.decay_episodes=10",
    "td3.n_step=3",
    "train.eval_every_episodes=5",
    "system.torch_threads=1",
];

/// Flags of this command.
#[derive(Debug, Args)]
pub struct LocalArgs {
    /// Task (default: cartpole-balance with the quick settings).
    #[arg(long)]
    pub task: Option<String>,
    /// Train actor processes.
    #[arg(long, default_value_t = 1)]
    pub actors: usize,
    /// Environments per train actor.
    #[arg(long, default_value_t = 1)]
    pub envs: usize,
    /// Run seed (same as `--set train.seed=S`).
    #[arg(long)]
    pub seed: Option<u64>,
    /// Train these seeds in one learner process, their updates batched (e.g. `--seeds
    /// 1,2,3`); every seed gets `--actors` train actors and its own evaluator.
    #[arg(long, value_delimiter = ',', conflicts_with = "seed")]
    pub seeds: Vec<u64>,
    /// Env-step budget (default: 40000 for the default task, else train.env_steps).
    #[arg(long)]
    pub env_steps: Option<u64>,
    /// No evaluator process.
    #[arg(long)]
    pub no_eval: bool,
    /// Run directory (default: runs/<task>-local-<YYYYmmdd-HHMMSS>, UTC).
    #[arg(long, value_name = "DIR")]
    pub run_dir: Option<PathBuf>,
    /// Continue the run (or the group of seeds) in DIR from the learner's latest
    /// checkpoint with new actors and evaluators, under the run's own config.toml
    /// (`iqrl learner --resume`); `--env-steps` with a larger budget trains on, and
    /// `--set` may change what `iqrl learner --resume` lets it change.
    #[arg(long, value_name = "DIR", conflicts_with_all = ["task", "seed", "seeds", "run_dir", "config"])]
    pub resume: Option<PathBuf>,
    /// A TOML file with any subset of the config's keys.
    #[arg(long, value_name = "FILE")]
    pub config: Option<PathBuf>,
    /// Override one key (repeatable), passed to the learner.
    #[arg(long = "set", value_name = "SECTION.KEY=VALUE")]
    pub set: Vec<String>,
    /// Give the learner a Prometheus metrics endpoint on this address (its
    /// `--metrics-listen`).
    #[arg(long, value_name = "ADDR")]
    pub metrics_listen: Option<std::net::SocketAddr>,
    /// Seconds between progress lines.
    #[arg(long, default_value_t = 10)]
    pub progress_every: u64,
    /// Log the run to Weights & Biases (the learner's `--wandb`).
    #[arg(long)]
    pub wandb: bool,
}

struct Proc {
    name: String,
    child: Child,
}

/// What one `iqrl local` starts: the learner's command line and the run it serves.
struct Plan {
    run_dir: PathBuf,
    /// The group's seeds (empty for a single-seed run).
    seeds: Vec<u64>,
    /// The env-step budget, for the progress lines (None: the config's, unknown here).
    env_steps: Option<u64>,
    /// `iqrl learner` flags besides `--listen`, `--addr-file` and `--wait-final-eval`.
    learner_args: Vec<String>,
}

impl LocalArgs {
    /// A new run: the task (or the quick default), its seeds and settings.
    fn new_plan(&self) -> Plan {
        let quick = self.task.is_none();
        let task = self.task.clone().unwrap_or_else(|| DEFAULT_TASK.to_string());
        let env_steps = self.env_steps.or(quick.then_some(DEFAULT_ENV_STEPS));
        let run_dir = match &self.run_dir {
            Some(d) => d.clone(),
            None => {
                let stamp = iqrl_common::rundir::utc_stamp(std::time::SystemTime::now());
                let name = iqrl_common::rundir::dir_name(&task);
                let seeds = if self.seeds.is_empty() {
                    String::new()
                } else {
                    let s: Vec<String> = self.seeds.iter().map(u64::to_string).collect();
                    format!("-seeds{}", s.join("-"))
                };
                PathBuf::from("runs").join(format!("{name}-local{seeds}-{stamp}"))
            }
        };
        let mut args = vec!["--task".to_string(), task];
        args.extend(["--run-dir".to_string(), run_dir.display().to_string()]);
        if let Some(s) = self.seed {
            args.extend(["--seed".to_string(), s.to_string()]);
        }
        if !self.seeds.is_empty() {
            let s: Vec<String> = self.seeds.iter().map(u64::to_string).collect();
            args.extend(["--seeds".to_string(), s.join(",")]);
        }
        if let Some(c) = &self.config {
            args.extend(["--config".to_string(), c.display().to_string()]);
        }
        if let Some(n) = env_steps {
            args.extend(["--env-steps".to_string(), n.to_string()]);
        }
        let quick_sets = DEFAULT_QUICK_SETS.iter().filter(|_| quick).map(|s| s.to_string());
        for s in quick_sets.chain(self.set.iter().cloned()) {
            args.extend(["--set".to_string(), s]);
        }
        Plan { run_dir, seeds: self.seeds.clone(), env_steps, learner_args: args }
    }

    /// A resumed run: the directory's seeds and budget; the learner checks the rest
    /// (that a checkpoint is there, which `--set` keys may change).
    fn resume_plan(&self, dir: &Path) -> anyhow::Result<Plan> {
        use iqrl_common::rundir::{group_seeds, is_group, RunDir};
        let (seeds, runs): (Vec<u64>, Vec<PathBuf>) = match is_group(dir) {
            true => group_seeds(dir).into_iter().unzip(),
            false => (Vec::new(), vec![dir.to_path_buf()]),
        };
        let stored = RunDir::open(&runs[0])
            .with_context(|| format!("--resume {}: not a run directory", dir.display()))?
            .read_config()?;
        // A run whose learner finished its budget has nothing to resume unless the budget
        // grows (the learner would start, find the budget spent and wait for an evaluation).
        let statuses: Vec<_> = runs.iter().map(|r| read_status(&r.join("status.json"))).collect();
        let done = statuses.iter().all(|s| s["done"].as_bool() == Some(true));
        let done_at = statuses.iter().filter_map(|s| s["state"]["env_steps"].as_u64()).max();
        let done_at = done_at.unwrap_or(0);
        if done && self.env_steps.is_none_or(|n| n <= done_at) {
            anyhow::bail!(
                "{} is complete ({done_at} env steps of its budget); pass --env-steps N with \
                 a larger N to train on",
                dir.display()
            );
        }
        let mut args = vec!["--resume".to_string(), dir.display().to_string()];
        if let Some(n) = self.env_steps {
            args.extend(["--env-steps".to_string(), n.to_string()]);
        }
        for s in &self.set {
            args.extend(["--set".to_string(), s.clone()]);
        }
        Ok(Plan {
            run_dir: dir.to_path_buf(),
            seeds,
            env_steps: Some(self.env_steps.unwrap_or(stored.train.env_steps)),
            learner_args: args,
        })
    }
}

/// Runs the command.
pub fn run(a: LocalArgs) -> anyhow::Result<()> {
    if a.wandb {
        crate::wandb::check()?;
    }
    let plan = match &a.resume {
        Some(dir) => a.resume_plan(dir)?,
        None => a.new_plan(),
    };
    supervise(plan, &a)
}

/// Starts the learner of `plan`, then its actors and evaluators, prints progress, and
/// stops them all in order.
fn supervise(plan: Plan, a: &LocalArgs) -> anyhow::Result<()> {
    let Plan { run_dir, seeds, env_steps, learner_args } = plan;
    let logs = run_dir.join("logs");
    std::fs::create_dir_all(&logs).with_context(|| format!("creating {}", logs.display()))?;
    let exe = std::env::current_exe().context("finding the iqrl binary")?;
    let addr_file = run_dir.join("learner.addr");
    // A resumed run's file names the ports of the learner before; the new one writes its own.
    match std::fs::remove_file(&addr_file) {
        Err(e) if e.kind() != std::io::ErrorKind::NotFound => {
            return Err(e).with_context(|| format!("removing {}", addr_file.display()));
        }
        _ => {}
    }

    let mut learner_cmd = Command::new(&exe);
    learner_cmd.args(["learner", "--listen", "127.0.0.1:0"]).arg("--addr-file").arg(&addr_file);
    learner_cmd.args(["--wait-final-eval", if a.no_eval { "0" } else { "900" }]);
    learner_cmd.args(&learner_args);
    if let Some(m) = a.metrics_listen {
        learner_cmd.args(["--metrics-listen", &m.to_string()]);
        match seeds.is_empty() {
            true => println!("learner metrics: http://{m}/metrics"),
            false => println!(
                "learner metrics: http://{m}/metrics for the first seed, port + k for seed k"
            ),
        }
    }
    if a.wandb {
        learner_cmd.arg("--wandb");
    }
    println!("run directory: {}", run_dir.display());
    let stop = Arc::new(AtomicBool::new(false));
    super::signals::watch(stop.clone()).context("installing SIGINT/SIGTERM")?;
    let mut procs = vec![spawn("learner", learner_cmd, &logs)?];
    let addrs = wait_for_addr(&addr_file, &mut procs[0], &stop)?;
    let members = members(&seeds, &run_dir, &addrs)?;
    for m in &members {
        let url = format!("http://{}", m.addr);
        println!(
            "{}learner listening on {url}; starting {} actor(s) and {} evaluator",
            m.label,
            a.actors,
            if a.no_eval { 0 } else { 1 }
        );
        for i in 0..a.actors {
            let mut c = Command::new(&exe);
            c.args(["actor", "--learner", &url, "--role", "train", "--envs", &a.envs.to_string()]);
            procs.push(spawn(&format!("{}{i}", m.actor_prefix), c, &logs)?);
        }
        if !a.no_eval {
            let mut c = Command::new(&exe);
            c.args(["actor", "--learner", &url, "--role", "eval"]);
            procs.push(spawn(&m.eval_name, c, &logs)?);
        }
    }

    let started = Instant::now();
    let mut last_print = Instant::now() - Duration::from_secs(a.progress_every);
    let mut learner_exit = None;
    let mut signalled = false;
    // When every train actor has exited before the run is done, since when, and why.
    let mut actors_gone: Option<Instant> = None;
    let mut gave_up: Option<String> = None;
    loop {
        std::thread::sleep(Duration::from_millis(250));
        if stop.load(Ordering::SeqCst) && !signalled {
            println!("stopping: the learner writes its final checkpoint");
            for p in &procs {
                terminate(&p.child);
            }
            signalled = true;
        }
        for p in procs.iter_mut() {
            if let Some(st) = p.child.try_wait()? {
                if p.name == "learner" && learner_exit.is_none() {
                    learner_exit = Some((st, Instant::now()));
                }
            }
        }
        if learner_exit.is_none() && gave_up.is_none() && !signalled {
            // A member (seed) whose train actors have all exited before it is done.
            let mut exits = Vec::new();
            for m in &members {
                let e = actor_exits(&mut procs, &m.actor_prefix)?;
                let done = read_status(&m.status)["done"].as_bool().unwrap_or(false);
                if !e.is_empty() && !done {
                    exits = e;
                    break;
                }
            }
            actors_gone = match exits.is_empty() {
                false => actors_gone.or(Some(Instant::now())),
                true => None,
            };
            // The learner says `done` within a second of the actors' last chunk: give it
            // a few before calling their exit a failure.
            if actors_gone.is_some_and(|t| t.elapsed() > Duration::from_secs(5)) {
                let why = format!(
                    "every train actor exited before the run was done ({}); see their logs in \
                     {}. Stopping the learner: it writes a checkpoint, and `iqrl local \
                     --resume {}` goes on with new actors",
                    exits.join(", "),
                    logs.display(),
                    run_dir.display()
                );
                println!("{why}");
                terminate(&procs[0].child);
                gave_up = Some(why);
            }
        }
        if last_print.elapsed() >= Duration::from_secs(a.progress_every) {
            last_print = Instant::now();
            for m in &members {
                let line = progress_line(&m.status, &m.eval_csv, env_steps, started.elapsed());
                println!("{}{line}", m.label);
            }
        }
        if let Some((st, at)) = learner_exit {
            let all_done = procs.iter_mut().all(|p| matches!(p.child.try_wait(), Ok(Some(_))));
            if all_done || at.elapsed() > Duration::from_secs(20) {
                for p in procs.iter_mut() {
                    if p.child.try_wait()?.is_none() {
                        terminate(&p.child);
                    }
                }
                let end = Instant::now() + Duration::from_secs(10);
                for p in procs.iter_mut() {
                    while p.child.try_wait()?.is_none() && Instant::now() < end {
                        std::thread::sleep(Duration::from_millis(100));
                    }
                    if p.child.try_wait()?.is_none() {
                        let _ = p.child.kill();
                        let _ = p.child.wait();
                    }
                }
                for m in &members {
                    let line = progress_line(&m.status, &m.eval_csv, env_steps, started.elapsed());
                    println!("{}{line}", m.label);
                }
                if let Some(why) = gave_up {
                    anyhow::bail!(why);
                }
                anyhow::ensure!(
                    st.success() || signalled,
                    "the learner failed ({st}); see {}",
                    logs.join("learner.log").display()
                );
                println!("done: {}", run_dir.display());
                return Ok(());
            }
        }
    }
}

fn spawn(name: &str, mut cmd: Command, logs: &Path) -> anyhow::Result<Proc> {
    // Appended to: a resumed run keeps the logs of the processes before.
    let open = |ext: &str| {
        let path = logs.join(format!("{name}.{ext}"));
        std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&path)
            .with_context(|| format!("opening {}", path.display()))
    };
    let (err, out) = (open("log")?, open("out")?);
    cmd.stdin(Stdio::null()).stdout(out).stderr(err);
    // Children get their own process group so a terminal Ctrl-C reaches only this
    // process, which then stops them in order.
    use std::os::unix::process::CommandExt;
    cmd.process_group(0);
    let child = cmd.spawn().with_context(|| format!("starting {name}"))?;
    Ok(Proc { name: name.to_string(), child })
}

fn terminate(c: &Child) {
    // SAFETY: kill(2) on the pid of a child we started and have not reaped.
    unsafe {
        libc::kill(c.id() as i32, libc::SIGTERM);
    }
}

fn wait_for_addr(file: &Path, learner: &mut Proc, stop: &AtomicBool) -> anyhow::Result<String> {
    let end = Instant::now() + Duration::from_secs(300);
    loop {
        if let Ok(s) = std::fs::read_to_string(file) {
            if !s.trim().is_empty() {
                return Ok(s.trim().to_string());
            }
        }
        if let Some(st) = learner.child.try_wait()? {
            anyhow::bail!(
                "the learner exited ({st}) before listening; see its log in logs/learner.log"
            );
        }
        if stop.load(Ordering::SeqCst) || Instant::now() > end {
            terminate(&learner.child);
            let _ = learner.child.wait();
            anyhow::bail!("stopped before the learner was listening");
        }
        std::thread::sleep(Duration::from_millis(100));
    }
}

/// One learner of the run (one seed of `--seeds`), and where its actors and files are.
struct Member {
    /// Printed before its progress lines (`seed 2: `; empty for a single seed).
    label: String,
    addr: String,
    /// Its train actors are named this plus their index (`actor-s2-0`).
    actor_prefix: String,
    /// Its evaluator's name (`eval-s2`).
    eval_name: String,
    status: PathBuf,
    eval_csv: PathBuf,
}

/// The run's learners from the learner's address file: one address, or with `seeds` one
/// `SEED ADDR` line per seed.
fn members(seeds: &[u64], run_dir: &Path, addrs: &str) -> anyhow::Result<Vec<Member>> {
    if seeds.is_empty() {
        return Ok(vec![Member {
            label: String::new(),
            addr: addrs.trim().to_string(),
            actor_prefix: "actor-".into(),
            eval_name: "eval".into(),
            status: run_dir.join("status.json"),
            eval_csv: run_dir.join("eval.csv"),
        }]);
    }
    let mut out = Vec::new();
    for line in addrs.lines().filter(|l| !l.trim().is_empty()) {
        let (seed, addr) = line
            .split_once(' ')
            .with_context(|| format!("the learner's address file: `{line}` is not `SEED ADDR`"))?;
        let dir = run_dir.join(format!("s{seed}"));
        out.push(Member {
            label: format!("seed {seed}: "),
            addr: addr.trim().to_string(),
            actor_prefix: format!("actor-s{seed}-"),
            eval_name: format!("eval-s{seed}"),
            status: dir.join("status.json"),
            eval_csv: dir.join("eval.csv"),
        });
    }
    anyhow::ensure!(
        out.len() == seeds.len(),
        "the learner's address file names {} seeds, not {}",
        out.len(),
        seeds.len()
    );
    Ok(out)
}

/// `name (exit status)` of every train actor named `prefix<i>` when all have exited;
/// empty otherwise.
fn actor_exits(procs: &mut [Proc], prefix: &str) -> anyhow::Result<Vec<String>> {
    let mut exits = Vec::new();
    for p in procs.iter_mut().filter(|p| p.name.starts_with(prefix)) {
        match p.child.try_wait()? {
            Some(st) => exits.push(format!("{}: {st}", p.name)),
            None => return Ok(Vec::new()),
        }
    }
    Ok(exits)
}

/// The learner's `status.json` (null before its first write).
fn read_status(status: &Path) -> serde_json::Value {
    std::fs::read_to_string(status)
        .ok()
        .and_then(|t| serde_json::from_str(&t).ok())
        .unwrap_or_default()
}

fn progress_line(status: &Path, eval_csv: &Path, budget: Option<u64>, t: Duration) -> String {
    let s = read_status(status);
    let st = &s["state"];
    let steps = st["env_steps"].as_u64().unwrap_or(0);
    let last_eval = std::fs::read_to_string(eval_csv)
        .ok()
        .and_then(|t| t.lines().last().map(str::to_string))
        .filter(|l| !l.starts_with("env_step"))
        .map(|l| {
            let f: Vec<&str> = l.split(',').collect();
            format!(
                "eval return {} at {} steps",
                f.get(2).unwrap_or(&"?"),
                f.first().unwrap_or(&"?")
            )
        })
        .unwrap_or_else(|| "no evaluation yet".into());
    format!(
        "[{:>5}s] env steps {}{}  episodes {}  updates {}  weights v{}  {}",
        t.as_secs(),
        steps,
        budget.map(|b| format!("/{b}")).unwrap_or_default(),
        st["episodes"].as_u64().unwrap_or(0),
        st["updates"].as_u64().unwrap_or(0),
        st["weights_version"].as_u64().unwrap_or(0),
        last_eval
    )
}
