//! dm_control, Gymnasium and custom environments through embedded CPython: live task
//! specs, seeding, and the batch of K environments one actor steps in lockstep
//! ([`VecEnv`], an [`iqrl_common::env::BatchEnv`]).
//!
//! - Tasks are named `domain-task` (dm_control), `gym:<Id>` (Gymnasium's MuJoCo tasks)
//!   or `py:MODULE:FUNCTION` / `py:PATH.py:FUNCTION` (a factory of the user's), resolved
//!   by [`iqrl_common::tasks::find`] (aliases such as `cup-catch` =
//!   `ball_in_cup-catch`). The Gymnasium and custom environments go through
//!   `env/env_helper.py`, whose module doc says what a factory may return, how its
//!   observations are flattened and what is refused (discrete or unbounded actions,
//!   image observations).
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
//!   is `truncated`; an end with discount 0 (a true terminal state) is `terminated`;
//!   Gymnasium's two flags are passed on as it sets them. An env whose episode ended is
//!   parked until it is reset ([`iqrl_common::env::BatchEnv`]).
//! - **Seeds**: env `i` of actor `a` gets [`iqrl_common::env::env_seed`]`(run seed, a,
//!   i)`, passed to `suite.load(..., task_kwargs={'random': seed})`, or to a Gymnasium
//!   environment's first `reset(seed=seed)` (and to a factory's `seed` parameter).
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

/// The spec of `task` at `action_repeat`, read from a live environment.
pub fn probe(task: &str, action_repeat: u32) -> Result<TaskSpec> {
    Ok(describe(&[task], action_repeat)?.remove(0))
}

/// Specs of several tasks read from live environments (one of each).
#[cfg(feature = "python")]
pub fn describe(tasks: &[&str], action_repeat: u32) -> Result<Vec<TaskSpec>> {
    use iqrl_common::tasks::Source;
    check_repeat(action_repeat)?;
    let resolved: Vec<iqrl_common::tasks::Task> =
        tasks.iter().map(|t| iqrl_common::tasks::find(t)).collect::<Result<_, _>>()?;
    let mut out = Vec::with_capacity(resolved.len());
    for t in &resolved {
        let spec_of = |py: Python<'_>, helper: &Bound<'_, pyo3::types::PyModule>| {
            // dm_control: (domain, task); the others: (kind, id or factory).
            let first =
                if t.source == Source::DmControl { t.domain.as_str() } else { helper_kind(t) };
            let d = helper
                .getattr("spec")
                .and_then(|f| f.call1((first, t.task.as_str())))
                .map_err(|e| python::py_err(py, &t.name, e))?;
            task_spec(py, &t.name, &d, action_repeat)
        };
        out.push(match t.source {
            Source::DmControl => python::with_helper(spec_of)?,
            Source::Gym | Source::Python => python::with_env_helper(spec_of)?,
        });
    }
    Ok(out)
}

/// The environment kind `env_helper.py` takes (`gym` or `py`).
#[cfg(feature = "python")]
fn helper_kind(t: &iqrl_common::tasks::Task) -> &'static str {
    match t.source {
        iqrl_common::tasks::Source::Gym => "gym",
        _ => "py",
    }
}

/// Checks that `live` (an actor's environment) has the shape of `want` (what the
/// learner trains, from its tables or `[custom_env]`): sizes, bounds, time limit.
pub fn check_same_shape(live: &TaskSpec, want: &TaskSpec) -> Result<()> {
    let same = live.obs_dim == want.obs_dim
        && live.action_low == want.action_low
        && live.action_high == want.action_high
        && live.episode_env_steps == want.episode_env_steps;
    if same {
        return Ok(());
    }
    Err(crate::error::ActorError::EnvUsage(format!(
        "{}: this environment has obs {} action bounds {:?}..{:?} and time limit {:?}, but the \
         run trains obs {} action bounds {:?}..{:?} and time limit {:?} (for a py: task: the \
         run config's [custom_env]); run the same environment everywhere",
        live.task,
        live.obs_dim,
        live.action_low,
        live.action_high,
        live.episode_env_steps,
        want.obs_dim,
        want.action_low,
        want.action_high,
        want.episode_env_steps
    )))
}

/// Without the `python` feature there is no Python environment.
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

/// Reads the dict of `dmc_helper.spec` (or `env_helper.spec`) into a [`TaskSpec`].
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
