//! Figures as PNG and SVG (plotters), the same drawing on both backends: line panels
//! (with optional standard-deviation bands) and grouped-bar panels, laid out in a grid.
//! Text uses DejaVu Sans, embedded (`assets/`), so no system font library is needed.

use actor::eval::EvalSummary;
use anyhow::Context;
use plotters::coord::Shift;
use plotters::prelude::*;
use std::path::{Path, PathBuf};

/// Pixels of one panel.
pub const PANEL_SIZE: (u32, u32) = (640, 420);

/// The paper's scheme colours: R1 blue, R2 orange, R3 green, R4 grey.
pub const SCHEME_COLORS: [RGBColor; 4] =
    [RGBColor(31, 119, 180), RGBColor(255, 127, 14), RGBColor(44, 160, 44), RGBColor(127, 127, 127)];
/// Fig. 4's agent colours: diff-drive green, holonomic 1 orange, holonomic 2 purple.
pub const DIFF_DRIVE_COLOR: RGBColor = RGBColor(44, 160, 44);
/// Holonomic agents, in id order (then cycling).
pub const HOLONOMIC_COLORS: [RGBColor; 3] = [RGBColor(255, 127, 14), RGBColor(148, 103, 189), RGBColor(214, 39, 40)];
/// Other series.
pub const PALETTE: [RGBColor; 6] = [
    RGBColor(31, 119, 180),
    RGBColor(255, 127, 14),
    RGBColor(44, 160, 44),
    RGBColor(214, 39, 40),
    RGBColor(148, 103, 189),
    RGBColor(127, 127, 127),
];

/// The colour of scheme "R1".."R4" (others from the palette).
pub fn scheme_color(scheme: &str, k: usize) -> RGBColor {
    match scheme {
        "R1" => SCHEME_COLORS[0],
        "R2" => SCHEME_COLORS[1],
        "R3" => SCHEME_COLORS[2],
        "R4" => SCHEME_COLORS[3],
        _ => PALETTE[k % PALETTE.len()],
    }
}

/// One curve.
#[derive(Debug, Clone)]
pub struct Series {
    /// Legend entry.
    pub name: String,
    /// Line colour.
    pub color: RGBColor,
    /// (x, y); non-finite points are skipped.
    pub points: Vec<(f64, f64)>,
    /// (x, lo, hi) of a shaded band, if any.
    pub band: Option<Vec<(f64, f64, f64)>>,
}

/// A panel of curves.
#[derive(Debug, Clone, Default)]
pub struct LinePanel {
    /// Caption.
    pub title: String,
    /// Axis descriptions.
    pub x_label: String,
    /// Y axis description.
    pub y_label: String,
    /// The curves.
    pub series: Vec<Series>,
    /// Fixed axis ranges (x, y), so that panels drawn beside each other share their
    /// axes; `None`: each fitted to the panel's own data, widened by 5%.
    pub ranges: Option<(std::ops::Range<f64>, std::ops::Range<f64>)>,
}

/// A panel of grouped bars: one group of bars per category, one bar per group entry.
#[derive(Debug, Clone)]
pub struct BarPanel {
    /// Caption.
    pub title: String,
    /// Axis descriptions.
    pub x_label: String,
    /// Y axis description.
    pub y_label: String,
    /// Category names along x.
    pub categories: Vec<String>,
    /// (legend, colour, one value per category).
    pub groups: Vec<(String, RGBColor, Vec<f64>)>,
    /// A fixed top of the y axis (bars start at 0), so that panels beside each other
    /// share it; `None`: 10% above the tallest bar.
    pub y_top: Option<f64>,
}

/// A panel.
#[derive(Debug, Clone)]
pub enum Panel {
    /// Curves.
    Line(LinePanel),
    /// Grouped bars.
    Bar(BarPanel),
}

/// Registers the embedded DejaVu Sans as "sans-serif" (once).
pub fn register_font() {
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| {
        let font: &'static [u8] = include_bytes!("../../assets/DejaVuSans.ttf");
        // The embedded font parses (checked by the figure tests); nothing to do otherwise.
        let _ = plotters::style::register_font("sans-serif", FontStyle::Normal, font);
    });
}

/// `path` with `suffix` appended to its file name.
pub fn with_suffix(path: &Path, suffix: &str) -> PathBuf {
    let mut name = path.as_os_str().to_owned();
    name.push(suffix);
    PathBuf::from(name)
}

/// Draws `panels` in a grid of `cols` columns into `stem.png` and `stem.svg`; returns the
/// two paths.
pub fn draw(stem: &Path, panels: &[Panel], cols: usize) -> anyhow::Result<[PathBuf; 2]> {
    register_font();
    let cols = cols.clamp(1, panels.len().max(1));
    let rows = panels.len().div_ceil(cols).max(1);
    let size = (PANEL_SIZE.0 * cols as u32, PANEL_SIZE.1 * rows as u32);
    if let Some(dir) = stem.parent() {
        std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    }
    // Appended, not `with_extension`: a stem may hold dots (an evaluation named after
    // its `--set env.safety.filter=off`), which must not be cut.
    let (png, svg) = (with_suffix(stem, ".png"), with_suffix(stem, ".svg"));
    {
        let root = BitMapBackend::new(&png, size).into_drawing_area();
        draw_grid(&root, panels, rows, cols).with_context(|| format!("cannot draw {}", png.display()))?;
        root.present().map_err(|e| anyhow::anyhow!("cannot write {}: {e}", png.display()))?;
    }
    {
        let root = SVGBackend::new(&svg, size).into_drawing_area();
        draw_grid(&root, panels, rows, cols).with_context(|| format!("cannot draw {}", svg.display()))?;
        root.present().map_err(|e| anyhow::anyhow!("cannot write {}: {e}", svg.display()))?;
    }
    Ok([png, svg])
}

fn draw_grid<DB: DrawingBackend>(
    root: &DrawingArea<DB, Shift>,
    panels: &[Panel],
    rows: usize,
    cols: usize,
) -> anyhow::Result<()> {
    root.fill(&WHITE).map_err(|e| anyhow::anyhow!("{e}"))?;
    let areas = root.split_evenly((rows, cols));
    for (panel, area) in panels.iter().zip(areas.iter()) {
        match panel {
            Panel::Line(p) => draw_lines(area, p),
            Panel::Bar(p) => draw_bars(area, p),
        }
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    }
    Ok(())
}

type DrawResult<DB> = Result<(), DrawingAreaErrorKind<<DB as DrawingBackend>::ErrorType>>;

/// A tick label on an axis of counts: the integer at an integral tick, nothing between
/// (plotters puts ticks at 0.2 steps on a short range).
pub fn count_label(x: &f64) -> String {
    let k = x.round();
    if (x - k).abs() < 1e-9 { format!("{}", k as i64) } else { String::new() }
}

/// The range of `vals`, widened by 5% (a flat or empty range gets a unit width).
fn padded(vals: impl Iterator<Item = f64>) -> std::ops::Range<f64> {
    let (lo, hi) =
        vals.filter(|v| v.is_finite()).fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), v| (a.min(v), b.max(v)));
    if !lo.is_finite() {
        return 0.0..1.0;
    }
    let w = if hi - lo > 1e-12 { hi - lo } else { hi.abs().max(1.0) };
    (lo - 0.05 * w)..(hi + 0.05 * w)
}

/// The x values of a panel's curves.
pub fn xs(p: &LinePanel) -> impl Iterator<Item = f64> + '_ {
    p.series.iter().flat_map(|s| s.points.iter().map(|q| q.0))
}

/// The y values of a panel's curves and bands.
pub fn ys(p: &LinePanel) -> impl Iterator<Item = f64> + '_ {
    p.series.iter().flat_map(|s| s.points.iter().map(|q| q.1).chain(s.band.iter().flatten().flat_map(|b| [b.1, b.2])))
}

/// Gives every line panel of `panels` the same axis ranges (the union of their data,
/// widened by 5%) and every bar panel the same top, so that they read on one scale.
pub fn share_axes(panels: &mut [Panel]) {
    let lines = || panels.iter().filter_map(|p| if let Panel::Line(l) = p { Some(l) } else { None });
    let (xr, yr) = (padded(lines().flat_map(xs)), padded(lines().flat_map(ys)));
    let top = panels
        .iter()
        .filter_map(|p| if let Panel::Bar(b) = p { Some(bar_top(b)) } else { None })
        .fold(f64::NAN, f64::max);
    for p in panels {
        match p {
            Panel::Line(l) => l.ranges = Some((xr.clone(), yr.clone())),
            Panel::Bar(b) => b.y_top = Some(top),
        }
    }
}

/// 10% above a bar panel's tallest bar (1 where it has none above 0).
fn bar_top(p: &BarPanel) -> f64 {
    let top = p.groups.iter().flat_map(|g| g.2.iter().copied()).filter(|v| v.is_finite()).fold(0.0f64, f64::max);
    if top > 0.0 { top * 1.1 } else { 1.0 }
}

fn draw_lines<DB: DrawingBackend>(area: &DrawingArea<DB, Shift>, p: &LinePanel) -> DrawResult<DB> {
    let (xr, yr) = p.ranges.clone().unwrap_or_else(|| (padded(xs(p)), padded(ys(p))));
    let mut chart = ChartBuilder::on(area)
        .caption(&p.title, ("sans-serif", 20))
        .margin(12)
        .x_label_area_size(40)
        .y_label_area_size(60)
        .build_cartesian_2d(xr, yr)?;
    // Counts along x (iterations, steps) take integer ticks only: "100", not "100.0".
    let counts = p.series.iter().flat_map(|s| s.points.iter()).all(|q| !q.0.is_finite() || q.0.fract() == 0.0);
    let mut mesh = chart.configure_mesh();
    mesh.x_desc(&p.x_label).y_desc(&p.y_label).label_style(("sans-serif", 13));
    if counts {
        mesh.x_label_formatter(&count_label);
    }
    mesh.draw()?;
    for s in &p.series {
        if let Some(band) = &s.band {
            let band: Vec<_> = band.iter().filter(|b| b.0.is_finite() && b.1.is_finite() && b.2.is_finite()).collect();
            if band.len() >= 2 {
                let mut poly: Vec<(f64, f64)> = band.iter().map(|b| (b.0, b.2)).collect();
                poly.extend(band.iter().rev().map(|b| (b.0, b.1)));
                chart.draw_series(std::iter::once(Polygon::new(poly, s.color.mix(0.18).filled())))?;
            }
        }
    }
    let mut labelled = false;
    for s in &p.series {
        let pts: Vec<(f64, f64)> = s.points.iter().copied().filter(|q| q.0.is_finite() && q.1.is_finite()).collect();
        let color = s.color;
        let drawn = chart.draw_series(LineSeries::new(pts, color.stroke_width(2)))?;
        if !s.name.is_empty() {
            labelled = true;
            drawn
                .label(&s.name)
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], color.stroke_width(2)));
        }
    }
    if labelled {
        chart
            .configure_series_labels()
            .label_font(("sans-serif", 13))
            .background_style(WHITE.mix(0.85))
            .border_style(BLACK.mix(0.4))
            .position(SeriesLabelPosition::UpperLeft)
            .draw()?;
    }
    Ok(())
}

fn draw_bars<DB: DrawingBackend>(area: &DrawingArea<DB, Shift>, p: &BarPanel) -> DrawResult<DB> {
    let n = p.categories.len().max(1);
    let top = p.y_top.unwrap_or_else(|| bar_top(p));
    let mut chart = ChartBuilder::on(area)
        .caption(&p.title, ("sans-serif", 20))
        .margin(12)
        .x_label_area_size(40)
        .y_label_area_size(60)
        .build_cartesian_2d(-0.5f64..(n as f64 - 0.5), 0.0f64..top)?;
    let cats = p.categories.clone();
    chart
        .configure_mesh()
        .x_desc(&p.x_label)
        .y_desc(&p.y_label)
        .x_labels(n)
        .x_label_formatter(&move |x| {
            let k = x.round();
            if (x - k).abs() < 1e-6 && k >= 0.0 {
                cats.get(k as usize).cloned().unwrap_or_default()
            } else {
                String::new()
            }
        })
        .label_style(("sans-serif", 13))
        .draw()?;
    let g = p.groups.len().max(1) as f64;
    let width = 0.8 / g;
    for (k, (name, color, vals)) in p.groups.iter().enumerate() {
        let color = *color;
        let bars = vals.iter().enumerate().filter(|(_, v)| v.is_finite()).map(move |(i, &v)| {
            let x0 = i as f64 - 0.4 + k as f64 * width;
            Rectangle::new([(x0, 0.0), (x0 + width * 0.95, v)], color.filled())
        });
        let drawn = chart.draw_series(bars)?;
        if !name.is_empty() {
            drawn.label(name).legend(move |(x, y)| Rectangle::new([(x, y - 5), (x + 12, y + 5)], color.filled()));
        }
    }
    if p.groups.iter().any(|g| !g.0.is_empty()) {
        chart
            .configure_series_labels()
            .label_font(("sans-serif", 13))
            .background_style(WHITE.mix(0.85))
            .border_style(BLACK.mix(0.4))
            .position(SeriesLabelPosition::UpperRight)
            .draw()?;
    }
    Ok(())
}

/// (step, value) points of a per-step vector (steps count from 1).
pub fn by_step(v: &[f64]) -> Vec<(f64, f64)> {
    v.iter().enumerate().map(|(k, &y)| ((k + 1) as f64, y)).collect()
}

/// The colour of agent `i` of kind `kind` in per-agent figures (Fig. 4's colours).
pub fn agent_color(kind: &str, holonomic_rank: usize) -> RGBColor {
    if kind == "diff_drive" { DIFF_DRIVE_COLOR } else { HOLONOMIC_COLORS[holonomic_rank % HOLONOMIC_COLORS.len()] }
}

/// The legend entries and colours of a team's agents in per-agent figures, in id order:
/// "agent 2 (diff-drive)", "agent 0 (holonomic 1)", ... (`kinds`: "holonomic" or
/// "diff_drive" per agent).
pub fn agent_names(kinds: &[&str]) -> Vec<(String, RGBColor)> {
    let mut rank = 0;
    kinds
        .iter()
        .enumerate()
        .map(|(i, &kind)| {
            let color = agent_color(kind, rank);
            if kind == "diff_drive" {
                (format!("agent {i} (diff-drive)"), color)
            } else {
                rank += 1;
                (format!("agent {i} (holonomic {rank})"), color)
            }
        })
        .collect()
}

/// Per-agent discovery curves of one evaluation.
pub fn discovery_series(s: &EvalSummary) -> Vec<Series> {
    let kinds: Vec<&str> = s.agents.iter().map(|a| a.kind).collect();
    s.agents
        .iter()
        .zip(agent_names(&kinds))
        .map(|(a, (name, color))| {
            let pts = s.discovery_mean.iter().enumerate().map(|(t, row)| ((t + 1) as f64, row[a.agent])).collect();
            Series { name, color, points: pts, band: None }
        })
        .collect()
}

/// Targets over time, with its ±1 std band.
pub fn targets_series(name: &str, color: RGBColor, s: &EvalSummary) -> Series {
    mean_std_series(name, color, &s.targets_mean, &s.targets_std)
}

/// A per-step mean (steps count from 1) with its ±1 std band.
pub fn mean_std_series(name: &str, color: RGBColor, mean: &[f64], std: &[f64]) -> Series {
    Series {
        name: name.to_string(),
        color,
        points: by_step(mean),
        band: Some(mean.iter().zip(std).enumerate().map(|(k, (m, d))| ((k + 1) as f64, m - d, m + d)).collect()),
    }
}

/// The evaluation figures of one result `name` into `dir`: targets over time (std band),
/// PMF of the final count, per-agent discovery, and safety per agent.
pub fn eval_figures(dir: &Path, name: &str, s: &EvalSummary) -> anyhow::Result<Vec<PathBuf>> {
    let mut out = Vec::new();
    let stem = |what: &str| dir.join(format!("eval-{name}-{what}"));
    let targets = Panel::Line(LinePanel {
        title: format!("Targets acquired over time ({})", s.policy),
        x_label: "step".into(),
        y_label: "targets acquired (mean ± std)".into(),
        series: vec![targets_series(s.policy, PALETTE[0], s)],
        ranges: None,
    });
    out.extend(draw(&stem("targets"), &[targets], 1)?);
    let pmf = Panel::Bar(BarPanel {
        title: "Targets acquired at the final step".into(),
        x_label: "targets".into(),
        y_label: "probability".into(),
        categories: (0..s.final_targets_pmf.len()).map(|k| k.to_string()).collect(),
        groups: vec![(s.policy.to_string(), PALETTE[0], s.final_targets_pmf.clone())],
        y_top: None,
    });
    out.extend(draw(&stem("pmf"), &[pmf], 1)?);
    let disc = Panel::Line(LinePanel {
        title: "Per-agent target discovery".into(),
        x_label: "step".into(),
        y_label: "targets acquired by the agent (mean)".into(),
        series: discovery_series(s),
        ranges: None,
    });
    out.extend(draw(&stem("discovery"), &[disc], 1)?);
    let agents: Vec<String> = s.agents.iter().map(|a| format!("{} {}", a.agent, short_kind(a.kind))).collect();
    let safety = Panel::Bar(BarPanel {
        title: "Safety per agent (mean per episode)".into(),
        x_label: "agent".into(),
        y_label: "steps".into(),
        categories: agents,
        groups: vec![
            ("collisions".into(), PALETTE[3], s.agents.iter().map(|a| a.collisions).collect()),
            ("filter interventions".into(), PALETTE[0], s.agents.iter().map(|a| a.interventions).collect()),
            ("infeasible".into(), PALETTE[5], s.agents.iter().map(|a| a.infeasible).collect()),
        ],
        y_top: None,
    });
    out.extend(draw(&stem("safety"), &[safety], 1)?);
    Ok(out)
}

/// "holo" or "diff".
pub fn short_kind(kind: &str) -> &'static str {
    if kind == "diff_drive" { "diff" } else { "holo" }
}
