//! `--wandb` of `iqrl train | local | learner`: logs the run to Weights & Biases through
//! a sidecar, `python/iqrl_wandb.py`, run by an external Python as a child process. The
//! W&B client is Python and the learner-only binary has no libpython, so the binary only
//! starts the program (its text is compiled in, so an installed binary needs no checkout)
//! and the program follows the run directory's files (what it logs, how it resumes the
//! same W&B run and when it is online: the program's doc comment).
//!
//! The child's stdin is a pipe from this process: it closes when this process ends,
//! however it ends, and the sidecar then makes a last pass and finishes its W&B run. A
//! clean end writes `exit 0` (or `exit 1` after an error) first and waits for the
//! sidecar. The sidecar has its own process group, so a terminal's Ctrl-C reaches only
//! this process; its output goes to `logs/wandb.log` of the run.
//!
//! The Python: `IQRL_WANDB_PYTHON` (an interpreter) if set, else `bin/python` of the
//! environment the actors use (`IQRL_PYTHON_ENV`, else the build-time venv), else
//! `python3` on PATH.

use std::io::{BufRead, BufReader, Read, Seek, Write};
use std::path::{Path, PathBuf};
use std::process::{Child, ChildStdin, Command, Stdio};
use std::sync::mpsc;
use std::time::{Duration, Instant};

use anyhow::{bail, Context};
use iqrl_common::rundir::RunDir;

/// The sidecar program, as shipped in the repository.
const SCRIPT: &str = include_str!("../python/iqrl_wandb.py");
/// The line the sidecar prints once its W&B run is open.
const READY: &str = "IQRL_WANDB_READY";
/// How long the sidecar may take to open its W&B run (it waits for an earlier sidecar of
/// the same run to finish first, and online it talks to the server).
const READY_WAIT: Duration = Duration::from_secs(300);
/// How long the sidecar may take for its last pass and the upload at the end.
const FINISH_WAIT: Duration = Duration::from_secs(600);

/// A running sidecar; [`Sidecar::finish`] ends it (dropping it ends it as after an error).
pub struct Sidecar {
    child: Child,
    stdin: Option<ChildStdin>,
    log: PathBuf,
    finished: bool,
}

/// The Python interpreter that runs the sidecar (see the module docs).
pub fn python() -> PathBuf {
    if let Some(p) = std::env::var_os("IQRL_WANDB_PYTHON") {
        return PathBuf::from(p);
    }
    let env = match std::env::var_os("IQRL_PYTHON_ENV") {
        Some(v) if !v.is_empty() => PathBuf::from(v),
        _ => PathBuf::from(env!("IQRL_VENV_DIR")),
    };
    let venv_python = env.join("bin").join("python");
    if venv_python.exists() {
        venv_python
    } else {
        PathBuf::from("python3")
    }
}

/// Checks, before a run directory is made, that [`python`] runs and has `wandb`; the
/// error says what to install.
pub fn check() -> anyhow::Result<()> {
    let python = python();
    let probe =
        "import importlib.util, sys; sys.exit(0 if importlib.util.find_spec('wandb') else 3)";
    let status = Command::new(&python).args(["-c", probe]).stdin(Stdio::null()).status();
    match status {
        Ok(st) if st.success() => Ok(()),
        Ok(st) => bail!(
            "--wandb: the Python `{}` has no `wandb` package ({st}); install the project's \
             requirements: {} -m pip install -r requirements.txt (scripts/setup does it), or \
             set IQRL_WANDB_PYTHON=/path/to/python",
            python.display(),
            python.display()
        ),
        Err(e) => bail!(cannot_start(&python, &e)),
    }
}

fn cannot_start(python: &Path, e: &std::io::Error) -> String {
    format!(
        "--wandb: cannot start the W&B sidecar with the Python `{}` ({e}); it needs a Python \
         with the `wandb` package: run scripts/setup (the project's .venv), or set \
         IQRL_WANDB_PYTHON=/path/to/python",
        python.display()
    )
}

impl Sidecar {
    /// Starts the sidecar for `run` and waits until its W&B run is open; an error names
    /// what went wrong with the sidecar's own words (call [`check`] first, before the run
    /// directory exists).
    pub fn start(run: &RunDir) -> anyhow::Result<Self> {
        let python = python();
        let log = run.log_path("wandb");
        let mut log_file = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&log)
            .with_context(|| format!("opening {}", log.display()))?;
        let log_start = log_file.seek(std::io::SeekFrom::End(0))?;
        let mut cmd = Command::new(&python);
        cmd.arg("-c").arg(SCRIPT).arg("--parent-pipe").arg(run.root());
        cmd.stdin(Stdio::piped()).stdout(Stdio::piped()).stderr(log_file);
        use std::os::unix::process::CommandExt;
        cmd.process_group(0);
        let mut child = cmd.spawn().map_err(|e| anyhow::anyhow!(cannot_start(&python, &e)))?;
        let stdout = child.stdout.take().expect("stdout is piped");
        let (tx, rx) = mpsc::channel();
        std::thread::spawn(move || {
            let ready = BufReader::new(stdout)
                .lines()
                .map_while(Result::ok)
                .find_map(|l| l.strip_prefix(READY).map(|r| r.trim().to_string()));
            let _ = tx.send(ready);
        });
        let stdin = child.stdin.take();
        let mut sidecar = Self { child, stdin, log: log.clone(), finished: false };
        match rx.recv_timeout(READY_WAIT) {
            Ok(Some(fields)) => {
                tracing::info!(sidecar = %fields, log = %log.display(), "W&B sidecar ready");
                println!("W&B {fields} (log: {})", log.display());
                Ok(sidecar)
            }
            Ok(None) | Err(mpsc::RecvTimeoutError::Disconnected) => {
                let status = sidecar.child.wait()?;
                sidecar.finished = true;
                bail!(
                    "--wandb: the W&B sidecar (`{}`) stopped before it was ready ({status}):\n{}",
                    python.display(),
                    tail(&log, log_start)
                )
            }
            Err(mpsc::RecvTimeoutError::Timeout) => {
                sidecar.kill();
                bail!(
                    "--wandb: the W&B sidecar did not open its W&B run in {} s; see {}",
                    READY_WAIT.as_secs(),
                    log.display()
                )
            }
        }
    }

    /// Tells the sidecar how the run ended and waits for its last pass; a sidecar that
    /// fails is reported, not an error of the run.
    pub fn finish(mut self, ok: bool) {
        self.stop(ok);
    }

    fn stop(&mut self, ok: bool) {
        if std::mem::replace(&mut self.finished, true) {
            return;
        }
        if let Some(mut stdin) = self.stdin.take() {
            let _ = writeln!(stdin, "exit {}", if ok { 0 } else { 1 });
        }
        let started = Instant::now();
        let mut said = false;
        let status = loop {
            match self.child.try_wait() {
                Ok(Some(st)) => break Some(st),
                Ok(None) if started.elapsed() > FINISH_WAIT => break None,
                Ok(None) => {}
                Err(_) => break None,
            }
            if !said && started.elapsed() > Duration::from_secs(3) {
                println!("W&B: waiting for the sidecar's last pass ({})", self.log.display());
                said = true;
            }
            std::thread::sleep(Duration::from_millis(100));
        };
        match status {
            Some(st) if st.success() => tracing::info!("W&B sidecar finished"),
            Some(st) => tracing::warn!(
                status = %st, log = %self.log.display(),
                "the W&B sidecar failed; the W&B run may miss rows (run python/iqrl_wandb.py \
                 RUN_DIR --once to log the rest)"
            ),
            None => {
                tracing::warn!(log = %self.log.display(), "the W&B sidecar did not finish; killing it");
                self.kill();
            }
        }
    }

    fn kill(&mut self) {
        self.finished = true;
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

impl Drop for Sidecar {
    fn drop(&mut self) {
        self.stop(false);
    }
}

/// Ends `sidecar` (if any) with the outcome of the run and hands the outcome back.
pub fn finish<T>(sidecar: Option<Sidecar>, result: anyhow::Result<T>) -> anyhow::Result<T> {
    if let Some(s) = sidecar {
        s.finish(result.is_ok());
    }
    result
}

/// What the sidecar wrote to its log since byte `from` (the last 20 lines).
fn tail(log: &Path, from: u64) -> String {
    let mut text = String::new();
    if let Ok(mut f) = std::fs::File::open(log) {
        let _ = f.seek(std::io::SeekFrom::Start(from));
        let _ = f.read_to_string(&mut text);
    }
    let lines: Vec<&str> = text.lines().collect();
    lines[lines.len().saturating_sub(20)..].join("\n")
}
