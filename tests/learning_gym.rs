//! Learning on a Gymnasium task whose episodes end in failure: `gym:InvertedPendulum-v5`
//! (reward 1 a step until the pole falls, which terminates the episode; a time limit of
//! 1000 steps), in the synchronous mode (`iqrl train`) and the distributed one (`iqrl
//! local`, one actor with two environments, whose episodes end at different steps), the
//! real binaries as child processes with small networks on the CPU.
//!
//! What a pass says: the terminal transitions reach the targets without a bootstrap
//! (a critic that bootstrapped through the fall would value falling like balancing),
//! and every episode of the two environments runs to its own end. The untrained policy
//! drops the pole within a few steps (returns about 5 to 10); the assertion asks that the
//! run balances through its second half: the evaluations from half the env-step budget on
//! (at least two) average at least [`LEARNED`]. An early peak that is lost again does not
//! count (with one-step targets both iQRL and plain TD3 peak once and fall back to about
//! 50); a single dip does not fail a run that balances otherwise (the distributed run,
//! whose timing is not reproducible, has held 1000 from 3.1k env steps, dipped to 271 at
//! 13.1k and held 1000 again at 16.1k). Once the pole is held an episode lasts 1000 steps,
//! so both runs evaluate every 4 episodes (every ~4k env steps once balancing): with
//! evaluations every 10 episodes a synchronous run that balanced for good from 5.5k env
//! steps had only one evaluation in its second half. The test looks at a mean, not at
//! each evaluation.
//! These are regression tests of one seed each, not statements about the method's average.
//!
//! Why n-step 3: with one-step targets (the preset's n = 1) neither iQRL nor a plain TD3
//! with the same settings keeps the balance in 12k env steps; both peak once and fall
//! back to episodes of about 50 steps, while the critics' values are still rising
//! (BENCHMARKS.md, "InvertedPendulum: lasting learning needs n-step targets"). With
//! n = 3, seed 1 balances for good within 10k env steps in both modes and under both
//! initialisations (measured under the loss sign `negative_cosine`; under `as_printed`,
//! the default since 2026-12-18, the synchronous run held every episode to the limit
//! from 5.5k env steps, and both runs of this test pass); the distributed run gets 16k
//! env steps for the margin its unreproducible timing needs.

use std::path::Path;
use std::process::Command;

mod run_support;
use run_support::*;

const TASK: &str = "gym:InvertedPendulum-v5";
/// Eval return (of at most 1000) a learnt policy reaches.
const LEARNED: f64 = 500.0;
/// Env-step budgets of the synchronous and the distributed run.
const SYNC_STEPS: u32 = 12_000;
const LOCAL_STEPS: u32 = 16_000;

const SMALL: &[&str] = &[
    "td3.n_step=3",
    "train.random_episodes=20",
    "train.eval_every_episodes=4",
    "train.eval_episodes=5",
    "explore.decay_episodes=30",
    "train.checkpoint_every_episodes=0",
    "system.device=\"cpu\"",
    "system.torch_threads=1",
];

/// `eval.csv` rows as (env_step, return_mean, updates).
fn eval_rows(run: &Path) -> Vec<(f64, f64, f64)> {
    let text = std::fs::read_to_string(run.join("eval.csv")).unwrap();
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    let at = |name: &str| header.iter().position(|h| *h == name).unwrap();
    let (s, r, u) = (at("env_step"), at("return_mean"), at("updates"));
    lines
        .map(|l| {
            let v: Vec<f64> = l.split(',').map(|x| x.parse().unwrap()).collect();
            (v[s], v[r], v[u])
        })
        .collect()
}

/// `budget`: the run's env steps.
fn assert_learns(rows: &[(f64, f64, f64)], budget: f64, what: &str) {
    let first = rows.first().unwrap().1;
    assert!(first < 100.0, "{what}: the first evaluation already balances: {rows:?}");
    let late: Vec<f64> = rows.iter().filter(|r| r.0 >= budget / 2.0).map(|r| r.1).collect();
    assert!(late.len() >= 2, "{what}: fewer than two evaluations in the second half: {rows:?}");
    let mean = late.iter().sum::<f64>() / late.len() as f64;
    assert!(
        mean >= LEARNED,
        "{what}: the second half's evaluations average {mean:.0}, below {LEARNED}: {rows:?}"
    );
}

#[test]
fn sync_trainer_learns_inverted_pendulum_with_terminations() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("sync");
    let mut c = Command::new(env!("CARGO_BIN_EXE_iqrl"));
    c.args(["train", "--task", TASK, "--seed", "1", "--env-steps"]);
    c.arg(SYNC_STEPS.to_string());
    c.arg("--run-dir").arg(&run);
    set_all(&mut c, SMALL_AGENT, SMALL);
    let out = c.output().unwrap();
    assert!(
        out.status.success(),
        "{}\n{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    let rows = eval_rows(&run);
    assert_learns(&rows, SYNC_STEPS as f64, "iqrl train");
    // Gymnasium presets: no action repeat.
    let cfg = std::fs::read_to_string(run.join("config.toml")).unwrap();
    assert!(cfg.contains("action_repeat = 1"), "{cfg}");
}

#[test]
fn local_run_learns_inverted_pendulum_with_two_envs_ending_apart() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("local");
    let mut c = Command::new(env!("CARGO_BIN_EXE_iqrl"));
    c.args(["local", "--task", TASK, "--actors", "1", "--envs", "2", "--env-steps"]);
    c.arg(LOCAL_STEPS.to_string());
    c.arg("--run-dir").arg(&run).args(["--progress-every", "30"]);
    set_all(&mut c, SMALL_AGENT, SMALL);
    let out = c.output().unwrap();
    let log = std::fs::read_to_string(run.join("logs/learner.log")).unwrap_or_default();
    assert!(out.status.success(), "{}\n{log}", String::from_utf8_lossy(&out.stdout));
    let rows = eval_rows(&run);
    assert_learns(&rows, LOCAL_STEPS as f64, "iqrl local");
    let status: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run.join("status.json")).unwrap()).unwrap();
    // Every transition the actor sent was stored: none fell between a reset of one env
    // and the other's episode going on.
    assert_eq!(status["state"]["dropped_transitions"], 0, "{status}");
    assert!(status["state"]["episodes"].as_u64().unwrap() > 40, "{status}");
}
