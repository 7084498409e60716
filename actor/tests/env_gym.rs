//! Gymnasium and custom (`py:`) environments against plain Python: the static table of
//! `iqrl_common::gym_table` against `gymnasium.make`, bit-exact parity of observations,
//! rewards and both end flags with a plain loop of the same environments (same seeds,
//! each env reset on its own when its episode ends), the refusals of what iqrl cannot
//! train on, generator state, rendering.
//!
//! The oracle is Gymnasium (or the test environment, `tests/envs/tiny_env.py`) stepped
//! directly by `.venv/bin/python` in a child process, not through the actor's helper.
#![cfg(feature = "python")]

use iqrl_actor::env::{describe, probe, VecEnv};
use iqrl_actor::ActorError;
use iqrl_common::env::env_seed;
use iqrl_common::gym_table::GYM_TASKS;
use iqrl_common::TaskSpec;

mod support;
use support::*;

/// The test environments' factory `f` as a file-path task.
fn tiny(f: &str) -> String {
    format!("py:{}:{f}", repo().join("tests/envs/tiny_env.py").display())
}

const GYM_SPECS: &str = r#"
import json, sys
import numpy as np
import gymnasium as gym
out = {}
for id in sys.argv[1:]:
    e = gym.make(id)
    a = e.action_space
    out[id] = {"obs": int(np.prod(e.observation_space.shape)),
               "low": [float(x) for x in a.low.astype(np.float32)],
               "high": [float(x) for x in a.high.astype(np.float32)],
               "env_steps": e.spec.max_episode_steps}
print(json.dumps(out))
"#;

#[test]
fn gym_table_equals_gymnasium_specs() {
    let ids: Vec<&str> = GYM_TASKS.iter().map(|e| e.id).collect();
    let oracle: serde_json::Value = serde_json::from_str(&python(GYM_SPECS, &ids)).unwrap();
    let floats = |v: &serde_json::Value| -> Vec<f32> {
        v.as_array().unwrap().iter().map(|x| x.as_f64().unwrap() as f32).collect()
    };
    let mut wrong = Vec::new();
    for e in GYM_TASKS {
        let o = &oracle[e.id];
        let name = format!("gym:{}", e.id);
        let live = TaskSpec::from_layout(
            &name,
            vec![("observation".into(), vec![o["obs"].as_u64().unwrap() as usize])],
            (floats(&o["low"]), floats(&o["high"])),
            o["env_steps"].as_u64(),
            1,
        )
        .unwrap();
        if TaskSpec::of(&name, 1).unwrap() != live {
            wrong.push(format!("{}: gymnasium gives {live:?}", e.id));
        }
    }
    assert!(wrong.is_empty(), "common/src/gym_table.rs is out of date:\n{}", wrong.join("\n"));
    // The specs the actor reads through its helper module agree too.
    let names = ["gym:Hopper-v5", "gym:InvertedPendulum-v5", "gym:Humanoid-v5"];
    for (name, live) in names.iter().zip(describe(&names, 1).unwrap()) {
        assert_eq!(live, TaskSpec::of(name, 1).unwrap(), "{name}");
    }
}

/// Plain Python: K envs with the given seeds (`reset(seed=s)` once, `reset()` after an
/// episode end), one action sequence (float32 in a file), repeat R; writes float32
/// [reset obs | per step, per env: obs, reward, terminated, truncated | per env that
/// ended at that step: its new first obs] to a file. `make` builds one env from a seed;
/// observations flatten as gymnasium.spaces.flatten does.
const PLAIN_LOOP: &str = r#"
import sys
import numpy as np
import gymnasium as gym
kind, name, seeds, repeat, steps, act_path, out_path = sys.argv[1:]
seeds = [int(s) for s in seeds.split(",")]
repeat, steps = int(repeat), int(steps)
if kind == "gym":
    envs = [gym.make(name) for s in seeds]
else:
    import importlib
    module, fn = name.split(":")
    envs = [getattr(importlib.import_module(module), fn)(seed=s) for s in seeds]
acts = np.fromfile(act_path, dtype="<f4").reshape(steps, len(envs), -1)
flat = lambda e, o: gym.spaces.flatten(e.observation_space, o).astype(np.float32)
out = [flat(e, e.reset(seed=s)[0]) for e, s in zip(envs, seeds)]
for t in range(steps):
    fresh = []
    for i, e in enumerate(envs):
        r = 0.0
        for _ in range(repeat):
            o, x, term, trunc, _ = e.step(acts[t, i])
            r += float(x)
            if term or trunc:
                break
        out.append(flat(e, o))
        out.append(np.array([r, term, trunc], dtype=np.float32))
        if term or trunc:
            fresh.append(flat(e, e.reset()[0]))
    out.extend(fresh)
np.concatenate(out).astype("<f4").tofile(out_path)
"#;

/// Steps `task` through [`VecEnv`] and `plain` (PLAIN_LOOP's `kind name`) with the same
/// seeds and actions, resetting ended envs one by one; compares every number bit for
/// bit. Returns (episodes terminated, episodes truncated).
fn parity(task: &str, plain: (&str, &str), seeds: &[u64], repeat: u32, steps: usize) -> (u32, u32) {
    let mut env = VecEnv::with_seeds(task, seeds, repeat).unwrap();
    let (k, a_dim, o_dim) = (seeds.len(), env.spec().action_dim, env.spec().obs_dim);
    let (lo, hi) = (env.spec().action_low.clone(), env.spec().action_high.clone());
    let actions: Vec<f32> = (0..steps * k * a_dim)
        .map(|j| {
            let f = (j as f32 * 0.618_034).fract();
            let d = j % a_dim;
            (lo[d] + (hi[d] - lo[d]) * f).clamp(lo[d], hi[d])
        })
        .collect();
    let plain = plain_loop(PLAIN_LOOP, &[plain.0, plain.1], seeds, repeat, steps, &actions);
    let first = env.reset().unwrap();
    assert_eq!(bits(&first), plain[..k * o_dim], "{task}: reset observations");
    let mut at = k * o_dim;
    let (mut terminated, mut truncated) = (0, 0);
    for s in 0..steps {
        let b = env.step(&actions[s * k * a_dim..(s + 1) * k * a_dim]).unwrap();
        for i in 0..k {
            let row = &plain[at..at + o_dim + 3];
            let obs = bits(&b.obs[i * o_dim..(i + 1) * o_dim]);
            assert_eq!(obs, row[..o_dim], "{task}: step {s} env {i} obs");
            assert_eq!(b.reward[i].to_bits(), row[o_dim], "{task}: step {s} env {i} reward");
            let flags =
                (f32::from_bits(row[o_dim + 1]) != 0.0, f32::from_bits(row[o_dim + 2]) != 0.0);
            assert_eq!((b.terminated[i], b.truncated[i]), flags, "{task}: step {s} env {i} flags");
            terminated += u32::from(flags.0);
            truncated += u32::from(flags.1 && !flags.0);
            at += o_dim + 3;
        }
        let ended: Vec<usize> = (0..k).filter(|&i| b.done(i)).collect();
        if !ended.is_empty() {
            let fresh = env.reset_some(&ended).unwrap();
            let n = ended.len() * o_dim;
            assert_eq!(bits(&fresh), plain[at..at + n], "{task}: step {s} resets of {ended:?}");
            at += n;
        }
    }
    assert_eq!(at, plain.len(), "{task}: every number compared");
    (terminated, truncated)
}

#[test]
fn hopper_parity_with_plain_gymnasium_over_episodes_that_terminate() {
    let seeds = [env_seed(7, 0, 0), env_seed(7, 0, 1)];
    let (terminated, _) = parity("gym:Hopper-v5", ("gym", "Hopper-v5"), &seeds, 1, 300);
    // The fixed action pattern makes Hopper fall again and again, at its own step in
    // each env.
    assert!(terminated >= 4, "only {terminated} terminated episodes");
    // Repeat 2, and the time limit (Reacher-v5 runs 50 steps and never terminates).
    parity("gym:Hopper-v5", ("gym", "Hopper-v5"), &[3], 2, 60);
    let (t, u) = parity("gym:Reacher-v5", ("gym", "Reacher-v5"), &[5], 1, 110);
    assert_eq!((t, u), (0, 2), "Reacher is truncated at 50 and 100");
}

#[test]
fn custom_env_parity_with_plain_python_terminating_and_truncated() {
    // Dict observations (flattened in the space's order), a random start from the env's
    // own np_random, termination when the cart leaves the rail, truncation at 40 steps.
    let seeds = [11, 12, 13];
    let (t, u) = parity(&tiny("make_slider"), ("py", "tiny_env:make_slider"), &seeds, 1, 200);
    assert!(t >= 1 && u >= 1, "terminated {t}, truncated {u}: both kinds of end are covered");
    let spec = VecEnv::with_seeds("py:tiny_env:make_slider", &[1], 2);
    // The module form needs the module on the path: here it is not.
    let e = spec.unwrap_err().to_string();
    assert!(e.contains("cannot import module `tiny_env`") && e.contains("PYTHONPATH"), "{e}");
    let s = probe(&tiny("make_slider"), 2).unwrap();
    assert_eq!((s.obs_dim, s.action_dim, s.episode_agent_steps()), (3, 1, Some(20)));
    assert_eq!(s.obs_keys, vec![("position".to_string(), vec![2]), ("velocity".into(), vec![1])]);
    assert_eq!((s.action_low.clone(), s.action_high.clone()), (vec![-2.0], vec![2.0]));
}

#[test]
fn dm_env_style_custom_env_ends_by_termination_and_truncation() {
    let mut env = VecEnv::with_seeds(&tiny("make_dm_slider"), &[1, 2], 1).unwrap();
    assert_eq!(env.spec().episode_env_steps, None, "no time limit stated");
    env.reset().unwrap();
    // Env 0 pushed hard leaves the rail; env 1 pushed not at all runs out its 40 steps.
    let (mut ends, mut parked_obs) = (Vec::new(), None::<Vec<f32>>);
    for s in 0..40 {
        let b = env.step(&[2.0, 0.0]).unwrap();
        if let Some(o) = &parked_obs {
            assert_eq!(&b.obs[..2], &o[..], "an ended env is parked");
            assert_eq!((b.reward[0], b.done(0)), (0.0, false));
        }
        for i in 0..2 {
            if b.done(i) {
                ends.push((i, s, b.terminated[i], b.truncated[i]));
            }
        }
        if b.done(0) {
            parked_obs = Some(b.obs[..2].to_vec());
        }
    }
    assert_eq!(ends.len(), 2, "{ends:?}");
    assert!(ends[0].0 == 0 && ends[0].2 && !ends[0].3 && ends[0].1 < 39, "{ends:?}");
    assert_eq!(ends[1], (1, 39, false, true));
    let e = env.step(&[0.0, 0.0]).unwrap_err();
    assert!(matches!(e, ActorError::EnvUsage(_)), "stepping once every episode ended: {e}");
}

#[test]
fn what_iqrl_cannot_train_on_is_refused_with_the_reason() {
    for (f, want) in [
        ("make_discrete", "discrete actions"),
        ("make_unbounded", "finite bounds"),
        ("make_image", "image observations are not supported"),
        ("make_nothing", "neither a Gymnasium-style environment"),
        ("no_such_function", "has no function `no_such_function`"),
    ] {
        let e = probe(&tiny(f), 1).unwrap_err().to_string();
        assert!(e.contains(want) && e.contains("tiny_env.py"), "{f}: {e}");
    }
    let e = probe("py:/nonexistent/envs.py:make", 1).unwrap_err().to_string();
    assert!(e.contains("no file /nonexistent/envs.py"), "{e}");
    let e = probe("gym:Hoper-v5", 1).unwrap_err().to_string();
    assert!(e.contains("gym:Hopper-v5"), "{e}");
}

#[test]
fn gym_generator_state_restores_the_next_episodes() {
    let seeds = [env_seed(2, 0, 0), env_seed(2, 0, 1)];
    let mut a = VecEnv::with_seeds("gym:Hopper-v5", &seeds, 1).unwrap();
    let first = a.reset().unwrap();
    let state = a.rng_state().unwrap();
    let next = a.reset().unwrap();
    assert_ne!(first, next, "a reset after the first is not seeded again");
    let mut b = VecEnv::with_seeds("gym:Hopper-v5", &seeds, 1).unwrap();
    b.set_rng_state(&state).unwrap();
    assert_eq!(b.reset().unwrap(), next, "restored generators give the same next episodes");
}

#[test]
fn gym_and_custom_rendering() {
    let mut env = VecEnv::with_seeds("gym:Hopper-v5", &[1, 2], 1).unwrap();
    env.reset().unwrap();
    env.step(&[0.2f32; 6]).unwrap();
    let f = env.render(1, 48, 64).unwrap();
    assert_eq!((f.height, f.width, f.rgb.len()), (48, 64, 48 * 64 * 3));
    let colours: std::collections::HashSet<&[u8]> = f.rgb.chunks_exact(3).collect();
    assert!(colours.len() > 50, "only {} distinct colours: a blank frame", colours.len());
    // A custom environment renders at its own size.
    let mut c = VecEnv::with_seeds(&tiny("make_slider"), &[1], 1).unwrap();
    c.reset().unwrap();
    let f = c.render(0, 48, 64).unwrap();
    assert_eq!((f.height, f.width), (24, 40));
    assert!(f.rgb.chunks_exact(3).any(|p| p == [255, 128, 0]), "the cart is drawn");
}
