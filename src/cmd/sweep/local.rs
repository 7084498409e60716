//! Runs a sweep's runs on this machine, `parallel` at a time, each an `iqrl train`
//! child process with `cores / parallel` libtorch threads; prints a progress line
//! (runs done, running, left, failed; env steps; ETA) every `progress_every`.
//!
//! A run that exits with an error is reported with its log file and the others go on;
//! the sweep then ends with an error that lists them. Running the sweep again continues
//! them (`iqrl train --resume`), as it does runs stopped by Ctrl-C or a crash. Ctrl-C
//! (or SIGTERM) starts no more runs and stops the running ones at their next episode end,
//! each after a checkpoint; a second one kills them.

use std::fs::OpenOptions;
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{bail, Context};

use super::plan::{Planned, Spec, Stage};

/// How to run the sweep here.
pub struct LocalOptions {
    /// Runs at once.
    pub parallel: usize,
    /// libtorch threads per run (`system.torch_threads`), unless the spec sets it.
    pub threads: usize,
    /// Seconds between progress lines.
    pub progress_every: Duration,
}

struct Running {
    run: Planned,
    child: Child,
}

/// Runs every run of `todo` that is not complete; `Ok` when all end well.
pub fn run_all(
    spec: &Spec,
    root: &Path,
    todo: Vec<Planned>,
    opt: &LocalOptions,
) -> anyhow::Result<()> {
    let exe = std::env::current_exe().context("cannot find the iqrl binary")?;
    let total = todo.len();
    let mut queue: std::collections::VecDeque<Planned> = todo.into();
    let mut running: Vec<Running> = Vec::new();
    let (mut done, mut failed) = (0usize, Vec::<Planned>::new());
    let budget = spec.env_steps * total as u64;
    let start = Instant::now();
    let steps_at_start: u64 = queue.iter().map(|r| r.env_step().min(spec.env_steps)).sum();
    let mut last_line = Instant::now();
    let signals = Arc::new(AtomicUsize::new(0));
    crate::cmd::signals::watch_count(signals.clone()).context("installing SIGINT/SIGTERM")?;
    let mut forwarded = 0;
    loop {
        let signalled = signals.load(Ordering::SeqCst);
        if signalled > forwarded {
            forwarded = signalled;
            forward_stop(&running, signalled);
        }
        while signalled == 0 && running.len() < opt.parallel {
            let Some(run) = queue.pop_front() else { break };
            match start_run(&exe, spec, root, &run, opt) {
                Ok(Some(child)) => running.push(Running { run, child }),
                Ok(None) => done += 1,
                Err(e) => {
                    eprintln!("sweep: {} could not start: {e:#}", run.name);
                    failed.push(run);
                }
            }
        }
        if running.is_empty() {
            break;
        }
        std::thread::sleep(Duration::from_millis(200));
        let mut i = 0;
        while i < running.len() {
            match running[i].child.try_wait()? {
                None => i += 1,
                Some(status) => {
                    let r = running.swap_remove(i);
                    if forwarded > 0 {
                        println!("sweep: {} stopped ({status})", r.run.name);
                    } else if status.success() {
                        done += 1;
                        println!("sweep: {} finished", r.run.name);
                    } else {
                        eprintln!(
                            "sweep: {} failed ({status}); its log: {}{}",
                            r.run.name,
                            r.run.log.display(),
                            log_tail(&r.run.log)
                        );
                        failed.push(r.run);
                    }
                }
            }
        }
        if last_line.elapsed() >= opt.progress_every {
            last_line = Instant::now();
            let now: u64 =
                running.iter().map(|r| r.run.env_step()).chain(std::iter::once(0)).sum::<u64>();
            let finished_steps = (done as u64) * spec.env_steps;
            let reached = (now + finished_steps).min(budget);
            println!(
                "sweep: {done}/{total} done, {} running, {} left, {} failed; {reached}/{budget} env \
                 steps; ETA {}",
                running.len(),
                queue.len(),
                failed.len(),
                eta(start.elapsed(), reached.saturating_sub(steps_at_start), budget - reached)
            );
        }
    }
    if forwarded > 0 {
        println!(
            "sweep: stopped, {done}/{total} runs complete; run the same `iqrl sweep` again to \
             continue the others from their checkpoints"
        );
        return Ok(());
    }
    println!("sweep: {done}/{total} runs complete in {:.0} s", start.elapsed().as_secs_f64());
    if !failed.is_empty() {
        let names: Vec<&str> = failed.iter().map(|r| r.name.as_str()).collect();
        bail!(
            "{} of {total} runs failed: {} (logs in {}); run the same `iqrl sweep` again to \
             continue them",
            failed.len(),
            names.join(", "),
            root.join("logs").display()
        );
    }
    Ok(())
}

/// Passes the sweep's `n`-th stop signal on to its runs: the first as SIGTERM (each run
/// checkpoints at its next episode end and exits), a later one as SIGKILL.
fn forward_stop(running: &[Running], n: usize) {
    let (signal, what) = match n {
        1 => {
            (libc::SIGTERM, "every run checkpoints at its next episode end; again to kill them now")
        }
        _ => (libc::SIGKILL, "killing the runs; each resumes from its latest checkpoint"),
    };
    println!("sweep: stopping: {what}");
    for r in running {
        // SAFETY: kill(2) on the pid of a child this process started and has not reaped.
        unsafe {
            libc::kill(r.child.id() as i32, signal);
        }
    }
}

/// Starts the process of one run, or `None` when it is already complete.
fn start_run(
    exe: &Path,
    spec: &Spec,
    root: &Path,
    run: &Planned,
    opt: &LocalOptions,
) -> anyhow::Result<Option<Child>> {
    let Some(mut cmd) = command(exe, spec, root, run, Some(opt.threads))? else {
        println!("sweep: {} is complete; skipped", run.name);
        return Ok(None);
    };
    std::fs::create_dir_all(root.join("logs"))?;
    let log = OpenOptions::new()
        .create(true)
        .append(true)
        .open(&run.log)
        .with_context(|| format!("cannot open {}", run.log.display()))?;
    cmd.stdin(Stdio::null()).stdout(log.try_clone()?).stderr(log);
    // Its own process group, so that a terminal's Ctrl-C reaches only the sweep, which
    // passes one stop on (a run signalled twice would exit without its checkpoint); and
    // killed with the sweep, so that a killed sweep leaves no run writing behind it.
    use std::os::unix::process::CommandExt;
    cmd.process_group(0);
    // SAFETY: prctl(2) is async-signal-safe, and the closure touches nothing else.
    unsafe {
        cmd.pre_exec(|| {
            if libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGKILL) != 0 {
                return Err(std::io::Error::last_os_error());
            }
            Ok(())
        });
    }
    Ok(Some(cmd.spawn().with_context(|| format!("cannot start {}", exe.display()))?))
}

/// The `iqrl train` command that brings `run` forward: a new run, a resume, or (for a
/// run stopped before its first checkpoint) a new run after moving the old folder to
/// `abandoned/`; `None` when the run is complete. A new run gets `threads` libtorch
/// threads unless the spec sets them; a resumed one keeps those of its config.toml
/// (`iqrl train --resume` refuses to change them).
pub fn command(
    exe: &Path,
    spec: &Spec,
    root: &Path,
    run: &Planned,
    threads: Option<usize>,
) -> anyhow::Result<Option<Command>> {
    let mut cmd = Command::new(exe);
    let steps = spec.env_steps.to_string();
    match run.stage(spec.env_steps)? {
        Stage::Complete => return Ok(None),
        Stage::Resume => {
            println!("sweep: {} resumes from its latest checkpoint", run.name);
            cmd.arg("train").arg("--resume").arg(&run.dir).args(["--env-steps", &steps]);
            if spec.wandb {
                cmd.arg("--wandb");
            }
            return Ok(Some(cmd));
        }
        Stage::Restart => {
            let aside = root.join("abandoned").join(format!(
                "{}-{}",
                run.name,
                iqrl_common::rundir::utc_stamp(std::time::SystemTime::now())
            ));
            std::fs::create_dir_all(root.join("abandoned"))?;
            std::fs::rename(&run.dir, &aside).with_context(|| {
                format!("cannot move {} to {}", run.dir.display(), aside.display())
            })?;
            println!(
                "sweep: {} stopped before its first checkpoint; moved to {} and started again",
                run.name,
                aside.display()
            );
        }
        Stage::New => println!("sweep: {} starts", run.name),
    }
    if let Some(parent) = run.dir.parent() {
        std::fs::create_dir_all(parent)?;
    }
    cmd.args([
        "train",
        "--task",
        &run.task,
        "--seed",
        &run.seed.to_string(),
        "--env-steps",
        &steps,
    ]);
    if let Some(c) = spec.config_file(root)? {
        cmd.arg("--config").arg(c);
    }
    for s in spec.set.iter().cloned().chain(run.point.iter().map(|(k, v)| format!("{k}={v}"))) {
        cmd.args(["--set", &s]);
    }
    let sets_threads = spec
        .set
        .iter()
        .chain(run.point.iter().map(|(k, _)| k))
        .any(|s| s.starts_with("system.torch_threads"));
    if let (Some(t), false) = (threads, sets_threads) {
        cmd.args(["--set", &format!("system.torch_threads={t}")]);
    }
    if spec.wandb {
        cmd.arg("--wandb");
    }
    cmd.arg("--run-dir").arg(&run.dir);
    Ok(Some(cmd))
}

/// `"12 min"` from the time spent on `done` env steps and the `left` ones.
fn eta(elapsed: Duration, done: u64, left: u64) -> String {
    if left == 0 {
        return "finishing (last updates and evaluations)".into();
    }
    if done == 0 {
        return "unknown (no progress yet)".into();
    }
    let s = elapsed.as_secs_f64() * left as f64 / done as f64;
    if s < 120.0 {
        format!("{s:.0} s")
    } else if s < 7200.0 {
        format!("{:.0} min", s / 60.0)
    } else {
        format!("{:.1} h", s / 3600.0)
    }
}

/// The last lines of a log, for a failure message.
fn log_tail(path: &Path) -> String {
    let text = std::fs::read_to_string(path).unwrap_or_default();
    let lines: Vec<&str> = text.lines().collect();
    let tail = lines[lines.len().saturating_sub(5)..].join("\n  ");
    if tail.is_empty() {
        String::new()
    } else {
        format!("; it ends:\n  {tail}")
    }
}
