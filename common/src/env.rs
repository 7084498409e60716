//! The environment side that the learner and the actors share: the [`BatchEnv`] trait
//! (K environments of one task stepped in lockstep; the actor crate implements it over
//! dm_control, Gymnasium and custom Python environments), the seeds of a run's
//! environments ([`env_seed`]), and the one evaluation routine that the synchronous
//! trainer, `iqrl eval` and the eval actor run ([`run_episodes`], [`mean_std`]).
//!
//! Episodes of the K environments need not end together: dm_control's all run to the
//! same time limit, but a Gymnasium task ends when its robot falls. An environment whose
//! episode has ended is *parked* until it is reset: a batch step leaves it alone (its row
//! repeats the final observation, with reward 0 and neither flag set), so a caller can
//! run every episode to its own end (evaluation, the synchronous trainer) or restart the
//! ended ones at once ([`BatchEnv::reset_some`], the distributed actors).

use crate::task_spec::TaskSpec;

/// An error of an environment or of the policy driving it, boxed so that the learner
/// needs to know nothing of the implementation's own error type.
pub type EnvError = Box<dyn std::error::Error + Send + Sync>;

/// One batch step of K environments.
#[derive(Debug, Clone, PartialEq)]
pub struct StepBatch {
    /// Next observations, `K * obs_dim`, row-major (env `i` is row `i`).
    pub obs: Vec<f32>,
    /// Reward summed over the repeated env steps, one per env (0 for a parked env).
    pub reward: Vec<f32>,
    /// The episode reached a terminal state (no bootstrap from the next observation).
    pub terminated: Vec<bool>,
    /// The episode hit its time limit (the next observation is bootstrapped from).
    /// Gymnasium may set both flags on one step; terminated is what counts then.
    pub truncated: Vec<bool>,
}

impl StepBatch {
    /// Whether env `i`'s episode ended (either way).
    pub fn done(&self, i: usize) -> bool {
        self.terminated[i] || self.truncated[i]
    }
}

/// K environments of one task stepped in lockstep: the caller acts for all K rows at
/// once and steps them. An env whose episode ended is parked until [`BatchEnv::reset`]
/// (all K) or [`BatchEnv::reset_some`] starts it again (module docs).
pub trait BatchEnv {
    /// The task's spec.
    fn spec(&self) -> &TaskSpec;
    /// K.
    fn num_envs(&self) -> usize;
    /// Starts a new episode in every env; the first observations, `K * obs_dim`.
    fn reset(&mut self) -> Result<Vec<f32>, EnvError>;
    /// Starts a new episode in the envs `which` (increasing indices) only; their first
    /// observations, `which.len() * obs_dim`, in that order. The others go on.
    fn reset_some(&mut self, which: &[usize]) -> Result<Vec<f32>, EnvError>;
    /// Steps every env whose episode goes on with its row of `actions` (`K *
    /// action_dim`, within the bounds; a parked env's row is ignored), each action
    /// repeated `spec().action_repeat` times. An error when every episode has ended.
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
/// Each episode runs to its own end (an ended env is parked while the others go on);
/// with dm_control's fixed time limit all K end on the same step. `after_step` runs
/// after the reset and after every step with which envs' episodes have ended (`iqrl
/// eval` renders its video frames of env 0 there until its episode ends).
pub fn run_episodes<E: BatchEnv>(
    env: &mut E,
    mut policy: impl FnMut(&[f32]) -> Result<Vec<f32>, EnvError>,
    mut after_step: impl FnMut(&E, &[bool]) -> Result<(), EnvError>,
) -> Result<Vec<f64>, EnvError> {
    let k = env.num_envs();
    let mut returns = vec![0f64; k];
    let mut ended = vec![false; k];
    let mut obs = env.reset()?;
    after_step(env, &ended)?;
    loop {
        let actions = policy(&obs)?;
        let step = env.step(&actions)?;
        for i in 0..k {
            if !ended[i] {
                returns[i] += f64::from(step.reward[i]);
                ended[i] = step.done(i);
            }
        }
        after_step(env, &ended)?;
        if ended.iter().all(|&e| e) {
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

    /// Envs whose reward is the action; env `i`'s episode ends after `len[i]` steps,
    /// terminated where `terminal[i]`, else truncated; ended envs are parked.
    struct Counter {
        spec: TaskSpec,
        t: Vec<usize>,
        len: Vec<usize>,
        terminal: Vec<bool>,
    }

    impl BatchEnv for Counter {
        fn spec(&self) -> &TaskSpec {
            &self.spec
        }
        fn num_envs(&self) -> usize {
            self.len.len()
        }
        fn reset(&mut self) -> Result<Vec<f32>, EnvError> {
            self.t.iter_mut().for_each(|t| *t = 0);
            Ok(vec![0.0; self.len.len() * self.spec.obs_dim])
        }
        fn reset_some(&mut self, which: &[usize]) -> Result<Vec<f32>, EnvError> {
            which.iter().for_each(|&i| self.t[i] = 0);
            Ok(vec![0.0; which.len() * self.spec.obs_dim])
        }
        fn step(&mut self, actions: &[f32]) -> Result<StepBatch, EnvError> {
            let k = self.len.len();
            let mut b = StepBatch {
                obs: Vec::new(),
                reward: vec![0.0; k],
                terminated: vec![false; k],
                truncated: vec![false; k],
            };
            // One action value per env (the test's tasks have one action dimension).
            for (i, &a) in actions.iter().take(k).enumerate() {
                if self.t[i] < self.len[i] {
                    self.t[i] += 1;
                    b.reward[i] = a;
                    let end = self.t[i] == self.len[i];
                    b.terminated[i] = end && self.terminal[i];
                    b.truncated[i] = end && !self.terminal[i];
                }
                b.obs.extend(std::iter::repeat_n(self.t[i] as f32, self.spec.obs_dim));
            }
            Ok(b)
        }
    }

    #[test]
    fn run_episodes_sums_each_envs_rewards_to_the_episode_end() {
        let spec = TaskSpec::of("cartpole-balance", 2).unwrap();
        let mut env = Counter { spec, t: vec![0; 2], len: vec![4, 4], terminal: vec![false; 2] };
        let mut frames = 0;
        let returns = run_episodes(
            &mut env,
            |obs| Ok(vec![1.0 + obs[0], 0.5]),
            |_, _| {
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

    #[test]
    fn run_episodes_runs_each_episode_to_its_own_end() {
        // Env 1 terminates after 2 steps, env 0 is truncated after 5, env 2 terminates
        // after 3: every return counts its own episode's steps, none is cut at the first
        // end, and the policy never sees a parked env's reward.
        let spec = TaskSpec::of("cartpole-balance", 2).unwrap();
        let od = spec.obs_dim;
        let mut env =
            Counter { spec, t: vec![0; 3], len: vec![5, 2, 3], terminal: vec![false, true, true] };
        let mut seen = Vec::new();
        let returns = run_episodes(
            &mut env,
            |_| Ok(vec![1.0, 10.0, 100.0]),
            |_, ended| {
                seen.push(ended.to_vec());
                Ok(())
            },
        )
        .unwrap();
        assert_eq!(returns, vec![5.0, 20.0, 300.0]);
        assert_eq!(seen.len(), 6, "the reset and five steps, until the longest episode ends");
        assert_eq!(seen[2], vec![false, true, false]);
        assert_eq!(seen[3], vec![false, true, true]);
        assert_eq!(env.step(&[1.0; 3]).unwrap().obs[od], 2.0, "env 1 stays parked");
    }
}
