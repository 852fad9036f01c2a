//! Plots (plotters; SVG or PNG by the file extension): the map with the
//! trajectories, movers' paths and trigger points; a latency histogram.
//!
//! Text is drawn with DejaVu Sans from Debian's `fonts-dejavu-core` (installed
//! by `make`), registered at run time: plotters' pure-Rust font backend needs
//! the font bytes, and a missing font is a clear error rather than a panic.

use crate::sim::Traces;
use anyhow::{Context, bail};
use hdrhistogram::Histogram;
use hybridnav_protocol::Situation;
use hybridnav_sim::{OccupancyGrid, Point, Pose};
use plotters::coord::Shift;
use plotters::prelude::*;
use std::path::Path;
use std::sync::OnceLock;

const FONT_PATHS: [&str; 2] =
    ["/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf", "/usr/share/fonts/TTF/DejaVuSans.ttf"];

fn ensure_font() -> anyhow::Result<()> {
    static DONE: OnceLock<Result<(), String>> = OnceLock::new();
    DONE.get_or_init(|| {
        let bytes = FONT_PATHS
            .iter()
            .find_map(|p| std::fs::read(p).ok())
            .ok_or_else(|| format!("no DejaVu Sans font found at {FONT_PATHS:?}: install fonts-dejavu-core"))?;
        let bytes: &'static [u8] = Box::leak(bytes.into_boxed_slice());
        plotters::style::register_font("sans-serif", FontStyle::Normal, bytes).map_err(|_| "invalid font".to_string())
    })
    .clone()
    .map_err(|e| anyhow::anyhow!(e))
}

fn situation_color(s: Situation) -> RGBColor {
    match s {
        Situation::HighRiskAvoidance => RGBColor(214, 39, 40),
        Situation::DeadlockResolution => RGBColor(148, 103, 189),
        Situation::NavigationOptimization => RGBColor(31, 119, 180),
        Situation::QTableEnhancement => RGBColor(140, 86, 75),
        Situation::AdaptiveExploration => RGBColor(227, 119, 194),
        Situation::LearningRateOptimization => RGBColor(127, 127, 127),
        Situation::AdaptiveSpeed => RGBColor(188, 189, 34),
    }
}

fn outcome_color(o: &str) -> RGBColor {
    match o {
        "success" => RGBColor(44, 160, 44),
        "collision" => RGBColor(214, 39, 40),
        _ => RGBColor(255, 127, 14),
    }
}

/// Occupied cells merged into horizontal runs (fewer rectangles to draw).
fn runs(grid: &OccupancyGrid) -> Vec<((f64, f64), (f64, f64))> {
    let r = grid.resolution();
    let o = grid.origin();
    let mut out = Vec::new();
    for j in 0..grid.height() as i64 {
        let mut i = 0i64;
        while i < grid.width() as i64 {
            if grid.is_occupied_cell(i, j) {
                let start = i;
                while i < grid.width() as i64 && grid.is_occupied_cell(i, j) {
                    i += 1;
                }
                let (x0, y0) = (o.x + start as f64 * r, o.y + j as f64 * r);
                out.push(((x0, y0), (o.x + i as f64 * r, y0 + r)));
            } else {
                i += 1;
            }
        }
    }
    out
}

fn draw_map<DB: DrawingBackend>(
    root: DrawingArea<DB, Shift>,
    grid: &OccupancyGrid,
    start: Pose,
    goal: Point,
    traces: &Traces,
    title: &str,
) -> anyhow::Result<()>
where
    DB::ErrorType: 'static,
{
    root.fill(&WHITE).map_err(|e| anyhow::anyhow!("{e:?}"))?;
    let b = grid.bounds();
    let mut chart = ChartBuilder::on(&root)
        .caption(title, ("sans-serif", 18))
        .margin(10)
        .x_label_area_size(30)
        .y_label_area_size(40)
        .build_cartesian_2d(b.min.x..b.max.x, b.min.y..b.max.y)
        .map_err(|e| anyhow::anyhow!("{e:?}"))?;
    chart
        .configure_mesh()
        .disable_mesh()
        .x_desc("x (m)")
        .y_desc("y (m)")
        .draw()
        .map_err(|e| anyhow::anyhow!("{e:?}"))?;
    chart
        .draw_series(runs(grid).into_iter().map(|(a, c)| Rectangle::new([a, c], BLACK.mix(0.8).filled())))
        .map_err(|e| anyhow::anyhow!("{e:?}"))?;
    for m in &traces.movers {
        chart
            .draw_series(LineSeries::new(m.iter().copied(), RGBColor(150, 150, 150).stroke_width(1)))
            .map_err(|e| anyhow::anyhow!("{e:?}"))?;
    }
    for (outcome, path) in &traces.paths {
        chart
            .draw_series(LineSeries::new(path.iter().copied(), outcome_color(outcome).stroke_width(2)))
            .map_err(|e| anyhow::anyhow!("{e:?}"))?;
    }
    for (x, y, s) in &traces.triggers {
        chart
            .draw_series(std::iter::once(Circle::new((*x, *y), 3, situation_color(*s).filled())))
            .map_err(|e| anyhow::anyhow!("{e:?}"))?;
    }
    chart
        .draw_series([
            Circle::new((start.x, start.y), 6, BLUE.filled()),
            Circle::new((goal.x, goal.y), 6, GREEN.filled()),
        ])
        .map_err(|e| anyhow::anyhow!("{e:?}"))?;
    // Legend, drawn by hand in the top-left corner of the plot area.
    let mut y = b.max.y - 0.3;
    let x = b.min.x + 0.1;
    let step = (b.max.y - b.min.y) / 40.0;
    let mut items: Vec<(String, RGBColor)> =
        ["success", "collision", "timeout"].iter().map(|o| (format!("path: {o}"), outcome_color(o))).collect();
    for s in Situation::ALL {
        if traces.triggers.iter().any(|t| t.2 == s) {
            items.push((format!("trigger: {}", s.name()), situation_color(s)));
        }
    }
    for (label, color) in items {
        chart.draw_series([Circle::new((x, y), 3, color.filled())]).map_err(|e| anyhow::anyhow!("{e:?}"))?;
        chart
            .draw_series([Text::new(label, (x + 0.1, y + step * 0.3), ("sans-serif", 11))])
            .map_err(|e| anyhow::anyhow!("{e:?}"))?;
        y -= step;
    }
    root.present().map_err(|e| anyhow::anyhow!("{e:?}"))?;
    Ok(())
}

fn size(grid: &OccupancyGrid) -> (u32, u32) {
    let w = 520u32;
    let aspect = grid.height_m() / grid.width_m().max(1e-6);
    (w, ((w as f64 - 50.0) * aspect + 60.0).clamp(200.0, 2000.0) as u32)
}

/// Draws the map, the trajectories, movers' paths and trigger points.
pub fn trajectories(
    path: &Path,
    grid: &OccupancyGrid,
    start: Pose,
    goal: Point,
    traces: &Traces,
    title: &str,
) -> anyhow::Result<()> {
    ensure_font()?;
    if let Some(d) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(d).with_context(|| format!("cannot create {}", d.display()))?;
    }
    let dims = size(grid);
    match path.extension().and_then(|e| e.to_str()) {
        Some("svg") => draw_map(SVGBackend::new(path, dims).into_drawing_area(), grid, start, goal, traces, title),
        Some("png") => draw_map(BitMapBackend::new(path, dims).into_drawing_area(), grid, start, goal, traces, title),
        _ => bail!("plot file {} must end in .svg or .png", path.display()),
    }
}

/// About 40 linear bins up to the maximum, from hdrhistogram's linear
/// iterator: each bin's start (ms) and count, and the bins' width (ms).
fn linear_bins(h: &Histogram<u64>) -> (Vec<(f64, u64)>, f64) {
    let step_us = (h.max() / 40).max(1);
    let bars = h
        .iter_linear(step_us)
        .map(|v| ((v.value_iterated_to() + 1).saturating_sub(step_us) as f64 / 1000.0, v.count_since_last_iteration()))
        .collect();
    (bars, step_us as f64 / 1000.0)
}

fn draw_hist<DB: DrawingBackend>(root: DrawingArea<DB, Shift>, h: &Histogram<u64>, title: &str) -> anyhow::Result<()>
where
    DB::ErrorType: 'static,
{
    root.fill(&WHITE).map_err(|e| anyhow::anyhow!("{e:?}"))?;
    let max_ms = (h.max() as f64 / 1000.0).max(1.0);
    let (bars, width) = linear_bins(h);
    let top = bars.iter().map(|b| b.1).max().unwrap_or(1).max(1);
    let mut chart = ChartBuilder::on(&root)
        .caption(title, ("sans-serif", 18))
        .margin(10)
        .x_label_area_size(30)
        .y_label_area_size(40)
        .build_cartesian_2d(0.0..max_ms * 1.02, 0u64..top + top / 10 + 1)
        .map_err(|e| anyhow::anyhow!("{e:?}"))?;
    chart.configure_mesh().x_desc("ms").y_desc("count").draw().map_err(|e| anyhow::anyhow!("{e:?}"))?;
    chart
        .draw_series(
            bars.iter()
                .map(|(x0, c)| Rectangle::new([(*x0, 0), (x0 + width * 0.9, *c)], RGBColor(31, 119, 180).filled())),
        )
        .map_err(|e| anyhow::anyhow!("{e:?}"))?;
    for (q, label) in [(0.5, "p50"), (0.99, "p99")] {
        let x = h.value_at_quantile(q) as f64 / 1000.0;
        chart
            .draw_series(LineSeries::new([(x, 0), (x, top)], RED.stroke_width(1)))
            .map_err(|e| anyhow::anyhow!("{e:?}"))?
            .label(format!("{label} {x:.0} ms"));
    }
    root.present().map_err(|e| anyhow::anyhow!("{e:?}"))?;
    Ok(())
}

/// Draws a latency histogram (values in µs, shown in ms) with p50/p99 lines.
pub fn latency_histogram(path: &Path, h: &Histogram<u64>, title: &str) -> anyhow::Result<()> {
    ensure_font()?;
    if h.is_empty() {
        bail!("no samples to plot for {title}");
    }
    let dims = (640, 360);
    match path.extension().and_then(|e| e.to_str()) {
        Some("svg") => draw_hist(SVGBackend::new(path, dims).into_drawing_area(), h, title),
        Some("png") => draw_hist(BitMapBackend::new(path, dims).into_drawing_area(), h, title),
        _ => bail!("plot file {} must end in .svg or .png", path.display()),
    }
}

/// A bar of a grouped bar chart: its series, value, and 95 % interval.
pub type Bar = (String, f64, Option<(f64, f64)>);

const PALETTE: [RGBColor; 8] = [
    RGBColor(31, 119, 180),
    RGBColor(255, 127, 14),
    RGBColor(44, 160, 44),
    RGBColor(214, 39, 40),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
    RGBColor(227, 119, 194),
    RGBColor(127, 127, 127),
];

fn err(e: impl std::fmt::Debug) -> anyhow::Error {
    anyhow::anyhow!("{e:?}")
}

fn draw_bars<DB: DrawingBackend>(
    root: DrawingArea<DB, Shift>,
    title: &str,
    y_desc: &str,
    groups: &[(String, Vec<Bar>)],
) -> anyhow::Result<()>
where
    DB::ErrorType: 'static,
{
    root.fill(&WHITE).map_err(err)?;
    let per = groups.iter().map(|(_, b)| b.len()).max().unwrap_or(1).max(1);
    let n = groups.len().max(1);
    let top = groups
        .iter()
        .flat_map(|(_, b)| b.iter().map(|(_, v, ci)| ci.map_or(*v, |c| c.1).max(*v)))
        .fold(0.0f64, f64::max)
        .max(1e-9)
        * 1.1;
    let mut chart = ChartBuilder::on(&root)
        .caption(title, ("sans-serif", 18))
        .margin(10)
        .x_label_area_size(30)
        .y_label_area_size(50)
        .build_cartesian_2d(0.0..n as f64, 0.0..top)
        .map_err(err)?;
    let names: Vec<String> = groups.iter().map(|(g, _)| g.clone()).collect();
    chart
        .configure_mesh()
        .disable_x_mesh()
        .x_labels(n)
        .x_label_formatter(&|x| names.get(x.floor() as usize).cloned().unwrap_or_default())
        .y_desc(y_desc)
        .draw()
        .map_err(err)?;
    let w = 0.8 / per as f64;
    let mut legend: Vec<String> = Vec::new();
    for (gi, (_, bars)) in groups.iter().enumerate() {
        for (bi, (series, v, ci)) in bars.iter().enumerate() {
            let x0 = gi as f64 + 0.1 + bi as f64 * w;
            let color = PALETTE[bi % PALETTE.len()];
            let s =
                chart.draw_series([Rectangle::new([(x0, 0.0), (x0 + w * 0.9, *v)], color.filled())]).map_err(err)?;
            if !legend.contains(series) {
                legend.push(series.clone());
                s.label(series.clone())
                    .legend(move |(x, y)| Rectangle::new([(x, y - 5), (x + 10, y + 5)], color.filled()));
            }
            if let Some((lo, hi)) = ci {
                let xm = x0 + w * 0.45;
                chart.draw_series([PathElement::new([(xm, *lo), (xm, *hi)], BLACK.stroke_width(1))]).map_err(err)?;
            }
        }
    }
    chart.configure_series_labels().background_style(WHITE.mix(0.8)).border_style(BLACK).draw().map_err(err)?;
    root.present().map_err(err)?;
    Ok(())
}

/// A grouped bar chart (e.g. success per method, grouped by scenario) with
/// 95 % interval whiskers.
pub fn grouped_bars(path: &Path, title: &str, y_desc: &str, groups: &[(String, Vec<Bar>)]) -> anyhow::Result<()> {
    ensure_font()?;
    let dims = (720, 400);
    match path.extension().and_then(|e| e.to_str()) {
        Some("svg") => draw_bars(SVGBackend::new(path, dims).into_drawing_area(), title, y_desc, groups),
        Some("png") => draw_bars(BitMapBackend::new(path, dims).into_drawing_area(), title, y_desc, groups),
        _ => bail!("plot file {} must end in .svg or .png", path.display()),
    }
}

fn draw_curves<DB: DrawingBackend>(
    root: DrawingArea<DB, Shift>,
    title: &str,
    axes: (&str, &str),
    series: &[(String, Vec<(f64, f64)>)],
) -> anyhow::Result<()>
where
    DB::ErrorType: 'static,
{
    root.fill(&WHITE).map_err(err)?;
    let pts = series.iter().flat_map(|(_, p)| p.iter());
    let (x0, x1, y0, y1) = pts.fold((f64::MAX, f64::MIN, f64::MAX, f64::MIN), |(a, b, c, d), (x, y)| {
        (a.min(*x), b.max(*x), c.min(*y), d.max(*y))
    });
    if x0 > x1 {
        bail!("nothing to plot for {title}");
    }
    let pad = ((y1 - y0) * 0.1).max(1e-3);
    let mut chart = ChartBuilder::on(&root)
        .caption(title, ("sans-serif", 18))
        .margin(10)
        .x_label_area_size(30)
        .y_label_area_size(50)
        .build_cartesian_2d(x0..x1.max(x0 + 1.0), (y0 - pad)..(y1 + pad))
        .map_err(err)?;
    chart.configure_mesh().x_desc(axes.0).y_desc(axes.1).draw().map_err(err)?;
    for (i, (name, p)) in series.iter().enumerate() {
        let color = PALETTE[i % PALETTE.len()];
        chart
            .draw_series(LineSeries::new(p.iter().copied(), color.stroke_width(2)))
            .map_err(err)?
            .label(name.clone())
            .legend(move |(x, y)| PathElement::new([(x, y), (x + 15, y)], color.stroke_width(2)));
        chart.draw_series(p.iter().map(|(x, y)| Circle::new((*x, *y), 3, color.filled()))).map_err(err)?;
    }
    chart.configure_series_labels().background_style(WHITE.mix(0.8)).border_style(BLACK).draw().map_err(err)?;
    root.present().map_err(err)?;
    Ok(())
}

/// Line charts of (x, y) series, e.g. success per block of episodes.
pub fn curves(
    path: &Path,
    title: &str,
    axes: (&str, &str),
    series: &[(String, Vec<(f64, f64)>)],
) -> anyhow::Result<()> {
    ensure_font()?;
    let dims = (640, 380);
    match path.extension().and_then(|e| e.to_str()) {
        Some("svg") => draw_curves(SVGBackend::new(path, dims).into_drawing_area(), title, axes, series),
        Some("png") => draw_curves(BitMapBackend::new(path, dims).into_drawing_area(), title, axes, series),
        _ => bail!("plot file {} must end in .svg or .png", path.display()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_histogram_bins_hold_every_sample_once_in_order() {
        let mut h = Histogram::<u64>::new(3).unwrap();
        for us in [100u64, 150, 900, 20_000, 20_500, 399_000, 400_000] {
            h.record(us).unwrap();
        }
        let (bins, width) = linear_bins(&h);
        assert_eq!(bins.iter().map(|b| b.1).sum::<u64>(), h.len());
        assert!(bins.len() <= 41, "{}", bins.len());
        assert!((width - 10.0).abs() < 0.01, "{width}");
        assert_eq!(bins[0], (0.0, 3));
        assert!(bins.windows(2).all(|w| (w[1].0 - w[0].0 - width).abs() < 1e-9));
    }
}
