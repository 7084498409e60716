//! [`VecEnv`]: K environments of one task (dm_control, Gymnasium or custom) stepped in
//! lockstep, one Python call per batch step.

use pyo3::buffer::PyBuffer;
use pyo3::prelude::*;
use pyo3::types::PyBytes;

use iqrl_common::env::{env_seeds, BatchEnv, EnvError};
use iqrl_common::tasks::Source;
use iqrl_common::TaskSpec;

use super::{check_repeat, helper_kind, python, task_spec, Frame, StepBatch};
use crate::error::{ActorError, Result};

/// K environments of one task. The caller runs its policy for all K rows at once,
/// then [`VecEnv::step`]s them; an env whose episode ended is parked until
/// [`VecEnv::reset`] (all K) or [`VecEnv::reset_some`] starts it again.
pub struct VecEnv {
    spec: TaskSpec,
    num_envs: usize,
    seeds: Vec<u64>,
    /// The helper's `Batch` object.
    batch: Py<PyAny>,
    /// Per env: its episode ended (or never began); stepping it needs a reset.
    ended: Vec<bool>,
}

impl std::fmt::Debug for VecEnv {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("VecEnv")
            .field("task", &self.spec.task)
            .field("num_envs", &self.num_envs)
            .field("seeds", &self.seeds)
            .finish()
    }
}

impl VecEnv {
    /// Loads `num_envs` environments of `task`, env `i` seeded with
    /// `env_seed(run_seed, actor_id, i)`.
    pub fn new(
        task: &str,
        num_envs: usize,
        run_seed: u64,
        actor_id: u64,
        action_repeat: u32,
    ) -> Result<Self> {
        Self::with_seeds(task, &env_seeds(run_seed, actor_id, num_envs), action_repeat)
    }

    /// Loads one environment per seed (given directly to dm_control's `random`, or to a
    /// Gymnasium environment's first `reset(seed=)`).
    pub fn with_seeds(task: &str, seeds: &[u64], action_repeat: u32) -> Result<Self> {
        check_repeat(action_repeat)?;
        if seeds.is_empty() {
            return Err(ActorError::EnvUsage("a VecEnv needs at least one environment".into()));
        }
        if let Some(s) = seeds.iter().find(|&&s| s >= 1 << 32) {
            return Err(ActorError::EnvUsage(format!(
                "seed {s} does not fit numpy's RandomState (< 2^32)"
            )));
        }
        let t = iqrl_common::tasks::find(task)?;
        // dm_control: Batch(domain, task, ...); the others: Batch(kind, id or factory, ...).
        let first = if t.source == Source::DmControl { t.domain.as_str() } else { helper_kind(&t) };
        let load = |py: Python<'_>, helper: &Bound<'_, pyo3::types::PyModule>| {
            let batch = helper
                .getattr("Batch")
                .and_then(|c| c.call1((first, t.task.as_str(), seeds.to_vec(), action_repeat)))
                .map_err(|e| python::py_err(py, &t.name, e))?;
            let d = batch.getattr("spec").map_err(|e| python::py_err(py, &t.name, e))?;
            let spec = task_spec(py, &t.name, &d, action_repeat)?;
            Ok((batch.unbind(), spec))
        };
        let (batch, spec) = match t.source {
            Source::DmControl => python::with_helper(load)?,
            Source::Gym | Source::Python => python::with_env_helper(load)?,
        };
        tracing::debug!(task = %t.name, num_envs = seeds.len(), obs_dim = spec.obs_dim,
            action_dim = spec.action_dim, "environments loaded");
        Ok(Self {
            spec,
            num_envs: seeds.len(),
            seeds: seeds.to_vec(),
            batch,
            ended: vec![true; seeds.len()],
        })
    }

    /// The task's spec, as the live environment states it.
    pub fn spec(&self) -> &TaskSpec {
        &self.spec
    }

    /// K.
    pub fn num_envs(&self) -> usize {
        self.num_envs
    }

    /// The seed of each env.
    pub fn seeds(&self) -> &[u64] {
        &self.seeds
    }

    /// Starts a new episode in every env; returns the first observations
    /// (`K * obs_dim`, row-major).
    pub fn reset(&mut self) -> Result<Vec<f32>> {
        let n = self.num_envs * self.spec.obs_dim;
        let mut buf = self.call("reset", ())?;
        buf.truncate(n);
        self.ended.iter_mut().for_each(|e| *e = false);
        Ok(buf)
    }

    /// Starts a new episode in the envs `which` only (distinct indices below K); returns
    /// their first observations (`which.len() * obs_dim`, in the order of `which`).
    pub fn reset_some(&mut self, which: &[usize]) -> Result<Vec<f32>> {
        let k = self.num_envs;
        let mut seen = vec![false; k];
        for &i in which {
            if i >= k || std::mem::replace(&mut seen[i], true) {
                return Err(ActorError::EnvUsage(format!(
                    "{}: reset_some({which:?}) needs distinct env indices below {k}",
                    self.spec.task
                )));
            }
        }
        let buf = self.call("reset_some", (which.to_vec(),))?;
        let od = self.spec.obs_dim;
        let mut out = Vec::with_capacity(which.len() * od);
        for &i in which {
            out.extend_from_slice(&buf[i * od..(i + 1) * od]);
            self.ended[i] = false;
        }
        Ok(out)
    }

    /// Steps every env whose episode goes on with its row of `actions` (`K *
    /// action_dim`, row-major, each within the spec bounds, a parked env's too) repeated
    /// `action_repeat` times; an env whose episode has ended is parked (its row repeats
    /// the final observation, reward 0, neither flag). An error when every env's
    /// episode has ended (or none has begun).
    pub fn step(&mut self, actions: &[f32]) -> Result<StepBatch> {
        self.check_actions(actions)?;
        if self.ended.iter().all(|&e| e) {
            return Err(ActorError::EnvUsage(format!(
                "{}: stepped before reset() or after every episode ended; call reset()",
                self.spec.task
            )));
        }
        let bytes: Vec<u8> = actions.iter().flat_map(|a| a.to_ne_bytes()).collect();
        let buf = self.call("step", (BytesArg(bytes),))?;
        let (k, n) = (self.num_envs, self.num_envs * self.spec.obs_dim);
        let flags = |off: usize| {
            buf[n + off * k..n + (off + 1) * k].iter().map(|&x| x != 0.0).collect::<Vec<bool>>()
        };
        let batch = StepBatch {
            reward: buf[n..n + k].to_vec(),
            terminated: flags(1),
            truncated: flags(2),
            obs: buf[..n].to_vec(),
        };
        for i in 0..k {
            self.ended[i] |= batch.done(i);
        }
        Ok(batch)
    }

    /// The K environments' generators (dm_control's task `RandomState`s, a Gymnasium
    /// environment's `np_random`, which every reset draws the initial state from) as
    /// JSON; restored by [`VecEnv::set_rng_state`]. A custom environment whose generator
    /// is neither is recorded as unknown (`null`), and a resumed run's resets of it may
    /// differ.
    pub fn rng_state(&self) -> Result<String> {
        self.call_text("rng_state", ())
    }

    /// Sets the K generators to a state [`VecEnv::rng_state`] returned (of as many
    /// environments); call it between episodes.
    pub fn set_rng_state(&mut self, state: &str) -> Result<()> {
        self.call_text("set_rng_state", (state,)).map(|_| ())
    }

    /// Calls a method of the helper's `Batch` that returns a string.
    fn call_text<A>(&self, method: &str, args: A) -> Result<String>
    where
        A: for<'py> pyo3::call::PyCallArgs<'py>,
    {
        self.call_with(method, args, |py, out| {
            out.extract::<String>().map_err(|e| python::py_err(py, &self.spec.task, e))
        })
    }

    /// Calls a method of the helper's `Batch`; `read` takes what it returned.
    fn call_with<A, R>(
        &self,
        method: &str,
        args: A,
        read: impl for<'py> FnOnce(Python<'py>, &Bound<'py, PyAny>) -> Result<R>,
    ) -> Result<R>
    where
        A: for<'py> pyo3::call::PyCallArgs<'py>,
    {
        python::with_gil(|py| {
            let out = self
                .batch
                .bind(py)
                .call_method1(method, args)
                .map_err(|e| python::py_err(py, &self.spec.task, e))?;
            read(py, &out)
        })
    }

    /// Renders env `env_index`'s current state from camera 0.
    pub fn render(&self, env_index: usize, height: usize, width: usize) -> Result<Frame> {
        self.render_camera(env_index, height, width, 0)
    }

    /// Renders env `env_index`'s current state from camera `camera_id` (MuJoCo's
    /// numbering; -1 is the free camera). For a Gymnasium task camera 0 is the task's
    /// own default view; a custom environment renders what its `render()` gives (at its
    /// own size when it is not a MuJoCo environment of Gymnasium).
    pub fn render_camera(
        &self,
        env_index: usize,
        height: usize,
        width: usize,
        camera_id: i32,
    ) -> Result<Frame> {
        if env_index >= self.num_envs || height == 0 || width == 0 {
            return Err(ActorError::EnvUsage(format!(
                "render(env {env_index}, {height}x{width}): need env < {} and a non-empty size",
                self.num_envs
            )));
        }
        let task = &self.spec.task;
        let (h, w, rgb) = python::with_gil(|py| {
            let out = self
                .batch
                .bind(py)
                .call_method1("render", (env_index, height, width, camera_id))
                .map_err(|e| render_err(py, task, e))?;
            let (h, w, bytes): (usize, usize, Bound<'_, PyAny>) =
                out.extract().map_err(|e| python::py_err(py, task, e))?;
            let bytes = bytes.cast::<PyBytes>().map_err(|e| python::py_err(py, task, e.into()))?;
            Ok((h, w, bytes.as_bytes().to_vec()))
        })?;
        if rgb.len() != h * w * 3 || h == 0 || w == 0 {
            return Err(ActorError::Python {
                task: task.clone(),
                message: format!("rendered {} bytes, expected {h}x{w}x3", rgb.len()),
            });
        }
        Ok(Frame { height: h, width: w, rgb })
    }

    /// Calls a method of the helper's `Batch` and copies its float32 buffer out.
    fn call<A>(&self, method: &str, args: A) -> Result<Vec<f32>>
    where
        A: for<'py> pyo3::call::PyCallArgs<'py>,
    {
        let task = &self.spec.task;
        let k = self.num_envs;
        let want = k * self.spec.obs_dim + 3 * k;
        self.call_with(method, args, |py, out| {
            let buf = PyBuffer::<f32>::get(out).map_err(|e| python::py_err(py, task, e))?;
            if buf.item_count() != want {
                return Err(ActorError::Python {
                    task: task.clone(),
                    message: format!(
                        "step buffer has {} values, expected {want}",
                        buf.item_count()
                    ),
                });
            }
            buf.to_vec(py).map_err(|e| python::py_err(py, task, e))
        })
    }

    /// Length, NaN and bounds of a batch of actions.
    fn check_actions(&self, actions: &[f32]) -> Result<()> {
        let s = &self.spec;
        if actions.len() != self.num_envs * s.action_dim {
            return Err(ActorError::InvalidAction(format!(
                "{}: got {} action values, expected {} envs x {} = {}",
                s.task,
                actions.len(),
                self.num_envs,
                s.action_dim,
                self.num_envs * s.action_dim
            )));
        }
        for (j, &a) in actions.iter().enumerate() {
            let d = j % s.action_dim;
            let (lo, hi) = (s.action_low[d], s.action_high[d]);
            if !(lo..=hi).contains(&a) {
                return Err(ActorError::InvalidAction(format!(
                    "{}: env {} action[{d}] = {a} is outside the bounds [{lo}, {hi}] (a policy must \
                     produce in-bounds, finite actions)",
                    s.task,
                    j / s.action_dim
                )));
            }
        }
        Ok(())
    }
}

impl BatchEnv for VecEnv {
    fn spec(&self) -> &TaskSpec {
        &self.spec
    }

    fn num_envs(&self) -> usize {
        self.num_envs
    }

    fn reset(&mut self) -> Result<Vec<f32>, EnvError> {
        Ok(VecEnv::reset(self)?)
    }

    fn reset_some(&mut self, which: &[usize]) -> Result<Vec<f32>, EnvError> {
        Ok(VecEnv::reset_some(self, which)?)
    }

    fn step(&mut self, actions: &[f32]) -> Result<StepBatch, EnvError> {
        Ok(VecEnv::step(self, actions)?)
    }

    fn rng_state(&self) -> Result<Option<String>, EnvError> {
        Ok(Some(VecEnv::rng_state(self)?))
    }

    fn set_rng_state(&mut self, state: &str) -> Result<(), EnvError> {
        Ok(VecEnv::set_rng_state(self, state)?)
    }
}

/// Bytes handed to Python as `bytes`.
struct BytesArg(Vec<u8>);

impl<'py> IntoPyObject<'py> for BytesArg {
    type Target = PyBytes;
    type Output = Bound<'py, PyBytes>;
    type Error = std::convert::Infallible;
    fn into_pyobject(self, py: Python<'py>) -> Result<Self::Output, Self::Error> {
        Ok(PyBytes::new(py, &self.0))
    }
}

/// A render failure, with the set-up hint when no OpenGL backend is available.
fn render_err(py: Python<'_>, task: &str, e: PyErr) -> ActorError {
    let mut message = python::format_py_err(py, &e);
    if message.contains("OpenGL") || message.contains("OSMesa") || message.contains("EGL") {
        message.push_str(
            "\nheadless rendering needs OSMesa (CPU) or EGL (GPU): run `scripts/setup`, or set MUJOCO_GL",
        );
    }
    ActorError::Python { task: task.into(), message }
}
