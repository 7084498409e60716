//! dm_control environments through embedded CPython: task specs, seeding, and the
//! batch of K environments one actor steps in lockstep ([`VecEnv`]).
//!
//! - Tasks are named `domain-task` and resolved by [`iqrl_common::tasks::find`]
//!   (aliases such as `cup-catch` = `ball_in_cup-catch`).
//! - **Observations** are flattened to one `f32` vector: the keys in the order of the
//!   task's observation `OrderedDict` (the order its `get_observation` inserts them, as
//!   the authors' flatten does), each value raveled in C order and rounded from `f64`
//!   to `f32`. `iqrl tasks --json` prints the keys of every task. E.g. walker:
//!   `orientations` (14), `height` (1), `velocity` (9) = 24.
//! - **Actions** are checked against the spec bounds before they reach MuJoCo: a value
//!   out of bounds or NaN is an error, not a silent clip.
//! - **Episodes**: each agent step repeats its action `action_repeat` times (fewer if
//!   the episode ends first) and sums the rewards. dm_control's 1000 env steps are 500
//!   agent steps at repeat 2; env steps = agent steps x action repeat. A time-limit end
//!   is `truncated`; an end with discount 0 (a true terminal state) is `terminated`.
//! - **Seeds**: [`env_seed`] mixes (run seed, actor id, env index) with splitmix64 and
//!   passes the result to `suite.load(..., task_kwargs={'random': seed})`.
//! - **Python** is held only while stepping: one call per batch step does the K x
//!   repeat `env.step`s and the flattening and hands back one contiguous `float32`
//!   buffer (see `env/dmc_helper.py`); the policy runs outside it.

#[cfg(feature = "python")]
mod python;
#[cfg(feature = "python")]
mod vec_env;

#[cfg(feature = "python")]
pub use python::venv_dir;
#[cfg(feature = "python")]
pub use vec_env::VecEnv;

#[cfg(feature = "python")]
use pyo3::prelude::*;
use serde::Serialize;

#[cfg(feature = "python")]
use crate::error::ActorError;
use crate::error::Result;

/// What a policy needs to know about a task, read from dm_control's own specs.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct EnvSpec {
    /// The task's user-facing name (`cup-catch`, `walker-walk`).
    pub task: String,
    /// Length of the flattened observation.
    pub obs_dim: usize,
    /// Length of the action vector.
    pub action_dim: usize,
    /// Lower action bounds, one per action dimension.
    pub action_low: Vec<f32>,
    /// Upper action bounds, one per action dimension.
    pub action_high: Vec<f32>,
    /// Agent steps per episode: ceil(env step limit / action repeat), 500 for the
    /// usual 1000 env steps at repeat 2; `usize::MAX` for the two `lqr` tasks, which
    /// have no time limit and end only on termination.
    pub episode_agent_steps: usize,
    /// Env steps per agent step.
    pub action_repeat: u32,
}

/// A task's spec plus its observation layout (for `iqrl tasks` and documentation).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct TaskInfo {
    /// Sizes and bounds.
    pub spec: EnvSpec,
    /// Observation keys in flattening order, with their shapes.
    pub obs_keys: Vec<(String, Vec<usize>)>,
    /// dm_control's episode length in env steps (`None`: no time limit).
    pub episode_env_steps: Option<u64>,
}

/// One batch step of K environments.
#[derive(Debug, Clone, PartialEq)]
pub struct StepBatch {
    /// Next observations, `K * obs_dim`, row-major (env `i` is row `i`).
    pub obs: Vec<f32>,
    /// Reward summed over the repeated env steps, one per env.
    pub reward: Vec<f32>,
    /// The episode reached a terminal state (discount 0).
    pub terminated: Vec<bool>,
    /// The episode hit its time limit.
    pub truncated: Vec<bool>,
}

impl StepBatch {
    /// Whether env `i`'s episode ended (either way).
    pub fn done(&self, i: usize) -> bool {
        self.terminated[i] || self.truncated[i]
    }
}

/// A rendered RGB frame, `height x width x 3` bytes, row-major from the top.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Frame {
    /// Rows.
    pub height: usize,
    /// Columns.
    pub width: usize,
    /// `height * width * 3` bytes, RGB.
    pub rgb: Vec<u8>,
}

/// The seed of environment `env_index` of actor `actor_id` in the run seeded
/// `run_seed`: splitmix64 applied through the three in turn, so neighbouring ids give
/// unrelated streams. The top 32 bits are kept: numpy's `RandomState` (what
/// dm_control seeds from) takes seeds below 2^32.
pub fn env_seed(run_seed: u64, actor_id: u64, env_index: u64) -> u64 {
    let h = splitmix64(splitmix64(splitmix64(run_seed) ^ actor_id) ^ env_index);
    h >> 32
}

/// One step of the splitmix64 generator (Steele, Lea, Flood 2014) as a hash.
fn splitmix64(x: u64) -> u64 {
    let mut z = x.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// The spec of `task` at `action_repeat`, read from dm_control.
pub fn probe(task: &str, action_repeat: u32) -> Result<EnvSpec> {
    Ok(describe(&[task], action_repeat)?.remove(0).spec)
}

/// Specs and observation layouts of several tasks, loaded in one interpreter call.
#[cfg(feature = "python")]
pub fn describe(tasks: &[&str], action_repeat: u32) -> Result<Vec<TaskInfo>> {
    check_repeat(action_repeat)?;
    let resolved: Vec<iqrl_common::tasks::Task> =
        tasks.iter().map(|t| iqrl_common::tasks::find(t)).collect::<Result<_, _>>()?;
    python::with_helper(|py, helper| {
        let mut out = Vec::with_capacity(resolved.len());
        for t in &resolved {
            let d = helper
                .getattr("spec")
                .and_then(|f| f.call1((t.domain.as_str(), t.task.as_str())))
                .map_err(|e| python::py_err(py, &t.name, e))?;
            out.push(task_info(py, &t.name, &d, action_repeat)?);
        }
        Ok(out)
    })
}

/// Without the `python` feature there is no dm_control.
#[cfg(not(feature = "python"))]
pub fn describe(_tasks: &[&str], _action_repeat: u32) -> Result<Vec<TaskInfo>> {
    Err(crate::error::ActorError::NoPython)
}

#[cfg(feature = "python")]
fn check_repeat(action_repeat: u32) -> Result<()> {
    if action_repeat == 0 {
        return Err(crate::error::ActorError::EnvUsage(
            "action_repeat must be at least 1 (train.action_repeat)".into(),
        ));
    }
    Ok(())
}

/// Reads the dict of `dmc_helper.spec` into a [`TaskInfo`].
#[cfg(feature = "python")]
fn task_info(
    py: Python<'_>,
    task: &str,
    d: &Bound<'_, PyAny>,
    action_repeat: u32,
) -> Result<TaskInfo> {
    let get = |k: &str| d.get_item(k).map_err(|e| python::py_err(py, task, e));
    let err = |e: PyErr| python::py_err(py, task, e);
    let keys: Vec<String> = get("obs_keys")?.extract().map_err(err)?;
    let shapes: Vec<Vec<usize>> = get("obs_shapes")?.extract().map_err(err)?;
    let obs_dim: usize = get("obs_dim")?.extract().map_err(err)?;
    let action_dim: usize = get("action_dim")?.extract().map_err(err)?;
    let low: Vec<f64> = get("action_low")?.extract().map_err(err)?;
    let high: Vec<f64> = get("action_high")?.extract().map_err(err)?;
    let step_limit: f64 = get("step_limit")?.extract().map_err(err)?;
    let summed: usize = shapes.iter().map(|s| s.iter().product::<usize>()).sum();
    if summed != obs_dim || low.len() != action_dim || high.len() != action_dim {
        return Err(ActorError::Python {
            task: task.into(),
            message: format!(
                "inconsistent spec: obs shapes sum to {summed} but obs_dim is {obs_dim}; \
                 {} low / {} high bounds for {action_dim} actions",
                low.len(),
                high.len()
            ),
        });
    }
    let episode_env_steps = step_limit.is_finite().then(|| step_limit.round() as u64);
    let episode_agent_steps =
        episode_env_steps.map_or(usize::MAX, |n| n.div_ceil(u64::from(action_repeat)) as usize);
    Ok(TaskInfo {
        spec: EnvSpec {
            task: task.into(),
            obs_dim,
            action_dim,
            action_low: low.iter().map(|&x| x as f32).collect(),
            action_high: high.iter().map(|&x| x as f32).collect(),
            episode_agent_steps,
            action_repeat,
        },
        obs_keys: keys.into_iter().zip(shapes).collect(),
        episode_env_steps,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn env_seeds_are_distinct_across_runs_actors_and_envs() {
        let mut seen = std::collections::HashSet::new();
        for run in 0..4 {
            for actor in 0..16 {
                for env in 0..16 {
                    let s = env_seed(run, actor, env);
                    assert!(s < 1 << 32, "{s} does not fit numpy's RandomState");
                    assert!(seen.insert(s), "seed collision at ({run}, {actor}, {env})");
                }
            }
        }
        assert_eq!(env_seed(1, 2, 3), env_seed(1, 2, 3));
        assert_ne!(env_seed(1, 2, 3), env_seed(1, 3, 2));
    }

    /// Actor workers and the trainer hold a `VecEnv` on whichever thread runs them.
    #[cfg(feature = "python")]
    #[test]
    fn vec_env_is_send_and_sync() {
        fn both<T: Send + Sync>() {}
        both::<VecEnv>();
    }
}
