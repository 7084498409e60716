//! dm_control environments through embedded CPython: live task specs, seeding, and
//! the batch of K environments one actor steps in lockstep ([`VecEnv`], an
//! [`iqrl_common::env::BatchEnv`]).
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
//! - **Seeds**: env `i` of actor `a` gets [`iqrl_common::env::env_seed`]`(run seed, a,
//!   i)`, passed to `suite.load(..., task_kwargs={'random': seed})`.
//! - **Python** is held only while stepping: one call per batch step does the K x
//!   repeat `env.step`s and the flattening and hands back one contiguous `float32`
//!   buffer (see `env/dmc_helper.py`); the policy runs outside it.
//! - **Specs** read here ([`describe`], [`VecEnv::spec`]) come from live dm_control;
//!   `iqrl_common::TaskSpec::of` has the same from a static table, and
//!   `tests/env_dm_control.rs` checks that the two agree.

#[cfg(feature = "python")]
mod python;
#[cfg(feature = "python")]
mod vec_env;

#[cfg(feature = "python")]
pub use python::venv_dir;
#[cfg(feature = "python")]
pub use vec_env::VecEnv;

pub use iqrl_common::env::StepBatch;
use iqrl_common::TaskSpec;
#[cfg(feature = "python")]
use pyo3::prelude::*;

#[cfg(feature = "python")]
use crate::error::ActorError;
use crate::error::Result;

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

/// The spec of `task` at `action_repeat`, read from live dm_control.
pub fn probe(task: &str, action_repeat: u32) -> Result<TaskSpec> {
    Ok(describe(&[task], action_repeat)?.remove(0))
}

/// Specs of several tasks read from live dm_control, loaded in one interpreter call.
#[cfg(feature = "python")]
pub fn describe(tasks: &[&str], action_repeat: u32) -> Result<Vec<TaskSpec>> {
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
            out.push(task_spec(py, &t.name, &d, action_repeat)?);
        }
        Ok(out)
    })
}

/// Without the `python` feature there is no dm_control.
#[cfg(not(feature = "python"))]
pub fn describe(_tasks: &[&str], _action_repeat: u32) -> Result<Vec<TaskSpec>> {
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

/// Reads the dict of `dmc_helper.spec` into a [`TaskSpec`].
#[cfg(feature = "python")]
fn task_spec(
    py: Python<'_>,
    task: &str,
    d: &Bound<'_, PyAny>,
    action_repeat: u32,
) -> Result<TaskSpec> {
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
    let f32s = |v: &[f64]| v.iter().map(|&x| x as f32).collect::<Vec<f32>>();
    Ok(TaskSpec::from_layout(
        task,
        keys.into_iter().zip(shapes).collect(),
        (f32s(&low), f32s(&high)),
        step_limit.is_finite().then(|| step_limit.round() as u64),
        action_repeat,
    )?)
}

#[cfg(test)]
mod tests {
    /// Actor workers and the trainer hold a `VecEnv` on whichever thread runs them.
    #[cfg(feature = "python")]
    #[test]
    fn vec_env_is_send_and_sync() {
        fn both<T: Send + Sync>() {}
        both::<super::VecEnv>();
    }
}
