//! `iqrl train --seeds`: the real binary as child processes, real dm_control, real files.
//!
//! A group of seeds 3 and 4 (tiny networks, cartpole-balance, 4 episodes) writes one
//! ordinary run directory per seed. Before any update a seed's evaluation rows are
//! exactly the rows of a single-seed run with that seed (the same weights, environments
//! and generators); its first logged updates (`train.csv`) equal the single-seed run's to
//! float tolerance; the two seeds are different agents. `iqrl train --resume GROUP_DIR`
//! continues every seed, SIGTERM stops the group with every seed checkpointed at one
//! episode end, and bad `--seeds` requests are refused by name.

use std::path::Path;
use std::process::Command;

mod run_support;
use run_support::*;

const SETS: &[&str] = &[
    "train.random_episodes=1",
    "train.eval_every_episodes=1",
    "train.eval_episodes=2",
    "train.checkpoint_every_episodes=2",
    "system.log_every_updates=25",
    "system.device=cpu",
    "system.torch_threads=1",
];

fn train(args: &[&str], dir: &Path, env_steps: u64) -> Command {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_iqrl"));
    cmd.args(["train", "--task", "cartpole-balance"])
        .args(args)
        .args(["--env-steps", &env_steps.to_string()])
        .arg("--run-dir")
        .arg(dir);
    set_all(&mut cmd, TINY_AGENT, SETS);
    cmd
}

fn lines(p: &Path) -> Vec<String> {
    std::fs::read_to_string(p).unwrap().lines().map(str::to_string).collect()
}

/// A CSV file without `wall_s`: the header (as `.0`) then each row's values (`.1`).
fn csv_rows(csv: &Path) -> Vec<(Vec<String>, Vec<f64>)> {
    let all = lines(csv);
    let header: Vec<String> = all[0].split(',').map(str::to_string).collect();
    let keep: Vec<usize> = (0..header.len()).filter(|&i| header[i] != "wall_s").collect();
    let names: Vec<String> = keep.iter().map(|&i| header[i].clone()).collect();
    let mut out = vec![(names.clone(), Vec::new())];
    for l in &all[1..] {
        let cells: Vec<&str> = l.split(',').collect();
        out.push((names.clone(), keep.iter().map(|&i| cells[i].parse().unwrap()).collect()));
    }
    out
}

fn refusal(mut cmd: Command) -> String {
    let out = cmd.output().expect("iqrl runs");
    assert!(!out.status.success(), "expected a refusal: {}", String::from_utf8_lossy(&out.stdout));
    String::from_utf8_lossy(&out.stderr).into_owned()
}

#[test]
fn each_seed_of_a_group_is_a_single_seed_run_directory_and_the_group_resumes() {
    let tmp = tempfile::tempdir().unwrap();
    let (group, single) = (tmp.path().join("group"), tmp.path().join("single"));
    let out = run_ok(&mut train(&["--seeds", "3,4"], &group, 4000));
    assert!(out.contains("seed 3: final eval") && out.contains("seed 4: final eval"), "{out}");
    run_ok(&mut train(&["--seed", "3"], &single, 2000));

    let (s3, s4) = (group.join("s3"), group.join("s4"));
    for (dir, seed) in [(&s3, 3), (&s4, 4)] {
        let cfg = std::fs::read_to_string(dir.join("config.toml")).unwrap();
        assert!(cfg.contains(&format!("seed = {seed}")), "{cfg}");
        assert!(dir.join("checkpoints/latest").is_file(), "{} has no checkpoint", dir.display());
        // A row per episode plus the final evaluation after the last updates.
        assert_eq!(row_steps(&dir.join("eval.csv")), vec![1000, 2000, 3000, 4000, 4000]);
    }
    // Before the first update, seed 3 of the group is exactly seed 3 alone (the row at
    // 1000 env steps precedes every update).
    let (g, one) = (lines(&s3.join("eval.csv")), lines(&single.join("eval.csv")));
    assert_eq!(g[..2], one[..2], "header and the start-of-training row of seed 3");
    // Its updates are seed 3's updates alone, to float tolerance (the same batches and
    // random numbers, summed in another order by the batched products): every logged
    // update of the 500 after the first episode. (The second episode is collected by
    // policies 1e-5 apart, so its replays differ and the two runs part from there, as any
    // two float orders do. The evaluation after those updates is not compared: 1000
    // closed-loop steps of two such policies end a few percent apart, e.g. returns of
    // 347.3 and 343.9, and its diagnostics are counts on a replay batch that holds the
    // second episode.)
    let close = |what: &str, names: &[String], a: &[f64], b: &[f64]| {
        for ((name, x), y) in names.iter().zip(a).zip(b) {
            let tol = 1e-3 * (1.0 + x.abs().max(y.abs()));
            assert!((x - y).abs() <= tol, "{what}: {name} group {x} alone {y}");
        }
    };
    let (g, one) = (csv_rows(&s3.join("train.csv")), csv_rows(&single.join("train.csv")));
    assert_eq!(g[0].0, one[0].0, "train.csv columns");
    assert_eq!(one.len(), 1 + 1000 / 25, "train rows of the single run");
    for (i, (a, b)) in g.iter().zip(&one).enumerate().skip(1).take(500 / 25) {
        close(&format!("train row {i}"), &g[0].0, &a.1, &b.1);
    }
    // After updates the seeds are different agents.
    assert_ne!(lines(&s3.join("eval.csv"))[4], lines(&s4.join("eval.csv"))[4]);

    // The group resumes as a whole; only budget, checkpoint and logging keys may change.
    let mut bad = Command::new(env!("CARGO_BIN_EXE_iqrl"));
    bad.args(["train", "--resume"]).arg(&group).args(["--set", "td3.lr=0.1"]);
    assert!(refusal(bad).contains("`td3.lr` cannot change on --resume"));
    let mut resume = Command::new(env!("CARGO_BIN_EXE_iqrl"));
    resume.args(["train", "--resume"]).arg(&group).args(["--env-steps", "6000"]);
    let out = run_ok(&mut resume);
    assert!(out.contains("RESUMED group") && out.contains("at env_step 4000"), "{out}");
    for dir in [&s3, &s4] {
        let steps = row_steps(&dir.join("eval.csv"));
        assert_eq!(steps[steps.len() - 3..], [5000, 6000, 6000], "{}", dir.display());
    }

    // SIGTERM stops the group at an episode end with every seed checkpointed there, and
    // the group resumes from it.
    let mut resume = Command::new(env!("CARGO_BIN_EXE_iqrl"));
    resume.args(["train", "--resume"]).arg(&group).args(["--env-steps", "9000"]);
    let mut child = resume.stdout(std::process::Stdio::piped()).spawn().unwrap();
    let past = signal_past_a_checkpoint(&mut child, &s3, libc::SIGTERM);
    let out = child.wait_with_output().unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "a stopped group exits cleanly: {:?}\n{stdout}", out.status);
    let at = latest_checkpoint_step(&s3.join("checkpoints")).unwrap();
    assert!(at > past && at < 9000, "stopped at {at}, signalled past {past}");
    assert_eq!(latest_checkpoint_step(&s4.join("checkpoints")), Some(at), "seed 4 checkpointed");
    assert!(stdout.contains(&format!("stopped at env_step {at}, checkpoint written")), "{stdout}");
    let mut resume = Command::new(env!("CARGO_BIN_EXE_iqrl"));
    resume.args(["train", "--resume"]).arg(&group);
    let out = run_ok(&mut resume);
    assert!(out.contains(&format!("at env_step {at}")), "{out}");
    for dir in [&s3, &s4] {
        let steps = row_steps(&dir.join("eval.csv"));
        assert_eq!(steps[steps.len() - 2..], [9000, 9000], "{}", dir.display());
    }
}

/// The paper's TD3 baseline (no representation learning) trains as a group too: a run
/// directory per seed, evaluated after its updates, the seeds different agents.
#[test]
fn a_plain_td3_group_trains_a_run_per_seed() {
    let tmp = tempfile::tempdir().unwrap();
    let group = tmp.path().join("td3");
    let mut cmd = train(&["--seeds", "1,2"], &group, 3000);
    cmd.args(["--set", "encoder.enabled=false"]);
    let out = run_ok(&mut cmd);
    assert!(out.contains("seed 1: final eval") && out.contains("seed 2: final eval"), "{out}");
    let (s1, s2) = (group.join("s1"), group.join("s2"));
    for dir in [&s1, &s2] {
        let cfg = std::fs::read_to_string(dir.join("config.toml")).unwrap();
        assert!(cfg.contains("enabled = false"), "{cfg}");
        assert_eq!(row_steps(&dir.join("eval.csv")), vec![1000, 2000, 3000, 3000]);
        assert!(lines(&dir.join("train.csv")).len() > 1, "{} logged no update", dir.display());
    }
    assert_ne!(lines(&s1.join("eval.csv"))[3], lines(&s2.join("eval.csv"))[3]);
}

#[test]
fn bad_seed_requests_are_refused_by_name() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("g");
    let err = refusal(train(&["--seeds", "1,1"], &dir, 2000));
    assert!(err.contains("seed 1 twice"), "{err}");
    let mut cmd = train(&["--seeds", "1,2"], &dir, 2000);
    cmd.args(["--set", "system.cuda_graphs=true"]);
    let err = refusal(cmd);
    assert!(err.contains("system.cuda_graphs = true"), "{err}");
    let err = refusal(train(&["--seeds", "1,2", "--seed", "3"], &dir, 2000));
    assert!(err.contains("--seed"), "{err}");
    assert!(!dir.join("s1").exists(), "a refused group leaves no run behind");
}
