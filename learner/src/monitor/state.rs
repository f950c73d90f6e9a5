//! What a monitor knows of a run: [`MonitorState`], fed `stats` records (iterations,
//! worker throughput, live env frames) and the node list; [`Status`], its one-shot
//! summary.

use serde::Serialize;
use shared::stats::{IterationStats, LiveEnv, RankStats, StatsKind, StatsRecord, WorkerStats};
use std::collections::{BTreeMap, BTreeSet, VecDeque};
use std::time::{Duration, Instant};

/// Iterations kept for the curves.
const HISTORY: usize = 5000;
/// Live frames kept per worker (a chunk's steps, replayed while the learner trains).
const LIVE_FRAMES: usize = 64;
/// How often the view is redrawn and the node list read.
pub(crate) const TICK: Duration = Duration::from_millis(100);

/// A worker still in the node list that sent nothing for this long shows as hung (a
/// worker reports after every chunk and every second while it waits).
pub const HUNG_AFTER: Duration = Duration::from_secs(10);
/// A worker in the node list that a reader has not heard from at all after listening this
/// long is hung (every worker sends a heartbeat each second while it waits, and a record
/// after every chunk).
pub const SILENT_AFTER: Duration = Duration::from_secs(3);

/// A rank of a learner group, as the leader last reported it.
#[derive(Debug, Clone, Serialize)]
pub struct RankRow {
    /// The rank (0: the leader).
    pub rank: u32,
    /// Its process id.
    pub pid: u32,
    /// Its host.
    pub host: String,
    /// The iteration it was last reported in.
    pub iteration: u64,
    /// Frames of each minibatch step it computed.
    pub rows_per_step: f64,
    /// Seconds computing its shards in that iteration.
    pub compute_s: f64,
    /// Seconds in the gradient exchange in that iteration.
    pub exchange_s: f64,
    /// Microseconds of exchange per minibatch step.
    pub exchange_us_per_step: f64,
}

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
    /// `alive`, `idle` (alive, but the learner's newest plan gives it no envs: left out
    /// after stalling, or joined since the last split), `hung` (in the node list, silent
    /// for [`HUNG_AFTER`]) or `dead`, as of the last [`MonitorState::status`].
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
    /// A learner group's ranks, as of the newest iteration any was reported in.
    pub ranks: BTreeMap<u32, RankRow>,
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
    /// The workers the learner's newest plan gives envs to (None: no plan seen yet, or
    /// the run is stopping).
    pub planned: Option<BTreeSet<u32>>,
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
        } else if kind == StatsKind::Rank as u32 {
            RankStats::from_record(r, self.run_hash).map(|k| {
                let it = k.iteration as u64;
                // A rank the group dropped stops being reported: rows of older
                // iterations go.
                self.ranks.retain(|_, row| row.iteration >= it);
                self.ranks.insert(
                    k.rank as u32,
                    RankRow {
                        rank: k.rank as u32,
                        pid: k.pid as u32,
                        host: r.host(),
                        iteration: it,
                        rows_per_step: k.rows_per_step,
                        compute_s: k.compute_s,
                        exchange_s: k.exchange_s,
                        exchange_us_per_step: k.exchange_us_per_step,
                    },
                );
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

    /// Takes the learner's newest plan: who gets envs (a stop plan gives nobody any,
    /// and says nothing of who is idle). A plan of another run or build is refused
    /// and counted, as [`Self::ingest`] counts records.
    pub fn set_plan(&mut self, plan: &shared::wire::Plan) {
        if plan.magic != shared::wire::MAGIC || plan.run != self.run_hash {
            self.refused += 1;
            return;
        }
        let n = (plan.n_workers as usize).min(shared::wire::MAX_WORKERS);
        self.planned = (plan.stop == 0).then(|| plan.workers[..n].iter().map(|a| a.worker).collect());
    }

    /// The state of worker row `w` now: see [`WorkerRow::state_at`]; a worker never heard
    /// from is hung once this reader has listened for [`SILENT_AFTER`]; an alive one
    /// that the newest plan leaves out is idle.
    pub fn worker_state(&self, w: &WorkerRow) -> &'static str {
        let listened = self.attached.map_or(Duration::ZERO, |t| t.elapsed());
        if w.alive && w.last_seen.is_none() && listened >= SILENT_AFTER {
            return "hung";
        }
        match w.state_at(Instant::now(), shared::stats::unix_now_s()) {
            "alive" if self.planned.as_ref().is_some_and(|p| !p.contains(&w.id)) => "idle",
            state => state,
        }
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
    /// A learner group's ranks (empty for one learner).
    pub ranks: Vec<RankRow>,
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
            ranks: self.ranks.values().cloned().collect(),
        }
    }
}

pub(crate) fn eta(i: &IterationStats) -> Option<f64> {
    i.eta_s.is_finite().then_some(i.eta_s.max(0.0))
}

pub(crate) fn hms(s: f64) -> String {
    let s = s.max(0.0) as u64;
    format!("{}:{:02}:{:02}", s / 3600, s / 60 % 60, s % 60)
}
