//! The environment side that the learner and the actors share: the [`BatchEnv`] trait
//! (K environments of one task stepped in lockstep; the actor crate implements it over
//! dm_control), the seeds of a run's environments ([`env_seed`]), and the one
//! evaluation routine that the synchronous trainer, `iqrl eval` and the eval actor run
//! ([`run_episodes`], [`mean_std`]).

use crate::task_spec::TaskSpec;

/// An error of an environment or of the policy driving it, boxed so that the learner
/// needs to know nothing of the implementation's own error type.
pub type EnvError = Box<dyn std::error::Error + Send + Sync>;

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

/// K environments of one task stepped in lockstep: the caller acts for all K rows at
/// once, steps them, and resets all K after an episode end (dm_control's fixed time
/// limit makes all K end on the same step).
pub trait BatchEnv {
    /// The task's spec.
    fn spec(&self) -> &TaskSpec;
    /// K.
    fn num_envs(&self) -> usize;
    /// Starts a new episode in every env; the first observations, `K * obs_dim`.
    fn reset(&mut self) -> Result<Vec<f32>, EnvError>;
    /// Steps every env with its row of `actions` (`K * action_dim`, within the bounds),
    /// each action repeated `spec().action_repeat` times.
    fn step(&mut self, actions: &[f32]) -> Result<StepBatch, EnvError>;
    /// Between episodes: what the next resets depend on (the K environments' random
    /// generators), as text for a checkpoint; `None` when resets depend on nothing that
    /// changes (a resumed run then needs nothing restored).
    fn rng_state(&self) -> Result<Option<String>, EnvError> {
        Ok(None)
    }
    /// Restores what [`BatchEnv::rng_state`] returned, so that the next resets start the
    /// same episodes as they would have in the process that saved it.
    fn set_rng_state(&mut self, _state: &str) -> Result<(), EnvError> {
        Err("this environment keeps no generator state to restore".into())
    }
}

/// Actor id of the evaluation environments of the synchronous trainer and `iqrl eval`
/// in [`env_seed`] (the trainer's training environments are actor 0; the learner service
/// numbers its actors from 1).
pub const EVAL_ACTOR_ID: u64 = 1 << 20;

/// The seed of environment `env_index` of actor `actor_id` in the run seeded
/// `run_seed`: splitmix64 applied through the three in turn, so neighbouring ids give
/// unrelated streams. The top 32 bits are kept: numpy's `RandomState` (what
/// dm_control seeds from) takes seeds below 2^32.
pub fn env_seed(run_seed: u64, actor_id: u64, env_index: u64) -> u64 {
    let h = splitmix64(splitmix64(splitmix64(run_seed) ^ actor_id) ^ env_index);
    h >> 32
}

/// The seeds of `n` environments of actor `actor_id`.
pub fn env_seeds(run_seed: u64, actor_id: u64, n: usize) -> Vec<u64> {
    (0..n as u64).map(|i| env_seed(run_seed, actor_id, i)).collect()
}

/// One step of the splitmix64 generator (Steele, Lea, Flood 2014) as a hash.
fn splitmix64(x: u64) -> u64 {
    let mut z = x.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// One episode on each of `env`'s K environments in lockstep, acting with `policy`
/// (K observations, row-major, to K actions); returns the undiscounted return of each.
/// The episodes end together (dm_control's fixed time limit), so the first end closes
/// all K. `after_step` runs after the reset and after every step (`iqrl eval` renders
/// its video frames there).
pub fn run_episodes<E: BatchEnv>(
    env: &mut E,
    mut policy: impl FnMut(&[f32]) -> Result<Vec<f32>, EnvError>,
    mut after_step: impl FnMut(&E) -> Result<(), EnvError>,
) -> Result<Vec<f64>, EnvError> {
    let k = env.num_envs();
    let mut returns = vec![0f64; k];
    let mut obs = env.reset()?;
    after_step(env)?;
    loop {
        let actions = policy(&obs)?;
        let step = env.step(&actions)?;
        for (r, x) in returns.iter_mut().zip(&step.reward) {
            *r += f64::from(*x);
        }
        after_step(env)?;
        if (0..k).any(|i| step.done(i)) {
            return Ok(returns);
        }
        obs = step.obs;
    }
}

/// The return columns of an `eval.csv` row, in its order: `return_mean`, `return_std`,
/// `return_min`, `return_max`, `episodes` (the number of returns).
pub fn return_columns(returns: &[f64]) -> [(&'static str, f64); 5] {
    let (mean, std) = mean_std(returns);
    [
        ("return_mean", mean),
        ("return_std", std),
        ("return_min", returns.iter().cloned().fold(f64::INFINITY, f64::min)),
        ("return_max", returns.iter().cloned().fold(f64::NEG_INFINITY, f64::max)),
        ("episodes", returns.len() as f64),
    ]
}

/// Mean and population standard deviation (NaN for no values).
pub fn mean_std(xs: &[f64]) -> (f64, f64) {
    let n = xs.len() as f64;
    let mean = xs.iter().sum::<f64>() / n;
    let var = xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n;
    (mean, var.sqrt())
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
        assert_eq!(env_seeds(1, 2, 4)[3], env_seed(1, 2, 3));
    }

    /// Two envs whose reward is the action; the episode ends after `len` steps.
    struct Counter {
        spec: TaskSpec,
        t: usize,
        len: usize,
    }

    impl BatchEnv for Counter {
        fn spec(&self) -> &TaskSpec {
            &self.spec
        }
        fn num_envs(&self) -> usize {
            2
        }
        fn reset(&mut self) -> Result<Vec<f32>, EnvError> {
            self.t = 0;
            Ok(vec![0.0; 2 * self.spec.obs_dim])
        }
        fn step(&mut self, actions: &[f32]) -> Result<StepBatch, EnvError> {
            self.t += 1;
            let end = self.t == self.len;
            Ok(StepBatch {
                obs: vec![self.t as f32; 2 * self.spec.obs_dim],
                reward: actions.to_vec(),
                terminated: vec![false; 2],
                truncated: vec![end; 2],
            })
        }
    }

    #[test]
    fn run_episodes_sums_each_envs_rewards_to_the_episode_end() {
        let spec = TaskSpec::of("cartpole-balance", 2).unwrap();
        let mut env = Counter { spec, t: 0, len: 4 };
        let mut frames = 0;
        let returns = run_episodes(
            &mut env,
            |obs| Ok(vec![1.0 + obs[0], 0.5]),
            |_| {
                frames += 1;
                Ok(())
            },
        )
        .unwrap();
        // Env 0 gets 1, 2, 3, 4 (the observation is the step count); env 1 gets 0.5 each.
        assert_eq!(returns, vec![10.0, 2.0]);
        assert_eq!(frames, 5, "one after the reset, one per step");
        assert_eq!(mean_std(&[1.0, 3.0]), (2.0, 1.0));
    }
}
