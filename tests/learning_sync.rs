//! The synchronous trainer end to end: the real `iqrl train` binary as a child process,
//! real dm_control, real files.
//!
//! - Learning, a regression test of one trajectory: seed 3 of cartpole-balance with
//!   reduced network sizes (latent 32 x 2, MLPs [128, 128], batch 128), 2 random
//!   episodes, n-step 3 and the exploration decay over 10 episodes reaches a mean
//!   deterministic eval return (5 episodes) above [`LEARN_THRESHOLD`] at some evaluation
//!   after learning starts, within 16 000 env steps. One fixed seed (the trainer is
//!   deterministic on CPU), so a failure says this trajectory changed, not that the
//!   method stopped learning on average. Measured with the orthogonal initialisation
//!   (the default until 2026-12-17): 649 at 12 000 steps (the untrained policy scores
//!   ~160-310); 4 min 42 s wall (1 min 46 s CPU) on the shared 2-core VM under load 5-8.
//!   It passes with `torch_default`, the default since 2026-12-17, too, and with the
//!   loss sign `as_printed`, the default since 2026-12-18 (836 at 16 000 steps).
//! - The same seed gives the same eval.csv on CPU; at the start of training with FSQ
//!   (the row written before the first update) the diagnostic batch, as many latents as
//!   the latent has entries, has full numerical rank, and the rank with the authors'
//!   relative tolerance is at most the absolute-tolerance rank.
//! - The no-quantisation ablation runs and reports its rank (and no codebook).
//! - The learning trajectory with the linear layers in bf16, where the CPU has bf16 units.

use std::path::{Path, PathBuf};
use std::process::Command;

mod run_support;
use run_support::*;

/// Eval return the learning test asks for (see the module docs).
const LEARN_THRESHOLD: f64 = 500.0;

const SMALL: &[&str] = CARTPOLE_LEARNING;

const TINY: &[&str] = &[
    "train.random_episodes=1",
    "train.eval_every_episodes=1",
    "train.eval_episodes=2",
    "train.checkpoint_every_episodes=0",
    "system.device=cpu",
    "system.torch_threads=1",
];

fn train(
    dir: &Path,
    steps: u64,
    agent: (&[&str], &[&str]),
    extra: &[&str],
) -> Vec<Vec<(String, f64)>> {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_iqrl"));
    cmd.args(["train", "--task", "cartpole-balance", "--seed", "3", "--env-steps"])
        .arg(steps.to_string())
        .arg("--run-dir")
        .arg(dir);
    let (sizes, sets) = agent;
    set_all(&mut cmd, sizes, &[sets, extra].concat());
    let out = cmd.output().expect("iqrl runs");
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "iqrl train failed:\n{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(stdout.contains(&format!("RUN_DIR {}", dir.display())), "{stdout}");
    read_csv(&dir.join("eval.csv"))
}

fn read_csv(p: &Path) -> Vec<Vec<(String, f64)>> {
    let text = std::fs::read_to_string(p).unwrap();
    let mut lines = text.lines();
    let header: Vec<String> = lines.next().unwrap().split(',').map(str::to_string).collect();
    assert_eq!(&header[..4], ["env_step", "episode", "return_mean", "return_std"]);
    lines
        .map(|l| {
            header.iter().cloned().zip(l.split(',').map(|v| v.parse::<f64>().unwrap())).collect()
        })
        .collect()
}

fn col(row: &[(String, f64)], name: &str) -> f64 {
    row.iter().find(|(n, _)| n == name).unwrap_or_else(|| panic!("no column {name}")).1
}

fn tmp(name: &str) -> (tempfile::TempDir, PathBuf) {
    let t = tempfile::tempdir().unwrap();
    let p = t.path().join(name);
    (t, p)
}

#[test]
fn seed_3_trajectory_of_the_sync_trainer_learns_cartpole_balance() {
    let (_t, dir) = tmp("learn");
    let rows = train(&dir, 16_000, (SMALL_AGENT, SMALL), &[]);
    let last = rows.last().unwrap();
    assert_eq!(col(last, "env_step"), 16_000.0);
    assert_learned(&rows);
    // The start-of-training row (before any update): 32 x 2 latent entries, a square
    // diagnostic batch of full numerical rank; the relative tolerance max(t, t * s_max)
    // counts no more singular values than the absolute one.
    let start =
        rows.iter().find(|r| col(r, "updates") == 0.0 && col(r, "rank_full") > 0.0).unwrap();
    assert_eq!(col(start, "rank_full"), 64.0, "{start:?}");
    assert_ranks_ordered(start);
    assert!(col(last, "active_codebook_pct_mean") > 0.0);
}

/// The same trajectory with the linear layers in bf16 (`system.precision = "bf16"`) learns
/// too. Measured on a 2-core AMD EPYC with `avx512_bf16` (family 26): 956 at 8 000 env steps,
/// 548-595 at 16 000; 2 min 25 s wall at one thread. It runs only where the CPU has bf16 units:
/// elsewhere libtorch emulates bf16 products, 15x slower than float32 at the paper's sizes
/// (BENCHMARKS.md, "Mixed precision"), and says so instead.
#[test]
fn seed_3_trajectory_learns_cartpole_balance_in_bf16_where_the_cpu_has_bf16_units() {
    let cpuinfo = std::fs::read_to_string("/proc/cpuinfo").unwrap_or_default();
    if !iqrl_common::precision::cpu_has_bf16_units(&cpuinfo) {
        eprintln!(
            "not run: this CPU has neither amx_bf16 nor avx512_bf16, so bf16 products would \
             be emulated; the bf16 arithmetic itself is checked by agent_update's \
             bf16_updates_track_float32_on_cpu"
        );
        return;
    }
    let (_t, dir) = tmp("learn-bf16");
    let rows = train(
        &dir,
        16_000,
        (SMALL_AGENT, SMALL),
        &["system.precision=bf16", "system.torch_threads=1"],
    );
    assert_learned(&rows);
    assert!(col(rows.last().unwrap(), "active_codebook_pct_mean") > 0.0);
}

#[test]
fn same_seed_same_eval_csv_and_no_quantisation_reports_rank() {
    let (_a, d1) = tmp("a");
    let (_b, d2) = tmp("b");
    train(&d1, 3_000, (TINY_AGENT, TINY), &[]);
    train(&d2, 3_000, (TINY_AGENT, TINY), &[]);
    let (x, y) =
        (std::fs::read(d1.join("eval.csv")).unwrap(), std::fs::read(d2.join("eval.csv")).unwrap());
    assert!(x == y, "eval.csv differs between two runs of seed 3");
    let rows = read_csv(&d1.join("eval.csv"));
    // Evals after episodes 1 (start of training), 2, 3, and the final one after the
    // updates that follow episode 3.
    assert_eq!(rows.len(), 4);
    assert_eq!(col(&rows[0], "updates"), 0.0);
    assert_eq!(col(&rows[3], "updates"), 1500.0);
    // Full numerical rank at the start with FSQ (16 x 2 = 32 latent entries).
    assert_eq!(col(&rows[0], "rank_full"), 32.0);
    assert_ranks_ordered(&rows[0]);

    let (_c, d3) = tmp("noquant");
    let rows = train(&d3, 3_000, (TINY_AGENT, TINY), &["encoder.quantize=false"]);
    for r in &rows {
        // Without FSQ the latent has d = 16 entries, as in the authors' ablation.
        assert!(col(r, "rank_1e-3") >= 1.0 && col(r, "rank_full") == 16.0, "{r:?}");
        assert_ranks_ordered(r);
        assert!(col(r, "active_codebook_pct_mean").is_nan(), "no codebook without FSQ");
        assert!(col(r, "condition_number").is_finite());
    }
}

/// Some evaluation after learning starts passes [`LEARN_THRESHOLD`].
fn assert_learned(rows: &[Vec<(String, f64)>]) {
    let best_late = rows
        .iter()
        .filter(|r| col(r, "updates") > 0.0)
        .map(|r| col(r, "return_mean"))
        .fold(f64::MIN, f64::max);
    let returns: Vec<f64> = rows.iter().map(|r| col(r, "return_mean")).collect();
    assert!(best_late > LEARN_THRESHOLD, "eval returns {returns:?} never passed {LEARN_THRESHOLD}");
}

/// Rank at a larger tolerance never exceeds rank at a smaller one, and the relative
/// (authors') rank never exceeds the absolute one at the same tolerance.
fn assert_ranks_ordered(r: &[(String, f64)]) {
    let full = col(r, "rank_full");
    let mut last_rel = 0.0;
    let mut last_abs = 0.0;
    for t in ["1e-1", "1e-2", "1e-3"] {
        let (rel, abs) = (col(r, &format!("rank_{t}")), col(r, &format!("rank_abs_{t}")));
        assert!(rel <= abs && abs <= full, "rank_{t} {rel}, rank_abs_{t} {abs}: {r:?}");
        assert!(rel >= last_rel && abs >= last_abs, "ranks rise as the tolerance falls: {r:?}");
        (last_rel, last_abs) = (rel, abs);
    }
}
