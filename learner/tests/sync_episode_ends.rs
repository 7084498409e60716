//! The synchronous trainer over K environments whose episodes end at different steps,
//! some by termination (as Gymnasium's do): every episode runs to its own end, in
//! training and in evaluation, the counters count only the steps taken, and the
//! updates follow the transitions collected. The environments are a scripted
//! [`BatchEnv`] (reward 1 a step, known episode lengths), so the expected numbers are
//! exact.

mod support;

use iqrl_common::config::Config;
use iqrl_common::env::{BatchEnv, EnvError, StepBatch};
use iqrl_common::rundir::RunDir;
use iqrl_common::TaskSpec;
use iqrl_learner::sync_trainer::SyncTrainer;

/// K envs of cartpole-balance's shape; env `i`'s episodes last `len[i]` agent steps and
/// end terminated where `terminal[i]`, else truncated. Reward 1 a step; parked after the
/// end, as the actors' environments are.
struct Scripted {
    spec: TaskSpec,
    t: Vec<usize>,
    len: Vec<usize>,
    terminal: Vec<bool>,
    steps_taken: usize,
}

impl Scripted {
    fn new(len: &[usize], terminal: &[bool]) -> Self {
        Self {
            spec: TaskSpec::of("cartpole-balance", 2).unwrap(),
            t: vec![usize::MAX; len.len()],
            len: len.to_vec(),
            terminal: terminal.to_vec(),
            steps_taken: 0,
        }
    }

    fn obs(&self, i: usize) -> Vec<f32> {
        let x = (self.t[i] as f32) / 10.0;
        (0..self.spec.obs_dim).map(|j| x + j as f32 * 0.1).collect()
    }
}

impl BatchEnv for Scripted {
    fn spec(&self) -> &TaskSpec {
        &self.spec
    }
    fn num_envs(&self) -> usize {
        self.len.len()
    }
    fn reset(&mut self) -> Result<Vec<f32>, EnvError> {
        let all: Vec<usize> = (0..self.len.len()).collect();
        self.reset_some(&all)
    }
    fn reset_some(&mut self, which: &[usize]) -> Result<Vec<f32>, EnvError> {
        which.iter().for_each(|&i| self.t[i] = 0);
        Ok(which.iter().flat_map(|&i| self.obs(i)).collect())
    }
    fn step(&mut self, actions: &[f32]) -> Result<StepBatch, EnvError> {
        let k = self.len.len();
        assert_eq!(actions.len(), k * self.spec.action_dim);
        if self.t.iter().zip(&self.len).all(|(t, l)| t >= l) {
            return Err("stepped after every episode ended".into());
        }
        let mut b = StepBatch {
            obs: Vec::new(),
            reward: vec![0.0; k],
            terminated: vec![false; k],
            truncated: vec![false; k],
        };
        for i in 0..k {
            if self.t[i] < self.len[i] {
                self.t[i] += 1;
                self.steps_taken += 1;
                b.reward[i] = 1.0;
                let end = self.t[i] == self.len[i];
                b.terminated[i] = end && self.terminal[i];
                b.truncated[i] = end && !self.terminal[i];
            }
            b.obs.extend(self.obs(i));
        }
        Ok(b)
    }
}

#[test]
fn episodes_of_different_lengths_each_run_to_their_own_end() {
    let _g = support::lock();
    let mut cfg: Config = support::small_cfg();
    cfg.train.task = "cartpole-balance".into();
    cfg.system.device = "cpu".into();
    cfg.system.envs_per_actor = 3;
    cfg.train.random_episodes = 3; // the first round
    cfg.train.eval_every_episodes = 3;
    cfg.train.checkpoint_every_episodes = 0;
    cfg.train.checkpoint_every_minutes = 0.0;
    // Two rounds of 3 episodes of 4 + 9 + 6 = 19 agent steps = 38 env steps each.
    cfg.train.env_steps = 76;
    cfg.td3.batch_size = 8;
    let dir = tempfile::tempdir().unwrap();
    let run = RunDir::create(&cfg, Some(&dir.path().join("run"))).unwrap();
    let train = Scripted::new(&[4, 9, 6], &[true, false, true]);
    let eval = Scripted::new(&[2, 5, 8, 3], &[true, true, false, true]);
    let mut trainer = SyncTrainer::new(cfg, run, train, eval).unwrap();
    let evals = trainer.run().unwrap();
    // Env steps count the steps taken, not K x the longest episode.
    assert_eq!(trainer.env_step(), 2 * 19 * 2);
    // One update per transition collected, from the last random round on: 19 + 19.
    assert_eq!(trainer.agent().updates(), 38);
    // Every evaluation sums each env's whole episode: returns 2, 5, 8, 3.
    assert_eq!(evals.len(), 3, "after each round, and of the final weights");
    for e in &evals {
        assert_eq!(e.return_mean, 4.5, "{e:?}");
        assert!((e.return_std - 2.291_287_8).abs() < 1e-6, "{e:?}");
    }
}
