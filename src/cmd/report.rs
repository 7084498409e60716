//! `iqrl report`: a Markdown table of eval return at chosen env steps, per task and
//! variant (the same grouping as `iqrl plot`: seeds of one setting are one row), with
//! the mean and 95% t-interval over seeds, beside reference rows (published peers).
//!
//! A run's return at step x is its eval curve at x (linear between evaluations); a run
//! whose evaluations do not reach x does not count there, and the seed count of each
//! cell says how many did. Arguments may be run directories or folders holding them
//! (a sweep directory), searched to any depth, and recorded runs (a `--reference` CSV
//! with a `seed` column) count as run directories do. `--curves FILE` writes the runs'
//! curves as such a CSV, so that a run's evidence outlives its run directory and seeds
//! run apart can be combined later.

use std::fmt::Write as _;
use std::path::PathBuf;

use anyhow::{bail, Context};
use clap::Args;

use crate::plot::data::{self, Group, Reference};
use crate::plot::recorded;

/// Flags of this command.
#[derive(Debug, Args)]
pub struct ReportArgs {
    /// Run directories, or folders holding run directories (e.g. a sweep directory).
    /// May be left out when `--reference` names recorded runs.
    #[arg(value_name = "DIR")]
    runs: Vec<PathBuf>,
    /// Env steps to report the return at, comma-separated (default: a quarter, half and
    /// all of the longest run's last evaluation, rounded down to 1000s).
    #[arg(long, value_delimiter = ',', value_name = "STEPS")]
    at: Vec<u64>,
    /// Reference rows (a CSV with columns `task,method,env_step,return_mean`, e.g.
    /// bench/reference/peers.csv); only the tasks of the runs are shown. A CSV that also
    /// has a `seed` column holds recorded runs (see `--curves`): each method's seeds are
    /// one variant, with a mean and interval as run directories get.
    /// Repeatable: each file's rows are added.
    #[arg(long, value_name = "CSV")]
    reference: Vec<PathBuf>,
    /// Also write the table to this file.
    #[arg(long, value_name = "FILE")]
    out: Option<PathBuf>,
    /// Write the runs' curves (eval return, rank, active codebook against env steps, per
    /// seed) to this CSV, which `--reference` reads back as recorded runs.
    #[arg(long, value_name = "FILE")]
    curves: Option<PathBuf>,
    /// The method name `--curves` gives the runs (default: the variant's label, e.g.
    /// `iQRL`); only when they form one variant.
    #[arg(long, value_name = "NAME", requires = "curves")]
    method: Option<String>,
    /// A comment line for the top of the `--curves` file (e.g. the command that made the
    /// runs). Repeatable.
    #[arg(long, value_name = "TEXT", requires = "curves")]
    note: Vec<String>,
}

/// Runs the command.
pub fn run(a: ReportArgs) -> anyhow::Result<()> {
    let (groups, refs) = data::load_groups(&a.runs, &a.reference)?;
    let at = if a.at.is_empty() { default_steps(&groups)? } else { a.at.clone() };
    if at.contains(&0) {
        bail!("--at 0: env steps to report must be positive");
    }
    let table = markdown(&groups, &refs, &at);
    // Written before the table files so that a refused --method leaves nothing half done.
    if let Some(path) = &a.curves {
        let text = recorded::write(&groups, a.method.as_deref(), &a.note)?;
        std::fs::write(path, text).with_context(|| format!("cannot write {}", path.display()))?;
        eprintln!("wrote {}", path.display());
    }
    print!("{table}");
    if let Some(out) = &a.out {
        std::fs::write(out, &table).with_context(|| format!("cannot write {}", out.display()))?;
        eprintln!("wrote {}", out.display());
    }
    Ok(())
}

/// A quarter, half and all of the longest run's last evaluation, in 1000s.
fn default_steps(groups: &[Group]) -> anyhow::Result<Vec<u64>> {
    let last = groups
        .iter()
        .flat_map(|g| g.runs.iter())
        .filter_map(|r| r.eval_return.last().map(|p| p.0))
        .fold(0.0f64, f64::max) as u64;
    if last < 1000 {
        bail!("the runs' evaluations end before 1000 env steps; pass --at STEPS");
    }
    let mut steps: Vec<u64> = [last / 4, last / 2, last].iter().map(|s| s / 1000 * 1000).collect();
    steps.retain(|s| *s > 0);
    steps.dedup();
    Ok(steps)
}

/// The table: one row per (task, variant), then the task's reference methods.
pub fn markdown(groups: &[Group], refs: &[Reference], at: &[u64]) -> String {
    let mut s = String::new();
    let head: Vec<String> = at.iter().map(|x| format!("return @ {}", steps_label(*x))).collect();
    let _ = writeln!(s, "| task | variant | seeds | {} |", head.join(" | "));
    let _ = writeln!(s, "|---|---|---|{}", "---|".repeat(at.len()));
    let mut tasks: Vec<&str> = groups.iter().map(|g| g.task.as_str()).collect();
    tasks.dedup();
    for task in tasks {
        for g in groups.iter().filter(|g| g.task == task) {
            let curves: Vec<&[(f64, f64)]> =
                g.runs.iter().map(|r| r.eval_return.as_slice()).collect();
            let cells: Vec<String> = at.iter().map(|x| cell(&curves, *x as f64)).collect();
            let _ =
                writeln!(s, "| {task} | {} | {} | {} |", g.label, g.runs.len(), cells.join(" | "));
        }
        for r in refs.iter().filter(|r| r.task == task) {
            let cells: Vec<String> = at
                .iter()
                .map(|x| match r.points.iter().find(|p| p.0 == *x as f64) {
                    Some(p) => format!("{:.0}", p.1),
                    None => "-".to_string(),
                })
                .collect();
            let _ =
                writeln!(s, "| {task} | {} (reference) | - | {} |", r.method, cells.join(" | "));
        }
    }
    s
}

/// `mean ± half-width (n)` over the curves that reach x; `-` when none does.
fn cell(curves: &[&[(f64, f64)]], x: f64) -> String {
    let band = data::band_at(curves, x);
    match band {
        None => "-".to_string(),
        Some((mean, _, 1)) => format!("{mean:.0} (1)"),
        Some((mean, half, n)) => format!("{mean:.0} ± {half:.0} ({n})"),
    }
}

/// 20000 -> `20k`, 1500 -> `1500`.
fn steps_label(x: u64) -> String {
    if x >= 1000 && x.is_multiple_of(1000) {
        format!("{}k", x / 1000)
    } else {
        x.to_string()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::plot::data::Run;

    fn run(task: &str, lr: &str, curve: &[(f64, f64)]) -> Run {
        Run {
            task: task.into(),
            seed: 1,
            settings: [("td3.lr".to_string(), lr.to_string())].into_iter().collect(),
            eval_return: curve.to_vec(),
            rank: Vec::new(),
            rank_column: None,
            codebook: Vec::new(),
        }
    }

    #[test]
    fn cells_are_mean_interval_and_count_over_the_seeds_that_reach_the_step() {
        let groups = data::group(vec![
            run("cartpole-balance", "0.001", &[(0.0, 0.0), (2000.0, 100.0)]),
            run("cartpole-balance", "0.001", &[(0.0, 0.0), (2000.0, 300.0)]),
            run("cartpole-balance", "0.001", &[(0.0, 0.0), (1000.0, 50.0)]),
            run("cartpole-balance", "0.0003", &[(0.0, 0.0), (2000.0, 40.0)]),
        ]);
        let refs = vec![Reference {
            task: "cartpole-balance".into(),
            method: "Peer".into(),
            points: vec![(2000.0, 777.0)],
        }];
        let t = markdown(&groups, &refs, &[1000, 2000]);
        let lines: Vec<&str> = t.lines().collect();
        assert_eq!(lines[0], "| task | variant | seeds | return @ 1k | return @ 2k |");
        // At 1k: 50, 150, 50 -> mean 83.3, sd 57.7, t(2) = 4.303 -> half 143.4.
        assert_eq!(
            lines[2],
            "| cartpole-balance | td3.lr=0.001 | 3 | 83 ± 143 (3) | 200 ± 1271 (2) |"
        );
        assert_eq!(lines[3], "| cartpole-balance | td3.lr=0.0003 | 1 | 20 (1) | 40 (1) |");
        assert_eq!(lines[4], "| cartpole-balance | Peer (reference) | - | - | 777 |");
    }
}
