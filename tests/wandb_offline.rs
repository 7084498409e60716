//! `--wandb`: the real `iqrl train` binary, real dm_control, and the real `wandb` package
//! in offline mode, read back with wandb's own record schema
//! (`tests/wandb_support/read_offline.py`).
//!
//! - A tiny run with `--wandb`: its offline W&B run holds the run's `config.toml` as the
//!   config, every row of `eval.csv` and `train.csv` once with every column under the
//!   TensorBoard tag of [`tag_for`] at its `env_step`; a video made afterwards by `iqrl
//!   eval --video` and the sidecar's `--once` pass continue the same W&B run with the
//!   video and no row again.
//! - A run killed with SIGKILL after a checkpoint and an evaluation past it, then
//!   resumed with `--resume --wandb`: both parts are one W&B run (same id), offline by
//!   default (no WANDB_MODE, no credentials), and together they hold each row of the
//!   final CSV files exactly once, although the resumed run cut its files back to the
//!   checkpoint and wrote the rows after it again.
//! - `iqrl local --wandb`: the learner starts the sidecar, and the W&B run holds the
//!   learner's rows (its evaluation rows can come after training rows of later env steps).
//! - Without a usable Python or without the `wandb` package, `--wandb` is refused before
//!   the run directory is made, with an error that says what to install.
//!
//! Every W&B directory (config, cache, data, netrc) lives in the test's temporary
//! directory, so nothing is read from or written to the user's.

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use iqrl_learner::metrics::{tag_for, LogKind};
use serde_json::Value;

mod run_support;
use run_support::*;

const SETS: &[&str] = &[
    "td3.n_step=3",
    "train.random_episodes=1",
    "train.eval_every_episodes=1",
    "train.eval_episodes=2",
    "train.checkpoint_every_episodes=2",
    "explore.decay_episodes=4",
    "system.log_every_updates=100",
    "system.device=cpu",
    "system.torch_threads=1",
];

const PYTHON: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/.venv/bin/python");
const READER: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/wandb_support/read_offline.py");
const SIDECAR: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/python/iqrl_wandb.py");

/// W&B's own directories and credentials kept inside `home`; no mode, project or
/// directory from the caller's environment.
fn isolate(cmd: &mut Command, home: &Path) {
    for v in [
        "WANDB_MODE",
        "WANDB_DIR",
        "WANDB_API_KEY",
        "WANDB_IDENTITY_TOKEN_FILE",
        "WANDB_BASE_URL",
        "WANDB_PROJECT",
        "WANDB_ENTITY",
        "IQRL_WANDB_PYTHON",
    ] {
        cmd.env_remove(v);
    }
    cmd.env("WANDB_CONFIG_DIR", home.join("config"))
        .env("WANDB_CACHE_DIR", home.join("cache"))
        .env("WANDB_DATA_DIR", home.join("data"))
        .env("WANDB_ARTIFACT_DIR", home.join("artifacts"))
        .env("NETRC", home.join("netrc"));
}

fn train_cmd(dir: &Path, env_steps: u64, home: &Path) -> Command {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_iqrl"));
    cmd.args(["train", "--task", "cartpole-balance", "--seed", "3", "--wandb", "--env-steps"])
        .arg(env_steps.to_string())
        .arg("--run-dir")
        .arg(dir);
    set_all(&mut cmd, TINY_AGENT, SETS);
    isolate(&mut cmd, home);
    cmd
}

/// The offline W&B runs under `dir`, in order of their start.
fn offline_runs(dir: &Path) -> Vec<Value> {
    let out = Command::new(PYTHON).arg(READER).arg(dir).output().expect("the reader runs");
    assert!(out.status.success(), "reader: {}", String::from_utf8_lossy(&out.stderr));
    serde_json::from_slice::<Value>(&out.stdout).unwrap().as_array().unwrap().clone()
}

/// (header, rows) of a CSV file, each cell kept as text.
fn csv(path: &Path) -> (Vec<String>, Vec<Vec<String>>) {
    let text = std::fs::read_to_string(path).unwrap();
    let mut lines = text.lines();
    let header = lines.next().unwrap().split(',').map(str::to_string).collect();
    (header, lines.map(|l| l.split(',').map(str::to_string).collect()).collect())
}

/// The value W&B should hold for a CSV cell (NaN and infinities as the reader writes
/// them).
fn expected(cell: &str) -> Value {
    let v: f64 = cell.parse().unwrap();
    if v.is_finite() {
        serde_json::json!(v)
    } else {
        Value::String(cell.to_string())
    }
}

/// Equal JSON, numbers compared as numbers to within a few units in the last place:
/// serde_json's default float parser is not always correctly rounded (off by one unit
/// now and then), while the values themselves travel exactly.
fn same(a: &Value, b: &Value) -> bool {
    match (a, b) {
        (Value::Number(_), Value::Number(_)) => {
            let (x, y) = (a.as_f64().unwrap(), b.as_f64().unwrap());
            x == y || (x - y).abs() <= 4.0 * f64::EPSILON * x.abs().max(y.abs())
        }
        (Value::Array(x), Value::Array(y)) => {
            x.len() == y.len() && x.iter().zip(y).all(|(a, b)| same(a, b))
        }
        (Value::Object(x), Value::Object(y)) => {
            x.len() == y.len() && x.iter().all(|(k, v)| y.get(k).is_some_and(|w| same(v, w)))
        }
        _ => a == b,
    }
}

/// The history rows of `runs` (all parts, in order) that hold `kind`'s rows.
fn rows_of<'a>(runs: &'a [Value], marker: &str) -> Vec<&'a Value> {
    runs.iter()
        .flat_map(|r| r["history"].as_array().unwrap())
        .filter(|h| h.get(marker).is_some())
        .collect()
}

/// Every row of the CSV file is one history row, in order, with every column under its
/// tag and `env_step`.
fn assert_logged_once(runs: &[Value], csv_path: &Path, kind: LogKind) {
    let (header, rows) = csv(csv_path);
    let marker = tag_for(kind, &header[1]);
    let logged = rows_of(runs, &marker);
    assert_eq!(logged.len(), rows.len(), "{}: rows vs logged rows ({marker})", csv_path.display());
    assert!(!rows.is_empty(), "{} has rows", csv_path.display());
    for (row, h) in rows.iter().zip(&logged) {
        assert_eq!(h["env_step"].as_u64(), Some(row[0].parse().unwrap()), "{h}");
        for (col, cell) in header.iter().zip(row).skip(1) {
            let tag = tag_for(kind, col);
            assert!(same(&h[&tag], &expected(cell)), "{tag}: {} vs {cell} in {h}", h[&tag]);
        }
    }
}

/// `_step` rises by one over every history row of all parts.
fn assert_steps_unique(runs: &[Value]) {
    let steps: Vec<u64> = runs
        .iter()
        .flat_map(|r| r["history"].as_array().unwrap())
        .map(|h| h["_step"].as_u64().unwrap())
        .collect();
    assert_eq!(steps, (0..steps.len() as u64).collect::<Vec<_>>());
}

fn wandb_state(run_dir: &Path) -> Value {
    serde_json::from_str(&std::fs::read_to_string(run_dir.join("wandb.json")).unwrap()).unwrap()
}

#[test]
fn a_run_its_config_and_its_video_land_in_one_offline_wandb_run() {
    let tmp = tempfile::tempdir().unwrap();
    let (dir, wandb_dir, home) = (tmp.path().join("a"), tmp.path().join("w"), tmp.path());
    let mut cmd = train_cmd(&dir, 3000, home);
    cmd.env("WANDB_MODE", "offline").env("WANDB_DIR", &wandb_dir);
    let out = run_ok(&mut cmd);
    let id = wandb_state(&dir)["id"].as_str().unwrap().to_string();
    assert!(out.contains(&format!("W&B mode=offline id={id}")), "{out}");

    let runs = offline_runs(&wandb_dir);
    assert_eq!(runs.len(), 1, "{runs:?}");
    assert_eq!(runs[0]["id"], id.as_str());
    assert_eq!(runs[0]["exit_code"], 0);
    let cfg: toml::Table =
        toml::from_str(&std::fs::read_to_string(dir.join("config.toml")).unwrap()).unwrap();
    let cfg = serde_json::to_value(cfg).unwrap();
    assert!(
        same(&runs[0]["config"], &cfg),
        "the W&B config {} is config.toml {cfg}",
        runs[0]["config"]
    );
    assert_eq!(runs[0]["config"]["train"]["task"], "cartpole-balance");
    assert_eq!(runs[0]["config"]["encoder"]["latent_dim"], 16);
    assert_logged_once(&runs, &dir.join("eval.csv"), LogKind::Eval);
    assert_logged_once(&runs, &dir.join("train.csv"), LogKind::Train);
    assert_steps_unique(&runs);

    // A video of the finished run, then one pass of the sidecar by hand.
    let video = dir.join("videos").join("final.mp4");
    std::fs::create_dir_all(video.parent().unwrap()).unwrap();
    let mut eval = Command::new(env!("CARGO_BIN_EXE_iqrl"));
    eval.arg("eval").arg(&dir).args(["--episodes", "1", "--video-size", "64x48", "--video"]);
    run_ok(eval.arg(&video));
    let mut once = Command::new(PYTHON);
    once.arg(SIDECAR).arg(&dir).arg("--once");
    isolate(&mut once, home);
    run_ok(once.env("WANDB_MODE", "offline").env("WANDB_DIR", &wandb_dir));
    let runs = offline_runs(&wandb_dir);
    assert_eq!(runs.len(), 2, "{runs:?}");
    assert_eq!(runs[1]["id"], id.as_str(), "--once continues the run's W&B run");
    let history = runs[1]["history"].as_array().unwrap();
    assert_eq!(history.len(), 1, "only the video is new: {history:?}");
    let v = &history[0]["video/final"];
    assert_eq!(v["_type"], "video-file", "{v}");
    let stored =
        Path::new(runs[1]["dir"].as_str().unwrap()).join("files").join(v["path"].as_str().unwrap());
    assert_eq!(std::fs::read(stored).unwrap(), std::fs::read(&video).unwrap());
    assert_logged_once(&runs, &dir.join("eval.csv"), LogKind::Eval);
    assert_steps_unique(&runs);
}

#[test]
fn a_killed_and_resumed_run_continues_its_wandb_run_without_repeating_a_row() {
    let tmp = tempfile::tempdir().unwrap();
    let (dir, home) = (tmp.path().join("b"), tmp.path());
    let mut child = train_cmd(&dir, 6000, home)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .expect("iqrl starts");
    let checkpoint = kill_past_a_checkpoint(&mut child, &dir);
    child.wait().unwrap();
    // The sidecar outlives the killed run for its last pass: wait for its W&B run to end.
    let wandb_dir: PathBuf = dir.join("wandb");
    let deadline = Instant::now() + Duration::from_secs(120);
    while offline_runs(&wandb_dir).first().is_none_or(|r| r["exit_code"].is_null()) {
        assert!(Instant::now() < deadline, "the sidecar of the killed run did not finish");
        std::thread::sleep(Duration::from_millis(500));
    }
    let first = offline_runs(&wandb_dir);
    assert_eq!(first[0]["exit_code"], 1, "the killed run is recorded as failed");
    let logged_past: Vec<&Value> = rows_of(&first, "eval/return")
        .into_iter()
        .filter(|h| h["env_step"].as_u64().unwrap() > checkpoint)
        .collect();
    assert!(!logged_past.is_empty(), "the killed run's W&B run has a row past the checkpoint");

    let mut resume = Command::new(env!("CARGO_BIN_EXE_iqrl"));
    resume.arg("train").arg("--resume").arg(&dir).arg("--wandb");
    isolate(&mut resume, home);
    let out = run_ok(&mut resume);
    let id = wandb_state(&dir)["id"].as_str().unwrap().to_string();
    assert!(out.contains(&format!("W&B mode=offline id={id}")), "offline by default: {out}");

    let runs = offline_runs(&wandb_dir);
    assert_eq!(runs.len(), 2, "{runs:?}");
    for r in &runs {
        assert_eq!(r["id"], id.as_str(), "one W&B run");
    }
    assert_eq!(runs[1]["exit_code"], 0);
    assert!(!rows_of(&runs[1..], "eval/return").is_empty(), "the resumed part logged rows");
    assert_logged_once(&runs, &dir.join("eval.csv"), LogKind::Eval);
    assert_logged_once(&runs, &dir.join("train.csv"), LogKind::Train);
    assert_steps_unique(&runs);
}

#[test]
fn iqrl_local_logs_through_its_learner() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("local");
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_iqrl"));
    cmd.args(["local", "--actors", "1", "--env-steps", "3000", "--wandb", "--run-dir"]).arg(&dir);
    for s in ["train.eval_every_episodes=2", "train.checkpoint_every_episodes=1"] {
        cmd.args(["--set", s]);
    }
    for s in TINY_AGENT
        .iter()
        .chain(SETS)
        .filter(|s| !s.starts_with("train.checkpoint") && !s.starts_with("train.eval_every"))
    {
        cmd.args(["--set", s]);
    }
    isolate(&mut cmd, tmp.path());
    run_ok(cmd.env("WANDB_MODE", "offline"));
    let runs = offline_runs(&dir.join("wandb"));
    assert_eq!(runs.len(), 1, "{runs:?}");
    assert_eq!(runs[0]["id"], wandb_state(&dir)["id"]);
    assert_eq!(runs[0]["exit_code"], 0);
    assert_eq!(runs[0]["config"]["train"]["env_steps"], 3000);
    assert_logged_once(&runs, &dir.join("eval.csv"), LogKind::Eval);
    assert_logged_once(&runs, &dir.join("train.csv"), LogKind::Train);
    assert_steps_unique(&runs);
}

/// `iqrl train --seeds --wandb`: each seed is a W&B run of its own, named after its
/// group and grouped by it, holding that seed's rows.
#[test]
fn each_seed_of_a_group_is_its_own_wandb_run_in_the_group() {
    let tmp = tempfile::tempdir().unwrap();
    let group = tmp.path().join("grp");
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_iqrl"));
    cmd.args(["train", "--task", "cartpole-balance", "--seeds", "1,2", "--wandb"])
        .args(["--env-steps", "2000", "--run-dir"])
        .arg(&group);
    set_all(&mut cmd, TINY_AGENT, SETS);
    isolate(&mut cmd, tmp.path());
    run_ok(cmd.env("WANDB_MODE", "offline"));
    for seed in [1, 2] {
        let dir = group.join(format!("s{seed}"));
        let runs = offline_runs(&dir.join("wandb"));
        assert_eq!(runs.len(), 1, "seed {seed}: {runs:?}");
        assert_eq!(runs[0]["id"], wandb_state(&dir)["id"]);
        assert_eq!(runs[0]["name"], format!("grp/s{seed}"));
        assert_eq!(runs[0]["group"], "grp");
        assert_eq!(runs[0]["config"]["train"]["seed"], seed);
        assert_eq!(runs[0]["exit_code"], 0);
        assert_logged_once(&runs, &dir.join("eval.csv"), LogKind::Eval);
        assert_logged_once(&runs, &dir.join("train.csv"), LogKind::Train);
    }
}

#[test]
fn without_python_or_the_wandb_package_wandb_is_refused_with_what_to_install() {
    let tmp = tempfile::tempdir().unwrap();
    let bare = tmp.path().join("bare");
    let made = Command::new(PYTHON).args(["-m", "venv", "--without-pip"]).arg(&bare).status();
    assert!(made.unwrap().success(), "a venv without wandb");
    for (python, want) in [
        (bare.join("bin/python"), "has no `wandb` package"),
        (tmp.path().join("no-such-python"), "cannot start the W&B sidecar"),
    ] {
        let dir = tmp.path().join(format!("run-{}", python.file_name().unwrap().to_string_lossy()));
        let mut cmd = train_cmd(&dir, 1000, tmp.path());
        let out = cmd.env("IQRL_WANDB_PYTHON", &python).output().unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success(), "refused");
        assert!(err.contains(want), "{err}");
        assert!(err.contains("IQRL_WANDB_PYTHON=/path/to/python"), "{err}");
        assert!(!dir.exists(), "refused before the run directory is made");
    }
}

/// `iqrl sweep --wandb`: every run of the sweep is a W&B run of its own, its grid point in
/// its config; the sweep keeps the choice (`sweep.toml`), so its cluster elements and
/// later invocations log too.
#[test]
fn a_sweep_logs_each_of_its_runs_to_its_own_wandb_run() {
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path().join("sweep");
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_iqrl"));
    cmd.args(["sweep", "--wandb", "--parallel", "2", "--dir"]).arg(&root);
    cmd.args(["--task", "cartpole-balance", "--seeds", "1", "--grid", "td3.n_step=1,3"]);
    cmd.args(["--env-steps", "2000"]);
    for s in TINY_AGENT.iter().chain(SETS).filter(|s| !s.starts_with("td3.n_step")) {
        cmd.args(["--set", s]);
    }
    isolate(&mut cmd, tmp.path());
    let out = run_ok(cmd.env("WANDB_MODE", "offline"));
    assert!(out.contains("2/2 runs complete"), "{out}");
    let mut ids = Vec::new();
    for n in [1, 3] {
        let run = root.join(format!("runs/cartpole-balance/td3.n_step={n}/s1"));
        let runs = offline_runs(&run.join("wandb"));
        assert_eq!(runs.len(), 1, "{runs:?}");
        assert_eq!(runs[0]["id"], wandb_state(&run)["id"]);
        assert_eq!(runs[0]["config"]["td3"]["n_step"], n);
        assert_logged_once(&runs, &run.join("eval.csv"), LogKind::Eval);
        ids.push(runs[0]["id"].clone());
    }
    assert_ne!(ids[0], ids[1], "each run is a W&B run of its own");
    let spec = std::fs::read_to_string(root.join("sweep.toml")).unwrap();
    assert!(spec.contains("wandb = true"), "{spec}");
}
