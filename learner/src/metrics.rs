//! What a run writes for people to look at: `eval.csv`, `train.csv` and TensorBoard
//! scalars (through [`RunLogger`]), and the [`Progress`] line.
//!
//! # CSV files
//! Both files are plain comma-separated numbers with one header line. The first column
//! is always `env_step`: environment steps (agent steps x action repeat) collected by
//! the training actors when the row was written. The header is taken from the first
//! row a run writes; every later row has the same columns in the same order.
//!
//! `eval.csv`, one row per evaluation; it starts with
//! - `env_step`, `episode` (training episodes completed), `return_mean` and `return_std`
//!   (mean and population std of the undiscounted return over the deterministic
//!   evaluation episodes), then `return_min`, `return_max`, `episodes` (evaluation
//!   episodes averaged), `updates`, the latent diagnostics of a replay batch
//!   ([`crate::diagnostics`]: `rank_1e-1`, `rank_1e-2`, `rank_1e-3`: singular values
//!   above max(t, t x the largest), as the authors' code computes rank; `rank_pct_*`:
//!   the same in % of the latent size; `rank_abs_*`, `rank_abs_pct_*`: above t alone;
//!   `rank_full`; `condition_number`; `active_codebook_pct_mean|min|max`: distinct FSQ
//!   codes per latent dimension in a batch, in % of |C|) and the last update's
//!   statistics (as in `train.csv`). The learner service writes the same columns and
//!   appends `weights_version` (the version evaluated; `env_step` is when it was made).
//!
//! `train.csv`, one row per `system.log_every_updates` updates: `update` (updates
//! done), `rep_loss` (Eq. 5), `rep_cosine`, `critic_loss` (Eq. 6), `q_mean`, `q_std`,
//! `q_min`, `q_max`, `target_mean`, `rep_grad_norm`, `critic_grad_norm`, `actor_loss`
//! (Eq. 7), `explore_std`, `replay_size`, `wall_s` (seconds since the trainer, or the
//! learner process, started). Both writers write these columns; the learner service's
//! counters are also in `status.json`.
//!
//! # TensorBoard tags
//! Each row is also written as one TensorBoard event at step `env_step` under `tb/`,
//! one scalar per column (except `env_step`). The tag is chosen by [`tag_for`], in
//! this order:
//! 1. a column whose name already has a `/` is used as the tag unchanged;
//! 2. in `eval.csv`, `return_mean` is `eval/return`;
//! 3. in either file, a column starting with `rank_`, `active_codebook`, `codebook_`,
//!    `latent_` or `condition_number` is `repr/<column>`;
//! 4. in either file, a column ending in `_per_s`, or starting with `replay_`,
//!    `weights_`, `actors_` or `wall_`, is `system/<column>`;
//! 5. any other column is `eval/<column>` in `eval.csv` and `train/<column>` in
//!    `train.csv`.
//!
//! So `return_mean` -> `eval/return`, `q_loss` -> `train/q_loss`, `rank_pct_1e-2` ->
//! `repr/rank_pct_1e-2`, `active_codebook_pct` -> `repr/active_codebook_pct`,
//! `updates_per_s` -> `system/updates_per_s`.

mod csv_log;
mod progress;
pub mod tensorboard;

use std::sync::Mutex;

pub use csv_log::{truncate_after, CsvLog};
pub use progress::{Progress, ProgressMode};
pub use tensorboard::EventWriter;

use iqrl_common::rundir::RunDir;

use crate::error::Result;

/// Which of the two logs a row goes to.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LogKind {
    /// `eval.csv`, tags `eval/...`.
    Eval,
    /// `train.csv`, tags `train/...`, `repr/...`, `system/...`.
    Train,
}

/// The TensorBoard tag of a CSV column (rules in the module doc).
pub fn tag_for(kind: LogKind, column: &str) -> String {
    const REPR: [&str; 5] =
        ["rank_", "active_codebook", "codebook_", "latent_", "condition_number"];
    const SYSTEM: [&str; 4] = ["replay_", "weights_", "actors_", "wall_"];
    if column.contains('/') {
        column.to_string()
    } else if kind == LogKind::Eval && column == "return_mean" {
        "eval/return".into()
    } else if REPR.iter().any(|p| column.starts_with(p)) {
        format!("repr/{column}")
    } else if column.ends_with("_per_s") || SYSTEM.iter().any(|p| column.starts_with(p)) {
        format!("system/{column}")
    } else {
        match kind {
            LogKind::Eval => format!("eval/{column}"),
            LogKind::Train => format!("train/{column}"),
        }
    }
}

/// Writes the rows of a run to its CSV files and TensorBoard. Methods take `&self`
/// (a mutex inside), so one logger can be shared by the threads of a learner.
#[derive(Debug)]
pub struct RunLogger {
    inner: Mutex<Inner>,
}

#[derive(Debug)]
struct Inner {
    eval: CsvLog,
    train: CsvLog,
    tb: EventWriter,
}

impl RunLogger {
    /// Opens `eval.csv` and `train.csv` of `run` for appending and starts a new event
    /// file in its `tb/`.
    pub fn new(run: &RunDir) -> Result<Self> {
        run.make_folders()?;
        Ok(Self {
            inner: Mutex::new(Inner {
                eval: CsvLog::open(&run.eval_csv())?,
                train: CsvLog::open(&run.train_csv())?,
                tb: EventWriter::create(&run.tb_dir())?,
            }),
        })
    }

    /// Appends an evaluation row; `columns` conventionally start with `episode`,
    /// `return_mean`, `return_std`.
    pub fn eval(&self, env_step: u64, columns: &[(&str, f64)]) -> Result<()> {
        self.row(LogKind::Eval, env_step, columns)
    }

    /// Appends a training-statistics row.
    pub fn train(&self, env_step: u64, columns: &[(&str, f64)]) -> Result<()> {
        self.row(LogKind::Train, env_step, columns)
    }

    /// The event file being written.
    pub fn event_file(&self) -> std::path::PathBuf {
        self.lock().tb.path().to_path_buf()
    }

    fn row(&self, kind: LogKind, env_step: u64, columns: &[(&str, f64)]) -> Result<()> {
        let mut inner = self.lock();
        let csv = match kind {
            LogKind::Eval => &mut inner.eval,
            LogKind::Train => &mut inner.train,
        };
        csv.row(env_step, columns)?;
        let scalars: Vec<(String, f64)> =
            columns.iter().map(|(c, v)| (tag_for(kind, c), *v)).collect();
        inner.tb.scalars(env_step, &scalars)?;
        inner.tb.flush()
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, Inner> {
        // A panic while holding the lock leaves the files consistent line by line.
        self.inner.lock().unwrap_or_else(|p| p.into_inner())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tags_follow_the_documented_rule() {
        assert_eq!(tag_for(LogKind::Eval, "return_mean"), "eval/return");
        assert_eq!(tag_for(LogKind::Eval, "return_std"), "eval/return_std");
        assert_eq!(tag_for(LogKind::Train, "q_loss"), "train/q_loss");
        assert_eq!(tag_for(LogKind::Train, "rank_pct_1e-2"), "repr/rank_pct_1e-2");
        assert_eq!(tag_for(LogKind::Train, "active_codebook_pct"), "repr/active_codebook_pct");
        assert_eq!(tag_for(LogKind::Train, "updates_per_s"), "system/updates_per_s");
        assert_eq!(tag_for(LogKind::Train, "replay_size"), "system/replay_size");
        assert_eq!(tag_for(LogKind::Train, "weights_lag_mean"), "system/weights_lag_mean");
        assert_eq!(tag_for(LogKind::Train, "custom/thing"), "custom/thing");
        assert_eq!(tag_for(LogKind::Eval, "rank_pct_1e-2"), "repr/rank_pct_1e-2");
        assert_eq!(tag_for(LogKind::Eval, "critic_loss"), "eval/critic_loss");
    }
}
