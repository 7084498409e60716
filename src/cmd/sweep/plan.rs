//! What a sweep is: its spec (`sweep.toml` in the sweep directory), the runs it expands
//! to (tasks x grid points x seeds), and where each run stands on disk.
//!
//! ```text
//! SWEEP_DIR/
//!   sweep.toml                      the spec (written by the first `iqrl sweep`)
//!   base-config.toml                its `--config` file, when it has one
//!   runs/<task>/<variant>/s<seed>/  one ordinary run directory per run
//!   logs/<task>__<variant>__s<seed>.log   its process's output (appended on resume)
//!   abandoned/                      runs interrupted before their first checkpoint
//! ```
//!
//! `<variant>` names the grid point, e.g. `td3.n_step=3,encoder.quantize=false`, or
//! `base` without a grid.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context};
use iqrl_common::config::{Config, Override};
use iqrl_common::rundir::RunDir;
use serde::{Deserialize, Serialize};

/// One grid axis: a config key and the values it takes.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Axis {
    /// `section.key`.
    pub key: String,
    /// Values as written on the command line (TOML values).
    pub values: Vec<String>,
}

/// What `iqrl sweep` runs, as stored in `sweep.toml`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Spec {
    /// dm_control tasks.
    pub tasks: Vec<String>,
    /// Run seeds.
    pub seeds: Vec<u64>,
    /// Env-step budget of every run (may grow on a later invocation: runs continue).
    pub env_steps: u64,
    /// The text of a TOML config file applied to every run (kept here, and written to
    /// `base-config.toml` beside it, so that the sweep does not depend on the file it
    /// was read from, and a cluster node finds it in the sweep directory).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub config: Option<String>,
    /// `section.key=value` overrides applied to every run.
    #[serde(default)]
    pub set: Vec<String>,
    /// Grid axes; every combination is one variant.
    #[serde(default)]
    pub grid: Vec<Axis>,
    /// Every run logs to Weights & Biases (`iqrl train --wandb`): a way of recording,
    /// not of training, so a later invocation may turn it on (never off).
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub wandb: bool,
}

/// One run of a sweep.
#[derive(Debug, Clone, PartialEq)]
pub struct Planned {
    /// Task.
    pub task: String,
    /// Seed.
    pub seed: u64,
    /// The grid point, `key=value` pairs.
    pub point: Vec<(String, String)>,
    /// `<task>__<variant>__s<seed>`: the run's name in logs and progress.
    pub name: String,
    /// Its run directory.
    pub dir: PathBuf,
    /// Its log file.
    pub log: PathBuf,
}

/// Where a run stands.
#[derive(Debug, Clone, PartialEq)]
pub enum Stage {
    /// No run directory yet.
    New,
    /// Interrupted (or shorter than the budget) with a checkpoint: `iqrl train --resume`.
    Resume,
    /// Interrupted before its first checkpoint: moved aside and started again.
    Restart,
    /// Evaluated at the budget.
    Complete,
}

impl Spec {
    /// Checks the spec: lists not empty, each grid key once, and every run's config
    /// resolves (so a bad key, value or task fails before anything starts).
    pub fn validate(&self, root: &Path) -> anyhow::Result<()> {
        if self.tasks.is_empty() {
            bail!("a sweep needs at least one task (--task T1,T2)");
        }
        if self.seeds.is_empty() {
            bail!("a sweep needs at least one seed (--seeds 1,2,3)");
        }
        for (i, a) in self.grid.iter().enumerate() {
            if a.values.is_empty() {
                bail!("--grid {}: give at least one value (KEY=V1,V2)", a.key);
            }
            if self.grid[..i].iter().any(|b| b.key == a.key) {
                bail!("--grid {} is given twice; list all its values in one --grid", a.key);
            }
        }
        for p in self.points() {
            for task in &self.tasks {
                self.resolve(root, task, self.seeds[0], &p).with_context(|| {
                    format!("the sweep's run of {task} at {}", variant_name(&p))
                })?;
            }
        }
        Ok(())
    }

    /// Every grid point (one empty point without a grid), first axis slowest.
    pub fn points(&self) -> Vec<Vec<(String, String)>> {
        let mut points = vec![Vec::new()];
        for a in &self.grid {
            points = points
                .into_iter()
                .flat_map(|p| {
                    a.values.iter().map(move |v| {
                        let mut q = p.clone();
                        q.push((a.key.clone(), v.clone()));
                        q
                    })
                })
                .collect();
        }
        points
    }

    /// The `--set` overrides of one run (the spec's, then the grid point's).
    pub fn overrides(&self, point: &[(String, String)]) -> anyhow::Result<Vec<Override>> {
        self.set
            .iter()
            .cloned()
            .chain(point.iter().map(|(k, v)| format!("{k}={v}")))
            .map(|s| s.parse::<Override>().map_err(anyhow::Error::from))
            .collect()
    }

    /// The resolved config of one run.
    pub fn resolve(
        &self,
        root: &Path,
        task: &str,
        seed: u64,
        point: &[(String, String)],
    ) -> anyhow::Result<Config> {
        let mut o = self.overrides(point)?;
        o.push(Override { key: "train.seed".into(), value: toml::Value::Integer(seed as i64) });
        o.push(Override {
            key: "train.env_steps".into(),
            value: toml::Value::Integer(self.env_steps as i64),
        });
        Ok(Config::resolve(Some(task), self.config_file(root)?.as_deref(), &o)?)
    }

    /// `base-config.toml` in the sweep directory, written from [`Spec::config`] when
    /// missing or different; `None` without a config file.
    pub fn config_file(&self, root: &Path) -> anyhow::Result<Option<PathBuf>> {
        let Some(text) = &self.config else { return Ok(None) };
        let path = root.join("base-config.toml");
        if std::fs::read_to_string(&path).ok().as_deref() != Some(text.as_str()) {
            std::fs::write(&path, text)
                .with_context(|| format!("cannot write {}", path.display()))?;
        }
        Ok(Some(path))
    }

    /// Every run, in order: task, then grid point, then seed.
    pub fn runs(&self, root: &Path) -> Vec<Planned> {
        let mut out = Vec::new();
        for task in &self.tasks {
            for point in self.points() {
                let variant = variant_name(&point);
                for &seed in &self.seeds {
                    let name = format!("{task}__{variant}__s{seed}");
                    out.push(Planned {
                        task: task.clone(),
                        seed,
                        point: point.clone(),
                        dir: root.join("runs").join(task).join(&variant).join(format!("s{seed}")),
                        log: root.join("logs").join(format!("{name}.log")),
                        name,
                    });
                }
            }
        }
        out
    }

    /// Whether `other` is the same sweep (all but the budget equal).
    pub fn same_sweep(&self, other: &Spec) -> bool {
        let runs_of = |s: &Spec| Spec { env_steps: 0, wandb: false, ..s.clone() };
        runs_of(self) == runs_of(other)
    }

    /// Reads `sweep.toml`.
    pub fn load(path: &Path) -> anyhow::Result<Self> {
        let text = std::fs::read_to_string(path)
            .with_context(|| format!("cannot read {}", path.display()))?;
        toml::from_str(&text).with_context(|| format!("{} is not a sweep spec", path.display()))
    }

    /// Writes `sweep.toml` (through a temporary file, so a crash leaves the old one).
    pub fn store(&self, path: &Path) -> anyhow::Result<()> {
        let tmp = path.with_extension("toml.tmp");
        std::fs::write(&tmp, toml::to_string(self)?)
            .with_context(|| format!("cannot write {}", tmp.display()))?;
        std::fs::rename(&tmp, path).with_context(|| format!("cannot write {}", path.display()))?;
        Ok(())
    }
}

/// `key=value,key=value` with characters a folder name should not hold replaced; `base`
/// for the empty point.
pub fn variant_name(point: &[(String, String)]) -> String {
    if point.is_empty() {
        return "base".to_string();
    }
    point
        .iter()
        .map(|(k, v)| {
            let v: String = v
                .chars()
                .filter(|c| !c.is_whitespace())
                .map(|c| if c.is_ascii_alphanumeric() || "._-=+".contains(c) { c } else { '_' })
                .collect();
            format!("{k}={v}")
        })
        .collect::<Vec<_>>()
        .join(",")
}

/// Parses `KEY=V1,V2,...`; commas inside brackets or quotes belong to the value
/// (`td3.mlp_dims=[256,256],[512,512]` is two values).
pub fn parse_axis(s: &str) -> Result<Axis, String> {
    let (key, rest) = s
        .split_once('=')
        .ok_or_else(|| format!("`{s}`: expected KEY=V1,V2 (e.g. td3.n_step=1,3)"))?;
    let (mut values, mut cur, mut depth, mut quote) = (Vec::new(), String::new(), 0i32, false);
    for c in rest.chars() {
        match c {
            '"' => quote = !quote,
            '[' | '{' if !quote => depth += 1,
            ']' | '}' if !quote => depth -= 1,
            ',' if depth == 0 && !quote => {
                values.push(std::mem::take(&mut cur).trim().to_string());
                continue;
            }
            _ => {}
        }
        cur.push(c);
    }
    values.push(cur.trim().to_string());
    if key.trim().is_empty() || values.iter().any(String::is_empty) {
        return Err(format!("`{s}`: expected KEY=V1,V2 with no empty value"));
    }
    Ok(Axis { key: key.trim().to_string(), values })
}

impl Planned {
    /// Where this run stands, for a budget of `env_steps`.
    pub fn stage(&self, env_steps: u64) -> anyhow::Result<Stage> {
        if !self.dir.join("config.toml").is_file() {
            return Ok(Stage::New);
        }
        let run = RunDir::open(&self.dir)?;
        if last_env_step(&run.eval_csv()) >= env_steps && has_checkpoint(&run)? {
            return Ok(Stage::Complete);
        }
        Ok(if has_checkpoint(&run)? { Stage::Resume } else { Stage::Restart })
    }

    /// Env steps this run has reached, from the last rows of its CSV files.
    pub fn env_step(&self) -> u64 {
        last_env_step(&self.dir.join("train.csv")).max(last_env_step(&self.dir.join("eval.csv")))
    }
}

fn has_checkpoint(run: &RunDir) -> anyhow::Result<bool> {
    Ok(iqrl_learner::checkpoint::latest(&run.checkpoints_dir())?.is_some())
}

/// The `env_step` (first column) of a CSV's last complete row; 0 without one.
pub fn last_env_step(csv: &Path) -> u64 {
    let Ok(text) = std::fs::read_to_string(csv) else {
        return 0;
    };
    text.lines()
        .rev()
        .filter(|l| !l.starts_with('#'))
        .find_map(|l| l.split(',').next()?.trim().parse::<f64>().ok())
        .map_or(0, |x| x as u64)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn axes_keep_bracketed_commas_and_points_cover_the_grid() {
        let a = parse_axis("td3.mlp_dims=[256, 256],[512,512]").unwrap();
        assert_eq!(a.values, vec!["[256, 256]", "[512,512]"]);
        assert!(parse_axis("td3.n_step").is_err());
        assert!(parse_axis("td3.n_step=1,,3").is_err());
        let spec = Spec {
            tasks: vec!["cartpole-balance".into(), "reacher-easy".into()],
            seeds: vec![1, 2],
            env_steps: 2000,
            config: None,
            set: vec![],
            grid: vec![parse_axis("td3.n_step=1,3").unwrap(), a],
            wandb: false,
        };
        assert_eq!(spec.points().len(), 4);
        let runs = spec.runs(Path::new("/s"));
        assert_eq!(runs.len(), 16);
        assert_eq!(
            runs[0].dir,
            Path::new("/s/runs/cartpole-balance/td3.n_step=1,td3.mlp_dims=_256_256_/s1")
        );
        assert_eq!(runs[1].name, "cartpole-balance__td3.n_step=1,td3.mlp_dims=_256_256___s2");
        let tmp = tempfile::tempdir().unwrap();
        spec.validate(tmp.path()).unwrap();
        // Neither logging to W&B nor a larger budget makes another sweep; other seeds do.
        assert!(spec.same_sweep(&Spec { wandb: true, env_steps: 3000, ..spec.clone() }));
        assert!(!spec.same_sweep(&Spec { seeds: vec![1], ..spec.clone() }));
        let mut bad = spec.clone();
        bad.grid.push(parse_axis("td3.no_such_key=1").unwrap());
        let msg = format!("{:#}", bad.validate(tmp.path()).unwrap_err());
        assert!(msg.contains("no_such_key"), "{msg}");
        let mut longer = spec.clone();
        longer.env_steps = 9000;
        assert!(spec.same_sweep(&longer));
        longer.seeds.push(3);
        assert!(!spec.same_sweep(&longer));
    }
}
