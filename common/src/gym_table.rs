//! The MuJoCo tasks of Gymnasium 1.4.0 (`gymnasium[mujoco]`, the `-v5` versions) with
//! what their spaces say: observation size, action size and bounds, and the time limit
//! of their registration (`spec.max_episode_steps`), so that the learner knows a gym
//! task's sizes without Python. The actor crate's test (`actor/tests/env_gym.rs`) checks
//! every entry against `gymnasium.make` and, on a mismatch, prints what Gymnasium gives.
//!
//! The presets beside the sizes are ours, not the paper's (it trains on dm_control
//! only): action repeat 1 (the tasks already skip 2 to 5 MuJoCo frames a step, and
//! Gymnasium results are reported without repeat), n-step 1, the tier of the
//! exploration decay, and the warm-up and evaluation cadence in episodes, larger for
//! the tasks whose random episodes end within a few dozen steps (Hopper falls after
//! about 20, Ant and Humanoid after a few dozen), so that the warm-up holds a few thousand transitions and an evaluation
//! does not come every few hundred steps. None of these is tuned.

use crate::task_table::Bounds;
use crate::tasks::Tier;

/// One Gymnasium task and our preset for it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GymEntry {
    /// Gymnasium id, e.g. `Hopper-v5`.
    pub id: &'static str,
    /// Length of the (flat `Box`) observation.
    pub obs_dim: usize,
    /// Length of the action vector.
    pub action_dim: usize,
    /// Action bounds (float32, as the `Box` holds them).
    pub bounds: Bounds,
    /// The registered time limit in env steps.
    pub env_steps: u64,
    /// Whether an episode can end in a terminal state before the time limit.
    pub terminates: bool,
    /// Tier of the exploration decay (ours).
    pub tier: Tier,
    /// `train.random_episodes` (ours).
    pub random_episodes: u32,
    /// `train.eval_every_episodes` (ours).
    pub eval_every_episodes: u32,
}

/// Humanoid's actuators: +-0.4 as float32.
const HUMANOID_BOUNDS: Bounds = Bounds::Uniform(-0.4, 0.4);
const UNIT: Bounds = Bounds::Uniform(-1.0, 1.0);

#[allow(clippy::too_many_arguments)]
const fn gym(
    id: &'static str,
    obs_dim: usize,
    action_dim: usize,
    bounds: Bounds,
    env_steps: u64,
    terminates: bool,
    tier: Tier,
    (random_episodes, eval_every_episodes): (u32, u32),
) -> GymEntry {
    GymEntry {
        id,
        obs_dim,
        action_dim,
        bounds,
        env_steps,
        terminates,
        tier,
        random_episodes,
        eval_every_episodes,
    }
}

/// Warm-up and evaluation cadence of tasks whose episodes run to the limit: as on
/// dm_control.
const LONG: (u32, u32) = (10, 10);
/// Of tasks whose random episodes last a few dozen steps.
const SHORT: (u32, u32) = (200, 50);
/// Of the two pendulums, whose random episodes last 4 to 12 steps and which are learnt
/// within a few dozen episodes.
const PENDULUM: (u32, u32) = (50, 20);

/// The table, in alphabetical order of the ids.
pub const GYM_TASKS: &[GymEntry] = &[
    gym("Ant-v5", 105, 8, UNIT, 1000, true, Tier::Hard, SHORT),
    gym("HalfCheetah-v5", 17, 6, UNIT, 1000, false, Tier::Medium, LONG),
    gym("Hopper-v5", 11, 3, UNIT, 1000, true, Tier::Medium, SHORT),
    gym("Humanoid-v5", 348, 17, HUMANOID_BOUNDS, 1000, true, Tier::Hard, SHORT),
    gym("HumanoidStandup-v5", 348, 17, HUMANOID_BOUNDS, 1000, false, Tier::Hard, LONG),
    gym("InvertedDoublePendulum-v5", 9, 1, UNIT, 1000, true, Tier::Easy, PENDULUM),
    gym("InvertedPendulum-v5", 4, 1, Bounds::Uniform(-3.0, 3.0), 1000, true, Tier::Easy, PENDULUM),
    gym("Pusher-v5", 23, 7, Bounds::Uniform(-2.0, 2.0), 100, false, Tier::Medium, (50, 50)),
    gym("Reacher-v5", 10, 2, UNIT, 50, false, Tier::Easy, (50, 50)),
    gym("Swimmer-v5", 8, 2, UNIT, 1000, false, Tier::Medium, LONG),
    gym("Walker2d-v5", 17, 6, UNIT, 1000, true, Tier::Medium, SHORT),
];

/// The entry of a Gymnasium id, compared case-insensitively.
pub fn find(id: &str) -> Option<&'static GymEntry> {
    GYM_TASKS.iter().find(|e| e.id.eq_ignore_ascii_case(id))
}
