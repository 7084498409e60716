//! `iqrl train --resume`: the real binary as child processes, real dm_control, real
//! files, a real SIGKILL.
//!
//! Run A trains cartpole-balance (seed 3, tiny networks, 8 episodes = 8000 env steps)
//! uninterrupted. Run B, the same command, is killed with SIGKILL once it has written a
//! checkpoint and an evaluation row after it (so that the resumed run must drop that
//! row), temporaries of a killed checkpoint writer are planted beside its checkpoints,
//! and B is resumed. B's `eval.csv` must then equal A's exactly, byte for byte: on CPU
//! with one libtorch thread every number is a deterministic function of what the
//! checkpoint restores (networks, optimisers, both generators, replay, counters, the
//! environments' generators), so any difference means something was not restored.
//! `train.csv` must equal A's too, but for `wall_s`. Retention keeps two checkpoints,
//! the replay only in the newest, and the planted temporaries are gone. Run C is sent
//! SIGINT instead: it checkpoints at that episode's end, exits cleanly, and resumed it
//! writes A's `eval.csv` too.

use std::path::Path;
use std::process::{Command, Stdio};

mod run_support;
use run_support::*;

const ENV_STEPS: u64 = 8000;

const SETS: &[&str] = &[
    "td3.n_step=3",
    "train.random_episodes=1",
    "train.eval_every_episodes=1",
    "train.eval_episodes=2",
    "train.checkpoint_every_episodes=2",
    "train.keep_checkpoints=2",
    "explore.decay_episodes=4",
    "system.log_every_updates=25",
    "system.device=cpu",
    "system.torch_threads=1",
];

fn train_cmd(dir: &Path) -> Command {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_iqrl"));
    cmd.args(["train", "--task", "cartpole-balance", "--seed", "3", "--env-steps"])
        .arg(ENV_STEPS.to_string())
        .arg("--run-dir")
        .arg(dir);
    set_all(&mut cmd, TINY_AGENT, SETS);
    cmd
}

fn resume_cmd(dir: &Path, sets: &[&str]) -> Command {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_iqrl"));
    cmd.arg("train").arg("--resume").arg(dir);
    for s in sets {
        cmd.args(["--set", s]);
    }
    cmd
}

fn run_err(mut cmd: Command) -> String {
    let out = cmd.output().expect("iqrl runs");
    assert!(!out.status.success(), "expected a refusal: {}", String::from_utf8_lossy(&out.stdout));
    String::from_utf8_lossy(&out.stderr).into_owned()
}

/// `train.csv` without its `wall_s` column.
fn without_wall_time(csv: &Path) -> Vec<String> {
    let text = std::fs::read_to_string(csv).unwrap();
    let header: Vec<&str> = text.lines().next().unwrap().split(',').collect();
    let wall = header.iter().position(|c| *c == "wall_s").expect("train.csv has wall_s");
    text.lines()
        .map(|l| {
            let mut cells: Vec<&str> = l.split(',').collect();
            cells.remove(wall);
            cells.join(",")
        })
        .collect()
}

#[test]
fn killed_or_stopped_and_resumed_runs_write_the_same_eval_csv_as_an_uninterrupted_one() {
    let tmp = tempfile::tempdir().unwrap();
    let (a, b) = (tmp.path().join("a"), tmp.path().join("b"));
    run_ok(&mut train_cmd(&a));

    // B: killed after a checkpoint with an evaluation row written past it.
    let mut child =
        train_cmd(&b).stdout(Stdio::null()).stderr(Stdio::null()).spawn().expect("iqrl starts");
    let ckpts = b.join("checkpoints");
    let killed_at = kill_past_a_checkpoint(&mut child, &b);
    assert!(!child.wait().unwrap().success(), "B was killed, not finished");
    let step = latest_checkpoint_step(&ckpts).unwrap();
    assert!(step < ENV_STEPS, "killed before the end (checkpoint at {killed_at}, latest {step})");
    let past = row_steps(&b.join("eval.csv")).into_iter().filter(|&s| s > step).count();
    eprintln!("killed with the latest checkpoint at env_step {step}, {past} eval rows after it");

    // What a writer killed mid-checkpoint leaves.
    std::fs::create_dir_all(ckpts.join(".tmp-ckpt-0000000123-999999")).unwrap();
    std::fs::write(ckpts.join(".tmp-ckpt-0000000123-999999/state.json"), "{}").unwrap();
    std::fs::write(ckpts.join(".latest.tmp"), "ckpt-0000000123").unwrap();

    // Only the budget, checkpointing and logging may change on --resume.
    let err = run_err(resume_cmd(&b, &["td3.lr=0.1"]));
    assert!(err.contains("`td3.lr` cannot change on --resume"), "{err}");

    let out = run_ok(&mut resume_cmd(&b, &[]));
    assert!(out.contains(&format!("RESUMED at env_step {step}")), "{out}");

    let (ea, eb) = (std::fs::read_to_string(a.join("eval.csv")).unwrap(), b.join("eval.csv"));
    // A header, one row per episode, and the final evaluation after the last updates.
    assert_eq!(ea.lines().count() as u64, 2 + ENV_STEPS / 1000, "{ea}");
    assert_eq!(ea, std::fs::read_to_string(eb).unwrap(), "eval.csv of A vs the resumed B");
    assert_eq!(without_wall_time(&a.join("train.csv")), without_wall_time(&b.join("train.csv")));

    // Retention: two checkpoints, the replay in the newest only; the temporaries gone.
    let mut names: Vec<String> = std::fs::read_dir(&ckpts)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    names.sort();
    let dirs: Vec<&String> = names.iter().filter(|n| n.starts_with("ckpt-")).collect();
    assert_eq!(names.len(), 3, "two checkpoints and latest: {names:?}");
    let latest = std::fs::read_to_string(ckpts.join("latest")).unwrap();
    assert_eq!(dirs[1], latest.trim(), "{names:?}");
    assert!(ckpts.join(dirs[1]).join("replay.bin").is_file());
    assert!(!ckpts.join(dirs[0]).join("replay.bin").exists());
    assert!(ckpts.join(dirs[0]).join("networks.safetensors").is_file());

    // A finished run has nothing left to do unless its budget grows.
    let err = run_err(resume_cmd(&b, &[]));
    assert!(err.contains("is complete"), "{err}");

    // C: stopped by SIGINT once an evaluation row is past its latest checkpoint; it
    // checkpoints at that episode's end, exits cleanly, and resumes to A's rows.
    let c = tmp.path().join("c");
    let mut child = train_cmd(&c).stdout(Stdio::piped()).stderr(Stdio::null()).spawn().unwrap();
    let signalled_past = signal_past_a_checkpoint(&mut child, &c, libc::SIGINT);
    let out = child.wait_with_output().unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "a stopped run exits cleanly: {:?}\n{stdout}", out.status);
    let step = latest_checkpoint_step(&c.join("checkpoints")).unwrap();
    assert!(step > signalled_past && step < ENV_STEPS, "{signalled_past} < {step}\n{stdout}");
    assert!(
        stdout.contains(&format!("stopped at env_step {step}, checkpoint written")),
        "{stdout}"
    );
    let rows = row_steps(&c.join("eval.csv"));
    assert_eq!(rows.last(), Some(&step), "no evaluation after the stop's checkpoint: {rows:?}");
    let out = run_ok(&mut resume_cmd(&c, &[]));
    assert!(out.contains(&format!("RESUMED at env_step {step}")), "{out}");
    assert_eq!(ea, std::fs::read_to_string(c.join("eval.csv")).unwrap(), "A vs the stopped C");
}
