//! Recorded runs: the curves of runs of ours kept as a small CSV instead of their run
//! directories (which hold checkpoints and are seldom kept), so that seeds run on
//! different machines or days can be combined later, by `iqrl plot` and `iqrl report`,
//! into a mean and a 95% interval exactly as run directories are.
//!
//! The format is a CSV (comment lines `#...` allowed) with the columns
//! `task,method,seed,env_step,return_mean` and, optionally, `rank_pct_1e-2` and
//! `active_codebook_pct`: one row per run and env step, a field left empty where the run
//! has no value at that step. Each (task, method, seed) is one run; the seeds of one
//! (task, method) are one variant, labelled by the method. Its `seed` column is what
//! tells it from a reference CSV of published means. `iqrl report --curves FILE` writes
//! it from run directories.

use std::collections::{BTreeMap, BTreeSet};
use std::fmt::Write as _;
use std::path::Path;

use anyhow::{bail, Context};

use super::data::{Group, Run, Table};

/// The rank column recorded: the authors' definition at threshold 1e-2, what `iqrl
/// train` and the learner service log as `rank_pct_1e-2`.
pub const RANK_COLUMN: &str = "rank_pct_1e-2";
/// The active-codebook column recorded (% of the batch's codes in use).
pub const CODEBOOK_COLUMN: &str = "active_codebook_pct";
/// The setting a recorded run carries instead of a config: its method.
const METHOD_KEY: &str = "method";
const REQUIRED: [&str; 5] = ["task", "method", "seed", "env_step", "return_mean"];

/// Whether a CSV holds recorded runs (it has a `seed` column) rather than published means.
pub fn is_recorded(t: &Table) -> bool {
    t.col("seed").is_some()
}

/// The runs of a recorded-runs table read from `path` (named in errors).
pub fn runs(t: &Table, path: &Path) -> anyhow::Result<Vec<Run>> {
    let idx = t.require(&REQUIRED, "a recorded-runs CSV (one with a `seed` column)", path)?;
    let optional: Vec<usize> =
        [RANK_COLUMN, CODEBOOK_COLUMN].iter().filter_map(|c| t.col(c)).collect();
    let mut parts: BTreeMap<(String, String, u64), Table> = BTreeMap::new();
    for (i, r) in t.rows.iter().enumerate() {
        let at = || format!("{}: data line {}", path.display(), i + 1);
        let (task, method, seed) = (&r[idx[0]], &r[idx[1]], &r[idx[2]]);
        if task.is_empty() || method.is_empty() {
            bail!("{}: task and method must not be empty", at());
        }
        let seed: u64 = seed
            .parse()
            .with_context(|| format!("{}: seed `{seed}` is not a whole number", at()))?;
        // env_step is required; a value column may be empty where the run has no value.
        for &j in [idx[3], idx[4]].iter().chain(&optional) {
            let v = &r[j];
            if (j == idx[3] || !v.is_empty()) && v.parse::<f64>().is_err() {
                bail!("{}: {} `{v}` is not a number", at(), t.columns[j]);
            }
        }
        parts
            .entry((task.clone(), method.clone(), seed))
            .or_insert_with(|| Table { columns: t.columns.clone(), rows: Vec::new() })
            .rows
            .push(r.clone());
    }
    parts
        .into_iter()
        .map(|((task, method, seed), rows)| {
            let eval_return = rows.xy("env_step", "return_mean");
            if eval_return.is_empty() {
                bail!("{}: seed {seed} of `{method}` on {task} has no return_mean", path.display());
            }
            Ok(Run {
                task,
                settings: BTreeMap::from([(METHOD_KEY.to_string(), method)]),
                seed,
                eval_return,
                rank: rows.xy("env_step", RANK_COLUMN),
                rank_column: rows.col(RANK_COLUMN).map(|_| RANK_COLUMN.to_string()),
                codebook: rows.xy("env_step", CODEBOOK_COLUMN),
            })
        })
        .collect()
}

/// Recorded runs grouped by task and method, each group labelled by its method. A seed
/// that comes twice for one (task, method) is an error: two files of the same run, or
/// one file named twice, would otherwise count as two seeds.
pub fn group(runs: Vec<Run>) -> anyhow::Result<Vec<Group>> {
    let mut by: BTreeMap<(String, String), Vec<Run>> = BTreeMap::new();
    for r in runs {
        let method = r.settings.get(METHOD_KEY).cloned().unwrap_or_default();
        let key = (r.task.clone(), method);
        let seeds = by.entry(key.clone()).or_default();
        if seeds.iter().any(|s| s.seed == r.seed) {
            bail!(
                "seed {} of `{}` on {} is given twice (the same run in two recorded-runs \
                 files, or one file named twice)",
                r.seed,
                key.1,
                key.0
            );
        }
        seeds.push(r);
    }
    Ok(by.into_iter().map(|((task, label), runs)| Group { task, label, runs }).collect())
}

/// The recorded-runs CSV of the runs of `groups`: per run, its return, rank and
/// active-codebook points at the union of their env steps. Each group's method is its
/// label, or `method` when given (one group only). `notes` become comment lines on top.
pub fn write(groups: &[Group], method: Option<&str>, notes: &[String]) -> anyhow::Result<String> {
    if method.is_some() && groups.len() > 1 {
        let labels: Vec<String> =
            groups.iter().map(|g| format!("{}: {}", g.task, g.label)).collect();
        bail!(
            "--method names one variant, but these runs form {} ({}): record them one \
             variant at a time",
            groups.len(),
            labels.join("; ")
        );
    }
    let mut s = String::new();
    for n in notes {
        for line in n.lines() {
            let _ = writeln!(s, "# {line}");
        }
    }
    let _ = writeln!(s, "# Written by iqrl report --curves (iqrl {}).", env!("CARGO_PKG_VERSION"));
    let _ = writeln!(s, "{},{RANK_COLUMN},{CODEBOOK_COLUMN}", REQUIRED.join(","));
    for g in groups {
        let name = method.unwrap_or(&g.label);
        if name.contains(',') || name.trim() != name || name.is_empty() {
            bail!("method `{name}`: a recorded method name must be non-empty, without commas or outer spaces");
        }
        let mut seen = BTreeSet::new();
        for r in &g.runs {
            if !seen.insert(r.seed) {
                bail!(
                    "two runs of `{}` on {} have seed {}: record them in separate files",
                    g.label,
                    g.task,
                    r.seed
                );
            }
            let rank: &[(f64, f64)] =
                if r.rank_column.as_deref() == Some(RANK_COLUMN) { &r.rank } else { &[] };
            let mut steps: Vec<f64> =
                r.eval_return.iter().chain(rank).chain(&r.codebook).map(|p| p.0).collect();
            steps.sort_by(f64::total_cmp);
            steps.dedup();
            let value = |c: &[(f64, f64)], x: f64| {
                c.iter().find(|p| p.0 == x).map(|p| p.1.to_string()).unwrap_or_default()
            };
            for x in steps {
                let _ = writeln!(
                    s,
                    "{},{name},{},{x},{},{},{}",
                    r.task,
                    r.seed,
                    value(&r.eval_return, x),
                    value(rank, x),
                    value(&r.codebook, x)
                );
            }
        }
    }
    Ok(s)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn table(text: &str) -> Table {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("r.csv");
        std::fs::write(&p, text).unwrap();
        Table::read(&p).unwrap()
    }

    const TWO_SEEDS: &str = "# recorded\n\
        task,method,seed,env_step,return_mean,rank_pct_1e-2\n\
        walker-walk,ours,1,10000,20,50\n\
        walker-walk,ours,1,20000,100,\n\
        walker-walk,ours,2,10000,40,55\n\
        walker-walk,ours,2,20000,300,60\n\
        walker-walk,other,1,20000,7,\n";

    #[test]
    fn seeds_of_one_method_are_one_group_labelled_by_it() {
        let t = table(TWO_SEEDS);
        assert!(is_recorded(&t));
        let groups = group(runs(&t, Path::new("r.csv")).unwrap()).unwrap();
        let shape: Vec<(&str, usize)> =
            groups.iter().map(|g| (g.label.as_str(), g.runs.len())).collect();
        assert_eq!(shape, [("other", 1), ("ours", 2)]);
        let s1 = &groups[1].runs[0];
        assert_eq!((s1.seed, s1.eval_return.clone()), (1, vec![(10000.0, 20.0), (20000.0, 100.0)]));
        // An empty field is no value at that step, not zero.
        assert_eq!(s1.rank, vec![(10000.0, 50.0)]);
        assert_eq!(s1.rank_column.as_deref(), Some(RANK_COLUMN));
        assert!(s1.codebook.is_empty());
    }

    #[test]
    fn written_curves_read_back_the_same() {
        let t = table(TWO_SEEDS);
        let groups = group(runs(&t, Path::new("r.csv")).unwrap()).unwrap();
        let text = write(&groups, None, &["command: x".into()]).unwrap();
        assert!(text.starts_with("# command: x\n"));
        let again = group(runs(&table(&text), Path::new("w.csv")).unwrap()).unwrap();
        for (a, b) in groups.iter().zip(&again) {
            assert_eq!((&a.task, &a.label), (&b.task, &b.label));
            for (x, y) in a.runs.iter().zip(&b.runs) {
                assert_eq!((x.seed, &x.eval_return, &x.rank), (y.seed, &y.eval_return, &y.rank));
            }
        }
        let err = write(&groups, Some("iQRL"), &[]).unwrap_err().to_string();
        assert!(err.contains("these runs form 2"), "{err}");
    }

    #[test]
    fn bad_rows_and_repeated_seeds_are_errors_naming_them() {
        let bad_seed = "task,method,seed,env_step,return_mean\nwalker-walk,ours,one,1000,5\n";
        let err = runs(&table(bad_seed), Path::new("r.csv")).unwrap_err().to_string();
        assert!(err.contains("data line 1: seed `one` is not a whole number"), "{err}");
        let bad_value = "task,method,seed,env_step,return_mean\nwalker-walk,ours,1,1000,lots\n";
        let err = runs(&table(bad_value), Path::new("r.csv")).unwrap_err().to_string();
        assert!(err.contains("return_mean `lots` is not a number"), "{err}");
        let no_step = "task,method,seed,return_mean\nwalker-walk,ours,1,5\n";
        let err = runs(&table(no_step), Path::new("r.csv")).unwrap_err().to_string();
        assert!(err.contains("needs the columns task,method,seed,env_step,return_mean"), "{err}");
        let one = runs(&table(TWO_SEEDS), Path::new("r.csv")).unwrap();
        let twice: Vec<Run> = one.iter().chain(&one).cloned().collect();
        let err = group(twice).unwrap_err().to_string();
        assert!(err.contains("seed 1 of `other` on walker-walk is given twice"), "{err}");
    }
}
