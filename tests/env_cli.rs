//! `iqrl tasks` and `iqrl bench env` as a user runs them, and the set-up errors of the
//! embedded Python (each needs its own process: one interpreter per process); a
//! Gymnasium and a custom (`py:`) task through `iqrl train` and `iqrl eval --video`.
//!
//! `iqrl tasks` reads the static tables of dm_control's and Gymnasium's specs (no
//! Python); the oracle here is dm_control itself, run by the venv's Python.

use std::path::PathBuf;
use std::process::{Command, Output};

fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn iqrl(args: &[&str], envs: &[(&str, &str)]) -> Output {
    let mut c = Command::new(env!("CARGO_BIN_EXE_iqrl"));
    c.args(args).env_remove("IQRL_PYTHON_ENV");
    for (k, v) in envs {
        c.env(k, v);
    }
    c.output().expect("run iqrl")
}

#[test]
fn tasks_json_lists_every_dm_control_task_with_its_specs() {
    let out = iqrl(&["tasks", "--json"], &[]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let all: Vec<serde_json::Value> = serde_json::from_slice(&out.stdout).unwrap();
    let (rows, gym): (Vec<_>, Vec<_>) = all.into_iter().partition(|r| r["suite"] == "dm_control");
    assert_eq!(gym.len(), iqrl_common::gym_table::GYM_TASKS.len());
    let hopper = gym.iter().find(|r| r["name"] == "gym:Hopper-v5").unwrap();
    assert_eq!(
        (&hopper["obs_dim"], &hopper["action_dim"], &hopper["suite"]),
        (&11.into(), &3.into(), &"gym".into())
    );
    // The oracle: dm_control's own specs, read by the venv's Python directly.
    let code = r#"
import json
import numpy as np
from dm_control import suite
print(json.dumps({"%s-%s" % dt: [sum(int(np.prod(v.shape)) for v in e.observation_spec().values()),
                               int(e.action_spec().shape[0])]
                  for dt in suite.ALL_TASKS for e in [suite.load(*dt)]}))
"#;
    let py = Command::new(repo().join(".venv/bin/python"))
        .args(["-c", code])
        .env("MUJOCO_GL", "disabled")
        .output()
        .unwrap();
    assert!(py.status.success(), "{}", String::from_utf8_lossy(&py.stderr));
    let oracle: serde_json::Map<String, serde_json::Value> =
        serde_json::from_slice(&py.stdout).unwrap();
    assert_eq!(rows.len(), oracle.len());
    for r in &rows {
        let key = format!("{}-{}", r["domain"].as_str().unwrap(), r["task"].as_str().unwrap());
        let o = &oracle[&key];
        assert_eq!((&r["obs_dim"], &r["action_dim"]), (&o[0], &o[1]), "{key}");
        let t = iqrl_common::tasks::find(r["name"].as_str().unwrap()).unwrap();
        assert_eq!(r["tier"].as_str().unwrap(), t.tier.as_str());
    }
    let text = iqrl(&["tasks", "--paper"], &[]);
    assert!(text.status.success());
    assert_eq!(
        String::from_utf8_lossy(&text.stdout).lines().count(),
        21,
        "header + 20 paper tasks"
    );
}

/// `iqrl bench env` for one step: the cheapest command that starts dm_control.
const ONE_ENV_STEP: &[&str] = &["bench", "env", "--steps", "1", "--rounds", "1"];

#[test]
fn a_missing_python_environment_names_the_setup_command() {
    let dir = tempfile::tempdir().unwrap();
    let out = iqrl(ONE_ENV_STEP, &[("IQRL_PYTHON_ENV", dir.path().to_str().unwrap())]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("scripts/setup") && err.contains(dir.path().to_str().unwrap()), "{err}");

    // A real venv without dm_control: the Python message and the fix.
    let venv = dir.path().join("venv");
    let made = Command::new(repo().join(".venv/bin/python"))
        .args(["-m", "venv", "--without-pip"])
        .arg(&venv)
        .status()
        .unwrap();
    assert!(made.success());
    let out = iqrl(ONE_ENV_STEP, &[("IQRL_PYTHON_ENV", venv.to_str().unwrap())]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("scripts/setup") && err.contains("dm_control"), "{err}");
}

/// The test environments' factory `f` as a file-path task.
fn tiny(f: &str) -> String {
    format!("py:{}:{f}", repo().join("tests/envs/tiny_env.py").display())
}

#[test]
fn probe_prints_a_custom_envs_config_section() {
    let out = iqrl(&["tasks", "--probe", &tiny("make_slider")], &[]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        text.contains("obs 3 action 1") && text.contains("position [2], velocity [1]"),
        "{text}"
    );
    let section = &text[text.find("[custom_env]").expect("the section")..];
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("c.toml");
    std::fs::write(&file, section).unwrap();
    // The printed section is a config the learner reads as it is.
    let cfg = iqrl_common::Config::resolve(Some(&tiny("make_slider")), Some(&file), &[]).unwrap();
    assert_eq!((cfg.custom_env.obs_dim, cfg.custom_env.episode_env_steps), (3, 40));
    assert_eq!(iqrl_common::TaskSpec::of_config(&cfg).unwrap().action_high, vec![2.0]);
    let out = iqrl(&["tasks", "--probe", &tiny("make_discrete")], &[]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("discrete actions"));
}

#[test]
fn gym_and_custom_tasks_train_evaluate_and_render() {
    let dir = tempfile::tempdir().unwrap();
    let tiny_sets = [
        "encoder.latent_dim=8",
        "encoder.mlp_dims=[16]",
        "encoder.dynamics_mlp_dims=[16]",
        "td3.mlp_dims=[16,16]",
        "td3.batch_size=16",
        "train.random_episodes=2",
        "train.eval_every_episodes=4",
        "train.eval_episodes=2",
        "train.checkpoint_every_episodes=0",
        "system.device=cpu",
        "system.torch_threads=1",
    ];
    for (task, steps) in [(tiny("make_slider"), "300"), ("gym:InvertedPendulum-v5".into(), "200")] {
        let run = dir.path().join(iqrl_common::rundir::dir_name(&task));
        let mut args = vec!["train", "--task", &task, "--env-steps", steps, "--run-dir"];
        let run_s = run.to_str().unwrap().to_string();
        args.push(&run_s);
        for s in &tiny_sets {
            args.extend(["--set", s]);
        }
        let out = iqrl(&args, &[]);
        assert!(out.status.success(), "{task}: {}", String::from_utf8_lossy(&out.stderr));
        let cfg = std::fs::read_to_string(run.join("config.toml")).unwrap();
        if task.starts_with("py:") {
            // The probed sizes are part of the run, for the learner and `iqrl eval`.
            assert!(cfg.contains("obs_dim = 3") && cfg.contains("episode_env_steps = 40"), "{cfg}");
        }
        let gif = dir.path().join("episode.gif");
        let out = iqrl(&["eval", &run_s, "--episodes", "2", "--video", gif.to_str().unwrap()], &[]);
        let stdout = String::from_utf8_lossy(&out.stdout);
        assert!(out.status.success(), "{task}: {}", String::from_utf8_lossy(&out.stderr));
        assert!(stdout.contains("over 2 episodes") && stdout.contains("wrote"), "{stdout}");
        let bytes = std::fs::read(&gif).unwrap();
        assert!(
            bytes.starts_with(b"GIF89a") && bytes.len() > 1000,
            "{task}: {} bytes",
            bytes.len()
        );
    }
}

#[test]
fn bench_env_on_gym_and_custom_tasks_steps_the_same_episodes_as_plain_python() {
    for task in ["gym:Hopper-v5".to_string(), tiny("make_slider")] {
        let args = ["bench", "env", "--task", &task, "--envs", "2", "--steps", "200"];
        let out =
            iqrl(&[&args[..], &["--rounds", "1", "--action-repeat", "1", "--json"]].concat(), &[]);
        assert!(out.status.success(), "{task}: {}", String::from_utf8_lossy(&out.stderr));
        let j: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
        // 200 steps of the action pattern span several episodes that end apart.
        assert_eq!(j["checksums_agree"], true, "{j}");
        assert_eq!(j["checksum_actor"], j["checksum_plain"], "{j}");
    }
}

#[test]
fn bench_env_loops_step_the_same_episodes() {
    let out = iqrl(
        &[
            "bench",
            "env",
            "--task",
            "walker-walk",
            "--envs",
            "2",
            "--steps",
            "30",
            "--rounds",
            "1",
            "--json",
        ],
        &[],
    );
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let j: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(j["checksums_agree"], true, "{j}");
    assert_eq!(j["checksum_actor"], j["checksum_plain"], "{j}");
    assert!(j["actor_agent_steps_per_s"].as_f64().unwrap() > 0.0);
}
