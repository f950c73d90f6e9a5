//! The dashboard: [`draw`] renders a [`MonitorState`] with ratatui (header, five curve
//! panels, the arena canvas, the worker table, help).

use super::state::{MonitorState, eta, hms};
use ratatui::Frame;
use ratatui::layout::{Constraint, Direction, Layout, Rect};
use ratatui::style::{Color, Modifier, Style};
use ratatui::symbols::Marker;
use ratatui::text::{Line, Span};
use ratatui::widgets::canvas::{Canvas, Circle, Line as CanvasLine, Points, Rectangle};
use ratatui::widgets::{Axis, Block, Borders, Cell, Chart, Clear, Dataset, GraphType, Paragraph, Row, Table};
use shared::stats::IterationStats;
use std::time::Instant;

/// Renders the dashboard into `f`.
pub fn draw(f: &mut Frame, s: &MonitorState) {
    let area = f.area();
    let rows = Layout::default()
        .direction(Direction::Vertical)
        .constraints([Constraint::Length(3), Constraint::Min(10), Constraint::Length(s.workers.len() as u16 + 3)])
        .split(area);
    f.render_widget(header(s), rows[0]);
    let mid = Layout::default()
        .direction(Direction::Horizontal)
        .constraints([Constraint::Percentage(62), Constraint::Percentage(38)])
        .split(rows[1]);
    draw_curves(f, s, mid[0]);
    draw_arena(f, s, mid[1]);
    f.render_widget(worker_table(s), rows[2]);
    if s.help {
        let r = centered(area, 44, 9);
        f.render_widget(Clear, r);
        f.render_widget(
            Paragraph::new(vec![
                Line::from("q   quit"),
                Line::from("w   watch the next worker's env"),
                Line::from("p   pause / resume the arena view"),
                Line::from("?   this help"),
                Line::from(""),
                Line::from("curves: one point per iteration"),
            ])
            .block(Block::default().borders(Borders::ALL).title(" keys ")),
            r,
        );
    }
}

fn centered(area: Rect, w: u16, h: u16) -> Rect {
    let (w, h) = (w.min(area.width), h.min(area.height));
    Rect { x: area.x + (area.width - w) / 2, y: area.y + (area.height - h) / 2, width: w, height: h }
}

fn header(s: &MonitorState) -> Paragraph<'static> {
    let line = match s.latest() {
        Some(i) => format!(
            "run {}   iteration {}/{}   {:.0} frames/s   policy v{} lag {}   elapsed {}   ETA {}   workers {}",
            s.run,
            i.row.iteration,
            i.iterations,
            i.row.frames_per_s,
            i.policy_version,
            i.row.policy_lag,
            hms(i.elapsed_s),
            eta(i).map_or("-".into(), hms),
            i.live_workers
        ),
        None => format!("run {}   waiting for the first iteration...", s.run),
    };
    // A learner group: each rank's share of a minibatch step and its exchange time.
    let ranks: Vec<String> = s
        .ranks
        .values()
        .map(|r| format!("{}: {:.0} rows, {:.0} us/step", r.rank, r.rows_per_step, r.exchange_us_per_step))
        .collect();
    let line = if ranks.is_empty() { line } else { format!("{line}   learner ranks {}", ranks.join(" | ")) };
    Paragraph::new(line).block(Block::default().borders(Borders::ALL).title(" skein monitor (? for help) "))
}

type Curve = (&'static str, Color, Vec<(f64, f64)>);

fn curve(s: &MonitorState, name: &'static str, color: Color, f: fn(&IterationStats) -> f64) -> Curve {
    (name, color, s.iterations.iter().map(|i| (i.row.iteration as f64, f(i))).filter(|p| p.1.is_finite()).collect())
}

fn draw_curves(f: &mut Frame, s: &MonitorState, area: Rect) {
    let panels: Vec<(&str, Vec<Curve>)> = vec![
        (
            "mean return",
            vec![
                curve(s, "total", Color::Cyan, |i| i.row.return_mean),
                curve(s, "holonomic", Color::Yellow, |i| i.row.return_holonomic),
                curve(s, "diff-drive", Color::Green, |i| i.row.return_diff_drive),
            ],
        ),
        ("targets per episode", vec![curve(s, "targets", Color::Red, |i| i.row.targets_acquired)]),
        (
            "safety per episode",
            vec![
                curve(s, "collisions", Color::Red, |i| i.row.collisions),
                curve(s, "interventions", Color::Blue, |i| i.row.filter_interventions),
                curve(s, "invalid actions", Color::Magenta, |i| i.row.invalid_actions),
            ],
        ),
        (
            "entropy",
            vec![
                curve(s, "holonomic", Color::Yellow, |i| i.row.entropy_holonomic),
                curve(s, "diff-drive", Color::Green, |i| i.row.entropy_diff_drive),
            ],
        ),
        (
            "losses",
            vec![
                curve(s, "policy", Color::Magenta, |i| i.row.policy_loss),
                curve(s, "value", Color::Cyan, |i| i.row.value_loss),
            ],
        ),
    ];
    let grid = Layout::default()
        .direction(Direction::Vertical)
        .constraints([Constraint::Ratio(1, 3), Constraint::Ratio(1, 3), Constraint::Ratio(1, 3)])
        .split(area);
    let cells: Vec<Rect> = grid
        .iter()
        .flat_map(|r| {
            Layout::default()
                .direction(Direction::Horizontal)
                .constraints([Constraint::Percentage(50), Constraint::Percentage(50)])
                .split(*r)
                .to_vec()
        })
        .collect();
    for ((title, curves), cell) in panels.into_iter().zip(cells) {
        let xs = curves.iter().flat_map(|c| c.2.iter().map(|p| p.0));
        let ys = curves.iter().flat_map(|c| c.2.iter().map(|p| p.1));
        let (x0, x1) = bounds(xs);
        let (y0, y1) = bounds(ys);
        let sets: Vec<Dataset> = curves
            .iter()
            .map(|(name, color, pts)| {
                Dataset::default()
                    .name(*name)
                    .marker(Marker::Braille)
                    .graph_type(GraphType::Line)
                    .style(Style::default().fg(*color))
                    .data(pts)
            })
            .collect();
        let chart = Chart::new(sets)
            .block(Block::default().borders(Borders::ALL).title(format!(" {title} ")))
            .x_axis(
                Axis::default().bounds([x0, x1]).labels([Span::raw(format!("{x0:.0}")), Span::raw(format!("{x1:.0}"))]),
            )
            .y_axis(
                Axis::default().bounds([y0, y1]).labels([Span::raw(format!("{y0:.2}")), Span::raw(format!("{y1:.2}"))]),
            );
        f.render_widget(chart, cell);
    }
}

fn bounds(v: impl Iterator<Item = f64>) -> (f64, f64) {
    let (lo, hi) = v.fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), x| (a.min(x), b.max(x)));
    if !lo.is_finite() {
        (0.0, 1.0)
    } else if hi - lo < 1e-9 {
        (lo - 0.5, hi + 0.5)
    } else {
        (lo, hi)
    }
}

fn draw_arena(f: &mut Frame, s: &MonitorState, area: Rect) {
    let live = s.live_frame();
    let title = match (s.watched, live) {
        (Some(w), Some(l)) => format!(
            " worker {w} env {}  t {}  policy v{}{} ",
            l.env,
            l.t,
            l.policy_version,
            if s.paused { "  (paused)" } else { "" }
        ),
        _ => " arena (waiting for a worker's live env) ".into(),
    };
    let half = live.map_or(5.0, |l| l.arena / 2.0);
    let live = live.cloned();
    let canvas = Canvas::default()
        .block(Block::default().borders(Borders::ALL).title(title))
        .marker(Marker::Braille)
        .x_bounds([-half, half])
        .y_bounds([-half, half])
        .paint(move |ctx| {
            ctx.draw(&Rectangle { x: -half, y: -half, width: 2.0 * half, height: 2.0 * half, color: Color::White });
            let Some(l) = &live else { return };
            let pending: Vec<(f64, f64)> = l.targets.iter().filter(|g| !g.acquired).map(|g| (g.x, g.y)).collect();
            let done: Vec<(f64, f64)> = l.targets.iter().filter(|g| g.acquired).map(|g| (g.x, g.y)).collect();
            ctx.draw(&Points { coords: &done, color: Color::DarkGray });
            for &(x, y) in &pending {
                ctx.draw(&Circle { x, y, radius: 0.25, color: Color::Red });
            }
            for (i, a) in l.agents.iter().enumerate() {
                for b in &l.agents[i + 1..] {
                    if ((a.x - b.x).powi(2) + (a.y - b.y).powi(2)).sqrt() <= l.comm_radius {
                        ctx.draw(&CanvasLine { x1: a.x, y1: a.y, x2: b.x, y2: b.y, color: Color::Blue });
                    }
                }
            }
            for a in &l.agents {
                let color = if a.diff_drive { Color::Green } else { Color::Yellow };
                ctx.draw(&Circle { x: a.x, y: a.y, radius: 0.5, color });
                if a.diff_drive {
                    let (tx, ty) = (a.x + 0.9 * a.heading.cos(), a.y + 0.9 * a.heading.sin());
                    ctx.draw(&CanvasLine { x1: a.x, y1: a.y, x2: tx, y2: ty, color: Color::White });
                }
            }
        });
    f.render_widget(canvas, area);
}

fn worker_table(s: &MonitorState) -> Table<'static> {
    let now = Instant::now();
    let rows: Vec<Row> = s
        .workers
        .values()
        .map(|w| {
            let seen = w.last_seen.map_or("-".into(), |t| format!("{:.1} s ago", now.duration_since(t).as_secs_f64()));
            let state = match s.worker_state(w) {
                "alive" => Cell::from("alive"),
                "idle" => Cell::from("idle").style(Style::default().fg(Color::Yellow)),
                other => Cell::from(other).style(Style::default().fg(Color::Red)),
            };
            Row::new(vec![
                Cell::from(w.id.to_string()),
                Cell::from(w.pid.to_string()),
                Cell::from(w.host.clone()),
                Cell::from(w.envs.to_string()),
                Cell::from(format!("{:.0}", w.frames_per_s)),
                Cell::from(w.chunks.to_string()),
                Cell::from(seen),
                state,
            ])
        })
        .collect();
    let widths = [
        Constraint::Length(6),
        Constraint::Length(9),
        Constraint::Length(18),
        Constraint::Length(6),
        Constraint::Length(10),
        Constraint::Length(8),
        Constraint::Length(12),
        Constraint::Length(6),
    ];
    Table::new(rows, widths)
        .header(
            Row::new(["worker", "pid", "host", "envs", "frames/s", "chunks", "last seen", "state"])
                .style(Style::default().add_modifier(Modifier::BOLD)),
        )
        .block(Block::default().borders(Borders::ALL).title(" workers "))
}
