//! [`Config::validate`]: values that parse but cannot work, each refused by its key.

use super::{Config, CustomEnvConfig};
use crate::error::{CommonError, Result};

impl Config {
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
