//! Several seeds in one learner learn like separate runs: the real `iqrl train` binary,
//! real dm_control, real files.
//!
//! Seeds 1, 2 and 3 of cartpole-balance (the small networks and settings of
//! `tests/learning_sync.rs`, 16 000 env steps) are trained once as one group
//! (`iqrl train --seeds 1,2,3`, one batched update) and once as three single-seed runs.
//! Each run's outcome is the mean eval return of its evaluations from 8 000 env steps on.
//! The test asks that the group learns (its mean outcome at least [`LEARN_THRESHOLD`]) and
//! that it learns like the separate runs: the two means differ by less than
//! [`MAX_GAP`]. The group cannot match the separate runs number for number: its seeds
//! draw the same random numbers as the runs, but the batched products add in another
//! order, so the trajectories part slowly from the first update on
//! (`tests/train_seeds.rs` checks what is equal).
//!
//! Measured (2026-12-18, 2-core AMD EPYC), under the default loss sign `as_printed`:
//! outcomes of the group 837, 414, 619 (mean 624), of the three runs 761, 385, 592 (mean
//! 579); under `negative_cosine` (the default before) the group 600, 630, 568 (mean 599),
//! the runs 649, 628, 600 (mean 626). The untrained policy scores 208-294 at 2 000 env
//! steps. About 11 min of both cores.

use std::path::Path;
use std::process::Command;

mod run_support;
use run_support::*;

/// Mean outcome the group must reach (the untrained policy scores ~200-300).
const LEARN_THRESHOLD: f64 = 450.0;
/// Largest difference allowed between the group's and the separate runs' mean outcome.
const MAX_GAP: f64 = 150.0;
const ENV_STEPS: u64 = 16_000;

const SETS: &[&str] = CARTPOLE_LEARNING;

fn train(args: &[&str], dir: &Path) {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_iqrl"));
    cmd.args(["train", "--task", "cartpole-balance"])
        .args(args)
        .args(["--env-steps", &ENV_STEPS.to_string()])
        .arg("--run-dir")
        .arg(dir);
    set_all(&mut cmd, SMALL_AGENT, SETS);
    run_ok(&mut cmd);
}

/// Mean eval return of a run's evaluations from half the budget on.
fn outcome(run: &Path) -> f64 {
    mean_return_from(run, ENV_STEPS / 2)
}

#[test]
fn three_seeds_in_one_learner_learn_cartpole_balance_like_three_runs() {
    let tmp = tempfile::tempdir().unwrap();
    let group = tmp.path().join("group");
    train(&["--seeds", "1,2,3"], &group);
    let mut batched = Vec::new();
    let mut separate = Vec::new();
    for seed in [1, 2, 3] {
        let one = tmp.path().join(format!("single-{seed}"));
        train(&["--seed", &seed.to_string()], &one);
        batched.push(outcome(&group.join(format!("s{seed}"))));
        separate.push(outcome(&one));
    }
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
    let (b, s) = (mean(&batched), mean(&separate));
    eprintln!("outcomes: batched {batched:?} (mean {b:.1}), separate {separate:?} (mean {s:.1})");
    assert!(b >= LEARN_THRESHOLD, "the group did not learn: {batched:?}");
    assert!((b - s).abs() < MAX_GAP, "batched {batched:?} vs separate {separate:?}");
}
