//! What `iqrl plot` draws: the runs' CSV files, grouped by task and variant, reduced to
//! a mean and a 95% confidence interval over seeds.

use std::collections::BTreeMap;
use std::path::Path;

use anyhow::{bail, Context};
use iqrl_common::rundir::RunDir;

use super::recorded;

/// A numeric CSV: header names and rows (comment lines `#...` skipped).
#[derive(Debug, Clone, Default)]
pub struct Table {
    /// Column names.
    pub columns: Vec<String>,
    /// Rows of raw fields.
    pub rows: Vec<Vec<String>>,
}

impl Table {
    /// Reads a CSV file.
    pub fn read(path: &Path) -> anyhow::Result<Self> {
        let text = std::fs::read_to_string(path)
            .with_context(|| format!("cannot read {}", path.display()))?;
        let mut lines = text.lines().filter(|l| !l.trim().is_empty() && !l.starts_with('#'));
        let Some(header) = lines.next() else {
            return Ok(Self::default());
        };
        let columns: Vec<String> = header.split(',').map(|s| s.trim().to_string()).collect();
        let mut rows = Vec::new();
        for (i, l) in lines.enumerate() {
            let row: Vec<String> = l.split(',').map(|s| s.trim().to_string()).collect();
            if row.len() != columns.len() {
                bail!(
                    "{}: data line {} has {} fields, the header has {}",
                    path.display(),
                    i + 1,
                    row.len(),
                    columns.len()
                );
            }
            rows.push(row);
        }
        Ok(Self { columns, rows })
    }

    /// Index of a column.
    pub fn col(&self, name: &str) -> Option<usize> {
        self.columns.iter().position(|c| c == name)
    }

    /// Indices of the columns `names`, which a `what` read from `path` must have; the
    /// error names the file and every column needed.
    pub fn require(&self, names: &[&str], what: &str, path: &Path) -> anyhow::Result<Vec<usize>> {
        names
            .iter()
            .map(|n| {
                self.col(n).with_context(|| {
                    format!("{}: {what} needs the columns {}", path.display(), names.join(","))
                })
            })
            .collect()
    }

    /// `(x, y)` pairs of two numeric columns sorted by x, rows with a non-finite value
    /// dropped. Of rows with the same x the one written last wins: `iqrl train` ends
    /// with a final evaluation at the same env step as the periodic one before the last
    /// episode's updates.
    pub fn xy(&self, x: &str, y: &str) -> Vec<(f64, f64)> {
        let (Some(ix), Some(iy)) = (self.col(x), self.col(y)) else {
            return Vec::new();
        };
        let mut pts: Vec<(f64, f64)> = self
            .rows
            .iter()
            .filter_map(|r| Some((r[ix].parse::<f64>().ok()?, r[iy].parse::<f64>().ok()?)))
            .filter(|(a, b)| a.is_finite() && b.is_finite())
            .collect();
        // A stable sort keeps rows of one x in file order; keep the last of them.
        pts.sort_by(|a, b| a.0.total_cmp(&b.0));
        pts.reverse();
        pts.dedup_by(|later_in_file, kept| later_in_file.0 == kept.0);
        pts.reverse();
        pts
    }
}

/// One run's curves: of a run directory, or recorded in a CSV ([`super::recorded`]).
#[derive(Debug, Clone)]
pub struct Run {
    /// Its task.
    pub task: String,
    /// Its seed (`train.seed`).
    pub seed: u64,
    /// Its config flattened to `section.key = value` (seed and system settings removed),
    /// from which the variant label is derived.
    pub settings: BTreeMap<String, String>,
    /// eval.csv: (env_step, return_mean).
    pub eval_return: Vec<(f64, f64)>,
    /// (env_step, rank %) of the rank column plotted.
    pub rank: Vec<(f64, f64)>,
    /// Name of the rank column plotted (e.g. `rank_pct_1e-2`).
    pub rank_column: Option<String>,
    /// (env_step, active codebook %), from `active_codebook_pct[_mean]`.
    pub codebook: Vec<(f64, f64)>,
}

/// The run directories named by `paths`: each path that is a run directory (holds a
/// `config.toml`) as it is, and each other directory searched to any depth for run
/// directories (a sweep directory). A path that holds no run is an error naming it.
pub fn find_runs(paths: &[std::path::PathBuf]) -> anyhow::Result<Vec<std::path::PathBuf>> {
    fn walk(dir: &Path, out: &mut Vec<std::path::PathBuf>) -> anyhow::Result<()> {
        if dir.join("config.toml").is_file() {
            out.push(dir.to_path_buf());
            return Ok(());
        }
        let mut subs: Vec<std::path::PathBuf> = std::fs::read_dir(dir)
            .with_context(|| format!("cannot read directory {}", dir.display()))?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.is_dir())
            .collect();
        subs.sort();
        for s in subs {
            walk(&s, out)?;
        }
        Ok(())
    }
    let mut out = Vec::new();
    for p in paths {
        if !p.is_dir() {
            bail!("{} is not a directory; pass run directories or a sweep directory", p.display());
        }
        let before = out.len();
        walk(p, &mut out)?;
        if out.len() == before {
            bail!(
                "{} holds no run directory (none of its folders has a config.toml written by \
                 `iqrl train`, `iqrl local` or `iqrl sweep`)",
                p.display()
            );
        }
    }
    Ok(out)
}

/// Keys that do not make two runs different variants.
fn ignored(key: &str) -> bool {
    key == "train.seed"
        || key == "train.task"
        || key == "train.env_steps"
        // When the learner stops; `iqrl local` sets it, `iqrl learner` does not.
        || key == "distributed.wait_final_eval"
        || key.starts_with("system.")
}

/// The pseudo-setting that tells a synchronous run (`iqrl train`) from a distributed one
/// (a learner service, which writes `status.json` into its run directory).
const MODE_KEY: &str = "mode";

impl Run {
    /// Loads a run directory (its config.toml, eval.csv and, if present, train.csv).
    pub fn load(dir: &Path) -> anyhow::Result<Self> {
        let run = RunDir::open(dir)?;
        let cfg = run.read_config()?;
        let value = toml::Value::try_from(&cfg).context("config as TOML")?;
        let mut settings = BTreeMap::new();
        flatten("", &value, &mut settings);
        settings.retain(|k, _| !ignored(k));
        // A synchronous run's `distributed.*` settings have no effect on it, so they
        // neither split it from nor label it against a distributed run.
        let distributed = run.status_json().is_file();
        if !distributed {
            settings.retain(|k, _| !k.starts_with("distributed."));
        }
        let mode = if distributed { "distributed" } else { "synchronous" };
        settings.insert(MODE_KEY.to_string(), mode.to_string());
        if !run.eval_csv().is_file() {
            bail!("{} has no eval.csv yet (no evaluation has finished)", dir.display());
        }
        let eval = Table::read(&run.eval_csv())?;
        if eval.col("return_mean").is_none() {
            bail!("{}: no return_mean column", run.eval_csv().display());
        }
        let train = if run.train_csv().is_file() {
            Table::read(&run.train_csv())?
        } else {
            Table::default()
        };
        // Latent diagnostics may be logged with the training rows or the evaluation rows;
        // take them from train.csv when it has them.
        let rank_of = |t: &Table| {
            if t.col("rank_pct_1e-2").is_some() {
                Some("rank_pct_1e-2".to_string())
            } else {
                t.columns.iter().find(|c| c.starts_with("rank_pct")).cloned()
            }
        };
        let codebook_of = |t: &Table| {
            ["active_codebook_pct", "active_codebook_pct_mean"]
                .into_iter()
                .find(|c| t.col(c).is_some())
        };
        let (rank_table, rank_column) = match (rank_of(&train), rank_of(&eval)) {
            (Some(c), _) => (&train, Some(c)),
            (None, Some(c)) => (&eval, Some(c)),
            (None, None) => (&train, None),
        };
        let codebook = match (codebook_of(&train), codebook_of(&eval)) {
            (Some(c), _) => train.xy("env_step", c),
            (None, Some(c)) => eval.xy("env_step", c),
            (None, None) => Vec::new(),
        };
        Ok(Self {
            task: cfg.train.task.clone(),
            seed: cfg.train.seed,
            settings,
            eval_return: eval.xy("env_step", "return_mean"),
            rank: rank_column.as_deref().map(|c| rank_table.xy("env_step", c)).unwrap_or_default(),
            rank_column,
            codebook,
        })
    }
}

fn flatten(prefix: &str, v: &toml::Value, out: &mut BTreeMap<String, String>) {
    match v {
        toml::Value::Table(t) => {
            for (k, v) in t {
                let key = if prefix.is_empty() { k.clone() } else { format!("{prefix}.{k}") };
                flatten(&key, v, out);
            }
        }
        other => {
            out.insert(prefix.to_string(), other.to_string());
        }
    }
}

/// Runs of one task with the same settings (seeds of one variant).
#[derive(Debug, Clone)]
pub struct Group {
    /// The task.
    pub task: String,
    /// What sets this variant apart from the task's other variants, e.g.
    /// `encoder.quantize=false`; `iQRL` when the task has one variant.
    pub label: String,
    /// Its runs.
    pub runs: Vec<Run>,
}

/// The runs under `paths` (see [`find_runs`]), loaded and grouped (see [`group`]), and
/// what every file of `references` holds: published curves, or recorded runs of ours (a
/// CSV with a `seed` column, [`super::recorded`]) grouped by method and shown as run
/// directories are. What `iqrl plot` and `iqrl report` both start from.
pub fn load_groups(
    paths: &[std::path::PathBuf],
    references: &[std::path::PathBuf],
) -> anyhow::Result<(Vec<Group>, Vec<Reference>)> {
    let runs = find_runs(paths)?
        .iter()
        .map(|d| Run::load(d).with_context(|| format!("loading run {}", d.display())))
        .collect::<anyhow::Result<Vec<_>>>()?;
    let mut refs = Vec::new();
    let mut recorded_runs = Vec::new();
    for p in references {
        let t = Table::read(p)?;
        if recorded::is_recorded(&t) {
            recorded_runs.extend(recorded::runs(&t, p)?);
        } else {
            refs.extend(references_of(&t, p)?);
        }
    }
    if runs.is_empty() && recorded_runs.is_empty() {
        bail!(
            "no runs to show: name run directories, or pass a recorded-runs CSV (one with a \
             `seed` column, as `iqrl report --curves` writes) with --reference"
        );
    }
    let mut groups = group(runs);
    groups.extend(recorded::group(recorded_runs)?);
    // One task's groups next to each other (run directories first): the figure has a
    // row per task and the table a block per task.
    groups.sort_by(|a, b| a.task.cmp(&b.task));
    Ok((groups, refs))
}

/// Groups runs by task, then by settings; labels name the settings that differ.
pub fn group(runs: Vec<Run>) -> Vec<Group> {
    let mut by_task: BTreeMap<String, Vec<Run>> = BTreeMap::new();
    for r in runs {
        by_task.entry(r.task.clone()).or_default().push(r);
    }
    let mut groups = Vec::new();
    for (task, runs) in by_task {
        let mut variants: Vec<(BTreeMap<String, String>, Vec<Run>)> = Vec::new();
        for r in runs {
            match variants.iter_mut().find(|(s, _)| *s == r.settings) {
                Some((_, v)) => v.push(r),
                None => variants.push((r.settings.clone(), vec![r])),
            }
        }
        // Keys that two variants of this task both have with different values. A key
        // only some variants have (a distributed setting beside a synchronous run) labels
        // only those that have it.
        let keys: std::collections::BTreeSet<&String> =
            variants.iter().flat_map(|(s, _)| s.keys()).collect();
        let differing: Vec<&String> = keys
            .into_iter()
            .filter(|k| {
                let mut values = variants.iter().filter_map(|(s, _)| s.get(*k));
                let first = values.next();
                values.any(|v| Some(v) != first)
            })
            .collect();
        let labels: Vec<String> = variants
            .iter()
            .map(|(s, _)| {
                let parts: Vec<String> = differing
                    .iter()
                    .filter_map(|k| s.get(*k).map(|v| format!("{k}={v}")))
                    .collect();
                if parts.is_empty() {
                    "iQRL".to_string()
                } else {
                    parts.join(", ")
                }
            })
            .collect();
        for ((_, runs), label) in variants.into_iter().zip(labels) {
            groups.push(Group { task: task.clone(), label, runs });
        }
    }
    groups
}

/// A curve over seeds: at each x, the mean and the 95% interval half-width (0 with
/// one seed) and how many seeds cover x.
#[derive(Debug, Clone, PartialEq)]
pub struct Band {
    /// (x, mean, half-width, n).
    pub points: Vec<(f64, f64, f64, usize)>,
}

/// Mean and 95% t-interval over curves, on the union of their x values; a curve counts
/// at x when x lies within its range (linear interpolation between its points).
pub fn band(curves: &[&[(f64, f64)]]) -> Band {
    let mut xs: Vec<f64> = curves.iter().flat_map(|c| c.iter().map(|p| p.0)).collect();
    xs.sort_by(f64::total_cmp);
    xs.dedup();
    let points =
        xs.into_iter().filter_map(|x| band_at(curves, x).map(|(m, h, n)| (x, m, h, n))).collect();
    Band { points }
}

/// Mean, 95% interval half-width (0 with one curve) and count of the curves that
/// cover x; `None` when none does.
pub fn band_at(curves: &[&[(f64, f64)]], x: f64) -> Option<(f64, f64, usize)> {
    let ys: Vec<f64> = curves.iter().filter_map(|c| interp(c, x)).collect();
    let n = ys.len();
    if n == 0 {
        return None;
    }
    let mean = ys.iter().sum::<f64>() / n as f64;
    let half = if n >= 2 {
        let var = ys.iter().map(|y| (y - mean).powi(2)).sum::<f64>() / (n - 1) as f64;
        t_975(n - 1) * (var / n as f64).sqrt()
    } else {
        0.0
    };
    Some((mean, half, n))
}

fn interp(c: &[(f64, f64)], x: f64) -> Option<f64> {
    let (first, last) = (c.first()?, c.last()?);
    if x < first.0 || x > last.0 {
        return None;
    }
    let i = c.partition_point(|p| p.0 < x);
    let b = c[i];
    if b.0 == x || i == 0 {
        return Some(b.1);
    }
    let a = c[i - 1];
    Some(a.1 + (b.1 - a.1) * (x - a.0) / (b.0 - a.0))
}

/// The 97.5% quantile of Student's t with `df` degrees of freedom.
pub fn t_975(df: usize) -> f64 {
    const T: [f64; 30] = [
        12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228, 2.201, 2.179, 2.160,
        2.145, 2.131, 2.120, 2.110, 2.101, 2.093, 2.086, 2.080, 2.074, 2.069, 2.064, 2.060, 2.056,
        2.052, 2.048, 2.045, 2.042,
    ];
    match df {
        0 => f64::NAN,
        1..=30 => T[df - 1],
        _ => 1.96,
    }
}

/// A published curve from a `--reference` CSV (columns `task,method,env_step,return_mean`).
#[derive(Debug, Clone)]
pub struct Reference {
    /// Task.
    pub task: String,
    /// Method name, e.g. TD-MPC2.
    pub method: String,
    /// (env_step, return_mean), sorted.
    pub points: Vec<(f64, f64)>,
}

/// The published curves of a reference CSV such as `bench/reference/peers.csv`, read
/// from `path` (named in errors).
fn references_of(t: &Table, path: &Path) -> anyhow::Result<Vec<Reference>> {
    let idx = t.require(&["task", "method", "env_step", "return_mean"], "a reference CSV", path)?;
    let mut map: BTreeMap<(String, String), Vec<(f64, f64)>> = BTreeMap::new();
    for (i, r) in t.rows.iter().enumerate() {
        let num = |j: usize| {
            r[idx[j]].parse::<f64>().with_context(|| {
                format!("{}: data line {}: `{}` is not a number", path.display(), i + 1, r[idx[j]])
            })
        };
        let pt = (num(2)?, num(3)?);
        map.entry((r[idx[0]].clone(), r[idx[1]].clone())).or_default().push(pt);
    }
    Ok(map
        .into_iter()
        .map(|((task, method), mut points)| {
            points.sort_by(|a, b| a.0.total_cmp(&b.0));
            Reference { task, method, points }
        })
        .collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_later_row_at_the_same_step_wins() {
        let table = Table {
            columns: vec!["env_step".into(), "return_mean".into()],
            rows: [["20", "5"], ["10", "1"], ["20", "7"], ["30", "x"]]
                .iter()
                .map(|r| r.iter().map(|v| v.to_string()).collect())
                .collect(),
        };
        assert_eq!(table.xy("env_step", "return_mean"), vec![(10.0, 1.0), (20.0, 7.0)]);
    }

    fn run(settings: &[(&str, &str)]) -> Run {
        Run {
            task: "cartpole-balance".into(),
            seed: 1,
            settings: settings.iter().map(|(k, v)| (k.to_string(), v.to_string())).collect(),
            eval_return: vec![(1000.0, 1.0)],
            rank: Vec::new(),
            rank_column: None,
            codebook: Vec::new(),
        }
    }

    #[test]
    fn variants_are_labelled_by_the_settings_they_both_have() {
        let sync = [("mode", "synchronous"), ("td3.n_step", "3")];
        let dist = [
            ("mode", "distributed"),
            ("td3.n_step", "3"),
            ("distributed.publish_every_updates", "8"),
        ];
        let dist_16 = [
            ("mode", "distributed"),
            ("td3.n_step", "3"),
            ("distributed.publish_every_updates", "16"),
        ];
        // Two seeds of one setting are one variant.
        let groups = group(vec![run(&sync), run(&sync)]);
        assert_eq!(
            groups.iter().map(|g| (g.label.as_str(), g.runs.len())).collect::<Vec<_>>(),
            [("iQRL", 2)]
        );
        // A synchronous run beside a distributed one: the mode tells them apart, and the
        // distributed setting the synchronous run lacks does not label it.
        let labels = |g: Vec<Group>| g.into_iter().map(|g| g.label).collect::<Vec<_>>();
        assert_eq!(
            labels(group(vec![run(&sync), run(&dist)])),
            ["mode=synchronous", "mode=distributed"]
        );
        assert_eq!(
            labels(group(vec![run(&dist), run(&sync), run(&dist_16)])),
            [
                "distributed.publish_every_updates=8, mode=distributed",
                "mode=synchronous",
                "distributed.publish_every_updates=16, mode=distributed"
            ]
        );
    }

    #[test]
    fn band_mean_and_interval() {
        let a = [(0.0, 0.0), (10.0, 10.0)];
        let b = [(0.0, 2.0), (10.0, 14.0)];
        let c = [(0.0, 1.0), (5.0, 3.0)];
        let band = band(&[&a, &b, &c]);
        let (x, m, h, n) = band.points[1];
        // At x=5: a=5, b=8, c=3 -> mean 16/3, sample std sqrt(6.333), t(2)=4.303.
        assert_eq!((x, n), (5.0, 3));
        assert!((m - 16.0 / 3.0).abs() < 1e-12);
        let s = ((5.0f64 - m).powi(2) + (8.0 - m).powi(2) + (3.0 - m).powi(2)) / 2.0;
        assert!((h - 4.303 * (s / 3.0).sqrt()).abs() < 1e-9);
        // At x=10 only a and b cover it.
        assert_eq!(band.points[2].3, 2);
        assert_eq!(band.points[2].1, 12.0);
    }
}
