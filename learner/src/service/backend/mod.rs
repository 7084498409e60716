//! [`Backend`]s of the learner loop: [`AgentBackend`] (the iQRL agent and its replay
//! buffer, what `iqrl learner` runs) and [`ReplayOnly`] (a replay buffer without
//! learning, what `iqrl bench ingest` measures storing into), and [`SeedBackend`]
//! (one seed of a learner that trains several, its updates batched with the others'
//! through a [`SeedEngine`]).

mod seeds;

pub use seeds::{SeedBackend, SeedEngine};

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use iqrl_common::TaskSpec;

use super::learner_loop::Backend;
use crate::diagnostics::{diagnose, diagnostic_batch, LatentDiagnostics};
use crate::replay::ReplayBuffer;

/// Mixed into `train.seed` for the diagnostic batches' generator, so that they draw
/// apart from the replay's own sampling.
const DIAGNOSTIC_RNG_STREAM: u64 = 0x6469_6167;

/// Stores into a real replay buffer and never learns; weights are a fixed blob.
pub struct ReplayOnly {
    /// The buffer.
    pub replay: ReplayBuffer,
    /// What `acting_weights` returns.
    pub weights: Vec<u8>,
    /// Called each time a weights version is made, before it is published (the ingest
    /// bench times the broadcast from here).
    pub on_publish: Option<Box<dyn FnMut() + Send>>,
}

impl Backend for ReplayOnly {
    fn replay(&mut self) -> &mut ReplayBuffer {
        &mut self.replay
    }

    fn can_update(&self) -> bool {
        true
    }

    fn update(&mut self, _want_stats: bool) -> crate::Result<Option<Vec<(String, f64)>>> {
        Ok(None)
    }

    fn acting_weights(&mut self) -> crate::Result<Vec<u8>> {
        if let Some(f) = self.on_publish.as_mut() {
            f();
        }
        Ok(self.weights.clone())
    }

    fn noise_std(&self, _episodes: u64) -> f64 {
        0.0
    }

    fn checkpoint(&mut self, _service: &str) -> crate::Result<()> {
        Ok(())
    }
}

/// The iQRL agent and its replay buffer: what `iqrl learner` runs.
pub struct AgentBackend {
    agent: crate::agent::Agent,
    replay: ReplayBuffer,
    /// The last update's statistics, for the next evaluation row.
    last_stats: Option<crate::agent::UpdateStats>,
    /// Draws the diagnostic batches (seeded from `train.seed`).
    diag_rng: ChaCha8Rng,
    explore: iqrl_common::config::ExploreConfig,
    random_episodes: u64,
    run: iqrl_common::rundir::RunDir,
    /// `train.keep_checkpoints`.
    keep_checkpoints: usize,
}

impl AgentBackend {
    /// A fresh agent and empty replay for `cfg`, or (`resume`) the latest checkpoint of
    /// `run` with the service state saved beside it.
    pub fn open(
        cfg: &iqrl_common::Config,
        spec: &TaskSpec,
        run: &iqrl_common::rundir::RunDir,
        resume: bool,
    ) -> crate::Result<(Self, Option<super::state::ServiceState>)> {
        let device = crate::device::device_of(cfg)?;
        if cfg.system.torch_threads > 0 {
            tch::set_num_threads(cfg.system.torch_threads);
        }
        let agent = crate::agent::Agent::new(cfg, spec, device)?;
        let replay = ReplayBuffer::new(
            cfg.td3.buffer_size,
            spec.obs_dim,
            spec.action_dim,
            crate::agent::replay_window(cfg),
        );
        let mut me = Self {
            agent,
            replay,
            last_stats: None,
            diag_rng: ChaCha8Rng::seed_from_u64(cfg.train.seed ^ DIAGNOSTIC_RNG_STREAM),
            explore: cfg.explore.clone(),
            random_episodes: cfg.train.random_episodes as u64,
            run: run.clone(),
            keep_checkpoints: cfg.train.keep_checkpoints as usize,
        };
        crate::checkpoint::remove_stale_temporaries(&run.checkpoints_dir())?;
        let state = if resume { Some(me.restore()?) } else { None };
        Ok((me, state))
    }

    fn restore(&mut self) -> crate::Result<super::state::ServiceState> {
        let dir = self.run.checkpoints_dir();
        let Some(path) = crate::checkpoint::latest(&dir)? else {
            return Err(crate::LearnerError::Checkpoint(format!(
                "{} holds no checkpoint to resume from",
                dir.display()
            )));
        };
        let (extra, replay) = crate::checkpoint::load(&path, &mut self.agent)?;
        if let Some(r) = replay {
            self.replay = r;
        }
        tracing::info!(checkpoint = %path.display(), replay = self.replay.len(), "resumed");
        serde_json::from_value(extra).map_err(|e| {
            crate::LearnerError::Checkpoint(format!(
                "{}: no service counters in this checkpoint ({e}); was it written by `iqrl learner`?",
                path.display()
            ))
        })
    }
}

impl Backend for AgentBackend {
    fn replay(&mut self) -> &mut ReplayBuffer {
        &mut self.replay
    }

    fn can_update(&self) -> bool {
        self.replay.sampleable() > 0
    }

    fn update(&mut self, want_stats: bool) -> crate::Result<Option<Vec<(String, f64)>>> {
        let stats =
            self.agent.update(&mut self.replay)?.carrying_actor_loss(self.last_stats.as_ref());
        let values = want_stats
            .then(|| stats.values().into_iter().map(|(k, v)| (k.to_string(), v)).collect());
        self.last_stats = Some(stats);
        Ok(values)
    }

    fn acting_weights(&mut self) -> crate::Result<Vec<u8>> {
        self.agent.acting_weights()
    }

    fn noise_std(&self, episodes: u64) -> f64 {
        crate::schedule::exploration_std(
            &self.explore,
            episodes.saturating_sub(self.random_episodes),
        )
    }

    fn checkpoint(&mut self, service: &str) -> crate::Result<()> {
        let extra: serde_json::Value =
            serde_json::from_str(service).expect("the service state is JSON");
        let dir = self.run.checkpoints_dir();
        crate::checkpoint::save(
            &dir,
            &mut self.agent,
            &extra,
            Some(&self.replay),
            self.keep_checkpoints,
        )?;
        Ok(())
    }

    fn eval_columns(&mut self) -> crate::Result<Vec<(String, f64)>> {
        // The current networks, which may be a few updates past the version evaluated
        // (the synchronous trainer's diagnostics see exactly the evaluated networks).
        let n = diagnostic_batch(&self.agent);
        let diag = diagnose(&self.agent, &self.replay, n, &mut self.diag_rng)?
            .unwrap_or_else(LatentDiagnostics::empty);
        let stats = match &self.last_stats {
            Some(s) => s.values(),
            None => crate::agent::UpdateStats::nan_values(),
        };
        let mut cols = diag.columns();
        cols.extend(stats.into_iter().map(|(k, v)| (k.to_string(), v)));
        Ok(cols)
    }
}
