//! The one run configuration, as TOML, with the paper's Table 2 as defaults.
//!
//! Resolution order (later wins): defaults -> task preset ([`crate::tasks::apply_preset`])
//! -> `--config FILE` -> each `--set section.key=value`. [`Config::resolve`] does all
//! four and validates the result, so every error names the offending key.
//!
//! - this file: the settings, one struct per section with a doc line per field, and
//!   their defaults;
//! - `resolve.rs`: [`Config::resolve`], `--set` overrides ([`Override`]) and the TOML
//!   merge that names unknown keys and wrong types by their path;
//! - `validate.rs`: [`Config::validate`], the values that parse but cannot work.

use serde::{Deserialize, Serialize};

pub use crate::fused::FusedKernels;
pub use crate::precision::Precision;
pub use resolve::Override;

mod resolve;
#[cfg(test)]
mod tests;
mod validate;

/// Every setting of a run. Sections: `train`, `td3`, `encoder`, `explore`, `system`,
/// `distributed`, `custom_env`.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Config {
    /// What to train and for how long.
    pub train: TrainConfig,
    /// The model-free RL part (TD3 on the latent).
    pub td3: Td3Config,
    /// The representation: encoder, FSQ, dynamics, the consistency loss, ablations.
    pub encoder: EncoderConfig,
    /// Exploration noise schedule.
    pub explore: ExploreConfig,
    /// Devices, threads, output locations, logging cadence.
    pub system: SystemConfig,
    /// The learner service and its actors (`iqrl learner`, `iqrl actor`, `iqrl local`).
    pub distributed: DistributedConfig,
    /// The sizes of a custom (`py:`) environment, which only Python can read.
    pub custom_env: CustomEnvConfig,
}

/// `[custom_env]`: the shape of a `py:` task, so that a learner knows it without loading
/// the environment (the learner-only binary has no Python). `iqrl train`, `iqrl local`
/// and a learner built with Python fill it by loading the environment once when it is
/// empty; `iqrl tasks --probe py:...` prints it. The run's `config.toml` keeps it, every
/// actor gets it at registration and refuses to run an environment of another shape.
/// Unused (and empty) for the other tasks.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CustomEnvConfig {
    /// Length of the flattened observation (0: not read yet).
    pub obs_dim: usize,
    /// Lower action bounds, one per action dimension.
    pub action_low: Vec<f64>,
    /// Upper action bounds, one per action dimension.
    pub action_high: Vec<f64>,
    /// The environment's time limit in env steps (0: it states none).
    pub episode_env_steps: u64,
}

/// `[train]`: the run itself (paper Table 2, "Training").
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TrainConfig {
    /// dm_control task as `domain-task`, Gymnasium task as `gym:<Id>` (`iqrl tasks` lists
    /// them), or a custom environment's factory as `py:MODULE:FUNCTION`.
    pub task: String,
    /// Run seed; every environment and network seed derives from it.
    pub seed: u64,
    /// Total environment steps (agent steps x action repeat) to train for.
    pub env_steps: u64,
    /// Each agent action is repeated this many environment steps, rewards summed.
    pub action_repeat: u32,
    /// Episodes collected before learning starts, with `train.random_policy`.
    pub random_episodes: u32,
    /// How the `random_episodes` act: uniform over the action bounds, or the untrained
    /// actor with exploration noise of std `explore.std_start` (the authors' code).
    pub random_policy: RandomPolicy,
    /// Evaluate every this many training episodes.
    pub eval_every_episodes: u32,
    /// Deterministic episodes per evaluation.
    pub eval_episodes: u32,
    /// Updates per agent step (update-to-data ratio).
    pub utd: f64,
    /// Write a checkpoint every this many training episodes (0: only at the end).
    pub checkpoint_every_episodes: u32,
    /// Also write one once this many minutes have passed since the last (0: off; the
    /// synchronous trainer at the next episode end), so a crash loses little more work.
    pub checkpoint_every_minutes: f64,
    /// Checkpoints kept: the newest this many (0: all); only the newest holds the replay.
    pub keep_checkpoints: u32,
}

/// `[td3]`: TD3 with n-step returns (paper Eq. 6 and 7, Table 2 "TD3").
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Td3Config {
    /// Transitions (windows) per update.
    pub batch_size: usize,
    /// Replay capacity in transitions.
    pub buffer_size: usize,
    /// Discount factor gamma.
    pub gamma: f64,
    /// Polyak rate of the target actor and critics.
    pub tau: f64,
    /// When the target critics take their Polyak step: after every critic update (paper
    /// Algorithm 1 and the authors' code) or only with the actor's (TD3's original delay).
    pub critic_target_update: CriticTargetUpdate,
    /// Adam learning rate of actor and critics.
    pub lr: f64,
    /// Update the actor (and targets) once every this many critic updates.
    pub actor_update_freq: u32,
    /// Std of the target policy smoothing noise, as a fraction of the action scale.
    pub policy_noise: f64,
    /// Clip of the target policy smoothing noise, as a fraction of the action scale.
    pub noise_clip: f64,
    /// Hidden layer sizes of actor and critics.
    pub mlp_dims: Vec<i64>,
    /// Number of critics in the ensemble (paper: 2; the authors' newest code: 5).
    pub num_critics: usize,
    /// Critics drawn at random (per update, separately for the target and the actor)
    /// from a larger ensemble; every critic when the ensemble has no more than this.
    pub critic_subset: usize,
    /// How the actor's objective (Eq. 7) combines the drawn critics: `min` as Eq. (7)
    /// is printed, or `mean` as the authors' code computes it.
    pub actor_q: ActorQ,
    /// Weight initialisation of the critics: `torch_default` (what the authors' code runs,
    /// the default) or `orthogonal` (Section 3 as printed); README "Where the paper and
    /// the authors' code differ".
    pub critic_init: Init,
    /// n of the n-step TD target (1 or 3 in the paper).
    pub n_step: usize,
}

/// How the consistency loss of Eq. (5) is signed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum LossSign {
    /// Minimise sum_h gamma^h cos(pred, target), exactly as Eq. (5) is printed.
    AsPrinted,
    /// Minimise -sum_h gamma^h cos(pred, target): maximise agreement.
    NegativeCosine,
}

/// How the warm-up episodes (`train.random_episodes`) choose actions.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RandomPolicy {
    /// Uniform over the action bounds.
    Uniform,
    /// The untrained actor plus Gaussian noise of std `explore.std_start` x action scale,
    /// clipped to the bounds (what the authors' code does).
    InitialPolicy,
}

/// When the target critics move (`td3.critic_target_update`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum CriticTargetUpdate {
    /// After every critic step (paper Algorithm 1, the authors' code).
    EveryUpdate,
    /// Only on actor steps, with the target actor (TD3 as Fujimoto et al. wrote it).
    WithActor,
}

/// How the actor's objective combines the critics (`td3.actor_q`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ActorQ {
    /// The minimum, as Eq. (7) is printed.
    Min,
    /// The mean, as the authors' code computes it.
    Mean,
}

/// Weight initialisation of a network.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Init {
    /// Orthogonal weights (gain 1), zero biases.
    Orthogonal,
    /// PyTorch's `nn.Linear` default: uniform in +-1/sqrt(fan_in), biases too.
    TorchDefault,
}

/// Where the representation targets of Eq. (5) come from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TargetEncoder {
    /// Momentum (EMA) encoder, the paper's choice.
    Ema,
    /// The online encoder under stop-gradient (ablation, paper Fig. 8).
    StopGrad,
}

/// `[encoder]`: representation learning (paper Eq. 1, 2, 5; Table 2 "Encoder").
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EncoderConfig {
    /// false: no representation learning at all, plain TD3 on observations (baseline).
    pub enabled: bool,
    /// Hidden layer sizes of the encoder MLP.
    pub mlp_dims: Vec<i64>,
    /// Hidden layer sizes of the latent dynamics MLP.
    pub dynamics_mlp_dims: Vec<i64>,
    /// Latent dimension d; the encoder emits d x c numbers, c = len(fsq_levels).
    pub latent_dim: i64,
    /// FSQ levels per channel; the implicit codebook has prod(levels) entries.
    pub fsq_levels: Vec<i64>,
    /// false: no quantisation (ablation, paper Fig. 3): z = e(o) unbounded.
    pub quantize: bool,
    /// AdamW learning rate of encoder and dynamics.
    pub lr: f64,
    /// AdamW weight decay of encoder and dynamics.
    pub weight_decay: f64,
    /// EMA rate of the momentum encoder.
    pub tau: f64,
    /// Per-step weight gamma_rep of the consistency loss.
    pub gamma_rep: f64,
    /// Latent rollout horizon H of the consistency loss.
    pub horizon: usize,
    /// Gradient-norm clip over encoder and dynamics parameters.
    pub grad_clip: f64,
    /// Sign convention of Eq. (5): `as_printed` (the default) or `negative_cosine`; see
    /// README "Loss sign" for why the default is what it is.
    pub loss_sign: LossSign,
    /// Weight initialisation of the encoder: `torch_default` (what the authors' code runs,
    /// and learned cartpole-balance faster here; the default) or `orthogonal` (paper
    /// Section 3 as printed: full rank at the start).
    pub init: Init,
    /// Target of the consistency loss: momentum encoder or stop-gradient (ablation).
    pub target: TargetEncoder,
    /// Add a reward-prediction head to the representation loss (ablation, paper Fig. 7).
    pub reward_head: bool,
    /// Add an SPR-style projection head before the loss (ablation, paper Fig. 9): an MLP
    /// with `td3.mlp_dims` hidden layers to `latent / 16`, the target through its EMA copy.
    pub projection_head: bool,
}

/// `[explore]`: Gaussian exploration noise std = schedule x action scale.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ExploreConfig {
    /// Schedule value at the first training episode.
    pub std_start: f64,
    /// Schedule value after `decay_episodes` training episodes (and ever after).
    pub std_end: f64,
    /// Training episodes of the linear decay: easy 50, medium 150, hard 500.
    pub decay_episodes: u32,
}

/// `[system]`: where and how the run executes.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SystemConfig {
    /// "auto" (CUDA if present), "cpu", "cuda" or "cuda:N".
    pub device: String,
    /// Parent folder of run directories.
    pub runs_dir: String,
    /// Host-side threads for libtorch (0: libtorch's default).
    pub torch_threads: i32,
    /// Log training statistics every this many updates.
    pub log_every_updates: u64,
    /// Environments stepped together by one actor.
    pub envs_per_actor: usize,
    /// On CUDA, capture the update as CUDA graphs (one with the actor step, one without)
    /// and replay them: no per-kernel launch cost. Experimental: not yet measured on a GPU
    /// (BENCHMARKS.md); ignored on CPU.
    pub cuda_graphs: bool,
    /// Where replay batches are sampled: "host", "device" (a copy of the replay in device
    /// memory, sampled with tensor ops and captured with the update by `cuda_graphs`), or
    /// "auto" (device when the update is CUDA-graphed, else host).
    pub replay_sampling: ReplaySampling,
    /// What the linear layers compute in: "fp32" (default), "bf16" (products and their
    /// backward in bfloat16; weights, optimiser state, LayerNorm, FSQ, losses and
    /// targets in float32) or "auto" (bf16 only where the device has fast bf16 units).
    /// The learner's update uses it; actors use bf16 for inference only where their own
    /// hardware resolves `auto` to bf16.
    pub precision: Precision,
    /// Whether the learner's update, and the actors' inference, run the CPU kernels for
    /// LayerNorm/affine/Mish and FSQ (one pass each way instead of the composed ATen
    /// ops): "off" (default), "auto" (under bf16 only: the speed of the bf16 figures) or
    /// "on". Off by default because runs with the kernels have learned walker-walk more
    /// slowly in the middle of the budget (BENCHMARKS.md, "The kernels behind a switch").
    pub fused_kernels: FusedKernels,
}

/// `[distributed]`: how the learner service and its actors exchange data. The learner
/// records these in the run's `config.toml` and sends them to its actors; `--resume`
/// restores them.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DistributedConfig {
    /// The learner publishes new weights to the actors every this many updates.
    pub publish_every_updates: u64,
    /// Agent steps the actors may run ahead of `train.utd` before their acks wait.
    pub tolerance_steps: u64,
    /// Agent steps per environment in one transition chunk an actor sends.
    pub chunk_steps: usize,
    /// Chunks an actor may have unacknowledged before it pauses.
    pub window: usize,
    /// Seconds the learner waits, once the budget is spent, for an evaluation of the
    /// final weights before it stops (0: stop at once).
    pub wait_final_eval: u64,
    /// Most actors (train and eval) one run registers: each is remembered for the run's
    /// life, in memory, `status.json` and every checkpoint.
    pub max_actors: u64,
    /// Most environments one actor may register (at most 65536: a replay stream key
    /// holds the env index in 16 bits).
    pub max_envs_per_actor: u32,
    /// Most agent steps, all segments together, in one transition chunk (at least
    /// `chunk_steps`; an actor sends `chunk_steps` x its envs).
    pub max_chunk_steps: u64,
    /// Most segments in one transition chunk.
    pub max_chunk_segments: u64,
    /// Largest magnitude an observation or reward may have; larger values (and NaN or
    /// infinities) are refused.
    pub max_abs_value: f64,
    /// Most returns in one evaluation report.
    pub max_eval_returns: u64,
    /// Largest message the learner decodes, in bytes (one limit for every RPC; a chunk
    /// is the largest message there is).
    pub max_message_bytes: u64,
    /// Longest string (the task name) a request may hold, in bytes.
    pub max_string_bytes: u64,
    /// Seconds the learner waits, once it stops, for its clients to close their
    /// streams before it closes them itself.
    pub shutdown_grace: u64,
    /// Acknowledge a chunk only once it is on disk (in the ingest journal, fsynced), so
    /// that a crashed learner resumes with every acknowledged chunk; false: acks at
    /// receipt, and a crash loses what came after the last checkpoint.
    pub durable_acks: bool,
    /// Most client connections the learner holds open at once; more wait to be accepted.
    pub max_connections: u32,
    /// Most concurrent streams (calls) on one connection.
    pub max_streams_per_connection: u32,
    /// Seconds an ingest stream may stay without a chunk before the learner closes it
    /// (the actor reconnects when it has something to send; 0: never).
    pub idle_stream_timeout: u64,
    /// Seconds the learning thread may go without finishing a step of its loop before
    /// health says NOT_SERVING and the stall is counted (checkpoints of a large replay
    /// take a while: leave room).
    pub stall_after: u64,
    /// Seconds with no train actor connected, once one has been, after which the learner
    /// says so in its log and `status.json` (`iqrl local` then stops; 0: never).
    pub actors_gone_after: u64,
}

/// Where replay batches are sampled (`system.replay_sampling`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ReplaySampling {
    /// On the device when the update runs as CUDA graphs, on the host otherwise.
    Auto,
    /// On the host, then one copy of the batch to the device.
    Host,
    /// From a copy of the replay in device memory.
    Device,
}

impl Default for TrainConfig {
    fn default() -> Self {
        Self {
            task: "walker-walk".into(),
            seed: 1,
            env_steps: 1_000_000,
            action_repeat: 2,
            random_episodes: 10,
            random_policy: RandomPolicy::Uniform,
            eval_every_episodes: 10,
            eval_episodes: 10,
            utd: 1.0,
            checkpoint_every_episodes: 50,
            checkpoint_every_minutes: 30.0,
            keep_checkpoints: 3,
        }
    }
}

impl Default for Td3Config {
    fn default() -> Self {
        Self {
            batch_size: 256,
            buffer_size: 1_000_000,
            gamma: 0.99,
            tau: 0.005,
            critic_target_update: CriticTargetUpdate::EveryUpdate,
            lr: 3e-4,
            actor_update_freq: 2,
            policy_noise: 0.2,
            noise_clip: 0.3,
            mlp_dims: vec![512, 512],
            num_critics: 2,
            critic_subset: 2,
            actor_q: ActorQ::Min,
            critic_init: Init::TorchDefault,
            n_step: 1,
        }
    }
}

impl Default for EncoderConfig {
    fn default() -> Self {
        Self {
            enabled: true,
            mlp_dims: vec![256],
            dynamics_mlp_dims: vec![512, 512],
            latent_dim: 512,
            fsq_levels: vec![8, 8],
            quantize: true,
            lr: 1e-4,
            weight_decay: 0.01,
            tau: 0.005,
            gamma_rep: 0.9,
            horizon: 5,
            grad_clip: 20.0,
            loss_sign: LossSign::AsPrinted,
            init: Init::TorchDefault,
            target: TargetEncoder::Ema,
            reward_head: false,
            projection_head: false,
        }
    }
}

impl Default for ExploreConfig {
    fn default() -> Self {
        Self { std_start: 1.0, std_end: 0.1, decay_episodes: 50 }
    }
}

impl Default for DistributedConfig {
    fn default() -> Self {
        Self {
            publish_every_updates: 100,
            tolerance_steps: 250,
            chunk_steps: 50,
            window: 4,
            wait_final_eval: 0,
            max_actors: 10_000,
            max_envs_per_actor: 1024,
            max_chunk_steps: 1 << 16,
            max_chunk_segments: 8192,
            max_abs_value: 1e6,
            max_eval_returns: 1000,
            max_message_bytes: 64 << 20,
            max_string_bytes: 256,
            shutdown_grace: 3,
            durable_acks: true,
            max_connections: 256,
            max_streams_per_connection: 16,
            idle_stream_timeout: 600,
            stall_after: 300,
            actors_gone_after: 600,
        }
    }
}

impl Default for SystemConfig {
    fn default() -> Self {
        Self {
            device: "auto".into(),
            runs_dir: "runs".into(),
            torch_threads: 0,
            log_every_updates: 1000,
            envs_per_actor: 1,
            cuda_graphs: false,
            replay_sampling: ReplaySampling::Auto,
            precision: Precision::Fp32,
            fused_kernels: FusedKernels::Off,
        }
    }
}

/// Sizes derived from the settings.
impl Config {
    /// Channels per latent dimension (number of FSQ levels).
    pub fn fsq_channels(&self) -> i64 {
        self.encoder.fsq_levels.len() as i64
    }

    /// Entries of the latent `z` with the encoder on: d x c with FSQ (each of the d
    /// dimensions has c channels), d without (the no-FSQ ablation has no channels, as
    /// in the authors' code).
    pub fn latent_size(&self) -> i64 {
        if self.encoder.quantize {
            self.encoder.latent_dim * self.fsq_channels()
        } else {
            self.encoder.latent_dim
        }
    }
}
