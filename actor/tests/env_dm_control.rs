//! The dm_control environments against dm_control itself: the static task table of
//! `iqrl_common` and the specs the actor reads, bit-exact parity with a plain Python
//! loop, action repeat and episode ends, bad input, rendering.
//!
//! The oracle is dm_control stepped directly by `.venv/bin/python` in a child process
//! (not through the actor's helper module). All tests of this binary share one
//! embedded interpreter; each keeps its work small.
#![cfg(feature = "python")]

use iqrl_actor::env::{describe, probe, VecEnv};
use iqrl_actor::ActorError;
use iqrl_common::env::env_seed;
use iqrl_common::task_table::TASKS;
use iqrl_common::tasks::{self, Source, PAPER_TASKS};
use iqrl_common::TaskSpec;

mod support;
use support::*;

/// Every task's specs as plain dm_control states them: observation keys and shapes,
/// action bounds (as float32), time limit in env steps (null: none).
const ALL_SPECS: &str = r#"
import json
import numpy as np
from dm_control import suite
out = {}
for d, t in suite.ALL_TASKS:
    env = suite.load(d, t)
    a = env.action_spec()
    f32 = lambda v: [float(np.float32(x)) for x in np.broadcast_to(v, a.shape)]
    limit = env._step_limit
    out["%s:%s" % (d, t)] = {
        "obs": [[k, list(v.shape)] for k, v in env.observation_spec().items()],
        "low": f32(a.minimum), "high": f32(a.maximum),
        "env_steps": None if np.isinf(limit) else int(round(limit)),
    }
print(json.dumps(out))
"#;

/// The spec dm_control gives for `name` (a key of [`ALL_SPECS`]' output) at repeat 2.
fn oracle_spec(task: &str, o: &serde_json::Value) -> TaskSpec {
    let floats = |v: &serde_json::Value| -> Vec<f32> {
        v.as_array().unwrap().iter().map(|x| x.as_f64().unwrap() as f32).collect()
    };
    let obs = o["obs"]
        .as_array()
        .unwrap()
        .iter()
        .map(|kv| {
            let shape = kv[1].as_array().unwrap().iter().map(|d| d.as_u64().unwrap() as usize);
            (kv[0].as_str().unwrap().to_string(), shape.collect())
        })
        .collect();
    let bounds = (floats(&o["low"]), floats(&o["high"]));
    TaskSpec::from_layout(task, obs, bounds, o["env_steps"].as_u64(), 2).unwrap()
}

#[test]
fn task_table_equals_dm_control_specs() {
    let oracle: serde_json::Value = serde_json::from_str(&python(ALL_SPECS, &[])).unwrap();
    assert_eq!(oracle.as_object().unwrap().len(), TASKS.len());
    let mut wrong = Vec::new();
    // The Gymnasium tasks of the table have a test of their own (env_gym.rs).
    for t in tasks::all().into_iter().filter(|t| t.source == Source::DmControl) {
        let live = oracle_spec(&t.name, &oracle[format!("{}:{}", t.domain, t.task)]);
        if TaskSpec::of(&t.name, 2).unwrap() != live {
            wrong.push(format!("{}-{}: dm_control gives {live:?}", t.domain, t.task));
        }
    }
    assert!(wrong.is_empty(), "common/src/task_table.rs is out of date:\n{}", wrong.join("\n"));
    // The specs the actor reads through its helper module agree too.
    let ours = describe(PAPER_TASKS, 2).unwrap();
    assert_eq!(ours.len(), 20);
    for (name, live) in PAPER_TASKS.iter().zip(&ours) {
        assert_eq!(live, &TaskSpec::of(name, 2).unwrap(), "{name}");
        assert_eq!(live.episode_agent_steps(), Some(500), "{name}");
    }
}

#[test]
fn dm_control_task_table_equals_suite_all_tasks() {
    let code =
        "import json\nfrom dm_control import suite\nprint(json.dumps(list(suite.ALL_TASKS)))";
    let all: Vec<(String, String)> = serde_json::from_str(&python(code, &[])).unwrap();
    let ours: Vec<(String, String)> =
        TASKS.iter().map(|e| (e.domain.to_string(), e.task.to_string())).collect();
    assert_eq!(ours, all);
}

/// Plain dm_control: K envs with the given seeds, one action sequence (float32 bytes
/// in a file), repeat R; writes float32 [reset obs | per step: obs, reward,
/// terminated, truncated] to a file.
const PLAIN_LOOP: &str = r#"
import sys
import numpy as np
from dm_control import suite
domain, task, seeds, repeat, steps, act_path, out_path = sys.argv[1:]
seeds = [int(s) for s in seeds.split(",")]
repeat, steps = int(repeat), int(steps)
envs = [suite.load(domain, task, task_kwargs={"random": s}) for s in seeds]
acts = np.fromfile(act_path, dtype="<f4").reshape(steps, len(envs), -1)
flat = lambda o: np.concatenate([np.asarray(v).ravel() for v in o.values()]).astype(np.float32)
out = [flat(e.reset().observation) for e in envs]
for t in range(steps):
    for i, e in enumerate(envs):
        r = 0.0
        for _ in range(repeat):
            ts = e.step(acts[t, i].astype(np.float64))
            r += ts.reward
            if ts.last():
                break
        term = ts.last() and ts.discount == 0.0
        trunc = ts.last() and not term
        out.append(flat(ts.observation))
        out.append(np.array([r, term, trunc], dtype=np.float32))
np.concatenate(out).astype("<f4").tofile(out_path)
"#;

fn parity(task: &str, seeds: &[u64], repeat: u32, steps: usize) {
    let t = tasks::find(task).unwrap();
    let mut env = VecEnv::with_seeds(task, seeds, repeat).unwrap();
    let (k, a_dim, o_dim) = (seeds.len(), env.spec().action_dim, env.spec().obs_dim);
    // A fixed, varied action sequence inside [-1, 1] (every paper task's bounds).
    let actions: Vec<f32> = (0..steps * k * a_dim)
        .map(|j| ((j as f32 * 0.618_034).fract() * 2.0 - 1.0) * 0.999)
        .collect();
    let plain = plain_loop(PLAIN_LOOP, &[&t.domain, &t.task], seeds, repeat, steps, &actions);
    assert_eq!(plain.len(), k * o_dim + steps * k * (o_dim + 3));

    let first = env.reset().unwrap();
    assert_eq!(bits(&first), plain[..k * o_dim], "{task}: reset observations");
    let mut at = k * o_dim;
    for s in 0..steps {
        let b = env.step(&actions[s * k * a_dim..(s + 1) * k * a_dim]).unwrap();
        for i in 0..k {
            let row = &plain[at..at + o_dim + 3];
            assert_eq!(
                bits(&b.obs[i * o_dim..(i + 1) * o_dim]),
                row[..o_dim],
                "{task}: step {s} env {i} obs"
            );
            assert_eq!(b.reward[i].to_bits(), row[o_dim], "{task}: step {s} env {i} reward");
            let flags =
                (f32::from_bits(row[o_dim + 1]) != 0.0, f32::from_bits(row[o_dim + 2]) != 0.0);
            assert_eq!((b.terminated[i], b.truncated[i]), flags, "{task}: step {s} env {i} flags");
            at += o_dim + 3;
        }
    }
}

#[test]
fn parity_with_plain_dm_control_bit_for_bit_over_a_whole_episode() {
    // Two envs with the seeds a run would give them; the whole 500-step episode,
    // ending in the time limit.
    parity("cheetah-run", &[env_seed(7, 0, 0), env_seed(7, 0, 1)], 2, 500);
}

#[test]
fn parity_with_plain_dm_control_alias_and_odd_repeat() {
    parity("cup-catch", &[3], 3, 40);
    parity("humanoid-walk", &[11], 2, 20);
}

#[test]
fn action_repeat_sums_rewards_and_episode_ends_on_time() {
    let seed = [env_seed(1, 0, 0)];
    let mut one = VecEnv::with_seeds("cartpole-swingup", &seed, 1).unwrap();
    let mut two = VecEnv::with_seeds("cartpole-swingup", &seed, 2).unwrap();
    let mut three = VecEnv::with_seeds("cartpole-swingup", &seed, 3).unwrap();
    assert_eq!(
        (two.spec().episode_agent_steps(), three.spec().episode_agent_steps()),
        (Some(500), Some(334))
    );
    assert_eq!(one.reset().unwrap(), two.reset().unwrap());
    three.reset().unwrap();
    let act = [0.3f32];
    let (mut r1, mut r2, mut r3) = (Vec::new(), Vec::new(), Vec::new());
    for (env, rewards, n) in
        [(&mut one, &mut r1, 1000), (&mut two, &mut r2, 500), (&mut three, &mut r3, 334)]
    {
        for s in 0..n {
            let b = env.step(&act).unwrap();
            rewards.push(b.reward[0]);
            assert!(!b.terminated[0], "a time-limit end is not terminal");
            assert_eq!(
                b.truncated[0],
                s == n - 1,
                "truncated exactly at agent step {n}, got it at {s}"
            );
        }
        let e = env.step(&act).unwrap_err();
        assert!(matches!(e, ActorError::EnvUsage(_)), "stepping past the end: {e}");
    }
    for (j, r) in r2.iter().enumerate() {
        let summed = r1[2 * j] + r1[2 * j + 1];
        assert!(
            (r - summed).abs() <= 1e-5,
            "agent step {j}: {r} != {} + {}",
            r1[2 * j],
            r1[2 * j + 1]
        );
    }
    // Repeat 3: 333 full agent steps and a last one of a single env step.
    let last3 = r3[333];
    assert!((last3 - r1[999]).abs() <= 1e-6, "last repeat-3 step = env step 1000 alone");
    let total = |v: &[f32]| v.iter().map(|&x| f64::from(x)).sum::<f64>();
    assert!((total(&r1) - total(&r3)).abs() < 1e-3);
    // A new episode after reset.
    two.reset().unwrap();
    assert!(!two.step(&act).unwrap().done(0));
}

#[test]
fn unknown_task_fails_listing_close_matches() {
    let e = VecEnv::new("walker-wlak", 1, 1, 0, 2).unwrap_err().to_string();
    assert!(e.contains("walker-walk") && e.contains("walker-wlak"), "{e}");
    let e = probe("cheeta-run", 2).unwrap_err().to_string();
    assert!(e.contains("cheetah-run"), "{e}");
}

#[test]
fn out_of_bounds_nan_and_misshaped_actions_are_refused() {
    let mut env = VecEnv::new("walker-walk", 2, 5, 1, 2).unwrap();
    env.reset().unwrap();
    let good = vec![0.5f32; 12];
    for (j, bad) in [(3, 1.01f32), (7, -1.5), (11, f32::NAN), (0, f32::INFINITY)] {
        let mut a = good.clone();
        a[j] = bad;
        let e = env.step(&a).unwrap_err();
        assert!(matches!(e, ActorError::InvalidAction(_)), "{bad}: {e}");
        let msg = e.to_string();
        assert!(
            msg.contains(&format!("env {}", j / 6)) && msg.contains(&format!("action[{}]", j % 6)),
            "{msg}"
        );
    }
    let e = env.step(&good[..6]).unwrap_err();
    assert!(e.to_string().contains("expected 2 envs x 6"), "{e}");
    // Refused actions never reached MuJoCo: the episode goes on.
    assert!(!env.step(&good).unwrap().done(0));
    // Stepping before reset is an error too.
    let mut fresh = VecEnv::new("walker-walk", 1, 5, 2, 2).unwrap();
    assert!(matches!(fresh.step(&good[..6]), Err(ActorError::EnvUsage(_))));
}

#[test]
fn seeds_reproduce_and_differ_between_envs() {
    let mut a = VecEnv::new("cheetah-run", 3, 42, 1, 2).unwrap();
    let mut b = VecEnv::new("cheetah-run", 3, 42, 1, 2).unwrap();
    let mut c = VecEnv::new("cheetah-run", 3, 42, 2, 2).unwrap();
    let (oa, ob, oc) = (a.reset().unwrap(), b.reset().unwrap(), c.reset().unwrap());
    assert_eq!(oa, ob);
    assert_ne!(oa, oc);
    let d = a.spec().obs_dim;
    assert_ne!(oa[..d], oa[d..2 * d]);
    assert_eq!(a.seeds(), &[env_seed(42, 1, 0), env_seed(42, 1, 1), env_seed(42, 1, 2)]);
}

#[test]
fn rendering_gives_a_non_trivial_frame() {
    let mut env = VecEnv::new("walker-walk", 2, 3, 0, 2).unwrap();
    env.reset().unwrap();
    env.step(&[0.2f32; 12]).unwrap();
    let f = env.render(1, 48, 64).unwrap();
    assert_eq!((f.height, f.width, f.rgb.len()), (48, 64, 48 * 64 * 3));
    let colours: std::collections::HashSet<&[u8]> = f.rgb.chunks_exact(3).collect();
    assert!(colours.len() > 50, "only {} distinct colours: a blank frame", colours.len());
    let mean = f.rgb.iter().map(|&x| f64::from(x)).sum::<f64>() / f.rgb.len() as f64;
    let var =
        f.rgb.iter().map(|&x| (f64::from(x) - mean).powi(2)).sum::<f64>() / f.rgb.len() as f64;
    assert!(var.sqrt() > 10.0, "pixel std {}", var.sqrt());
    // A Python exception surfaces with the task name and Python's message.
    let e = env.render_camera(0, 8, 8, 99).unwrap_err().to_string();
    assert!(e.contains("walker-walk") && e.to_lowercase().contains("camera"), "{e}");
}
