//! What the environment tests share: the venv's Python as the oracle, and a plain
//! Python loop run over the same seeds and actions as the actor's [`VecEnv`].
#![allow(dead_code)]

use std::path::PathBuf;
use std::process::Command;

/// The repository root.
pub fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).parent().unwrap().to_path_buf()
}

/// Runs `code` in the venv's Python with `args` (tests/envs on PYTHONPATH, for the
/// custom test environments); returns stdout. MUJOCO_GL=disabled: the oracle never
/// renders.
pub fn python(code: &str, args: &[&str]) -> String {
    let out = Command::new(iqrl_actor::env::venv_dir().join("bin/python"))
        .arg("-c")
        .arg(code)
        .args(args)
        .env("MUJOCO_GL", "disabled")
        .env("PYTHONPATH", repo().join("tests/envs"))
        .output()
        .expect("run .venv/bin/python (scripts/setup creates it)");
    assert!(out.status.success(), "python failed: {}", String::from_utf8_lossy(&out.stderr));
    String::from_utf8(out.stdout).unwrap()
}

/// Runs a plain-Python loop `code` with the arguments `env` (which environment, as the
/// loop reads them), then `seeds repeat steps ACTIONS_FILE OUT_FILE`; `actions` are
/// written as little-endian float32. Returns the float32 words the loop wrote, as bits.
pub fn plain_loop(
    code: &str,
    env: &[&str],
    seeds: &[u64],
    repeat: u32,
    steps: usize,
    actions: &[f32],
) -> Vec<u32> {
    let dir = tempfile::tempdir().unwrap();
    let (act_path, out_path) = (dir.path().join("actions.f32"), dir.path().join("plain.f32"));
    std::fs::write(&act_path, actions.iter().flat_map(|a| a.to_le_bytes()).collect::<Vec<u8>>())
        .unwrap();
    let seeds_arg: Vec<String> = seeds.iter().map(u64::to_string).collect();
    let (repeat, steps) = (repeat.to_string(), steps.to_string());
    let rest = [
        seeds_arg.join(",").as_str(),
        &repeat,
        &steps,
        act_path.to_str().unwrap(),
        out_path.to_str().unwrap(),
    ]
    .map(str::to_string);
    let args: Vec<&str> = env.iter().copied().chain(rest.iter().map(String::as_str)).collect();
    python(code, &args);
    std::fs::read(&out_path)
        .unwrap()
        .chunks_exact(4)
        .map(|b| u32::from_le_bytes(b.try_into().unwrap()))
        .collect()
}

/// The bits of each float.
pub fn bits(v: &[f32]) -> Vec<u32> {
    v.iter().map(|x| x.to_bits()).collect()
}
