//! The learner's side of a multi-process run: it creates the run's services, starts
//! worker processes (`skein worker`, this binary), publishes the config, the work plan
//! and the weights, watches the workers through iceoryx2's node list (joins, leaves,
//! deaths), re-splits the envs when they change, and gathers the rollout chunks of one
//! iteration, checked header by header and read in place.

use actor::collector::CollectorSnapshot;
use actor::env_transfer;
mod envs;
mod gather;
mod membership;
mod ports;
pub mod stats_relay;

pub use gather::Gathered;

use crate::supervisor::{Attach, Supervisor};
use anyhow::{Context, bail};
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::update_connections::UpdateConnections;
use iceoryx2::prelude::*;
use iceoryx2::sample::Sample;
use membership::Health;
use ports::Ports;
use shared::config::{Config, Precision, TrainMode};
use shared::rollout::{Chunk, ChunkLayout};
use shared::services::Control;
use shared::stats::WorkerStats;
use shared::wire::{self, CheckedRollout, MAGIC, Plan, RolloutHeader, Sender, WeightsHeader};
use stats_relay::StatsRelay;
use std::collections::{BTreeMap, BTreeSet};
use std::process::{Child, Command};
use std::time::{Duration, Instant};

/// How often the node list is read while waiting for chunks.
const MEMBERSHIP_PERIOD: Duration = Duration::from_millis(50);
/// How long the learner waits for the workers it started before the first plan.
const START_TIMEOUT: Duration = Duration::from_secs(20);
/// Workers get this long to exit after a stop before they are killed.
const STOP_GRACE: Duration = Duration::from_secs(5);

/// A received chunk, held in shared memory until dropped.
pub type ChunkSample = Sample<ipc::Service, [f32], RolloutHeader>;

/// How a run's workers are started.
#[derive(Debug, Clone)]
pub struct ClusterOptions {
    /// Worker processes to start on this machine.
    pub workers: usize,
    /// Start a new worker in place of one that died.
    pub respawn: bool,
    /// How chunks and weights versions meet (`train.mode`).
    pub mode: TrainMode,
    /// Chunks older than this many policy versions are dropped (async).
    pub max_policy_lag: u64,
    /// Start `skein bridge --listen` on this endpoint, for workers on other hosts.
    pub listen: Option<String>,
    /// How that link is secured (passed to `skein bridge`).
    pub link: crate::bridge::LinkArgs,
    /// A live worker silent this long is hung (`None`: derived from the chunk times).
    pub worker_timeout: Option<Duration>,
}

/// The hang timeout before any worker has reported a chunk time (start-up included).
const FIRST_CHUNK_TIMEOUT: Duration = Duration::from_secs(60);
/// A waiting worker's heartbeat (every second) this recent shows it idle, not collecting.
const IDLE_EVIDENCE: Duration = Duration::from_millis(2500);
/// A stalled worker that holds the plan and the weights may be waiting for a resumed
/// run's envs (a worker waits up to 10 s): it gets this much longer.
const RESTORE_ALLOWANCE: Duration = Duration::from_secs(12);
/// A worker benched for the first time is out of the plan this long; each later time
/// twice as long as the time before, up to `BENCH_MAX`.
const BENCH_FIRST: Duration = Duration::from_secs(30);
const BENCH_MAX: Duration = Duration::from_secs(900);

/// Why a worker that reports waits while the learner waits for its chunk (its
/// heartbeat says what it holds).
#[derive(Debug, Clone, Copy, PartialEq)]
enum Stall {
    /// It holds another plan than the learner's (its epoch; -1: none): the plan was lost
    /// on the way (or it still holds one of a previous session of the learner).
    OtherPlan(f64),
    /// It holds weights the learner does not take chunks of (their version; -1: none):
    /// the weights were lost on the way.
    OtherWeights(f64),
    /// Its last chunk is the one awaited: the chunk was lost on the way.
    ChunkLost,
    /// It holds the plan and weights and has not collected: waiting for something
    /// else (a resumed run's envs), or wedged.
    Idle,
}

impl Stall {
    /// Its cause, for the log.
    fn cause(self) -> String {
        match self {
            Stall::OtherPlan(e) if e < 0.0 => "it has no plan".into(),
            Stall::OtherPlan(e) => format!("it holds plan {e}, not the learner's"),
            Stall::OtherWeights(v) if v < 0.0 => "it has no weights".into(),
            Stall::OtherWeights(v) => format!("it holds weights {v}, not ones the learner takes chunks of"),
            Stall::ChunkLost => "its chunk did not arrive".into(),
            Stall::Idle => "it holds the plan and the weights but does not collect".into(),
        }
    }
}

/// Counters of what the learner received.
#[derive(Debug, Default, Clone, PartialEq, Eq)]
pub struct ClusterCounters {
    /// Chunks refused for a bad header.
    pub rejected: u64,
    /// Chunks of an old plan or version, dropped.
    pub stale: u64,
    /// Workers that joined.
    pub joins: u64,
    /// Workers that left or died.
    pub leaves: u64,
    /// Workers declared hung (alive, but silent past the timeout).
    pub hangs: u64,
}

/// The learner's ports and its workers.
pub struct Cluster {
    run: String,
    run_hash: u64,
    /// The learner's ends of the run's services.
    ports: Ports,
    /// Iteration records for monitors.
    stats_relay: StatsRelay,
    /// The newest throughput record of each worker, and when it arrived.
    worker_stats: BTreeMap<u32, (WorkerStats, Instant)>,
    /// The worker processes started here.
    workers: Supervisor,
    /// The `skein bridge --listen` process, with `listen`.
    bridge: Option<Child>,
    next_id: u32,
    live: BTreeSet<u32>,
    /// Who was heard of when, and who is hung, stalled or benched.
    health: Health,
    /// The newest weights published, and their version (sent again to a worker that
    /// says it lacks them).
    last_weights: (u64, Vec<f32>),
    /// Per worker: the plan epoch and 1 + seq of the newest chunk of that plan taken out
    /// of its queue (the weights header's `received`: async workers pace by it).
    received: BTreeMap<u32, (u64, u64)>,
    /// The slowest chunk a worker reported, s.
    slowest_chunk_s: f64,
    /// The arithmetic of this learner's products, and the workers whose chunks came in
    /// another one (each told about once).
    precision: Precision,
    other_precision: BTreeSet<u32>,
    plan: Plan,
    opts: ClusterOptions,
    n_envs: usize,
    per_env: ChunkLayout,
    weights_schema: u64,
    last_scan: Instant,
    /// What was received.
    pub counters: ClusterCounters,
}

/// Publishes the run's resolved config (history 1: workers that join later read it).
fn publish_config(publisher: &Publisher<ipc::Service, [u8], ()>, config_toml: &str) -> anyhow::Result<()> {
    let sample = publisher.loan_slice_uninit(config_toml.len()).context("cannot loan a sample for the config")?;
    let sample = sample.write_from_fn(|i| config_toml.as_bytes()[i]);
    sample.send().context("cannot publish the config")?;
    Ok(())
}

/// Starts `skein bridge --listen ENDPOINT` for run `run`. It keeps this terminal: it may
/// outlive the learner (to relay the stop), and a pipe would close under it.
fn start_bridge(run: &str, endpoint: &str, link: &crate::bridge::LinkArgs) -> anyhow::Result<Child> {
    crate::bridge::check_endpoint(endpoint)?;
    let exe = std::env::current_exe().context("cannot find the skein binary to start the bridge")?;
    Command::new(exe)
        .args(["bridge", "--run", run, "--listen", endpoint])
        .args(link.to_args())
        .spawn()
        .context("cannot start `skein bridge`")
}

impl Cluster {
    /// Creates the services of `run` and starts `opts.workers` workers.
    pub fn start(
        cfg: &Config,
        config_toml: &str,
        run: &str,
        weights_schema: u64,
        n_params: usize,
        opts: ClusterOptions,
    ) -> anyhow::Result<Self> {
        if opts.workers > wire::MAX_WORKERS {
            crate::usage_bail!("--workers {}: at most {} workers per run", opts.workers, wire::MAX_WORKERS);
        }
        if config_toml.len() > shared::services::MAX_CONFIG_BYTES {
            bail!(
                "the resolved config is {} bytes, the config service carries {}",
                config_toml.len(),
                shared::services::MAX_CONFIG_BYTES
            );
        }
        let ports = Ports::open(run, n_params)?;
        publish_config(&ports.config_pub, config_toml)?;
        let stats_relay = StatsRelay::start(run)?;
        let steps = cfg.train.frames_per_batch / cfg.train.n_envs;
        let mut c = Cluster {
            run: run.to_string(),
            run_hash: wire::run_hash(run),
            ports,
            stats_relay,
            worker_stats: BTreeMap::new(),
            workers: Supervisor::new(run, Attach::PipedOwnGroup).with_notices_shown(),
            bridge: None,
            next_id: 0,
            health: Health::default(),
            received: BTreeMap::new(),
            last_weights: (0, Vec::new()),
            slowest_chunk_s: 0.0,
            precision: shared::model::dense::kernels::effective_precision(cfg.train.precision),
            other_precision: BTreeSet::new(),
            live: BTreeSet::new(),
            plan: {
                let mut plan = Plan { run: wire::run_hash(run), n_steps: steps as u32, ..Plan::default() };
                plan.set_mode(opts.mode);
                plan
            },
            n_envs: cfg.train.n_envs,
            per_env: ChunkLayout::for_config(cfg, 1, steps),
            weights_schema,
            last_scan: Instant::now() - MEMBERSHIP_PERIOD,
            opts,
            counters: ClusterCounters::default(),
        };
        for _ in 0..c.opts.workers {
            c.spawn()?;
        }
        if let Some(endpoint) = c.opts.listen.clone() {
            c.bridge = Some(start_bridge(run, &endpoint, &c.opts.link)?);
        }
        c.wait_for_workers()?;
        Ok(c)
    }

    /// Publishes `params` as policy `version` (workers take the newest).
    pub fn publish_weights(&mut self, version: u64, params: &[f32]) -> anyhow::Result<()> {
        self.last_weights.0 = version;
        self.last_weights.1.clear();
        self.last_weights.1.extend_from_slice(params);
        self.send_weights(version, params)
    }

    /// Sends the newest weights again (to a worker that says it lacks them).
    fn resend_weights(&self) -> anyhow::Result<()> {
        let (version, params) = (self.last_weights.0, &self.last_weights.1);
        self.send_weights(version, params)
    }

    fn send_weights(&self, version: u64, params: &[f32]) -> anyhow::Result<()> {
        let mut s =
            self.ports.weights.loan_slice_uninit(params.len()).context("cannot loan a sample for the weights")?;
        *s.user_header_mut() = WeightsHeader {
            magic: MAGIC,
            schema: self.weights_schema,
            run: self.run_hash,
            version,
            n_params: params.len() as u64,
            checksum: wire::checksum(params),
            plan_epoch: self.plan.epoch,
            received: self.received_of_plan(),
        };
        let s = s.write_from_slice(params);
        s.send().context("cannot publish weights")?;
        self.ports.control.notify(Control::Weights);
        Ok(())
    }

    /// The weights header's `received`: per assignment of the plan, 1 + seq of the newest
    /// chunk of this plan taken from that worker (0: none yet).
    fn received_of_plan(&self) -> [u64; wire::MAX_WORKERS] {
        let mut out = [0; wire::MAX_WORKERS];
        for (o, a) in out.iter_mut().zip(&self.plan.workers[..self.plan.n_workers as usize]) {
            *o = self.received.get(&a.worker).filter(|(e, _)| *e == self.plan.epoch).map_or(0, |&(_, n)| n);
        }
        out
    }

    fn publish_plan(&self) -> anyhow::Result<()> {
        let s = self.ports.plan_pub.loan_uninit().context("cannot loan a sample for the plan")?;
        s.write_payload(self.plan).send().context("cannot publish the plan")?;
        self.ports.control.notify(Control::Plan);
        Ok(())
    }

    /// The publisher of the learner's iteration records on `stats` (for monitors).
    pub fn stats_relay(&self) -> &StatsRelay {
        &self.stats_relay
    }

    /// Reads the `stats` records that arrived; keeps each live worker's newest.
    fn read_stats(&mut self) {
        while let Ok(Some(s)) = self.ports.stats_sub.receive() {
            let r = *s.payload();
            if Sender::of(r.source) == Sender::Learner {
                continue;
            }
            if let Ok(w) = WorkerStats::from_record(&r, self.run_hash) {
                self.worker_stats.insert(r.source, (w, Instant::now()));
                self.health.heard.insert(r.source, Instant::now());
                if w.collect_s.is_finite() {
                    self.slowest_chunk_s = self.slowest_chunk_s.max(w.collect_s);
                }
            }
        }
    }

    /// The newest throughput of each live worker: (id, record).
    pub fn worker_throughput(&mut self) -> Vec<(u32, WorkerStats)> {
        self.read_stats();
        let live = &self.live;
        self.worker_stats.retain(|w, _| live.contains(w));
        self.worker_stats.iter().map(|(w, (s, _))| (*w, *s)).collect()
    }

    /// Tells every worker to stop, waits up to 5 s for the ones it started, kills the rest.
    pub fn stop(&mut self) {
        let c = &self.counters;
        if c.rejected + c.stale > 0 {
            tracing::info!("skein train: {} chunks with a bad header, {} stale chunks dropped", c.rejected, c.stale);
        }
        self.plan.stop = 1;
        self.plan.epoch += 1;
        let _ = self.publish_plan();
        self.workers.stop(STOP_GRACE, "skein train", || std::thread::sleep(Duration::from_millis(10)));
        // The bridge relays the stop to the other hosts and then exits by itself.
        if let Some(mut b) = self.bridge.take() {
            let t = Instant::now();
            while t.elapsed() < STOP_GRACE && matches!(b.try_wait(), Ok(None)) {
                std::thread::sleep(Duration::from_millis(10));
            }
            if matches!(b.try_wait(), Ok(None)) {
                tracing::warn!("skein train: the bridge did not stop in time; killing it");
                let _ = b.kill();
            }
            let _ = b.wait();
        }
    }
}

impl Drop for Cluster {
    fn drop(&mut self) {
        if self.plan.stop == 0 {
            self.stop();
        }
    }
}

/// What a worker's death by SIGBUS most likely means: its shared memory ran out.
fn sigbus_hint(status: &std::process::ExitStatus) -> String {
    use std::os::unix::process::ExitStatusExt;
    if status.signal() != Some(SIGBUS) {
        return String::new();
    }
    let free = shared::shm::available(std::path::Path::new(shared::shm::SHM_DIR))
        .map_or_else(|e| format!("unknown: {e}"), shared::shm::human_bytes);
    format!(": SIGBUS is what a full {} gives a process writing to it ({free} free now)", shared::shm::SHM_DIR)
}

/// SIGBUS's number on Linux (x86-64 and aarch64).
const SIGBUS: i32 = 7;
