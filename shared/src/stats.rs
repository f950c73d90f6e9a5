//! The `stats` service's records (DESIGN.md): fixed-size, so a monitor can attach and
//! leave at any time and a publisher never blocks (the service overflows: a slow reader
//! loses old records, never stalls a worker).
//!
//! One record type, [`StatsRecord`], carries a kind tag and up to [`STATS_VALUES`] values;
//! the typed views [`WorkerStats`] and [`IterationStats`] convert to and from it and
//! refuse a record of another kind, run or size.

use crate::metrics::MetricsRow;
use crate::wire::{MAGIC, fnv1a};
use iceoryx2::prelude::ZeroCopySend;

/// Values one record carries.
pub const STATS_VALUES: usize = 48;
/// Bytes of the host name a record carries (longer names are cut).
pub const HOST_BYTES: usize = 32;

/// What a record is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u32)]
pub enum StatsKind {
    /// A worker's throughput after a chunk, or its heartbeat while idle.
    Worker = 1,
    /// The learner's summary of one training iteration.
    Iteration = 2,
    /// One env of a worker after one step, for a monitor's arena view (published only
    /// while a monitor reads the service).
    LiveEnv = 3,
    /// A learner group's rank after an iteration (the leader publishes every rank's).
    Rank = 4,
}

/// One record of the `stats` service.
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend, bytemuck::Pod, bytemuck::Zeroable)]
#[repr(C)]
pub struct StatsRecord {
    /// [`MAGIC`].
    pub magic: u64,
    /// [`crate::wire::run_hash`] of the run.
    pub run: u64,
    /// [`StatsKind`] as u32.
    pub kind: u32,
    /// The sender ([`crate::wire::Sender::id`]: a worker's id, or the learner's).
    pub source: u32,
    /// The publishing process.
    pub pid: u32,
    /// Valid entries of `values`.
    pub n_values: u32,
    /// Hash of the value names of this kind (a reader of another build refuses it).
    pub schema: u64,
    /// Milliseconds since the Unix epoch when it was published.
    pub unix_ms: u64,
    /// The publisher's host name, NUL-padded.
    pub host: [u8; HOST_BYTES],
    /// The values, in the order of the kind's field names.
    pub values: [f64; STATS_VALUES],
}

/// Why a record was refused.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum StatsError {
    /// Bad magic or another run.
    #[error("a stats record of another run or protocol (magic {magic:#x}, run {run:#x})")]
    Foreign { magic: u64, run: u64 },
    /// Another kind than the one asked for.
    #[error("a stats record of kind {got}, expected kind {expected}")]
    Kind { got: u32, expected: u32 },
    /// Another set of fields (another build).
    #[error("a stats record with {got} values of schema {schema:#x}, expected {expected} values")]
    Schema { got: u32, schema: u64, expected: usize },
}

/// This machine's host name, as `hostname` prints it (the kernel's, else /etc/hostname,
/// else "localhost"), read once: the one rule for the machine file, run.json, stats
/// records and TensorBoard file names.
pub fn host_name() -> String {
    static HOST: std::sync::OnceLock<String> = std::sync::OnceLock::new();
    HOST.get_or_init(|| {
        let read = |p: &str| std::fs::read_to_string(p).ok().map(|s| s.trim().to_string()).filter(|h| !h.is_empty());
        read("/proc/sys/kernel/hostname").or_else(|| read("/etc/hostname")).unwrap_or_else(|| "localhost".into())
    })
    .clone()
}

/// `h` NUL-padded (cut at a character boundary to fit).
pub fn host_bytes(h: &str) -> [u8; HOST_BYTES] {
    let mut host = [0u8; HOST_BYTES];
    let mut n = h.len().min(HOST_BYTES);
    while !h.is_char_boundary(n) {
        n -= 1;
    }
    host[..n].copy_from_slice(&h.as_bytes()[..n]);
    host
}

fn unix_ms() -> u64 {
    std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_millis() as u64)
}

impl StatsRecord {
    /// The host name it carries.
    pub fn host(&self) -> String {
        let end = self.host.iter().position(|&b| b == 0).unwrap_or(HOST_BYTES);
        String::from_utf8_lossy(&self.host[..end]).into_owned()
    }

    /// The same, naming `host` (cut to fit): a record the learner publishes for a
    /// process on another host.
    pub fn with_host(mut self, host: &str) -> Self {
        self.host = host_bytes(host);
        self
    }

    fn new(run: u64, kind: StatsKind, source: u32, names: &[&str], values: &[f64]) -> Self {
        let host = host_bytes(&host_name());
        let mut v = [0.0; STATS_VALUES];
        v[..values.len()].copy_from_slice(values);
        StatsRecord {
            magic: MAGIC,
            run,
            kind: kind as u32,
            source,
            pid: std::process::id(),
            n_values: values.len() as u32,
            schema: fields_schema(names),
            unix_ms: unix_ms(),
            host,
            values: v,
        }
    }

    /// The values of a record of `run` and `kind` with the fields `names`.
    fn checked(&self, run: u64, kind: StatsKind, names: &[&str]) -> Result<&[f64], StatsError> {
        if self.magic != MAGIC || self.run != run {
            return Err(StatsError::Foreign { magic: self.magic, run: self.run });
        }
        if self.kind != kind as u32 {
            return Err(StatsError::Kind { got: self.kind, expected: kind as u32 });
        }
        if self.n_values as usize != names.len() || self.schema != fields_schema(names) {
            return Err(StatsError::Schema { got: self.n_values, schema: self.schema, expected: names.len() });
        }
        Ok(&self.values[..names.len()])
    }
}

fn fields_schema(names: &[&str]) -> u64 {
    fnv1a(names.join(",").as_bytes())
}

/// Declares a typed view of a record kind: a struct of f64 fields, their names, and the
/// conversions to and from [`StatsRecord`].
macro_rules! stats_view {
    ($(#[$m:meta])* $name:ident, $kind:expr, { $($(#[$fm:meta])* $field:ident),+ $(,)? }) => {
        $(#[$m])*
        #[derive(Debug, Clone, Copy, Default, PartialEq)]
        pub struct $name {
            $($(#[$fm])* pub $field: f64,)+
        }

        impl $name {
            /// The field names, in record order.
            pub const FIELDS: &'static [&'static str] = &[$(stringify!($field)),+];

            /// The values in record order.
            pub fn values(&self) -> Vec<f64> {
                vec![$(self.$field),+]
            }

            /// As a record of run `run` from `source`.
            pub fn to_record(&self, run: u64, source: u32) -> StatsRecord {
                StatsRecord::new(run, $kind, source, Self::FIELDS, &self.values())
            }

            /// From a record of run `run`; refuses another run, kind or build.
            pub fn from_record(r: &StatsRecord, run: u64) -> Result<Self, StatsError> {
                let v = r.checked(run, $kind, Self::FIELDS)?;
                let mut it = v.iter().copied();
                Ok($name { $($field: it.next().unwrap_or(0.0),)+ })
            }
        }
    };
}

stats_view!(
    /// A worker's throughput, published after every chunk (and every second while it
    /// waits, as a heartbeat).
    WorkerStats, StatsKind::Worker, {
        /// First env of its assignment.
        env_start,
        /// Envs it simulates.
        n_envs,
        /// Chunks it has published.
        chunks,
        /// Frames (env steps) it has published.
        frames,
        /// Seconds the last chunk took to collect (sim + filter + inference).
        collect_s,
        /// Frames per second of the last chunk (`n_envs * n_steps / collect_s`).
        frames_per_s,
        /// Policy version the last chunk was collected with.
        policy_version,
        /// Episodes finished in the last chunk.
        episodes,
        /// 1 while collecting, 0 while waiting.
        busy,
        /// Epoch of the newest plan it holds (-1: none yet).
        plan_epoch,
        /// Version of the newest weights it holds (-1: none yet).
        weights_version,
        /// Plan epoch and weights version of its last chunk (-1: none yet): a waiting
        /// worker whose last chunk is the one the learner waits for lost it on the way.
        done_epoch,
        done_version,
        /// When it was sent, s since the Unix epoch (the sender's clock): how long a
        /// worker has been silent, for a reader that attaches late (`stats` history
        /// hands it the last record at once).
        sent_unix_s,
    }
);

stats_view!(
    /// One rank of a learner group (`skein train --learners N`) after an iteration, as the
    /// leader heard it: its share of each minibatch and where its time went.
    RankStats, StatsKind::Rank, {
        /// The rank (0: the leader).
        rank,
        /// Its process id.
        pid,
        /// The iteration.
        iteration,
        /// Frames of each minibatch step it computed.
        rows_per_step,
        /// Seconds computing its shards in the iteration.
        compute_s,
        /// Seconds in the gradient exchange in the iteration (waiting for sums, folding
        /// onto them, passing them on).
        exchange_s,
        /// Microseconds of exchange per minibatch step.
        exchange_us_per_step,
    }
);

/// The learner's record of one iteration: the number columns of its [`MetricsRow`] and
/// where the run stands.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct IterationStats {
    /// Iterations the run is asked for.
    pub iterations: f64,
    /// The policy version the learner published after it.
    pub policy_version: f64,
    /// Workers alive.
    pub live_workers: f64,
    /// Seconds since this learner process started training.
    pub elapsed_s: f64,
    /// Seconds left: the mean of the recent iteration times x the iterations left
    /// (NaN before the first iteration of this learner process).
    pub eta_s: f64,
    /// The iteration's metrics (its string columns do not travel: they are empty).
    pub row: MetricsRow,
}

impl IterationStats {
    /// The fields before the row's number columns, in record order.
    const PROGRESS: [&'static str; 5] = ["iterations", "policy_version", "live_workers", "elapsed_s", "eta_s"];

    /// The field names, in record order.
    pub fn fields() -> &'static [&'static str] {
        static FIELDS: std::sync::OnceLock<Vec<&'static str>> = std::sync::OnceLock::new();
        FIELDS.get_or_init(|| {
            let numbers = MetricsRow::default().numbers().into_iter().map(|(name, _)| name);
            Self::PROGRESS.into_iter().chain(numbers).collect()
        })
    }

    /// The values in record order.
    pub fn values(&self) -> Vec<f64> {
        let progress = [self.iterations, self.policy_version, self.live_workers, self.elapsed_s, self.eta_s];
        progress.into_iter().chain(self.row.numbers().into_iter().map(|(_, x)| x)).collect()
    }

    /// As a record of run `run` from `source`.
    pub fn to_record(&self, run: u64, source: u32) -> StatsRecord {
        StatsRecord::new(run, StatsKind::Iteration, source, Self::fields(), &self.values())
    }

    /// From a record of run `run`; refuses another run, kind or build.
    pub fn from_record(r: &StatsRecord, run: u64) -> Result<Self, StatsError> {
        let names = Self::fields();
        let v = r.checked(run, StatsKind::Iteration, names)?;
        let value = |name: &str| names.iter().position(|n| *n == name).map(|k| v[k]);
        let [iterations, policy_version, live_workers, elapsed_s, eta_s] =
            Self::PROGRESS.map(|n| value(n).unwrap_or(0.0));
        Ok(IterationStats {
            iterations,
            policy_version,
            live_workers,
            elapsed_s,
            eta_s,
            row: MetricsRow::from_numbers(value),
        })
    }
}

/// Now, s since the Unix epoch (0 if the clock is before it).
pub fn unix_now_s() -> f64 {
    std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0.0, |d| d.as_secs_f64())
}

/// One agent in a [`LiveEnv`] record.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct LiveAgent {
    /// Position, m.
    pub x: f64,
    /// Position, m.
    pub y: f64,
    /// Heading θ, rad (0 for holonomic agents).
    pub heading: f64,
    /// Whether it is a differential-drive agent.
    pub diff_drive: bool,
}

/// One target in a [`LiveEnv`] record.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct LiveTarget {
    /// Centre, m.
    pub x: f64,
    /// Centre, m.
    pub y: f64,
    /// Acquired already.
    pub acquired: bool,
}

/// The state of one env after a step, as a worker streams it to monitors.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct LiveEnv {
    /// Global index of the env.
    pub env: u64,
    /// Steps into its episode.
    pub t: u64,
    /// Arena side d, m.
    pub arena: f64,
    /// Communication radius r_c, m.
    pub comm_radius: f64,
    /// Policy version acting.
    pub policy_version: u64,
    /// The agents.
    pub agents: Vec<LiveAgent>,
    /// The targets.
    pub targets: Vec<LiveTarget>,
}

/// Values before the agents in a [`LiveEnv`] record.
const LIVE_HEAD: usize = 7;
const LIVE_NAMES: &[&str] = &["live-env-1"];

impl LiveEnv {
    /// Whether a team of `agents` and `targets` fits one record.
    pub fn fits(agents: usize, targets: usize) -> bool {
        LIVE_HEAD + 4 * agents + 3 * targets <= STATS_VALUES
    }

    /// As a record of run `run` from worker `source` (None when the team is too big).
    pub fn to_record(&self, run: u64, source: u32) -> Option<StatsRecord> {
        if !Self::fits(self.agents.len(), self.targets.len()) {
            return None;
        }
        let mut v = vec![
            self.env as f64,
            self.t as f64,
            self.arena,
            self.comm_radius,
            self.policy_version as f64,
            self.agents.len() as f64,
            self.targets.len() as f64,
        ];
        for a in &self.agents {
            v.extend([a.x, a.y, a.heading, f64::from(u8::from(a.diff_drive))]);
        }
        for g in &self.targets {
            v.extend([g.x, g.y, f64::from(u8::from(g.acquired))]);
        }
        let mut r = StatsRecord::new(run, StatsKind::LiveEnv, source, LIVE_NAMES, &v);
        r.schema = fields_schema(LIVE_NAMES);
        Some(r)
    }

    /// From a record of run `run`; refuses another run or kind, or counts that do not
    /// match the record's size.
    pub fn from_record(r: &StatsRecord, run: u64) -> Result<Self, StatsError> {
        if r.magic != MAGIC || r.run != run {
            return Err(StatsError::Foreign { magic: r.magic, run: r.run });
        }
        if r.kind != StatsKind::LiveEnv as u32 {
            return Err(StatsError::Kind { got: r.kind, expected: StatsKind::LiveEnv as u32 });
        }
        let n = r.n_values as usize;
        let bad = StatsError::Schema { got: r.n_values, schema: r.schema, expected: LIVE_HEAD };
        if r.schema != fields_schema(LIVE_NAMES) || !(LIVE_HEAD..=STATS_VALUES).contains(&n) {
            return Err(bad);
        }
        let v = &r.values[..n];
        let (na, nt) = (v[5] as usize, v[6] as usize);
        if v[5] < 0.0 || v[6] < 0.0 || LIVE_HEAD + 4 * na + 3 * nt != n {
            return Err(bad);
        }
        let agents = (0..na)
            .map(|i| {
                let a = &v[LIVE_HEAD + 4 * i..LIVE_HEAD + 4 * i + 4];
                LiveAgent { x: a[0], y: a[1], heading: a[2], diff_drive: a[3] != 0.0 }
            })
            .collect();
        let base = LIVE_HEAD + 4 * na;
        let targets = (0..nt)
            .map(|k| {
                let g = &v[base + 3 * k..base + 3 * k + 3];
                LiveTarget { x: g[0], y: g[1], acquired: g[2] != 0.0 }
            })
            .collect();
        Ok(LiveEnv {
            env: v[0] as u64,
            t: v[1] as u64,
            arena: v[2],
            comm_radius: v[3],
            policy_version: v[4] as u64,
            agents,
            targets,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_record_round_trips_and_refuses_others() {
        let w = WorkerStats { n_envs: 300.0, frames: 6000.0, frames_per_s: 51_000.0, ..Default::default() };
        let r = w.to_record(7, 3);
        assert_eq!(r.source, 3);
        assert_eq!(r.pid, std::process::id());
        assert_eq!(WorkerStats::from_record(&r, 7), Ok(w));
        assert!(matches!(WorkerStats::from_record(&r, 8), Err(StatsError::Foreign { .. })));
        assert!(matches!(IterationStats::from_record(&r, 7), Err(StatsError::Kind { got: 1, expected: 2 })));
        let mut bad = r;
        bad.n_values = 3;
        assert!(matches!(WorkerStats::from_record(&bad, 7), Err(StatsError::Schema { .. })));
        assert!(IterationStats::fields().len() <= STATS_VALUES);
        assert_eq!(r.host(), host_name().chars().take(HOST_BYTES).collect::<String>());
    }

    #[test]
    fn an_iteration_record_round_trips_every_number_column_of_its_row() {
        let row = MetricsRow {
            iteration: 12,
            frames: 144_000,
            return_mean: -0.25,
            explained_variance: f64::NAN,
            chunk_bytes: 9_876_543,
            frames_by_worker: "0:6000".into(),
            ..Default::default()
        };
        let i = IterationStats { iterations: 834.0, eta_s: 60.0, row: row.clone(), ..Default::default() };
        let back = IterationStats::from_record(&i.to_record(7, u32::MAX), 7).unwrap();
        assert_eq!((back.iterations, back.eta_s), (834.0, 60.0));
        assert_eq!((back.row.iteration, back.row.frames, back.row.chunk_bytes), (12, 144_000, 9_876_543));
        assert_eq!(back.row.return_mean, -0.25);
        assert!(back.row.explained_variance.is_nan());
        assert!(back.row.frames_by_worker.is_empty(), "strings do not travel on stats");
    }

    #[test]
    fn a_live_env_round_trips_and_a_lying_count_is_refused() {
        let live = LiveEnv {
            env: 5,
            t: 17,
            arena: 10.0,
            comm_radius: 4.5,
            policy_version: 3,
            agents: vec![
                LiveAgent { x: 1.0, y: -2.0, heading: 0.0, diff_drive: false },
                LiveAgent { x: 0.5, y: 0.25, heading: 1.5, diff_drive: true },
            ],
            targets: vec![LiveTarget { x: 3.0, y: 3.0, acquired: true }],
        };
        let r = live.to_record(9, 1).unwrap();
        assert_eq!(LiveEnv::from_record(&r, 9), Ok(live));
        let mut bad = r;
        bad.values[5] = 7.0;
        assert!(matches!(LiveEnv::from_record(&bad, 9), Err(StatsError::Schema { .. })));
        assert!(!LiveEnv::fits(20, 3));
    }
}
