//! Several seeds in one learner service learn: the real `iqrl local --seeds` (one learner
//! process serving three seeds, their updates batched, each seed with its own train
//! actor and evaluator as child processes, real dm_control).
//!
//! Seeds 1, 2 and 3 of cartpole-balance with the small networks and settings of
//! `tests/learning_seeds.rs` (16 000 env steps). Each seed's outcome is the mean eval
//! return of its evaluations from 8 000 env steps on; the test asks that the group's
//! mean outcome is at least [`LEARN_THRESHOLD`] (the untrained policy scores ~200-300),
//! the threshold `tests/learning_seeds.rs` asks of the synchronous group. Processes and
//! rate limiters interleave differently from run to run, so this is an outcome, not one
//! fixed trajectory.
//!
//! Measured (2026-12-18, 2-core AMD EPYC): under the default loss sign, `as_printed`,
//! outcomes 652, 604, 768 (mean 675); under `negative_cosine` (the default before, another
//! training run beside it) 703, 537, 575 (mean 605). About 5 min of both cores alone.

use std::path::Path;
use std::process::Command;

mod run_support;
use run_support::*;

/// Mean outcome the group must reach.
const LEARN_THRESHOLD: f64 = 450.0;
const ENV_STEPS: u64 = 16_000;

/// Mean eval return of a run's evaluations from half the budget on.
fn outcome(run: &Path) -> f64 {
    mean_return_from(run, ENV_STEPS / 2)
}

#[test]
fn three_seeds_in_one_learner_service_learn_cartpole_balance() {
    let tmp = tempfile::tempdir().unwrap();
    let group = tmp.path().join("group");
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_iqrl"));
    cmd.args(["local", "--task", "cartpole-balance", "--seeds", "1,2,3", "--actors", "1"])
        .args(["--env-steps", &ENV_STEPS.to_string(), "--progress-every", "60"])
        .arg("--run-dir")
        .arg(&group);
    set_all(&mut cmd, SMALL_AGENT, CARTPOLE_LEARNING);
    run_ok(&mut cmd);
    let outcomes: Vec<f64> =
        [1, 2, 3].iter().map(|s| outcome(&group.join(format!("s{s}")))).collect();
    let mean = outcomes.iter().sum::<f64>() / 3.0;
    eprintln!("outcomes: {outcomes:?} (mean {mean:.1})");
    assert!(mean >= LEARN_THRESHOLD, "the group did not learn: {outcomes:?}");
}
