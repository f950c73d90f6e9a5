//! `skein monitor` and `skein status`: a terminal dashboard (ratatui) and a one-shot
//! summary, both readers of a run's `stats` service that may attach and leave at any
//! time. The state (`MonitorState`) is fed records; the view (`draw`) renders it, so both
//! are tested without a terminal (ratatui's TestBackend).

use anyhow::{Context, bail};
use ratatui::Frame;
use ratatui::layout::{Constraint, Direction, Layout, Rect};
use ratatui::style::{Color, Modifier, Style};
use ratatui::symbols::Marker;
use ratatui::text::{Line, Span};
use ratatui::widgets::canvas::{Canvas, Circle, Line as CanvasLine, Points, Rectangle};
use ratatui::widgets::{Axis, Block, Borders, Cell, Chart, Clear, Dataset, GraphType, Paragraph, Row, Table};
use serde::Serialize;
use shared::stats::{IterationStats, LiveEnv, StatsKind, StatsRecord, WorkerStats};
use std::collections::{BTreeMap, BTreeSet, VecDeque};
use std::time::{Duration, Instant};

/// Iterations kept for the curves.
const HISTORY: usize = 5000;
/// Live frames kept per worker (a chunk's steps, replayed while the learner trains).
const LIVE_FRAMES: usize = 64;
/// How often the view is redrawn and the node list read.
const TICK: Duration = Duration::from_millis(100);

/// A worker still in the node list that sent nothing for this long shows as hung (a
/// worker reports after every chunk and every second while it waits).
pub const HUNG_AFTER: Duration = Duration::from_secs(10);
/// A worker in the node list that a reader has not heard from at all after listening this
/// long is hung (every worker sends a heartbeat each second while it waits, and a record
/// after every chunk).
pub const SILENT_AFTER: Duration = Duration::from_secs(3);

/// One row of the worker table.
#[derive(Debug, Clone, Serialize)]
pub struct WorkerRow {
    /// Worker id.
    pub id: u32,
    /// Its process id.
    pub pid: u32,
    /// Its host.
    pub host: String,
    /// Envs it simulates.
    pub envs: u64,
    /// Frames per second of its last chunk.
    pub frames_per_s: f64,
    /// Chunks it has sent.
    pub chunks: u64,
    /// Seconds since its last record.
    #[serde(skip)]
    pub last_seen: Option<Instant>,
    /// When its last record was sent, s since the Unix epoch (0: unknown).
    #[serde(skip)]
    pub sent_unix_s: f64,
    /// In the node list.
    pub alive: bool,
    /// `alive`, `hung` (in the node list, silent for [`HUNG_AFTER`]) or `dead`, as of
    /// the last [`MonitorState::status`].
    pub state: &'static str,
}

impl WorkerRow {
    /// A row for worker `id` (process `pid` on `host`) that nothing has been heard of yet.
    fn new(id: u32, pid: u32, host: String) -> Self {
        WorkerRow {
            id,
            pid,
            host,
            envs: 0,
            frames_per_s: 0.0,
            chunks: 0,
            last_seen: None,
            sent_unix_s: 0.0,
            alive: true,
            state: "alive",
        }
    }

    /// Its state at `now` (and `now_unix_s`, the same instant on the Unix clock): hung
    /// when its last record was sent, or arrived, more than [`HUNG_AFTER`] ago.
    pub fn state_at(&self, now: Instant, now_unix_s: f64) -> &'static str {
        let sent_long_ago = self.sent_unix_s > 0.0 && now_unix_s - self.sent_unix_s > HUNG_AFTER.as_secs_f64();
        match (self.alive, self.last_seen) {
            (false, _) => "dead",
            (true, Some(t)) if sent_long_ago || now.duration_since(t) > HUNG_AFTER => "hung",
            (true, _) => "alive",
        }
    }
}

/// Everything the dashboard shows, fed by records.
#[derive(Debug, Default)]
pub struct MonitorState {
    /// The run.
    pub run: String,
    run_hash: u64,
    /// The learner's iteration records, oldest first.
    pub iterations: Vec<IterationStats>,
    /// The workers seen.
    pub workers: BTreeMap<u32, WorkerRow>,
    /// Recent live frames per worker.
    pub live: BTreeMap<u32, VecDeque<LiveEnv>>,
    /// The worker whose env is shown.
    pub watched: Option<u32>,
    /// The frame being shown (replays the buffered steps at the tick rate).
    shown: usize,
    /// The view is frozen.
    pub paused: bool,
    /// The help overlay is shown.
    pub help: bool,
    /// Records refused (another run, kind or build).
    pub refused: u64,
    /// When this reader attached: a worker in the node list it has not heard from in
    /// [`SILENT_AFTER`] since is hung (a stopped process cannot even hand a late reader
    /// its last record).
    pub attached: Option<Instant>,
}

impl MonitorState {
    /// An empty state for `run`.
    pub fn new(run: &str) -> Self {
        MonitorState {
            run: run.to_string(),
            run_hash: shared::wire::run_hash(run),
            attached: Some(Instant::now()),
            ..Default::default()
        }
    }

    /// Takes one record of the run's `stats` service.
    pub fn ingest(&mut self, r: &StatsRecord, now: Instant) {
        let kind = r.kind;
        let ok = if kind == StatsKind::Iteration as u32 {
            IterationStats::from_record(r, self.run_hash).map(|it| {
                if self.iterations.last().is_none_or(|l| it.row.iteration > l.row.iteration) {
                    self.iterations.push(it);
                    if self.iterations.len() > HISTORY {
                        self.iterations.remove(0);
                    }
                }
            })
        } else if kind == StatsKind::Worker as u32 {
            WorkerStats::from_record(r, self.run_hash).map(|w| {
                let row = self.workers.entry(r.source).or_insert_with(|| WorkerRow::new(r.source, r.pid, r.host()));
                row.pid = r.pid;
                row.host = r.host();
                row.envs = w.n_envs as u64;
                row.chunks = w.chunks as u64;
                if w.frames_per_s > 0.0 {
                    row.frames_per_s = w.frames_per_s;
                }
                row.last_seen = Some(now);
                row.sent_unix_s = w.sent_unix_s;
            })
        } else {
            LiveEnv::from_record(r, self.run_hash).map(|l| {
                let q = self.live.entry(r.source).or_default();
                q.push_back(l);
                while q.len() > LIVE_FRAMES {
                    q.pop_front();
                }
                if self.watched.is_none() {
                    self.watched = Some(r.source);
                }
            })
        };
        if ok.is_err() {
            self.refused += 1;
        }
    }

    /// Marks workers alive or dead from the node list; a worker in it that sent nothing
    /// yet gets a row (pid 0) whose state says whether it stays silent.
    pub fn set_alive(&mut self, alive: &BTreeSet<u32>) {
        for &id in alive {
            self.workers.entry(id).or_insert_with(|| WorkerRow::new(id, 0, "?".into()));
        }
        for (id, w) in self.workers.iter_mut() {
            w.alive = alive.contains(id);
        }
    }

    /// The state of worker row `w` now: see [`WorkerRow::state_at`]; a worker never heard
    /// from is hung once this reader has listened for [`SILENT_AFTER`].
    pub fn worker_state(&self, w: &WorkerRow) -> &'static str {
        let listened = self.attached.map_or(Duration::ZERO, |t| t.elapsed());
        if w.alive && w.last_seen.is_none() && listened >= SILENT_AFTER {
            return "hung";
        }
        w.state_at(Instant::now(), shared::stats::unix_now_s())
    }

    /// Shows the next worker's env.
    pub fn next_watched(&mut self) {
        let ids: Vec<u32> = self.live.keys().copied().collect();
        self.watched = match self.watched.and_then(|w| ids.iter().position(|&i| i == w)) {
            Some(k) => ids.get((k + 1) % ids.len()).copied(),
            None => ids.first().copied(),
        };
        self.shown = 0;
    }

    /// Advances the replayed live frame (one per tick).
    pub fn tick(&mut self) {
        if !self.paused {
            self.shown = self.shown.wrapping_add(1);
        }
    }

    /// The live frame to show now.
    pub fn live_frame(&self) -> Option<&LiveEnv> {
        let q = self.live.get(&self.watched?)?;
        if q.is_empty() {
            return None;
        }
        // Replay the newest chunk's steps: from the last t = 0 (or the oldest kept).
        let start = q.iter().rposition(|l| l.t <= 1).unwrap_or(0);
        let n = q.len() - start;
        q.get(start + self.shown % n)
    }

    /// The newest iteration record.
    pub fn latest(&self) -> Option<&IterationStats> {
        self.iterations.last()
    }
}

/// The one-shot summary of `skein status`.
#[derive(Debug, Serialize)]
pub struct Status {
    /// The run.
    pub run: String,
    /// Iterations done (None before the first).
    pub iteration: Option<u64>,
    /// Iterations in all.
    pub iterations: Option<u64>,
    /// Frames collected.
    pub frames: Option<u64>,
    /// Frames/s of the last iteration.
    pub frames_per_s: Option<f64>,
    /// Mean return of the last iteration.
    pub return_mean: Option<f64>,
    /// Policy lag of the last iteration.
    pub policy_lag: Option<u64>,
    /// Seconds since training started.
    pub elapsed_s: Option<f64>,
    /// Estimated seconds left.
    pub eta_s: Option<f64>,
    /// The workers.
    pub workers: Vec<WorkerRow>,
}

impl MonitorState {
    /// The summary `skein status` prints.
    pub fn status(&self) -> Status {
        let it = self.latest();
        Status {
            run: self.run.clone(),
            iteration: it.map(|i| i.row.iteration),
            iterations: it.map(|i| i.iterations as u64),
            frames: it.map(|i| i.row.frames),
            frames_per_s: it.map(|i| i.row.frames_per_s),
            return_mean: it.map(|i| i.row.return_mean),
            policy_lag: it.map(|i| i.row.policy_lag),
            elapsed_s: it.map(|i| i.elapsed_s),
            eta_s: it.and_then(eta),
            workers: self.workers.values().map(|w| WorkerRow { state: self.worker_state(w), ..w.clone() }).collect(),
        }
    }
}

fn eta(i: &IterationStats) -> Option<f64> {
    i.eta_s.is_finite().then_some(i.eta_s.max(0.0))
}

fn hms(s: f64) -> String {
    let s = s.max(0.0) as u64;
    format!("{}:{:02}:{:02}", s / 3600, s / 60 % 60, s % 60)
}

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

/// A reader of one run's `stats`, and the node list for liveness.
pub struct StatsReader {
    _node: iceoryx2::prelude::Node<iceoryx2::prelude::ipc::Service>,
    sub: iceoryx2::port::subscriber::Subscriber<iceoryx2::prelude::ipc::Service, StatsRecord, ()>,
    run: String,
}

impl StatsReader {
    /// Attaches to `run` (which must be alive on this machine).
    pub fn attach(run: &str) -> anyhow::Result<Self> {
        let runs = shared::wire::live_runs();
        if !runs.iter().any(|r| r == run) {
            bail!("no training with run id {run} is alive on this machine (alive: {})", list(&runs));
        }
        let node = shared::services::node(&format!("skein-monitor-{}-{}", std::process::id(), unique()))?;
        let services = shared::services::RunServices::open_or_create(&node, run)?;
        let sub = services.stats.subscriber_builder().create().context("stats subscriber")?;
        Ok(StatsReader { _node: node, sub, run: run.to_string() })
    }

    /// Feeds everything that arrived into `state`; marks liveness.
    pub fn poll(&self, state: &mut MonitorState) -> anyhow::Result<()> {
        let now = Instant::now();
        while let Some(s) = self.sub.receive().context("stats")? {
            state.ingest(s.payload(), now);
        }
        state.set_alive(&shared::wire::scan(&self.run).workers);
        Ok(())
    }
}

fn unique() -> u64 {
    static N: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
    N.fetch_add(1, std::sync::atomic::Ordering::Relaxed)
}

fn list(runs: &[String]) -> String {
    if runs.is_empty() { "none".into() } else { runs.join(", ") }
}

/// The run to attach to: `--run`, else the only one alive.
pub fn pick_run(run: Option<&str>) -> anyhow::Result<String> {
    if let Some(r) = run {
        return Ok(r.to_string());
    }
    let runs = shared::wire::live_runs();
    match runs.as_slice() {
        [] => bail!("no training is alive on this machine (start one with `skein train`)"),
        [one] => Ok(one.clone()),
        many => bail!("several runs are alive here, pick one with --run: {}", many.join(", ")),
    }
}

/// `skein status`: attaches, waits up to `wait` for the learner's newest record, prints.
pub fn status(run: Option<&str>, json: bool, wait: Duration) -> anyhow::Result<()> {
    let run = pick_run(run)?;
    let reader = StatsReader::attach(&run)?;
    let mut state = MonitorState::new(&run);
    let t = Instant::now();
    // History brings the learner's last iteration record and each worker's last
    // heartbeat within one relay tick; wait a little longer for stragglers.
    // A worker in the node list not heard from yet gets until SILENT_AFTER to speak
    // before it is called hung.
    let unheard = |s: &MonitorState| s.workers.values().any(|w| w.alive && w.last_seen.is_none());
    while t.elapsed() < wait
        && (state.latest().is_none()
            || t.elapsed() < Duration::from_millis(1200)
            || (unheard(&state) && t.elapsed() < SILENT_AFTER + Duration::from_millis(200)))
    {
        reader.poll(&mut state)?;
        std::thread::sleep(Duration::from_millis(20));
    }
    let st = state.status();
    if json {
        println!("{}", serde_json::to_string_pretty(&st)?);
    } else {
        match (st.iteration, st.iterations) {
            (Some(i), Some(n)) => println!(
                "run {}: iteration {i}/{n}, {} frames, {:.0} frames/s, return {:.3}, lag {}, elapsed {}, ETA {}",
                st.run,
                st.frames.unwrap_or(0),
                st.frames_per_s.unwrap_or(0.0),
                st.return_mean.unwrap_or(f64::NAN),
                st.policy_lag.unwrap_or(0),
                hms(st.elapsed_s.unwrap_or(0.0)),
                st.eta_s.map_or("-".into(), hms)
            ),
            _ => println!("run {}: no iteration finished yet", st.run),
        }
        for w in &st.workers {
            println!(
                "  worker {} pid {} on {}: {} envs, {:.0} frames/s, {} chunks, {}",
                w.id, w.pid, w.host, w.envs, w.frames_per_s, w.chunks, w.state
            );
        }
    }
    Ok(())
}

/// `skein monitor`: the dashboard until `q`, Esc or Ctrl-C.
pub fn monitor(run: Option<&str>) -> anyhow::Result<()> {
    monitor_until(run, &std::sync::atomic::AtomicBool::new(false))
}

/// The dashboard until `q`, Esc, Ctrl-C, or `done` is set (`skein train --monitor`).
pub fn monitor_until(run: Option<&str>, done: &std::sync::atomic::AtomicBool) -> anyhow::Result<()> {
    let run = pick_run(run)?;
    let reader = StatsReader::attach(&run)?;
    let mut state = MonitorState::new(&run);
    let mut terminal = ratatui::try_init().context("cannot take over the terminal (is this a terminal?)")?;
    let result = (|| -> anyhow::Result<()> {
        loop {
            reader.poll(&mut state)?;
            state.tick();
            terminal.draw(|f| draw(f, &state))?;
            if crossterm::event::poll(TICK)?
                && let crossterm::event::Event::Key(k) = crossterm::event::read()?
                && k.kind == crossterm::event::KeyEventKind::Press
            {
                use crossterm::event::KeyCode;
                let ctrl_c =
                    k.code == KeyCode::Char('c') && k.modifiers.contains(crossterm::event::KeyModifiers::CONTROL);
                match k.code {
                    _ if ctrl_c => return Ok(()),
                    KeyCode::Char('q') | KeyCode::Esc => return Ok(()),
                    KeyCode::Char('w') => state.next_watched(),
                    KeyCode::Char('p') => state.paused = !state.paused,
                    KeyCode::Char('?') => state.help = !state.help,
                    _ => {}
                }
            }
            if shared::services::stop_requested() || done.load(std::sync::atomic::Ordering::SeqCst) {
                return Ok(());
            }
        }
    })();
    ratatui::restore();
    result
}
