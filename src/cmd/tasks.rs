//! `iqrl tasks`: every task with its sizes, from the static table of dm_control's specs
//! ([`TaskSpec::of`]; the actor crate's spec test checks it against dm_control itself).

use clap::Args;
use iqrl_common::TaskSpec;
use serde::Serialize;

/// Flags of `iqrl tasks`.
#[derive(Debug, Args)]
pub struct TasksArgs {
    /// Print a JSON array of objects with `name`, `obs_dim`, `action_dim`, `tier` (plus
    /// `domain`, `task`, `in_paper`, `episode_env_steps` and the observation keys in
    /// flattening order).
    #[arg(long)]
    json: bool,
    /// Only the 20 tasks of the paper's Table 3.
    #[arg(long)]
    paper: bool,
}

/// One row of the listing.
#[derive(Debug, Serialize)]
struct Row {
    name: String,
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

/// Lists the tasks.
pub fn run(a: TasksArgs) -> anyhow::Result<()> {
    let tasks: Vec<_> =
        iqrl_common::tasks::all().into_iter().filter(|t| !a.paper || t.in_paper).collect();
    let mut rows = Vec::with_capacity(tasks.len());
    for t in tasks {
        let s = TaskSpec::of(&t.name, 1)?;
        rows.push(Row {
            name: t.name,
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
    println!("{:<28} {:>7} {:>6}  {:<6}  paper", "task", "obs", "action", "tier");
    for r in &rows {
        let paper = if r.in_paper { "yes" } else { "" };
        let line =
            format!("{:<28} {:>7} {:>6}  {:<6}  {paper}", r.name, r.obs_dim, r.action_dim, r.tier);
        println!("{}", line.trim_end());
    }
    Ok(())
}
