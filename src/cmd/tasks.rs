//! `iqrl tasks`: every dm_control and Gymnasium task with its sizes, from the static
//! tables ([`TaskSpec::of`]; the actor crate's spec tests check them against dm_control
//! and Gymnasium themselves). `iqrl tasks --probe TASK` loads one environment of any
//! task, a custom `py:` one included, and prints what it states; for a custom one also
//! the `[custom_env]` section a learner without Python needs in its config.
//!
//! [`fill_custom_env`] is the same probe for a run: the commands that build a run
//! configuration call it, so a `py:` task's sizes are in the run's `config.toml`.

use clap::Args;
use iqrl_common::config::{Config, CustomEnvConfig};
use iqrl_common::tasks::Source;
use iqrl_common::TaskSpec;
use serde::Serialize;

/// Flags of `iqrl tasks`.
#[derive(Debug, Args)]
pub struct TasksArgs {
    /// Print a JSON array of objects with `name`, `suite` (`dm_control` or `gym`),
    /// `obs_dim`, `action_dim`, `tier` (plus `domain`, `task`, `in_paper`,
    /// `episode_env_steps` and the observation keys in flattening order).
    #[arg(long)]
    json: bool,
    /// Only the 20 tasks of the paper's Table 3.
    #[arg(long)]
    paper: bool,
    /// Load one environment of TASK (any task, `py:MODULE:FUNCTION` too) and print its
    /// spec as the environment states it, at action repeat 1.
    #[arg(long, value_name = "TASK")]
    probe: Option<String>,
}

/// One row of the listing.
#[derive(Debug, Serialize)]
struct Row {
    name: String,
    suite: Source,
    obs_dim: usize,
    action_dim: usize,
    tier: &'static str,
    domain: String,
    task: String,
    in_paper: bool,
    episode_env_steps: Option<u64>,
    obs_keys: Vec<ObsKey>,
}

#[derive(Debug, Serialize)]
struct ObsKey {
    key: String,
    shape: Vec<usize>,
}

/// Lists the tasks, or probes one.
pub fn run(a: TasksArgs) -> anyhow::Result<()> {
    if let Some(task) = &a.probe {
        return probe(task, a.json);
    }
    let tasks: Vec<_> =
        iqrl_common::tasks::all().into_iter().filter(|t| !a.paper || t.in_paper).collect();
    let mut rows = Vec::with_capacity(tasks.len());
    for t in tasks {
        let s = TaskSpec::of(&t.name, 1)?;
        rows.push(Row {
            name: t.name,
            suite: t.source,
            obs_dim: s.obs_dim,
            action_dim: s.action_dim,
            tier: t.tier.as_str(),
            domain: t.domain,
            task: t.task,
            in_paper: t.in_paper,
            episode_env_steps: s.episode_env_steps,
            obs_keys: s.obs_keys.into_iter().map(|(key, shape)| ObsKey { key, shape }).collect(),
        });
    }
    if a.json {
        println!("{}", serde_json::to_string_pretty(&rows)?);
        return Ok(());
    }
    println!("{:<30} {:>7} {:>6}  {:<6}  paper", "task", "obs", "action", "tier");
    for r in &rows {
        let paper = if r.in_paper { "yes" } else { "" };
        let line =
            format!("{:<30} {:>7} {:>6}  {:<6}  {paper}", r.name, r.obs_dim, r.action_dim, r.tier);
        println!("{}", line.trim_end());
    }
    if !a.paper {
        println!("py:MODULE:FUNCTION (or py:PATH.py:FUNCTION): your own environment; see README");
    }
    Ok(())
}

/// `[custom_env]` of a probed spec.
fn custom_env_of(s: &TaskSpec) -> CustomEnvConfig {
    let f64s = |v: &[f32]| v.iter().map(|&x| f64::from(x)).collect();
    CustomEnvConfig {
        obs_dim: s.obs_dim,
        action_low: f64s(&s.action_low),
        action_high: f64s(&s.action_high),
        episode_env_steps: s.episode_env_steps.unwrap_or(0),
    }
}

/// The config with `[custom_env]` filled from one environment of its task, when the task
/// is custom and the section is empty (without Python: as it is).
#[cfg_attr(not(feature = "python"), allow(unused_mut))]
pub fn fill_custom_env(mut cfg: Config) -> anyhow::Result<Config> {
    let t = iqrl_common::tasks::find(&cfg.train.task)?;
    if t.source != Source::Python || cfg.custom_env.obs_dim > 0 {
        return Ok(cfg);
    }
    #[cfg(feature = "python")]
    {
        let spec = iqrl_actor::env::probe(&cfg.train.task, cfg.train.action_repeat)?;
        cfg.custom_env = custom_env_of(&spec);
        cfg.validate()?;
        tracing::info!(task = %t.name, obs_dim = spec.obs_dim, action_dim = spec.action_dim,
            episode_env_steps = ?spec.episode_env_steps, "custom environment probed");
    }
    Ok(cfg)
}

fn probe(task: &str, json: bool) -> anyhow::Result<()> {
    let s = iqrl_actor::env::probe(task, 1)?;
    if json {
        println!("{}", serde_json::to_string_pretty(&s)?);
        return Ok(());
    }
    println!(
        "{}: obs {} action {} time limit {:?} env steps",
        s.task, s.obs_dim, s.action_dim, s.episode_env_steps
    );
    println!("action bounds: {:?} .. {:?}", s.action_low, s.action_high);
    let keys: Vec<String> = s.obs_keys.iter().map(|(k, sh)| format!("{k} {sh:?}")).collect();
    println!("observation (flattening order): {}", keys.join(", "));
    if iqrl_common::tasks::find(task)?.source == Source::Python {
        #[derive(Serialize)]
        struct Section {
            custom_env: CustomEnvConfig,
        }
        println!("\n# for the config of a learner without Python (--config FILE):");
        print!("{}", toml::to_string(&Section { custom_env: custom_env_of(&s) })?);
    }
    Ok(())
}
