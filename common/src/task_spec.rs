//! [`TaskSpec`]: everything the learner, the actors and the tools need to know about a
//! task's shape, in one type: observation and action sizes, action bounds, episode
//! length, action repeat and the observation keys in flattening order.
//!
//! [`TaskSpec::of`] reads it from the static tables of dm_control's and Gymnasium's
//! specs ([`crate::task_table`], [`crate::gym_table`]), so nothing here needs Python;
//! the actor builds the same type from the live environments
//! (`iqrl_actor::env::describe`), and its spec tests check that the two agree for every
//! task. A custom environment (`py:`) has no table entry: its sizes come from the run's
//! config (`[custom_env]`, filled by a probe of the environment), read by
//! [`TaskSpec::of_config`].

use serde::Serialize;

use crate::config::Config;
use crate::error::{CommonError, Result};
use crate::task_table::Bounds;
use crate::tasks::{self, Source};

/// The one observation key of an environment with a flat array observation.
pub const FLAT_OBS_KEY: &str = "observation";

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
    /// The episode's time limit in env steps (`None`: no time limit, as dm_control's
    /// two `lqr` tasks, which end only on termination).
    pub episode_env_steps: Option<u64>,
    /// Env steps per agent step.
    pub action_repeat: u32,
    /// Observation keys in flattening order, with their shapes.
    pub obs_keys: Vec<(String, Vec<usize>)>,
}

impl TaskSpec {
    /// The spec of `task` (a user-facing or dm_control name or a `gym:` id, see
    /// [`tasks::find`]) at `action_repeat`, from the static tables. A custom (`py:`)
    /// environment has no entry: [`TaskSpec::of_config`] reads its spec.
    pub fn of(task: &str, action_repeat: u32) -> Result<Self> {
        let t = tasks::find(task)?;
        match t.source {
            Source::DmControl => {
                let entry = tasks::entry(&t);
                Self::from_layout(
                    &t.name,
                    entry.obs.iter().map(|(k, s)| (k.to_string(), s.to_vec())).collect(),
                    bounds(entry.bounds, entry.action_dim),
                    entry.env_steps,
                    action_repeat,
                )
            }
            Source::Gym => {
                let e = crate::gym_table::find(&t.task).expect("find resolved it");
                Self::from_layout(
                    &t.name,
                    vec![(FLAT_OBS_KEY.to_string(), vec![e.obs_dim])],
                    bounds(e.bounds, e.action_dim),
                    Some(e.env_steps),
                    action_repeat,
                )
            }
            Source::Python => Err(CommonError::Config(format!(
                "task `{}`: the sizes of a custom environment are not in any table; they \
                 come from the run config's [custom_env] section (`iqrl train`, `iqrl local` \
                 and `iqrl learner` with Python fill it by loading the environment once; \
                 `iqrl tasks --probe {}` prints it for a learner without Python)",
                t.name, t.name
            ))),
        }
    }

    /// The spec of the task `cfg` trains, at its action repeat: from the tables, or
    /// for a custom environment from `cfg.custom_env`.
    pub fn of_config(cfg: &Config) -> Result<Self> {
        let (task, repeat) = (&cfg.train.task, cfg.train.action_repeat);
        let t = tasks::find(task)?;
        if t.source != Source::Python {
            return Self::of(task, repeat);
        }
        let c = &cfg.custom_env;
        if c.obs_dim == 0 {
            return Self::of(task, repeat);
        }
        let f32s = |v: &[f64]| v.iter().map(|&x| x as f32).collect::<Vec<f32>>();
        Self::from_layout(
            &t.name,
            vec![(FLAT_OBS_KEY.to_string(), vec![c.obs_dim])],
            (f32s(&c.action_low), f32s(&c.action_high)),
            (c.episode_env_steps > 0).then_some(c.episode_env_steps),
            repeat,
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

/// Bounds as two vectors of `action_dim` values.
fn bounds(b: Bounds, action_dim: usize) -> (Vec<f32>, Vec<f32>) {
    match b {
        Bounds::Uniform(lo, hi) => (vec![lo; action_dim], vec![hi; action_dim]),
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
            let (lo, hi) = bounds(e.bounds, e.action_dim);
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

    #[test]
    fn gym_sizes_follow_from_their_table() {
        let h = TaskSpec::of("gym:Hopper-v5", 1).unwrap();
        assert_eq!((h.obs_dim, h.action_dim, h.episode_agent_steps()), (11, 3, Some(1000)));
        assert_eq!(h.obs_keys, vec![(FLAT_OBS_KEY.to_string(), vec![11])]);
        let p = TaskSpec::of("gym:InvertedPendulum-v5", 1).unwrap();
        assert_eq!((p.action_low.clone(), p.action_high.clone()), (vec![-3.0], vec![3.0]));
        for e in crate::gym_table::GYM_TASKS {
            let (lo, hi) = bounds(e.bounds, e.action_dim);
            assert!(lo.iter().zip(&hi).all(|(l, h)| l < h), "{}", e.id);
        }
    }

    #[test]
    fn custom_sizes_come_from_the_config() {
        let mut cfg = Config::default();
        cfg.train.task = "py:my_envs:make".into();
        let e = TaskSpec::of_config(&cfg).unwrap_err().to_string();
        assert!(
            e.contains("[custom_env]") && e.contains("iqrl tasks --probe py:my_envs:make"),
            "{e}"
        );
        cfg.custom_env.obs_dim = 5;
        cfg.custom_env.action_low = vec![-2.0, -1.0];
        cfg.custom_env.action_high = vec![2.0, 0.5];
        cfg.custom_env.episode_env_steps = 200;
        let s = TaskSpec::of_config(&cfg).unwrap();
        assert_eq!((s.obs_dim, s.action_dim, s.episode_agent_steps()), (5, 2, Some(100)));
        assert_eq!((s.task.as_str(), s.action_high.clone()), ("py:my_envs:make", vec![2.0, 0.5]));
        // Other tasks ignore the section and read the tables.
        cfg.train.task = "walker-walk".into();
        assert_eq!(TaskSpec::of_config(&cfg).unwrap(), TaskSpec::of("walker-walk", 2).unwrap());
    }
}
