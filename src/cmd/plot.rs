//! `iqrl plot`: eval return, rank and active-codebook curves of run directories.
//!
//! Runs are grouped by task (one row of panels per task) and, within a task, by their
//! settings (config.toml less seed and `system.*`): each group is one curve, the mean
//! over its seeds with a shaded 95% t-interval, labelled by the settings that differ.
//! Recorded runs (a `--reference` CSV with a `seed` column) are grouped by method.

use std::path::PathBuf;

use anyhow::bail;
use clap::Args;
use plotters::prelude::*;

use crate::plot::{data, draw, font};

/// Flags of this command.
#[derive(Debug, Args)]
pub struct PlotArgs {
    /// Run directories (written by `iqrl train` or `iqrl local`), or folders holding
    /// them (a sweep directory). May be left out when `--reference` names recorded runs.
    #[arg(value_name = "RUN_DIR")]
    runs: Vec<PathBuf>,
    /// Output file; `.png` or `.svg`.
    #[arg(long, default_value = "plot.png")]
    out: PathBuf,
    /// Reference curves to draw beside the runs (published peers, or runs of another
    /// implementation), a CSV with columns
    /// `task,method,env_step,return_mean` (e.g. bench/reference/peers.csv). A CSV that
    /// also has a `seed` column holds recorded runs (`iqrl report --curves`): each
    /// method's seeds are drawn as one variant, as run directories are.
    /// Repeatable: each file's rows are added.
    #[arg(long, value_name = "CSV")]
    reference: Vec<PathBuf>,
    /// Figure width in pixels.
    #[arg(long, default_value_t = 1500)]
    width: u32,
    /// Figure height in pixels (default: 420 per task).
    #[arg(long)]
    height: Option<u32>,
}

/// Runs the command.
pub fn run(a: PlotArgs) -> anyhow::Result<()> {
    let (groups, refs) = data::load_groups(&a.runs, &a.reference)?;
    let mut tasks: Vec<&str> = groups.iter().map(|g| g.task.as_str()).collect();
    tasks.dedup();
    let height = a.height.unwrap_or(420 * tasks.len() as u32);
    if a.width < 300 || height < 200 {
        bail!("--width {} --height {height}: the figure needs at least 300 x 200 pixels", a.width);
    }
    font::register()?;
    let ext = a.out.extension().and_then(|e| e.to_str()).map(str::to_ascii_lowercase);
    match ext.as_deref() {
        Some("png") => {
            let root = BitMapBackend::new(&a.out, (a.width, height)).into_drawing_area();
            draw::figure(root, &groups, &refs)?;
        }
        Some("svg") => {
            let root = SVGBackend::new(&a.out, (a.width, height)).into_drawing_area();
            draw::figure(root, &groups, &refs)?;
        }
        _ => bail!("--out {}: the file name must end in .png or .svg", a.out.display()),
    }
    for g in &groups {
        tracing::info!(task = %g.task, variant = %g.label, seeds = g.runs.len(), "plotted");
    }
    println!("wrote {} ({} x {height})", a.out.display(), a.width);
    Ok(())
}
