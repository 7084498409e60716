//! The one run configuration, as TOML, with the paper's Table 2 as defaults.
//!
//! Resolution order (later wins): defaults -> task preset ([`crate::tasks::apply_preset`])
//! -> `--config FILE` -> each `--set section.key=value`. [`Config::resolve`] does all
//! four and validates the result, so every error names the offending key.

use serde::{Deserialize, Serialize};

use crate::error::{CommonError, Result};
pub use crate::precision::Precision;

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
        }
    }
}

/// One `--set section.key=value` override, parsed.
#[derive(Debug, Clone, PartialEq)]
pub struct Override {
    /// Dotted path, e.g. `td3.batch_size`.
    pub key: String,
    /// The value as TOML (bare words that are not TOML are taken as strings).
    pub value: toml::Value,
}

impl std::str::FromStr for Override {
    type Err = CommonError;
    fn from_str(s: &str) -> Result<Self> {
        let (key, raw) = s.split_once('=').ok_or_else(|| {
            CommonError::Config(format!("`--set {s}`: expected section.key=value"))
        })?;
        let key = key.trim().to_string();
        let raw = raw.trim();
        let value = toml::from_str::<toml::Table>(&format!("v = {raw}"))
            .ok()
            .and_then(|mut t| t.remove("v"))
            .unwrap_or_else(|| toml::Value::String(raw.to_string()));
        Ok(Self { key, value })
    }
}

impl Config {
    /// Builds the config of a run: defaults, the task's preset, an optional TOML file
    /// (sparse: only the keys it names), then the overrides; and validates it.
    pub fn resolve(
        task: Option<&str>,
        file: Option<&std::path::Path>,
        overrides: &[Override],
    ) -> Result<Self> {
        let mut cfg = Config::default();
        // The task can come from the command line, the file, or an override; the
        // preset must be applied before the file and overrides so they win over it.
        let file_table = match file {
            Some(path) => {
                let text = std::fs::read_to_string(path).map_err(|e| {
                    CommonError::Config(format!("cannot read config file {}: {e}", path.display()))
                })?;
                Some(text.parse::<toml::Table>().map_err(|e| {
                    CommonError::Config(format!("config file {}: {e}", path.display()))
                })?)
            }
            None => None,
        };
        let task_name = overrides
            .iter()
            .rev()
            .find(|o| o.key == "train.task")
            .and_then(|o| o.value.as_str().map(str::to_string))
            .or_else(|| task.map(str::to_string))
            .or_else(|| {
                file_table
                    .as_ref()
                    .and_then(|t| t.get("train")?.get("task")?.as_str().map(str::to_string))
            })
            .unwrap_or_else(|| cfg.train.task.clone());
        cfg.train.task = task_name.clone();
        crate::tasks::apply_preset(&mut cfg, &task_name)?;

        let mut value = toml::Value::try_from(&cfg)
            .map_err(|e| CommonError::Config(format!("internal: cannot serialise config: {e}")))?;
        if let Some(t) = file_table {
            merge(&mut value, toml::Value::Table(t), "")?;
        }
        for o in overrides {
            set_path(&mut value, &o.key, o.value.clone())?;
        }
        let cfg = Self::from_value(value)?;
        cfg.validate()?;
        Ok(cfg)
    }

    /// Parses a full or sparse TOML document (missing keys take defaults, not presets).
    pub fn from_toml_str(text: &str) -> Result<Self> {
        let value: toml::Value = text
            .parse::<toml::Table>()
            .map(toml::Value::Table)
            .map_err(|e| CommonError::Config(format!("{e}")))?;
        let cfg = Self::from_value(value)?;
        cfg.validate()?;
        Ok(cfg)
    }

    /// This config with `overrides` applied in order (no preset: the keys keep the values
    /// they have unless overridden), validated.
    pub fn with_overrides(&self, overrides: &[Override]) -> Result<Self> {
        let mut value = toml::Value::try_from(self)
            .map_err(|e| CommonError::Config(format!("internal: cannot serialise config: {e}")))?;
        for o in overrides {
            set_path(&mut value, &o.key, o.value.clone())?;
        }
        let cfg = Self::from_value(value)?;
        cfg.validate()?;
        Ok(cfg)
    }

    /// The config as TOML, as written to `RUN_DIR/config.toml`.
    pub fn to_toml_string(&self) -> String {
        toml::to_string(self).expect("config always serialises")
    }

    fn from_value(value: toml::Value) -> Result<Self> {
        let text = toml::to_string(&value)
            .map_err(|e| CommonError::Config(format!("internal: cannot serialise config: {e}")))?;
        let de =
            toml::Deserializer::parse(&text).map_err(|e| CommonError::Config(format!("{e}")))?;
        serde_path_to_error::deserialize(de).map_err(|e| {
            let path = e.path().to_string();
            let inner = e.into_inner();
            let msg = inner.message().to_string();
            CommonError::Config(format!("`{path}`: {msg}"))
        })
    }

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

    /// Checks values that parse but cannot work; every message names its key.
    pub fn validate(&self) -> Result<()> {
        let bad = |key: &str, why: String| Err(CommonError::Config(format!("`{key}`: {why}")));
        let t = &self.train;
        let q = &self.td3;
        let e = &self.encoder;
        let x = &self.explore;
        if t.action_repeat == 0 {
            return bad("train.action_repeat", "must be at least 1".into());
        }
        if t.eval_every_episodes == 0 {
            return bad("train.eval_every_episodes", "must be at least 1".into());
        }
        if !(t.checkpoint_every_minutes >= 0.0 && t.checkpoint_every_minutes.is_finite()) {
            return bad(
                "train.checkpoint_every_minutes",
                format!("must be 0 (off) or a positive number, got {}", t.checkpoint_every_minutes),
            );
        }
        if !(t.utd > 0.0 && t.utd.is_finite()) {
            return bad("train.utd", format!("must be a positive number, got {}", t.utd));
        }
        if q.batch_size == 0 {
            return bad("td3.batch_size", "must be at least 1 (the paper uses 256)".into());
        }
        if q.buffer_size < q.batch_size {
            return bad(
                "td3.buffer_size",
                format!("must be at least td3.batch_size ({})", q.batch_size),
            );
        }
        // gamma = 1 is allowed: it is the bootstrap factor the authors' code uses for
        // one-step targets (README "Discount"); dm_control's episodes end by time limits,
        // so an undiscounted critic's values grow with training rather than converge.
        if !(0.0..=1.0).contains(&q.gamma) {
            return bad("td3.gamma", format!("must be in [0, 1], got {}", q.gamma));
        }
        for (key, v) in [("td3.tau", q.tau), ("encoder.tau", e.tau)] {
            if !(v > 0.0 && v <= 1.0) {
                return bad(key, format!("must be in (0, 1], got {v}"));
            }
        }
        for (key, v) in [("td3.lr", q.lr), ("encoder.lr", e.lr)] {
            if !(v > 0.0 && v.is_finite()) {
                return bad(key, format!("must be a positive number, got {v}"));
            }
        }
        if q.actor_update_freq == 0 {
            return bad("td3.actor_update_freq", "must be at least 1".into());
        }
        if q.num_critics < 2 {
            return bad("td3.num_critics", format!("must be at least 2, got {}", q.num_critics));
        }
        if q.critic_subset < 2 {
            return bad(
                "td3.critic_subset",
                format!("must be at least 2 (the min of Eq. 6 needs two), got {}", q.critic_subset),
            );
        }
        if !(0.0..1.0).contains(&e.weight_decay) {
            return bad(
                "encoder.weight_decay",
                format!("must be in [0, 1), got {}", e.weight_decay),
            );
        }
        if q.n_step == 0 {
            return bad("td3.n_step", "must be at least 1 (the paper uses 1 or 3)".into());
        }
        for (key, dims) in [
            ("td3.mlp_dims", &q.mlp_dims),
            ("encoder.mlp_dims", &e.mlp_dims),
            ("encoder.dynamics_mlp_dims", &e.dynamics_mlp_dims),
        ] {
            if let Some(d) = dims.iter().find(|&&d| d < 1) {
                return bad(key, format!("layer sizes must be at least 1, got {d}"));
            }
        }
        if e.fsq_levels.is_empty() {
            return bad("encoder.fsq_levels", "needs at least one level, e.g. [8, 8]".into());
        }
        if let Some(l) = e.fsq_levels.iter().find(|&&l| l < 2) {
            return bad(
                "encoder.fsq_levels",
                format!(
                    "every level must be at least 2, got {l} (Table 1: [5,3], [8,8], [8,6,5], ...)"
                ),
            );
        }
        if e.latent_dim < 1 {
            return bad("encoder.latent_dim", format!("must be at least 1, got {}", e.latent_dim));
        }
        if e.horizon == 0 {
            return bad("encoder.horizon", "must be at least 1 (the paper uses 5)".into());
        }
        if !(0.0..=1.0).contains(&e.gamma_rep) {
            return bad("encoder.gamma_rep", format!("must be in [0, 1], got {}", e.gamma_rep));
        }
        if e.grad_clip.is_nan() || e.grad_clip <= 0.0 {
            return bad("encoder.grad_clip", format!("must be positive, got {}", e.grad_clip));
        }
        if x.std_start < 0.0 || x.std_end < 0.0 {
            return bad("explore.std_start", "noise std must not be negative".into());
        }
        if self.system.envs_per_actor == 0 {
            return bad("system.envs_per_actor", "must be at least 1".into());
        }
        let n = &self.distributed;
        for (key, v) in [
            ("distributed.publish_every_updates", n.publish_every_updates),
            ("distributed.chunk_steps", n.chunk_steps as u64),
            ("distributed.window", n.window as u64),
            ("distributed.max_actors", n.max_actors),
            ("distributed.max_envs_per_actor", n.max_envs_per_actor as u64),
            ("distributed.max_chunk_steps", n.max_chunk_steps),
            ("distributed.max_chunk_segments", n.max_chunk_segments),
            ("distributed.max_eval_returns", n.max_eval_returns),
            ("distributed.max_message_bytes", n.max_message_bytes),
            ("distributed.max_string_bytes", n.max_string_bytes),
            ("distributed.max_connections", n.max_connections as u64),
            ("distributed.max_streams_per_connection", n.max_streams_per_connection as u64),
            ("distributed.stall_after", n.stall_after),
        ] {
            if v == 0 {
                return bad(key, "must be at least 1".into());
            }
        }
        if n.max_envs_per_actor > 1 << 16 {
            return bad(
                "distributed.max_envs_per_actor",
                format!("must be at most 65536, got {}", n.max_envs_per_actor),
            );
        }
        if n.max_chunk_steps < n.chunk_steps as u64 {
            return bad(
                "distributed.max_chunk_steps",
                format!("must be at least distributed.chunk_steps ({})", n.chunk_steps),
            );
        }
        if !(n.max_abs_value.is_finite() && n.max_abs_value > 0.0) {
            return bad(
                "distributed.max_abs_value",
                format!("must be a positive finite number, got {}", n.max_abs_value),
            );
        }
        let d = self.system.device.as_str();
        if !(d == "auto"
            || d == "cpu"
            || d == "cuda"
            || d.strip_prefix("cuda:").is_some_and(|n| n.parse::<usize>().is_ok()))
        {
            return bad("system.device", format!("must be auto, cpu, cuda or cuda:N, got {d:?}"));
        }
        let task = crate::tasks::find(&t.task)?;
        self.validate_custom_env(task.source == crate::tasks::Source::Python)
    }

    /// `[custom_env]`: empty unless the task is custom; when filled, one pair of finite
    /// bounds per action dimension, low below high.
    fn validate_custom_env(&self, custom: bool) -> Result<()> {
        let c = &self.custom_env;
        let bad =
            |key: &str, why: String| Err(CommonError::Config(format!("`custom_env.{key}`: {why}")));
        if c == &CustomEnvConfig::default() {
            return Ok(());
        }
        if !custom {
            return bad(
                "obs_dim",
                format!(
                    "the [custom_env] section describes a py: task, but the run trains `{}` \
                     (its sizes come from the task tables); remove the section",
                    self.train.task
                ),
            );
        }
        if c.obs_dim == 0 {
            return bad("obs_dim", "must be at least 1 once the section is filled".into());
        }
        if c.action_low.is_empty() || c.action_low.len() != c.action_high.len() {
            return bad(
                "action_high",
                format!(
                    "needs one bound per action dimension, as action_low: got {} low and {} \
                     high",
                    c.action_low.len(),
                    c.action_high.len()
                ),
            );
        }
        let pairs = c.action_low.iter().zip(&c.action_high).enumerate();
        if let Some((j, (lo, hi))) =
            pairs.clone().find(|(_, (l, h))| !(l.is_finite() && h.is_finite() && l < h))
        {
            return bad(
                "action_low",
                format!("dimension {j}: bounds [{lo}, {hi}] must be finite with low < high"),
            );
        }
        Ok(())
    }
}

/// Merges `src` into `dst`, key by key; `path` names the table for error messages.
fn merge(dst: &mut toml::Value, src: toml::Value, path: &str) -> Result<()> {
    match (dst, src) {
        (toml::Value::Table(d), toml::Value::Table(s)) => {
            for (k, v) in s {
                let sub = if path.is_empty() { k.clone() } else { format!("{path}.{k}") };
                match d.get_mut(&k) {
                    Some(slot) if slot.is_table() => merge(slot, v, &sub)?,
                    Some(slot) => *slot = v,
                    None => return Err(unknown_key(&sub, d.keys())),
                }
            }
            Ok(())
        }
        (d, s) => {
            *d = s;
            Ok(())
        }
    }
}

/// Sets one dotted key; the key must exist (so typos are errors, not silent no-ops).
fn set_path(root: &mut toml::Value, key: &str, value: toml::Value) -> Result<()> {
    let mut node = root;
    let parts: Vec<&str> = key.split('.').collect();
    for (i, part) in parts.iter().enumerate() {
        let so_far = parts[..=i].join(".");
        let table = node.as_table_mut().ok_or_else(|| {
            CommonError::Config(format!(
                "`{key}`: `{}` is a value, not a section",
                parts[..i].join(".")
            ))
        })?;
        if !table.contains_key(*part) {
            return Err(unknown_key(&so_far, table.keys()));
        }
        let slot = table.get_mut(*part).expect("checked above");
        if i + 1 == parts.len() {
            if slot.is_table() {
                return Err(CommonError::Config(format!(
                    "`{key}` is a section; set one of its keys, e.g. `{key}.{}`",
                    slot.as_table().and_then(|t| t.keys().next().cloned()).unwrap_or_default()
                )));
            }
            // TOML reads `1` as an integer; float fields accept it as a float.
            *slot = match (&*slot, value) {
                (toml::Value::Float(_), toml::Value::Integer(i)) => toml::Value::Float(i as f64),
                (_, v) => v,
            };
            return Ok(());
        }
        node = slot;
    }
    Ok(())
}

fn unknown_key<'a>(key: &str, known: impl Iterator<Item = &'a String>) -> CommonError {
    let known: Vec<&str> = known.map(String::as_str).collect();
    CommonError::Config(format!("unknown key `{key}`; allowed here: {}", known.join(", ")))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn set(s: &str) -> Override {
        s.parse().unwrap()
    }

    #[test]
    fn defaults_are_table_2() {
        let c = Config::resolve(Some("walker-walk"), None, &[]).unwrap();
        assert_eq!(c.td3.batch_size, 256);
        assert_eq!(c.td3.buffer_size, 1_000_000);
        assert_eq!(c.encoder.latent_dim, 512);
        assert_eq!(c.encoder.fsq_levels, vec![8, 8]);
        assert_eq!(c.encoder.horizon, 5);
        assert_eq!(c.explore.decay_episodes, 50);
        assert_eq!(c.train.action_repeat, 2);
    }

    #[test]
    fn dog_preset_has_latent_1024_and_n_step_3() {
        let c = Config::resolve(Some("dog-run"), None, &[]).unwrap();
        assert_eq!(c.encoder.latent_dim, 1024);
        assert_eq!(c.td3.n_step, 3);
        assert_eq!(c.explore.decay_episodes, 500);
    }

    #[test]
    fn acrobot_preset_has_slow_encoder_tau() {
        let c = Config::resolve(Some("acrobot-swingup"), None, &[]).unwrap();
        assert_eq!(c.encoder.tau, 0.0005);
        assert_eq!(c.td3.n_step, 3);
        assert_eq!(c.explore.decay_episodes, 150);
    }

    #[test]
    fn overrides_win_over_presets() {
        let c = Config::resolve(
            Some("dog-run"),
            None,
            &[set("encoder.latent_dim=256"), set("td3.lr=1")],
        )
        .unwrap();
        assert_eq!(c.encoder.latent_dim, 256);
        assert_eq!(c.td3.lr, 1.0);
    }

    #[test]
    fn batch_zero_names_the_key() {
        let e = Config::resolve(None, None, &[set("td3.batch_size=0")]).unwrap_err().to_string();
        assert!(e.contains("td3.batch_size"), "{e}");
    }

    #[test]
    fn unknown_key_lists_allowed_keys() {
        let e = Config::resolve(None, None, &[set("td3.batchsize=3")]).unwrap_err().to_string();
        assert!(e.contains("td3.batchsize") && e.contains("batch_size"), "{e}");
        let e = Config::resolve(None, None, &[set("nope.x=3")]).unwrap_err().to_string();
        assert!(e.contains("nope") && e.contains("encoder"), "{e}");
    }

    #[test]
    fn wrong_type_names_the_key() {
        let e =
            Config::resolve(None, None, &[set("td3.batch_size=\"big\"")]).unwrap_err().to_string();
        assert!(e.contains("td3.batch_size"), "{e}");
    }

    #[test]
    fn fsq_level_below_two_is_refused() {
        let e = Config::resolve(None, None, &[set("encoder.fsq_levels=[8, 1]")])
            .unwrap_err()
            .to_string();
        assert!(e.contains("encoder.fsq_levels"), "{e}");
    }

    #[test]
    fn unknown_task_is_refused() {
        let e = Config::resolve(Some("walker-wlak"), None, &[]).unwrap_err().to_string();
        assert!(e.contains("walker-walk"), "{e}");
    }

    #[test]
    fn distributed_section_defaults_and_checks() {
        let c = Config::resolve(None, None, &[set("distributed.tolerance_steps=100")]).unwrap();
        assert_eq!(
            (c.distributed.tolerance_steps, c.distributed.publish_every_updates),
            (100, 100)
        );
        let back = Config::from_toml_str(&c.to_toml_string()).unwrap();
        assert_eq!(back.distributed, c.distributed);
        let e = Config::resolve(None, None, &[set("distributed.window=0")]).unwrap_err();
        assert!(e.to_string().contains("distributed.window"), "{e}");
        for bad in [
            "distributed.max_envs_per_actor=65537",
            "distributed.max_chunk_steps=10",
            "distributed.max_abs_value=0.0",
            "distributed.max_message_bytes=0",
        ] {
            let e = Config::resolve(None, None, &[set(bad)]).unwrap_err().to_string();
            let key = bad.split('=').next().unwrap();
            assert!(e.contains(key), "{bad}: {e}");
        }
    }

    #[test]
    fn custom_env_section_is_checked_and_kept() {
        let sets = [
            set("custom_env.obs_dim=3"),
            set("custom_env.action_low=[-1.0, -2]"),
            set("custom_env.action_high=[1.0, 2.0]"),
        ];
        let c = Config::resolve(Some("py:my_envs:make"), None, &sets).unwrap();
        assert_eq!((c.custom_env.obs_dim, c.custom_env.action_low[1]), (3, -2.0));
        assert_eq!(Config::from_toml_str(&c.to_toml_string()).unwrap(), c);
        let e = Config::resolve(Some("walker-walk"), None, &sets).unwrap_err().to_string();
        assert!(e.contains("custom_env") && e.contains("walker-walk"), "{e}");
        let mut bad = sets.to_vec();
        bad.push(set("custom_env.action_high=[1.0, -3.0]"));
        let e = Config::resolve(Some("py:m:f"), None, &bad).unwrap_err().to_string();
        assert!(e.contains("custom_env.action_low") && e.contains("dimension 1"), "{e}");
        bad.push(set("custom_env.action_high=[1.0]"));
        let e = Config::resolve(Some("py:m:f"), None, &bad).unwrap_err().to_string();
        assert!(e.contains("custom_env.action_high"), "{e}");
    }

    #[test]
    fn file_then_overrides_round_trip() {
        let dir = std::env::temp_dir().join(format!("iqrl-cfg-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let f = dir.join("c.toml");
        std::fs::write(&f, "[td3]\nbatch_size = 64\n[train]\ntask = \"cheetah-run\"\n").unwrap();
        let c = Config::resolve(None, Some(&f), &[set("train.seed=7")]).unwrap();
        assert_eq!((c.td3.batch_size, c.train.seed, c.train.task.as_str()), (64, 7, "cheetah-run"));
        let back = Config::from_toml_str(&c.to_toml_string()).unwrap();
        assert_eq!(back, c);
        std::fs::write(&f, "[td3]\nbatch = 64\n").unwrap();
        let e = Config::resolve(None, Some(&f), &[]).unwrap_err().to_string();
        assert!(e.contains("td3.batch"), "{e}");
    }
}
