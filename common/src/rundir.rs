//! The layout of a run directory: where `iqrl train` and `iqrl local` put everything a
//! run leaves behind, and where `iqrl eval | plot | export` find it again.
//!
//! ```text
//! runs/<task>-s<seed>-<YYYYmmdd-HHMMSS>/   (UTC time of creation; or --run-dir PATH)
//!   config.toml     the fully resolved Config of the run
//!   eval.csv        one row per evaluation  (columns: iqrl_learner::metrics)
//!   train.csv       one row per log interval of the learner
//!   checkpoints/    checkpoints (layout: iqrl_learner::checkpoint)
//!   tb/             TensorBoard event files (`tensorboard --logdir runs`)
//!   logs/           log files of the processes of the run (learner, actors, ...)
//! ```

use std::path::{Path, PathBuf};

use crate::config::Config;
use crate::error::{CommonError, Result};

/// A run directory on disk. Cheap to clone; all paths derive from [`RunDir::root`].
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RunDir {
    root: PathBuf,
}

impl RunDir {
    /// Creates a fresh run directory for `cfg`: `explicit` when given (`--run-dir`),
    /// else `cfg.system.runs_dir/<task>-s<seed>-<YYYYmmdd-HHMMSS>`; writes `config.toml`
    /// and the sub-folders. An explicit directory that already holds a run
    /// (a `config.toml`) is refused, so that two runs never mix their CSV rows.
    pub fn create(cfg: &Config, explicit: Option<&Path>) -> Result<Self> {
        let root = match explicit {
            Some(p) => {
                if p.join("config.toml").exists() {
                    return Err(CommonError::RunDir(format!(
                        "{} already holds a run (config.toml exists); pick another --run-dir \
                         or remove it",
                        p.display()
                    )));
                }
                p.to_path_buf()
            }
            None => {
                Self::fresh_path(Path::new(&cfg.system.runs_dir), &cfg.train.task, cfg.train.seed)
            }
        };
        let run = Self { root };
        run.make_folders()?;
        let cfg_path = run.config_path();
        write_atomic(&cfg_path, cfg.to_toml_string().as_bytes())?;
        Ok(run)
    }

    /// Opens an existing run directory (one with a `config.toml`), for eval, plot,
    /// export or resuming. The error says what is missing.
    pub fn open(path: &Path) -> Result<Self> {
        if !path.is_dir() {
            return Err(CommonError::RunDir(format!(
                "{} is not a directory; pass a run directory such as runs/walker-walk-s1-...",
                path.display()
            )));
        }
        let run = Self { root: path.to_path_buf() };
        if !run.config_path().is_file() {
            return Err(CommonError::RunDir(format!(
                "{} has no config.toml, so it is not a run directory written by `iqrl train` \
                 or `iqrl local`",
                path.display()
            )));
        }
        Ok(run)
    }

    /// Reads the run's `config.toml` back.
    pub fn read_config(&self) -> Result<Config> {
        let path = self.config_path();
        let text = std::fs::read_to_string(&path).map_err(|e| io_err(&path, e))?;
        Config::from_toml_str(&text).map_err(|e| {
            CommonError::RunDir(format!("{}: not a valid iqrl config: {e}", path.display()))
        })
    }

    /// Replaces the run's `config.toml` (a resumed run whose budget was extended).
    pub fn write_config(&self, cfg: &Config) -> Result<()> {
        write_atomic(&self.config_path(), cfg.to_toml_string().as_bytes())
    }

    /// Creates (if missing) `checkpoints/`, `tb/` and `logs/`.
    pub fn make_folders(&self) -> Result<()> {
        for d in [self.root.clone(), self.checkpoints_dir(), self.tb_dir(), self.logs_dir()] {
            std::fs::create_dir_all(&d).map_err(|e| io_err(&d, e))?;
        }
        Ok(())
    }

    /// The directory itself.
    pub fn root(&self) -> &Path {
        &self.root
    }
    /// `config.toml`: the resolved configuration.
    pub fn config_path(&self) -> PathBuf {
        self.root.join("config.toml")
    }
    /// `eval.csv`: one row per evaluation.
    pub fn eval_csv(&self) -> PathBuf {
        self.root.join("eval.csv")
    }
    /// `train.csv`: one row per learner log interval.
    pub fn train_csv(&self) -> PathBuf {
        self.root.join("train.csv")
    }
    /// `status.json`: a learner service's progress; only distributed runs have it.
    pub fn status_json(&self) -> PathBuf {
        self.root.join("status.json")
    }
    /// `checkpoints/`.
    pub fn checkpoints_dir(&self) -> PathBuf {
        self.root.join("checkpoints")
    }
    /// `tb/`: TensorBoard event files.
    pub fn tb_dir(&self) -> PathBuf {
        self.root.join("tb")
    }
    /// `logs/`: log files of the run's processes.
    pub fn logs_dir(&self) -> PathBuf {
        self.root.join("logs")
    }
    /// `logs/<name>.log`, e.g. `logs/actor-3.log`.
    pub fn log_path(&self, name: &str) -> PathBuf {
        self.logs_dir().join(format!("{name}.log"))
    }

    /// `parent/<task>-s<seed>-<YYYYmmdd-HHMMSS>`, with `-2`, `-3`, ... appended when two
    /// runs start within the same second.
    fn fresh_path(parent: &Path, task: &str, seed: u64) -> PathBuf {
        Self::fresh(parent, &format!("{}-s{seed}", dir_name(task)))
    }

    /// `parent/<task>-seeds<a>-<b>-..-<YYYYmmdd-HHMMSS>`: where `iqrl train --seeds`
    /// puts its seeds' run directories (`s<seed>/` each) when no `--run-dir` is given.
    pub fn fresh_group_path(parent: &Path, task: &str, seeds: &[u64]) -> PathBuf {
        let seeds: Vec<String> = seeds.iter().map(u64::to_string).collect();
        Self::fresh(parent, &format!("{}-seeds{}", dir_name(task), seeds.join("-")))
    }

    fn fresh(parent: &Path, name: &str) -> PathBuf {
        let base = format!("{name}-{}", utc_stamp(std::time::SystemTime::now()));
        let mut p = parent.join(&base);
        let mut n = 2;
        while p.exists() {
            p = parent.join(format!("{base}-{n}"));
            n += 1;
        }
        p
    }
}

/// Whether `dir` is the directory of a group of seeds (`iqrl train --seeds`, `iqrl
/// learner --seeds`): no run of its own, run directories `s<seed>/` in it.
pub fn is_group(dir: &Path) -> bool {
    !dir.join("config.toml").exists() && !group_seed_dirs(dir).is_empty()
}

/// The seeds' run directories `s<seed>/` of a group directory, in seed order (empty
/// when `dir` holds none or cannot be read).
pub fn group_seed_dirs(dir: &Path) -> Vec<PathBuf> {
    group_seeds(dir).into_iter().map(|(_, p)| p).collect()
}

/// The seeds of a group directory with their run directories `s<seed>/`, in seed
/// order (empty when `dir` holds none or cannot be read).
pub fn group_seeds(dir: &Path) -> Vec<(u64, PathBuf)> {
    let Ok(entries) = std::fs::read_dir(dir) else { return Vec::new() };
    let mut dirs: Vec<(u64, PathBuf)> = entries
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.join("config.toml").is_file())
        .filter_map(|p| {
            let seed = p.file_name()?.to_str()?.strip_prefix('s')?.parse().ok()?;
            Some((seed, p))
        })
        .collect();
    dirs.sort();
    dirs
}

/// A task name as one path component: `gym:Hopper-v5` is `gym-Hopper-v5`,
/// `py:/home/me/env.py:make` is `py-home-me-env.py-make` (no colons, no slashes).
pub fn dir_name(task: &str) -> String {
    let mut out = String::with_capacity(task.len());
    for c in task.chars() {
        let c = if c == ':' || c == '/' || c == '\\' || c.is_whitespace() { '-' } else { c };
        if !(c == '-' && out.ends_with('-')) {
            out.push(c);
        }
    }
    out.trim_matches('-').to_string()
}

/// Writes `bytes` to `path` through a temporary file and a rename, so a reader never
/// sees half a file.
fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    let tmp = path.with_extension("tmp");
    std::fs::write(&tmp, bytes).map_err(|e| io_err(&tmp, e))?;
    std::fs::rename(&tmp, path).map_err(|e| io_err(path, e))
}

fn io_err(path: &Path, source: std::io::Error) -> CommonError {
    CommonError::Io { path: path.display().to_string(), source }
}

/// `YYYYmmdd-HHMMSS` in UTC.
pub fn utc_stamp(t: std::time::SystemTime) -> String {
    let secs = t.duration_since(std::time::UNIX_EPOCH).map(|d| d.as_secs()).unwrap_or(0);
    let (days, rem) = (secs / 86_400, secs % 86_400);
    let (y, m, d) = civil_from_days(days as i64);
    format!("{y:04}{m:02}{d:02}-{:02}{:02}{:02}", rem / 3600, rem % 3600 / 60, rem % 60)
}

/// Days since 1970-01-01 to (year, month, day) in the proleptic Gregorian calendar
/// (H. Hinnant's `civil_from_days`).
fn civil_from_days(z: i64) -> (i64, u32, u32) {
    let z = z + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z.rem_euclid(146_097);
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = (doy - (153 * mp + 2) / 5 + 1) as u32;
    let m = if mp < 10 { mp + 3 } else { mp - 9 } as u32;
    let y = yoe + era * 400 + i64::from(m <= 2);
    (y, m, d)
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::time::{Duration, UNIX_EPOCH};

    #[test]
    fn stamp_of_known_instants() {
        assert_eq!(utc_stamp(UNIX_EPOCH), "19700101-000000");
        // 2024-02-29 13:45:07 UTC (a leap day).
        assert_eq!(utc_stamp(UNIX_EPOCH + Duration::from_secs(1_709_214_307)), "20240229-134507");
        // 2000-12-31 23:59:59 UTC.
        assert_eq!(utc_stamp(UNIX_EPOCH + Duration::from_secs(978_307_199)), "20001231-235959");
    }

    #[test]
    fn create_names_by_task_seed_time_and_round_trips_config() {
        let tmp = tempfile::tempdir().unwrap();
        let mut cfg = Config::default();
        cfg.system.runs_dir = tmp.path().display().to_string();
        cfg.train.seed = 7;
        let a = RunDir::create(&cfg, None).unwrap();
        let b = RunDir::create(&cfg, None).unwrap();
        assert_ne!(a.root(), b.root(), "two runs in one second get distinct folders");
        let name = a.root().file_name().unwrap().to_str().unwrap().to_string();
        assert!(name.starts_with("walker-walk-s7-"), "{name}");
        assert!(a.checkpoints_dir().is_dir() && a.tb_dir().is_dir() && a.logs_dir().is_dir());
        let opened = RunDir::open(a.root()).unwrap();
        assert_eq!(opened.read_config().unwrap(), cfg);
        cfg.train.task = "py:/home/me/my env.py:make".into();
        let c = RunDir::create(&cfg, None).unwrap();
        assert_eq!(c.root().parent().unwrap(), tmp.path(), "one folder, not nested ones");
        let name = c.root().file_name().unwrap().to_str().unwrap().to_string();
        assert!(name.starts_with("py-home-me-my-env.py-make-s7-"), "{name}");
        assert_eq!(dir_name("gym:Hopper-v5"), "gym-Hopper-v5");
    }

    #[test]
    fn explicit_dir_holding_a_run_is_refused() {
        let tmp = tempfile::tempdir().unwrap();
        let cfg = Config::default();
        let dir = tmp.path().join("mine");
        RunDir::create(&cfg, Some(&dir)).unwrap();
        let err = RunDir::create(&cfg, Some(&dir)).unwrap_err().to_string();
        assert!(err.contains("already holds a run"), "{err}");
    }

    #[test]
    fn open_of_a_non_run_names_what_is_missing() {
        let tmp = tempfile::tempdir().unwrap();
        let err = RunDir::open(tmp.path()).unwrap_err().to_string();
        assert!(err.contains("no config.toml"), "{err}");
        let err = RunDir::open(&tmp.path().join("nope")).unwrap_err().to_string();
        assert!(err.contains("not a directory"), "{err}");
    }
}
