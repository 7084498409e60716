//! What the tests that train through the built `iqrl` binary share: the network sizes
//! of a tiny and of a small agent, and readers of a run directory's files.
#![allow(dead_code)]

use std::path::Path;
use std::process::Child;
use std::time::{Duration, Instant};

/// A tiny agent (seconds per thousand env steps on one core): for tests of what runs
/// around the agent, not of learning.
pub const TINY_AGENT: &[&str] = &[
    "encoder.latent_dim=16",
    "encoder.mlp_dims=[32]",
    "encoder.dynamics_mlp_dims=[32]",
    "td3.mlp_dims=[32,32]",
    "td3.batch_size=32",
];

/// A small agent that learns cartpole-balance and InvertedPendulum within the learning
/// tests' budgets on this CPU.
pub const SMALL_AGENT: &[&str] = &[
    "encoder.latent_dim=32",
    "encoder.mlp_dims=[128]",
    "encoder.dynamics_mlp_dims=[128,128]",
    "td3.mlp_dims=[128,128]",
    "td3.batch_size=128",
];

/// The settings the cartpole-balance learning tests train [`SMALL_AGENT`] with: 2 random
/// episodes, an evaluation of 5 episodes every 2, n-step 3, exploration decaying over 10
/// episodes, no periodic checkpoints, CPU.
pub const CARTPOLE_LEARNING: &[&str] = &[
    "train.random_episodes=2",
    "train.eval_every_episodes=2",
    "train.eval_episodes=5",
    "td3.n_step=3",
    "explore.decay_episodes=10",
    "train.checkpoint_every_episodes=0",
    "system.device=cpu",
];

/// Mean eval return of a run's evaluations at `from` env steps and later (a learning
/// test's outcome); at least three such evaluations, or a panic naming the run.
pub fn mean_return_from(run: &Path, from: u64) -> f64 {
    let text = std::fs::read_to_string(run.join("eval.csv")).unwrap();
    let late: Vec<f64> = text
        .lines()
        .skip(1)
        .filter_map(|l| {
            let cells: Vec<&str> = l.split(',').collect();
            let step: u64 = cells[0].parse().ok()?;
            (step >= from).then(|| cells[2].parse().ok())?
        })
        .collect();
    assert!(late.len() >= 3, "{}: too few evaluations: {text}", run.display());
    late.iter().sum::<f64>() / late.len() as f64
}

/// `--set` for each of `agent`, then each of `sets` (a later one wins).
pub fn set_all(cmd: &mut std::process::Command, agent: &[&str], sets: &[&str]) {
    for s in agent.iter().chain(sets) {
        cmd.args(["--set", s]);
    }
}

/// Runs `cmd` to its end; its stdout, or a panic with both outputs if it failed.
pub fn run_ok(cmd: &mut std::process::Command) -> String {
    let out = cmd.output().expect("the command runs");
    let stdout = String::from_utf8_lossy(&out.stdout).into_owned();
    assert!(
        out.status.success(),
        "{cmd:?} failed:\n{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    stdout
}

/// `env_step` of each whole row of a CSV file (a row still being written is left out).
pub fn row_steps(csv: &Path) -> Vec<u64> {
    let text = std::fs::read_to_string(csv).unwrap_or_default();
    text.split_inclusive('\n')
        .skip(1)
        .filter(|l| l.ends_with('\n'))
        .filter_map(|l| l.split(',').next()?.parse().ok())
        .collect()
}

/// `env_step` of the checkpoint that `ckpts/latest` names, once it is readable.
pub fn latest_checkpoint_step(ckpts: &Path) -> Option<u64> {
    let name = std::fs::read_to_string(ckpts.join("latest")).ok()?;
    let text = std::fs::read_to_string(ckpts.join(name.trim()).join("state.json")).ok()?;
    let v: serde_json::Value = serde_json::from_str(&text).ok()?;
    v["extra"]["env_step"].as_u64()
}

/// Waits until the run in `run` has gone on past its latest checkpoint (an eval row after
/// it), then SIGKILLs `child`; returns that checkpoint's env step. Fails if the run ends
/// first or writes no such checkpoint in 10 minutes.
pub fn kill_past_a_checkpoint(child: &mut Child, run: &Path) -> u64 {
    signal_past_a_checkpoint(child, run, libc::SIGKILL)
}

/// [`kill_past_a_checkpoint`] with `signal` (a `libc::SIG*`) instead of SIGKILL.
pub fn signal_past_a_checkpoint(child: &mut Child, run: &Path, signal: i32) -> u64 {
    let deadline = Instant::now() + Duration::from_secs(600);
    loop {
        if let Some(step) = latest_checkpoint_step(&run.join("checkpoints")) {
            if row_steps(&run.join("eval.csv")).iter().any(|&s| s > step) {
                // SAFETY: kill(2) on the pid of a child the test started and has not reaped.
                assert_eq!(unsafe { libc::kill(child.id() as i32, signal) }, 0, "kill({signal})");
                return step;
            }
        }
        let what = run.display();
        assert!(child.try_wait().unwrap().is_none(), "{what} ended before it was signalled");
        assert!(Instant::now() < deadline, "{what} wrote no checkpoint in 10 minutes");
        std::thread::sleep(Duration::from_millis(5));
    }
}
