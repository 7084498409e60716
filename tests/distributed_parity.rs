//! Parity with the synchronous trainer: `iqrl local` with one actor and the rate
//! limiter (UTD 1, updates counted like the synchronous trainer's) learns
//! cartpole-balance within a small env-step budget, the same kind of outcome the
//! synchronous learning test asserts: deterministic eval returns clearly above the
//! untrained policy's, measured by the same run. Small networks (the bare `iqrl local`
//! settings); `iqrl local` stops its children.
//!
//! A regression test of one seed (the default, 1): processes and the rate limiter
//! interleave differently from run to run, so it is not even one fixed trajectory; a
//! failure says this seed's run no longer learns in the budget, not that the method
//! stopped learning on average.

use std::process::Command;

#[test]
fn seed_1_local_run_with_one_actor_learns_cartpole_balance() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    // A bare `iqrl local` (cartpole-balance with its quick settings, src/cmd/local.rs),
    // evaluated a little more often, on the CPU.
    let sets = ["train.eval_every_episodes=4", "system.device=\"cpu\""];
    let mut c = Command::new(env!("CARGO_BIN_EXE_iqrl"));
    c.args(["local", "--actors", "1", "--env-steps", "40000"]);
    c.arg("--run-dir").arg(&run).args(["--progress-every", "30"]);
    for s in sets {
        c.args(["--set", s]);
    }
    let out = c.output().unwrap();
    let log = std::fs::read_to_string(run.join("logs/learner.log")).unwrap_or_default();
    assert!(out.status.success(), "{}\n{log}", String::from_utf8_lossy(&out.stdout));
    let csv = std::fs::read_to_string(run.join("eval.csv")).unwrap();
    let rows: Vec<Vec<f64>> =
        csv.lines().skip(1).map(|l| l.split(',').map(|x| x.parse().unwrap()).collect()).collect();
    assert!(rows.len() >= 3, "{csv}");
    let last = rows.last().unwrap()[2];
    // The final row is the final weights at the end of the budget.
    assert!(rows.last().unwrap()[0] >= 40000.0, "{csv}");
    // Before learning has had an effect (the first 8000 env steps) the policy drops the
    // pole early: about 300 of 1000 in our runs (a random init scores 270-400). Later it
    // balances for clearly longer. The settings are those of the synchronous learning
    // test (n-step 3, decay over 10 episodes): with n-step 1 and decay 8, one of three
    // runs did not learn within the budget (best 405).
    let early: Vec<f64> = rows.iter().filter(|r| r[0] < 8000.0).map(|r| r[2]).collect();
    let early = early.iter().sum::<f64>() / early.len() as f64;
    let best_late = rows.iter().filter(|r| r[0] >= 20000.0).map(|r| r[2]).fold(0.0, f64::max);
    assert!(best_late >= 500.0 && best_late >= early + 150.0, "no clear learning: {csv}");
    assert!(last >= early + 100.0, "the final policy is not clearly better: {csv}");
    // Every child stopped: nothing listens on the learner's address any more.
    let addr = std::fs::read_to_string(run.join("learner.addr")).unwrap();
    assert!(std::net::TcpStream::connect(addr.trim()).is_err(), "the learner still listens");
}
