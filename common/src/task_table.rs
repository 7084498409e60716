//! Every task of dm_control 1.0.52 (`suite.ALL_TASKS`, in its order) with what its specs
//! say: observation keys and shapes in flattening order, action size and bounds, and the
//! time limit in env steps. The values are dm_control's own (`env.observation_spec()`,
//! `env.action_spec()`, `env._step_limit` of `suite.load(domain, task)`), so the learner
//! knows a task's sizes without loading it; the actor crate's spec test
//! (`actor/tests/env_dm_control.rs`) checks every entry against live dm_control and, on a
//! mismatch, prints the entry dm_control gives.

/// Observation keys with their shapes, in the order dm_control's observation dict has them.
pub type Layout = &'static [(&'static str, &'static [usize])];

/// Action bounds of a task.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Bounds {
    /// The same `[low, high]` for every action dimension.
    Uniform(f32, f32),
    /// Per dimension.
    PerDimension(&'static [f32], &'static [f32]),
}

/// One task as dm_control's specs describe it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TaskEntry {
    /// dm_control domain, e.g. `ball_in_cup`.
    pub domain: &'static str,
    /// dm_control task within the domain, e.g. `catch`.
    pub task: &'static str,
    /// Observation layout.
    pub obs: Layout,
    /// Length of the action vector.
    pub action_dim: usize,
    /// Action bounds.
    pub bounds: Bounds,
    /// Episode length in env steps (`None`: no time limit; the episode ends only on a
    /// terminal state).
    pub env_steps: Option<u64>,
}

/// `[-1, 1]` in every dimension, as almost every task has it.
const UNIT: Bounds = Bounds::Uniform(-1.0, 1.0);
/// The `lqr` tasks' bounds (dm_control states +-1e10: in effect unbounded).
const LQR_BOUNDS: Bounds = Bounds::Uniform(-1e10, 1e10);
/// Quadruped's actuators: hip, knee and ankle of each leg have their own ranges.
const QUADRUPED_BOUNDS: Bounds = Bounds::PerDimension(
    &[-1.0, -1.0, -0.8, -1.0, -1.0, -0.8, -1.0, -1.0, -0.8, -1.0, -1.0, -0.8],
    &[1.0, 1.1, 0.8, 1.0, 1.1, 0.8, 1.0, 1.1, 0.8, 1.0, 1.1, 0.8],
);

/// Every dm_control task runs 1000 env steps but the two `lqr` ones.
const fn entry(
    domain: &'static str,
    task: &'static str,
    obs: Layout,
    action_dim: usize,
    bounds: Bounds,
) -> TaskEntry {
    TaskEntry { domain, task, obs, action_dim, bounds, env_steps: Some(1000) }
}

/// A task without a time limit.
const fn entry_without_limit(
    domain: &'static str,
    task: &'static str,
    obs: Layout,
    action_dim: usize,
    bounds: Bounds,
) -> TaskEntry {
    TaskEntry { domain, task, obs, action_dim, bounds, env_steps: None }
}

const ACROBOT: Layout = &[("orientations", &[4]), ("velocity", &[2])];
const BALL_IN_CUP: Layout = &[("position", &[4]), ("velocity", &[4])];
const CARTPOLE: Layout = &[("position", &[3]), ("velocity", &[2])];
const CARTPOLE_TWO_POLES: Layout = &[("position", &[5]), ("velocity", &[3])];
const CARTPOLE_THREE_POLES: Layout = &[("position", &[7]), ("velocity", &[4])];
const CHEETAH: Layout = &[("position", &[8]), ("velocity", &[9])];
const DOG: Layout = &[
    ("joint_angles", &[73]),
    ("joint_velocites", &[73]),
    ("torso_pelvis_height", &[2]),
    ("z_projection", &[9]),
    ("torso_com_velocity", &[3]),
    ("inertial_sensors", &[9]),
    ("foot_forces", &[12]),
    ("touch_sensors", &[4]),
    ("actuator_state", &[38]),
];
const DOG_FETCH: Layout = &[
    ("joint_angles", &[73]),
    ("joint_velocites", &[73]),
    ("torso_pelvis_height", &[2]),
    ("z_projection", &[9]),
    ("torso_com_velocity", &[3]),
    ("inertial_sensors", &[9]),
    ("foot_forces", &[12]),
    ("touch_sensors", &[4]),
    ("actuator_state", &[38]),
    ("ball_state", &[6]),
    ("target_position", &[3]),
];
const FINGER: Layout = &[("position", &[4]), ("velocity", &[3]), ("touch", &[2])];
const FINGER_TURN: Layout = &[
    ("position", &[4]),
    ("velocity", &[3]),
    ("touch", &[2]),
    ("target_position", &[2]),
    ("dist_to_target", &[]),
];
const FISH: Layout = &[("joint_angles", &[7]), ("upright", &[]), ("velocity", &[13])];
const FISH_SWIM: Layout =
    &[("joint_angles", &[7]), ("upright", &[]), ("target", &[3]), ("velocity", &[13])];
const HOPPER: Layout = &[("position", &[6]), ("velocity", &[7]), ("touch", &[2])];
const HUMANOID: Layout = &[
    ("joint_angles", &[21]),
    ("head_height", &[]),
    ("extremities", &[12]),
    ("torso_vertical", &[3]),
    ("com_velocity", &[3]),
    ("velocity", &[27]),
];
const HUMANOID_RUN_PURE_STATE: Layout = &[("position", &[28]), ("velocity", &[27])];
const HUMANOID_CMU: Layout = &[
    ("joint_angles", &[56]),
    ("head_height", &[]),
    ("extremities", &[12]),
    ("torso_vertical", &[3]),
    ("com_velocity", &[3]),
    ("velocity", &[62]),
];
const POINT_2D: Layout = &[("position", &[2]), ("velocity", &[2])];
const POINT_6D: Layout = &[("position", &[6]), ("velocity", &[6])];
const MANIPULATOR: Layout = &[
    ("arm_pos", &[8, 2]),
    ("arm_vel", &[8]),
    ("touch", &[5]),
    ("hand_pos", &[4]),
    ("object_pos", &[4]),
    ("object_vel", &[3]),
    ("target_pos", &[4]),
];
const PENDULUM: Layout = &[("orientation", &[2]), ("velocity", &[1])];
const QUADRUPED: Layout = &[
    ("egocentric_state", &[44]),
    ("torso_velocity", &[3]),
    ("torso_upright", &[]),
    ("imu", &[6]),
    ("force_torque", &[24]),
];
const QUADRUPED_ESCAPE: Layout = &[
    ("egocentric_state", &[44]),
    ("torso_velocity", &[3]),
    ("torso_upright", &[]),
    ("imu", &[6]),
    ("force_torque", &[24]),
    ("origin", &[3]),
    ("rangefinder", &[20]),
];
const QUADRUPED_FETCH: Layout = &[
    ("egocentric_state", &[44]),
    ("torso_velocity", &[3]),
    ("torso_upright", &[]),
    ("imu", &[6]),
    ("force_torque", &[24]),
    ("ball_state", &[9]),
    ("target_position", &[3]),
];
const REACHER: Layout = &[("position", &[2]), ("to_target", &[2]), ("velocity", &[2])];
const STACKER_2: Layout = &[
    ("arm_pos", &[8, 2]),
    ("arm_vel", &[8]),
    ("touch", &[5]),
    ("hand_pos", &[4]),
    ("box_pos", &[2, 4]),
    ("box_vel", &[6]),
    ("target_pos", &[2]),
];
const STACKER_4: Layout = &[
    ("arm_pos", &[8, 2]),
    ("arm_vel", &[8]),
    ("touch", &[5]),
    ("hand_pos", &[4]),
    ("box_pos", &[4, 4]),
    ("box_vel", &[12]),
    ("target_pos", &[2]),
];
const SWIMMER6: Layout = &[("joints", &[5]), ("to_target", &[2]), ("body_velocities", &[18])];
const SWIMMER15: Layout = &[("joints", &[14]), ("to_target", &[2]), ("body_velocities", &[45])];
const WALKER: Layout = &[("orientations", &[14]), ("height", &[]), ("velocity", &[9])];

/// The table, in `suite.ALL_TASKS` order.
pub const TASKS: &[TaskEntry] = &[
    entry("acrobot", "swingup", ACROBOT, 1, UNIT),
    entry("acrobot", "swingup_sparse", ACROBOT, 1, UNIT),
    entry("ball_in_cup", "catch", BALL_IN_CUP, 2, UNIT),
    entry("cartpole", "balance", CARTPOLE, 1, UNIT),
    entry("cartpole", "balance_sparse", CARTPOLE, 1, UNIT),
    entry("cartpole", "swingup", CARTPOLE, 1, UNIT),
    entry("cartpole", "swingup_sparse", CARTPOLE, 1, UNIT),
    entry("cartpole", "two_poles", CARTPOLE_TWO_POLES, 1, UNIT),
    entry("cartpole", "three_poles", CARTPOLE_THREE_POLES, 1, UNIT),
    entry("cheetah", "run", CHEETAH, 6, UNIT),
    entry("dog", "stand", DOG, 38, UNIT),
    entry("dog", "walk", DOG, 38, UNIT),
    entry("dog", "trot", DOG, 38, UNIT),
    entry("dog", "run", DOG, 38, UNIT),
    entry("dog", "fetch", DOG_FETCH, 38, UNIT),
    entry("finger", "spin", FINGER, 2, UNIT),
    entry("finger", "turn_easy", FINGER_TURN, 2, UNIT),
    entry("finger", "turn_hard", FINGER_TURN, 2, UNIT),
    entry("fish", "upright", FISH, 5, UNIT),
    entry("fish", "swim", FISH_SWIM, 5, UNIT),
    entry("hopper", "stand", HOPPER, 4, UNIT),
    entry("hopper", "hop", HOPPER, 4, UNIT),
    entry("humanoid", "stand", HUMANOID, 21, UNIT),
    entry("humanoid", "walk", HUMANOID, 21, UNIT),
    entry("humanoid", "run", HUMANOID, 21, UNIT),
    entry("humanoid", "run_pure_state", HUMANOID_RUN_PURE_STATE, 21, UNIT),
    entry("humanoid_CMU", "stand", HUMANOID_CMU, 56, UNIT),
    entry("humanoid_CMU", "walk", HUMANOID_CMU, 56, UNIT),
    entry("humanoid_CMU", "run", HUMANOID_CMU, 56, UNIT),
    entry_without_limit("lqr", "lqr_2_1", POINT_2D, 1, LQR_BOUNDS),
    entry_without_limit("lqr", "lqr_6_2", POINT_6D, 2, LQR_BOUNDS),
    entry("manipulator", "bring_ball", MANIPULATOR, 5, UNIT),
    entry("manipulator", "bring_peg", MANIPULATOR, 5, UNIT),
    entry("manipulator", "insert_ball", MANIPULATOR, 5, UNIT),
    entry("manipulator", "insert_peg", MANIPULATOR, 5, UNIT),
    entry("pendulum", "swingup", PENDULUM, 1, UNIT),
    entry("point_mass", "easy", POINT_2D, 2, UNIT),
    entry("point_mass", "hard", POINT_2D, 2, UNIT),
    entry("quadruped", "walk", QUADRUPED, 12, QUADRUPED_BOUNDS),
    entry("quadruped", "run", QUADRUPED, 12, QUADRUPED_BOUNDS),
    entry("quadruped", "escape", QUADRUPED_ESCAPE, 12, QUADRUPED_BOUNDS),
    entry("quadruped", "fetch", QUADRUPED_FETCH, 12, QUADRUPED_BOUNDS),
    entry("reacher", "easy", REACHER, 2, UNIT),
    entry("reacher", "hard", REACHER, 2, UNIT),
    entry("stacker", "stack_2", STACKER_2, 5, UNIT),
    entry("stacker", "stack_4", STACKER_4, 5, UNIT),
    entry("swimmer", "swimmer6", SWIMMER6, 5, UNIT),
    entry("swimmer", "swimmer15", SWIMMER15, 14, UNIT),
    entry("walker", "stand", WALKER, 6, UNIT),
    entry("walker", "walk", WALKER, 6, UNIT),
    entry("walker", "run", WALKER, 6, UNIT),
];
