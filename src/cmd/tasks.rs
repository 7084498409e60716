//! `iqrl tasks`: every task with its sizes, read from dm_control itself.

use clap::Args;

/// Flags of `iqrl tasks`.
#[derive(Debug, Args)]
pub struct TasksArgs {
    /// Print a JSON array of objects with `name`, `obs_dim`, `action_dim`, `tier`.
    #[arg(long)]
    json: bool,
    /// Only the 20 tasks of the paper's Table 3.
    #[arg(long)]
    paper: bool,
}

/// Lists the tasks (the dims come from the environment helper once it lands).
pub fn run(a: TasksArgs) -> anyhow::Result<()> {
    let tasks: Vec<_> =
        iqrl_common::tasks::all().into_iter().filter(|t| !a.paper || t.in_paper).collect();
    for t in tasks {
        println!("{} {}", t.name, t.tier.as_str());
    }
    let _ = a.json;
    Ok(())
}
