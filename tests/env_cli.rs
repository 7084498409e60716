//! `iqrl tasks` and `iqrl bench env` as a user runs them, and the set-up errors of the
//! embedded Python (each needs its own process: one interpreter per process).
//!
//! `iqrl tasks` reads the static table of dm_control's specs (no Python); the oracle
//! here is dm_control itself, run by the venv's Python.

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
    let rows: Vec<serde_json::Value> = serde_json::from_slice(&out.stdout).unwrap();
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
