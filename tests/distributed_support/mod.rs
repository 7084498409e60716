//! Shared helpers of the `distributed_*` tests: start the built `iqrl` binary as real
//! learner and actor child processes on loopback, read their status and summaries.
#![allow(dead_code)]

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

/// Small networks: these tests are about the system, not learning.
pub const TINY: &[&str] = &[
    "td3.mlp_dims=[32, 32]",
    "encoder.mlp_dims=[32]",
    "encoder.dynamics_mlp_dims=[32]",
    "encoder.latent_dim=16",
    "td3.batch_size=32",
    "train.random_episodes=1",
    "system.torch_threads=1",
    "system.device=\"cpu\"",
    "train.eval_episodes=2",
    "train.eval_every_episodes=2",
    "train.checkpoint_every_episodes=1",
];

/// The task of the system tests: cheap to step, 500 agent steps an episode.
pub const TASK: &str = "cartpole-balance";

/// A child that is killed (SIGKILL) if the test ends without waiting for it.
pub struct Proc {
    pub child: Option<Child>,
    pub name: String,
    pub out: PathBuf,
    pub err: PathBuf,
}

impl Proc {
    pub fn pid(&self) -> i32 {
        self.child.as_ref().expect("running").id() as i32
    }

    pub fn signal(&self, sig: i32) {
        // SAFETY: kill(2) on our own unreaped child.
        unsafe {
            libc::kill(self.pid(), sig);
        }
    }

    /// Waits up to `timeout` for the exit; panics (with the log tail) if it does not.
    pub fn wait(&mut self, timeout: Duration) -> std::process::ExitStatus {
        let end = Instant::now() + timeout;
        let c = self.child.as_mut().expect("running");
        loop {
            if let Some(st) = c.try_wait().unwrap() {
                self.child = None;
                return st;
            }
            if Instant::now() > end {
                let _ = c.kill();
                panic!("{} did not exit in {timeout:?}; log:\n{}", self.name, self.log_tail());
            }
            std::thread::sleep(Duration::from_millis(100));
        }
    }

    pub fn running(&mut self) -> bool {
        matches!(self.child.as_mut().map(|c| c.try_wait()), Some(Ok(None)))
    }

    pub fn stdout(&self) -> String {
        std::fs::read_to_string(&self.out).unwrap_or_default()
    }

    pub fn stderr(&self) -> String {
        std::fs::read_to_string(&self.err).unwrap_or_default()
    }

    pub fn log_tail(&self) -> String {
        let e = self.stderr();
        let lines: Vec<&str> = e.lines().collect();
        lines[lines.len().saturating_sub(30)..].join("\n")
    }

    /// The JSON summary line an actor prints on exit.
    pub fn summary(&self) -> serde_json::Value {
        let out = self.stdout();
        let line = out.lines().rev().find(|l| l.starts_with('{')).unwrap_or_else(|| {
            panic!("{} printed no summary; log:\n{}", self.name, self.log_tail())
        });
        serde_json::from_str(line).unwrap()
    }
}

impl Drop for Proc {
    fn drop(&mut self) {
        if let Some(c) = self.child.as_mut() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

/// The `iqrl` binary this test was built with (the default build, with Python).
pub const IQRL: &str = env!("CARGO_BIN_EXE_iqrl");

/// Starts `iqrl ARGS` with stdout and stderr in files under `dir`.
pub fn spawn(dir: &Path, name: &str, args: &[String]) -> Proc {
    spawn_bin(Path::new(IQRL), dir, name, args)
}

/// Starts `BIN ARGS` (an `iqrl` binary) with stdout and stderr in files under `dir`.
pub fn spawn_bin(bin: &Path, dir: &Path, name: &str, args: &[String]) -> Proc {
    let out = dir.join(format!("{name}.out"));
    let err = dir.join(format!("{name}.err"));
    let child = Command::new(bin)
        .args(args)
        .env("IQRL_LOG", "info")
        .stdin(Stdio::null())
        .stdout(std::fs::File::create(&out).unwrap())
        .stderr(std::fs::File::create(&err).unwrap())
        .spawn()
        .expect("start iqrl");
    Proc { child: Some(child), name: name.to_string(), out, err }
}

/// `--set` flags for each of `sets`.
pub fn set_flags(sets: &[&str]) -> Vec<String> {
    sets.iter().flat_map(|s| ["--set".to_string(), s.to_string()]).collect()
}

/// A learner on `listen` (e.g. `127.0.0.1:0`), its run dir `dir/run`, and the address
/// it bound.
pub fn learner(dir: &Path, name: &str, listen: &str, extra: &[String]) -> (Proc, String) {
    learner_of(Path::new(IQRL), dir, name, listen, extra)
}

/// [`learner`] run by the `iqrl` binary `bin`.
pub fn learner_of(
    bin: &Path,
    dir: &Path,
    name: &str,
    listen: &str,
    extra: &[String],
) -> (Proc, String) {
    let addr_file = dir.join(format!("{name}.addr"));
    let _ = std::fs::remove_file(&addr_file);
    let mut args: Vec<String> = vec![
        "learner".into(),
        "--listen".into(),
        listen.into(),
        "--addr-file".into(),
        addr_file.display().to_string(),
    ];
    args.extend_from_slice(extra);
    let mut p = spawn_bin(bin, dir, name, &args);
    let end = Instant::now() + Duration::from_secs(120);
    loop {
        if let Ok(a) = std::fs::read_to_string(&addr_file) {
            if !a.trim().is_empty() {
                return (p, a.trim().to_string());
            }
        }
        assert!(p.running(), "the learner exited early:\n{}", p.log_tail());
        assert!(Instant::now() < end, "the learner did not listen in time:\n{}", p.log_tail());
        // Returns within a millisecond of the address appearing, as a supervisor may
        // signal that soon (`tests/learner_signals.rs`).
        std::thread::sleep(Duration::from_millis(1));
    }
}

/// Fresh-run learner flags: task, run dir, budget, tiny nets plus `sets`.
pub fn fresh_args(run: &Path, env_steps: u64, sets: &[&str]) -> Vec<String> {
    let mut a = vec![
        "--task".to_string(),
        TASK.into(),
        "--run-dir".into(),
        run.display().to_string(),
        "--env-steps".into(),
        env_steps.to_string(),
    ];
    a.extend(set_flags(TINY));
    a.extend(set_flags(sets));
    a
}

/// The learner's `RUN_DIR/status.json` (null before the first write).
pub fn status(run: &Path) -> serde_json::Value {
    std::fs::read_to_string(run.join("status.json"))
        .ok()
        .and_then(|t| serde_json::from_str(&t).ok())
        .unwrap_or_default()
}

/// Polls `status.json` until `pred` holds; panics with the learner's log after `timeout`.
pub fn wait_status(
    run: &Path,
    learner: &Proc,
    timeout: Duration,
    what: &str,
    pred: impl Fn(&serde_json::Value) -> bool,
) -> serde_json::Value {
    let end = Instant::now() + timeout;
    loop {
        let s = status(run);
        if pred(&s) {
            return s;
        }
        assert!(
            Instant::now() < end,
            "timed out waiting for {what}; status {s}\n{}",
            learner.log_tail()
        );
        std::thread::sleep(Duration::from_millis(250));
    }
}

/// `status.state.<key>` as u64.
pub fn st(s: &serde_json::Value, key: &str) -> u64 {
    s["state"][key].as_u64().unwrap_or(0)
}

/// Stored transitions of actor `id`.
pub fn stored_of(s: &serde_json::Value, id: u64) -> u64 {
    s["state"]["actors"][id.to_string()]["stored"].as_u64().unwrap_or(0)
}

/// Updates the rate limiter owes at UTD 1 for the stored steps: the sync trainer's
/// count, one episode (500 agent steps) at the learning start plus one per step after.
pub fn utd_target(s: &serde_json::Value) -> u64 {
    let s0 = s["state"]["learning_start_steps"].as_u64().expect("learning started");
    st(s, "agent_steps") - s0 + 500
}
