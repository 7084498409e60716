//! Drawing the figure of `iqrl plot` with plotters: one row of three panels per task
//! (eval return, latent rank, active codebook, each against environment steps).

use anyhow::anyhow;
use plotters::coord::Shift;
use plotters::prelude::*;

use super::data::{band, Group, Reference, Run};

/// Colours of the variants, then of the reference methods (colour-blind-safe order).
const COLORS: [RGBColor; 8] = [
    RGBColor(0, 114, 178),
    RGBColor(213, 94, 0),
    RGBColor(0, 158, 115),
    RGBColor(204, 121, 167),
    RGBColor(230, 159, 0),
    RGBColor(86, 180, 233),
    RGBColor(120, 120, 120),
    RGBColor(0, 0, 0),
];
const REF_COLORS: [RGBColor; 3] =
    [RGBColor(90, 90, 90), RGBColor(160, 60, 60), RGBColor(60, 120, 60)];

/// Which curve of a run a panel shows.
#[derive(Debug, Clone, Copy)]
enum Panel {
    Return,
    Rank,
    Codebook,
}

impl Panel {
    fn title(self, task: &str, rank_col: Option<&str>) -> String {
        match self {
            Panel::Return => format!("{task}: eval return"),
            Panel::Rank => {
                let thr = rank_col.and_then(|c| c.strip_prefix("rank_pct_")).unwrap_or("1e-2");
                format!("{task}: latent rank (sv > {thr})")
            }
            Panel::Codebook => format!("{task}: active FSQ codebook"),
        }
    }
    fn y_label(self) -> &'static str {
        match self {
            Panel::Return => "episode return (mean, 95% CI)",
            Panel::Rank => "rank (% of latent dim)",
            Panel::Codebook => "codes used (% of batch)",
        }
    }
    fn curve(self, r: &Run) -> &[(f64, f64)] {
        match self {
            Panel::Return => &r.eval_return,
            Panel::Rank => &r.rank,
            Panel::Codebook => &r.codebook,
        }
    }
}

/// Draws every task's row into `root`.
pub fn figure<DB: DrawingBackend>(
    root: DrawingArea<DB, Shift>,
    groups: &[Group],
    refs: &[Reference],
) -> anyhow::Result<()>
where
    DB::ErrorType: 'static,
{
    root.fill(&WHITE).map_err(|e| anyhow!("drawing: {e}"))?;
    let mut tasks: Vec<&str> = groups.iter().map(|g| g.task.as_str()).collect();
    tasks.dedup();
    let rows = root.split_evenly((tasks.len(), 3));
    for (t, task) in tasks.iter().enumerate() {
        let gs: Vec<&Group> = groups.iter().filter(|g| g.task == *task).collect();
        let rs: Vec<&Reference> = refs.iter().filter(|r| r.task == *task).collect();
        for (c, panel) in [Panel::Return, Panel::Rank, Panel::Codebook].into_iter().enumerate() {
            draw_panel(&rows[t * 3 + c], task, &gs, if c == 0 { &rs } else { &[] }, panel)
                .map_err(|e| anyhow!("drawing {task}: {e}"))?;
        }
    }
    root.present().map_err(|e| anyhow!("writing the figure: {e}"))
}

fn draw_panel<DB: DrawingBackend>(
    area: &DrawingArea<DB, Shift>,
    task: &str,
    groups: &[&Group],
    refs: &[&Reference],
    panel: Panel,
) -> Result<(), DrawingAreaErrorKind<DB::ErrorType>> {
    let bands: Vec<_> = groups
        .iter()
        .map(|g| band(&g.runs.iter().map(|r| panel.curve(r)).collect::<Vec<_>>()))
        .collect();
    // The x range is the runs' own (a 100k-step run is not squeezed into the left tenth
    // of a 1M axis by the peers' 1M figures); published points beyond it are not drawn.
    let run_x_max = bands.iter().flat_map(|b| &b.points).map(|p| p.0).fold(0.0, f64::max);
    let ref_x_max = refs.iter().flat_map(|r| &r.points).map(|p| p.0).fold(0.0, f64::max);
    let x_max = if run_x_max > 0.0 { run_x_max } else { ref_x_max };
    let refs: Vec<(&str, Vec<(f64, f64)>)> = refs
        .iter()
        .map(|r| (r.method.as_str(), within(&r.points, x_max)))
        .filter(|(_, points)| !points.is_empty())
        .collect();
    // The y axis fits the curves; an interval may reach at most half as high again
    // (with 2 seeds the 95% t-interval is 12.7 standard errors wide each way, and would
    // otherwise flatten the curves), and is cut at the top of the axis.
    let (mut curve_max, mut band_max) = (0.0f64, 0.0f64);
    for b in &bands {
        for &(_, m, h, _) in &b.points {
            curve_max = curve_max.max(m);
            band_max = band_max.max(m + h);
        }
    }
    for (_, points) in &refs {
        for &(_, y) in points {
            curve_max = curve_max.max(y);
        }
    }
    let x_max = if x_max > 0.0 { x_max * 1.02 } else { 1000.0 };
    let y_max = match panel {
        Panel::Return => (band_max.min(1.5 * curve_max).max(curve_max) * 1.08).max(10.0),
        Panel::Rank | Panel::Codebook => 105.0,
    };
    let rank_col = groups.iter().flat_map(|g| &g.runs).find_map(|r| r.rank_column.as_deref());
    let font_px = (area.dim_in_pixel().1 as f64 / 22.0).clamp(11.0, 20.0) as u32;
    let mut chart = ChartBuilder::on(area)
        .caption(panel.title(task, rank_col), ("sans-serif", font_px + 2))
        .margin(8)
        .x_label_area_size(font_px * 3)
        .y_label_area_size(font_px * 4)
        .build_cartesian_2d(0.0..x_max, 0.0..y_max)?;
    chart
        .configure_mesh()
        .x_desc("environment steps")
        .y_desc(panel.y_label())
        .x_label_formatter(&|x| steps_label(*x))
        .y_label_formatter(&|y| format!("{y:.0}"))
        .x_labels(6)
        .y_labels(6)
        .label_style(("sans-serif", font_px))
        .axis_desc_style(("sans-serif", font_px))
        .light_line_style(RGBColor(245, 245, 245))
        .draw()?;

    let mut any = false;
    // Everything drawn, in data coordinates, for placing the legend where it hides least.
    let mut drawn: Vec<(f64, f64)> = Vec::new();
    let mut labels: Vec<String> = Vec::new();
    for (i, (g, b)) in groups.iter().zip(&bands).enumerate() {
        if b.points.is_empty() {
            continue;
        }
        any = true;
        let color = COLORS[i % COLORS.len()];
        if b.points.iter().any(|p| p.2 > 0.0) {
            let mut poly: Vec<(f64, f64)> =
                b.points.iter().map(|p| (p.0, (p.1 + p.2).min(y_max))).collect();
            poly.extend(b.points.iter().rev().map(|p| (p.0, (p.1 - p.2).max(0.0))));
            chart.draw_series(std::iter::once(Polygon::new(poly, color.mix(0.2))))?;
        }
        let n_max = b.points.iter().map(|p| p.3).max().unwrap_or(0);
        let label = format!("{} ({} seed{})", g.label, n_max, if n_max == 1 { "" } else { "s" });
        drawn.extend(b.points.iter().flat_map(|p| {
            [(p.0, p.1), (p.0, (p.1 + p.2).min(y_max)), (p.0, (p.1 - p.2).max(0.0))]
        }));
        labels.push(label.clone());
        chart
            .draw_series(LineSeries::new(
                b.points.iter().map(|p| (p.0, p.1)),
                color.stroke_width(2),
            ))?
            .label(label)
            .legend(move |(x, y)| {
                PathElement::new(vec![(x, y), (x + 18, y)], color.stroke_width(2))
            });
    }
    for (i, (method, points)) in refs.iter().enumerate() {
        any = true;
        let color = REF_COLORS[i % REF_COLORS.len()];
        drawn.extend(points.iter().copied());
        labels.push(format!("{method} (reference)"));
        chart
            .draw_series(LineSeries::new(points.iter().copied(), color.mix(0.6).stroke_width(1)))?;
        chart
            .draw_series(points.iter().map(|&p| TriangleMarker::new(p, 5, color.filled())))?
            .label(format!("{method} (reference)"))
            .legend(move |(x, y)| TriangleMarker::new((x + 9, y), 5, color.filled()));
    }
    if any {
        chart
            .configure_series_labels()
            .position(legend_corner(&drawn, &labels, (x_max, y_max), area.dim_in_pixel(), font_px))
            .label_font(("sans-serif", font_px))
            .background_style(WHITE.mix(0.85))
            .border_style(RGBColor(200, 200, 200))
            .draw()?;
    } else {
        let (w, h) = area.dim_in_pixel();
        area.draw(&Text::new(
            "no data in this run's CSV files",
            (w as i32 / 3, h as i32 / 2),
            ("sans-serif", font_px).into_font().color(&RGBColor(120, 120, 120)),
        ))?;
    }
    Ok(())
}

/// The corner of a panel whose legend box covers the fewest drawn points (curves and
/// interval edges, in data coordinates, resampled along each segment so that a line
/// crossing the box counts), the lower right on a tie. The box's size is estimated from
/// the labels and the font, as a share of the panel.
fn legend_corner(
    drawn: &[(f64, f64)],
    labels: &[String],
    (x_max, y_max): (f64, f64),
    (w_px, h_px): (u32, u32),
    font_px: u32,
) -> SeriesLabelPosition {
    let chars = labels.iter().map(|l| l.chars().count()).max().unwrap_or(0) as f64;
    let box_w = ((chars * 0.55 + 4.0) * font_px as f64 / w_px.max(1) as f64).min(1.0);
    let box_h = ((labels.len() as f64 * 1.4 + 1.0) * font_px as f64 / h_px.max(1) as f64).min(1.0);
    let mut dense: Vec<(f64, f64)> = Vec::with_capacity(drawn.len() * 8);
    for pair in drawn.windows(2) {
        let ((x0, y0), (x1, y1)) = (pair[0], pair[1]);
        if x1 < x0 {
            continue; // the next series starts here
        }
        dense.extend((0..8).map(|k| {
            let t = k as f64 / 8.0;
            (x0 + t * (x1 - x0), y0 + t * (y1 - y0))
        }));
    }
    dense.extend(drawn.last().copied());
    let hidden = |left: bool, low: bool| {
        dense
            .iter()
            .filter(|(x, y)| {
                let (fx, fy) = (x / x_max, y / y_max);
                let in_x = if left { fx <= box_w } else { fx >= 1.0 - box_w };
                let in_y = if low { fy <= box_h } else { fy >= 1.0 - box_h };
                in_x && in_y
            })
            .count()
    };
    let corners = [
        (SeriesLabelPosition::LowerRight, false, true),
        (SeriesLabelPosition::UpperLeft, true, false),
        (SeriesLabelPosition::LowerLeft, true, true),
        (SeriesLabelPosition::UpperRight, false, false),
    ];
    corners
        .into_iter()
        .min_by_key(|&(_, left, low)| hidden(left, low))
        .map(|(pos, _, _)| pos)
        .unwrap_or(SeriesLabelPosition::LowerRight)
}

/// The points at or below `x_max` (plus a hair, for float noise in the CSVs).
fn within(points: &[(f64, f64)], x_max: f64) -> Vec<(f64, f64)> {
    points.iter().copied().filter(|p| p.0 <= x_max * (1.0 + 1e-9)).collect()
}

/// `0`, `250k`, `1M`, `1.5M`.
fn steps_label(x: f64) -> String {
    if x >= 1e6 {
        format!("{}M", trim(x / 1e6))
    } else if x >= 1e3 {
        format!("{}k", trim(x / 1e3))
    } else {
        format!("{}", x as i64)
    }
}

fn trim(v: f64) -> String {
    let s = format!("{v:.1}");
    s.strip_suffix(".0").map(str::to_string).unwrap_or(s)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn published_points_beyond_the_runs_are_left_out() {
        let peers = [(100_000.0, 962.0), (500_000.0, 979.0), (1_000_000.0, 980.0)];
        assert_eq!(within(&peers, 100_000.0), vec![(100_000.0, 962.0)]);
        assert_eq!(within(&peers, 99_999.0), vec![]);
        assert_eq!(within(&peers, 2e6).len(), 3);
    }

    #[test]
    fn the_legend_goes_where_the_curves_are_not() {
        let labels = vec!["a run (3 seeds)".to_string()];
        let place = |curve: &[(f64, f64)]| {
            format!("{:?}", legend_corner(curve, &labels, (100.0, 100.0), (500, 400), 12))
        };
        // A learning curve rising from the lower left to the upper right leaves the
        // lower right free, the first corner in the order of preference.
        let rising: Vec<(f64, f64)> =
            (0..=10).map(|i| (i as f64 * 10.0, i as f64 * 10.0)).collect();
        assert_eq!(place(&rising), "LowerRight");
        // A curve along the bottom (an active codebook of ~5%) leaves the upper corners.
        let low: Vec<(f64, f64)> = (0..=10).map(|i| (i as f64 * 10.0, 5.0)).collect();
        assert_eq!(place(&low), "UpperLeft");
        // A flat curve at the top leaves the lower corners.
        let high: Vec<(f64, f64)> = (0..=10).map(|i| (i as f64 * 10.0, 95.0)).collect();
        assert_eq!(place(&high), "LowerRight");
        // A segment crossing the lower-right box counts even without a point inside.
        let crossing = [(0.0, 50.0), (100.0, 0.0), (0.0, 95.0), (40.0, 95.0)];
        assert_ne!(place(&crossing), "LowerRight");
    }
}
