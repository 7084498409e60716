//! [`TaskSpec`]: everything the learner, the actors and the tools need to know about a
//! task's shape, in one type: observation and action sizes, action bounds, episode
//! length, action repeat and the observation keys in flattening order.
//!
//! [`TaskSpec::of`] reads it from the static table of dm_control's specs
//! ([`crate::task_table`]), so nothing here needs Python; the actor builds the same
//! type from live dm_control (`iqrl_actor::env::describe`), and its spec test checks
//! that the two agree for every task.

use serde::Serialize;

use crate::error::{CommonError, Result};
use crate::task_table::{Bounds, TaskEntry};
use crate::tasks;

/// The shape of one task at one action repeat.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct TaskSpec {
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
    /// dm_control's episode length in env steps (`None`: no time limit, the two `lqr`
    /// tasks, which end only on termination).
    pub episode_env_steps: Option<u64>,
    /// Env steps per agent step.
    pub action_repeat: u32,
    /// Observation keys in flattening order, with their shapes.
    pub obs_keys: Vec<(String, Vec<usize>)>,
}

impl TaskSpec {
    /// The spec of `task` (a user-facing or dm_control name, see [`tasks::find`]) at
    /// `action_repeat`, from the static table.
    pub fn of(task: &str, action_repeat: u32) -> Result<Self> {
        let t = tasks::find(task)?;
        let entry = tasks::entry(&t);
        Self::from_layout(
            &t.name,
            entry.obs.iter().map(|(k, s)| (k.to_string(), s.to_vec())).collect(),
            bounds(entry),
            entry.env_steps,
            action_repeat,
        )
    }

    /// A spec from its parts; the sizes follow from the layout and the bounds. Refuses
    /// an action repeat of 0 and bounds of different lengths.
    pub fn from_layout(
        task: &str,
        obs_keys: Vec<(String, Vec<usize>)>,
        (action_low, action_high): (Vec<f32>, Vec<f32>),
        episode_env_steps: Option<u64>,
        action_repeat: u32,
    ) -> Result<Self> {
        if action_repeat == 0 {
            return Err(CommonError::Config(
                "`train.action_repeat`: must be at least 1 (env steps per agent step)".into(),
            ));
        }
        if action_low.len() != action_high.len() {
            return Err(CommonError::Config(format!(
                "{task}: {} lower but {} upper action bounds",
                action_low.len(),
                action_high.len()
            )));
        }
        Ok(Self {
            task: task.to_string(),
            obs_dim: obs_keys.iter().map(|(_, s)| s.iter().product::<usize>()).sum(),
            action_dim: action_low.len(),
            action_low,
            action_high,
            episode_env_steps,
            action_repeat,
            obs_keys,
        })
    }

    /// Agent steps per episode: `ceil(env steps / action repeat)`, 500 for dm_control's
    /// 1000 env steps at repeat 2; `None` without a time limit.
    pub fn episode_agent_steps(&self) -> Option<u64> {
        self.episode_env_steps.map(|n| n.div_ceil(u64::from(self.action_repeat)))
    }
}

/// The bounds of an entry as two vectors of `action_dim` values.
fn bounds(e: &TaskEntry) -> (Vec<f32>, Vec<f32>) {
    match e.bounds {
        Bounds::Uniform(lo, hi) => (vec![lo; e.action_dim], vec![hi; e.action_dim]),
        Bounds::PerDimension(lo, hi) => (lo.to_vec(), hi.to_vec()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::task_table::TASKS;

    #[test]
    fn sizes_follow_from_the_table() {
        let w = TaskSpec::of("walker-walk", 2).unwrap();
        assert_eq!((w.obs_dim, w.action_dim, w.episode_agent_steps()), (24, 6, Some(500)));
        assert_eq!(w.obs_keys[1], ("height".to_string(), vec![]));
        let c = TaskSpec::of("ball_in_cup-catch", 3).unwrap();
        assert_eq!((c.task.as_str(), c.episode_agent_steps()), ("cup-catch", Some(334)));
        let q = TaskSpec::of("quadruped-run", 2).unwrap();
        assert_eq!((q.action_low[2], q.action_high[1]), (-0.8, 1.1));
        assert_eq!(TaskSpec::of("lqr-lqr-2-1", 2).unwrap().episode_agent_steps(), None);
    }

    #[test]
    fn every_table_entry_is_consistent() {
        for e in TASKS {
            let (lo, hi) = bounds(e);
            assert_eq!((lo.len(), hi.len()), (e.action_dim, e.action_dim), "{}", e.task);
            assert!(lo.iter().zip(&hi).all(|(l, h)| l < h), "{}-{}", e.domain, e.task);
        }
    }

    #[test]
    fn bad_input_is_refused_by_name() {
        let e = TaskSpec::of("walker-wlak", 2).unwrap_err().to_string();
        assert!(e.contains("walker-walk"), "{e}");
        let e = TaskSpec::of("walker-walk", 0).unwrap_err().to_string();
        assert!(e.contains("action_repeat"), "{e}");
    }
}
