//! The learner's side of a multi-process run: it creates the run's services, starts
//! worker processes (`skein worker`, this binary), publishes the config, the work plan
//! and the weights, watches the workers through iceoryx2's node list (joins, leaves,
//! deaths), re-splits the envs when they change, and gathers the rollout chunks of one
//! iteration, checked header by header and read in place.

use actor::collector::CollectorSnapshot;
use actor::env_transfer;
pub mod stats_relay;

use crate::supervisor::{Attach, Supervisor};
use anyhow::{Context, bail};
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::port::update_connections::UpdateConnections;
use iceoryx2::prelude::*;
use iceoryx2::sample::Sample;
use shared::config::{Config, Precision, TrainMode};
use shared::rollout::{Chunk, ChunkLayout};
use shared::services::{Control, ControlPorts, RunServices, node};
use shared::stats::{StatsRecord, WorkerStats};
use shared::wire::{self, CheckedRollout, EnvsHeader, MAGIC, Plan, RolloutHeader, Sender, WeightsHeader};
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

/// One iteration's chunks, sorted by first env.
pub struct Gathered {
    /// (header, its checked layout and precision, sample) per chunk.
    pub chunks: Vec<(RolloutHeader, CheckedRollout, ChunkSample)>,
    /// Frames per worker id, for the progress line.
    pub frames_by_worker: BTreeMap<u32, usize>,
    /// Largest policy lag among the chunks.
    pub max_lag: u64,
    /// The learner's weights version the chunks were gathered for.
    pub version: u64,
}

impl Gathered {
    /// Bytes the workers copied into these chunks, and the chunks' bytes.
    pub fn copy_counts(&self) -> (u64, u64) {
        self.chunks.iter().fold((0, 0), |(c, b), (h, l, _)| (c + h.bytes_copied as u64, b + 4 * l.layout.len() as u64))
    }
}

impl Gathered {
    /// The chunks as the learner reads them, in place.
    pub fn views(&self) -> Vec<Chunk<'_>> {
        self.chunks
            .iter()
            .map(|(h, c, s)| Chunk {
                layout: c.layout,
                data: s.payload(),
                sampled_in: c.sampled_in,
                lag: self.version.saturating_sub(h.policy_version),
            })
            .collect()
    }
}

/// The learner's ports and its workers.
pub struct Cluster {
    run: String,
    run_hash: u64,
    _node: Node<ipc::Service>,
    weights: Publisher<ipc::Service, [f32], WeightsHeader>,
    plan_pub: Publisher<ipc::Service, Plan, ()>,
    config_pub: Publisher<ipc::Service, [u8], ()>,
    rollouts: Subscriber<ipc::Service, [f32], RolloutHeader>,
    /// Iteration records for monitors.
    stats_relay: StatsRelay,
    stats_sub: Subscriber<ipc::Service, StatsRecord, ()>,
    /// The workers' answers to snapshot requests.
    snapshots_sub: Subscriber<ipc::Service, [u8], EnvsHeader>,
    /// A resumed run's envs for the workers (made when there are some).
    restore_pub: Option<Publisher<ipc::Service, [u8], EnvsHeader>>,
    services: RunServices,
    control: ControlPorts,
    /// The newest throughput record of each worker, and when it arrived.
    worker_stats: BTreeMap<u32, (WorkerStats, Instant)>,
    /// The worker processes started here.
    workers: Supervisor,
    /// The `skein bridge --listen` process, with `listen`.
    bridge: Option<Child>,
    next_id: u32,
    live: BTreeSet<u32>,
    /// When each worker was last heard of (a chunk or a stats record).
    heard: BTreeMap<u32, Instant>,
    /// Workers in the node list declared hung, out of the plan until heard of again.
    hung: BTreeSet<u32>,
    /// Workers that report (heartbeats) but delivered no chunk for a plan that assigned
    /// them envs, and how often in a row; a chunk of theirs clears it.
    stalls: BTreeMap<u32, u32>,
    /// Workers stalled twice in a row: out of the plan (each also in `hung`) until this
    /// instant or until a chunk of theirs arrives.
    benched: BTreeMap<u32, Instant>,
    /// How often each worker was benched (each time doubles its time out).
    benches: BTreeMap<u32, u32>,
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
fn start_bridge(run: &str, endpoint: &str) -> anyhow::Result<Child> {
    crate::bridge::check_endpoint(endpoint)?;
    let exe = std::env::current_exe().context("cannot find the skein binary to start the bridge")?;
    Command::new(exe)
        .args(["bridge", "--run", run, "--listen", endpoint])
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
        let node = node(&wire::learner_node(run))?;
        // Stale resources of a killed run with this id go first.
        let _ = wire::scan(run);
        let services = RunServices::open_or_create(&node, run)?;
        let weights = services
            .weights
            .publisher_builder()
            .initial_max_slice_len(n_params)
            .create()
            .context("weights publisher")?;
        let plan_pub = services.plan.publisher_builder().create().context("plan publisher")?;
        let config_pub = services
            .config
            .publisher_builder()
            .initial_max_slice_len(shared::services::MAX_CONFIG_BYTES)
            .create()
            .context("config publisher")?;
        let rollouts = services.rollouts.subscriber_builder().buffer_size(2).create().context("rollout subscriber")?;
        let stats_relay = StatsRelay::start(run)?;
        let stats_sub = services.stats.subscriber_builder().create().context("stats subscriber")?;
        let snapshots_sub = services.snapshots.subscriber_builder().create().context("snapshots subscriber")?;
        let control = ControlPorts::new(&services)?;
        publish_config(&config_pub, config_toml)?;
        let steps = cfg.train.frames_per_batch / cfg.train.n_envs;
        let mut c = Cluster {
            run: run.to_string(),
            run_hash: wire::run_hash(run),
            _node: node,
            weights,
            plan_pub,
            config_pub,
            rollouts,
            stats_relay,
            stats_sub,
            snapshots_sub,
            restore_pub: None,
            services,
            control,
            worker_stats: BTreeMap::new(),
            workers: Supervisor::new(run, Attach::PipedOwnGroup).with_notices_shown(),
            bridge: None,
            next_id: 0,
            heard: BTreeMap::new(),
            received: BTreeMap::new(),
            hung: BTreeSet::new(),
            stalls: BTreeMap::new(),
            benched: BTreeMap::new(),
            benches: BTreeMap::new(),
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
            c.bridge = Some(start_bridge(run, &endpoint)?);
        }
        c.wait_for_workers()?;
        Ok(c)
    }

    /// The first plan waits for the workers started here (so that their first chunks
    /// split the envs as every later iteration does), or for `START_TIMEOUT`; fails when
    /// every one of them exited.
    fn wait_for_workers(&mut self) -> anyhow::Result<()> {
        let t = Instant::now();
        while t.elapsed() < START_TIMEOUT {
            let peers = wire::scan(&self.run);
            if peers.workers.len() >= self.opts.workers {
                break;
            }
            if self.opts.workers > 0 && self.workers.all_exited() {
                bail!("every worker process exited before joining the run");
            }
            std::thread::sleep(Duration::from_millis(5));
        }
        Ok(())
    }

    /// Workers alive now.
    pub fn live_workers(&self) -> &BTreeSet<u32> {
        &self.live
    }

    /// Starts the next worker. In a process group of its own: the terminal's Ctrl-C
    /// reaches the learner only, which stops the workers through the plan once they have
    /// answered its last snapshot request (so that the final checkpoint holds their
    /// envs); its lines go to the terminal and the run's train.log, as the learner's do.
    fn spawn(&mut self) -> anyhow::Result<u32> {
        let id = self.next_id;
        self.next_id += 1;
        self.workers.spawn(id)?;
        Ok(id)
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
        let mut s = self.weights.loan_slice_uninit(params.len()).context("cannot loan a sample for the weights")?;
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
        self.control.notify(Control::Weights);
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

    /// The envs of every worker as they stand before the chunk of weights `version`
    /// (for the checkpoint of iteration `version`): asks through the plan (same epoch)
    /// and waits up to the hang timeout for answers that cover every env. `None`, and
    /// why, where that cannot be had: async mode (workers never stand still), workers
    /// of other hosts (their answers do not cross the bridge), or a worker that did not
    /// answer in time; the checkpoint then holds no envs and a resume starts them
    /// afresh.
    pub fn env_snapshot(&mut self, version: u64) -> Option<CollectorSnapshot> {
        let why = match self.collect_snapshot(version) {
            Ok(snap) => return Some(snap),
            Err(why) => why,
        };
        tracing::info!(
            "skein train: the checkpoint of iteration {version} holds no envs ({why}); a resume from it starts them afresh"
        );
        None
    }

    fn collect_snapshot(&mut self, version: u64) -> Result<CollectorSnapshot, String> {
        if self.opts.mode == TrainMode::Async {
            return Err("async mode".into());
        }
        if self.bridge.is_some() {
            return Err("workers of other hosts take part".into());
        }
        while self.snapshots_sub.receive().ok().flatten().is_some() {}
        self.plan.snapshot = version;
        let published = self.publish_plan();
        self.plan.snapshot = 0;
        published.map_err(|e| format!("{e:#}"))?;
        let want: BTreeMap<u32, wire::Assignment> =
            self.plan.workers[..self.plan.n_workers as usize].iter().map(|a| (a.worker, *a)).collect();
        if want.is_empty() {
            return Err("no worker holds envs".into());
        }
        let mut parts: BTreeMap<u32, (usize, CollectorSnapshot)> = BTreeMap::new();
        let deadline = Instant::now() + self.hang_timeout();
        let mut last_look = Instant::now();
        while parts.len() < want.len() {
            if last_look.elapsed() >= MEMBERSHIP_PERIOD {
                last_look = Instant::now();
                let alive = wire::scan(&self.run).workers;
                if let Some(gone) = want.keys().find(|w| !alive.contains(w)) {
                    return Err(format!("worker {gone} is gone"));
                }
            }
            match self.snapshots_sub.receive() {
                Ok(Some(sample)) => {
                    let h = *sample.user_header();
                    if h.version != version || !want.contains_key(&h.worker) {
                        continue;
                    }
                    if h.n_envs == 0 {
                        return Err(format!("worker {} does not hold them", h.worker));
                    }
                    if want.get(&h.worker).is_none_or(|a| a.env_start != h.env_start || a.n_envs != h.n_envs) {
                        continue;
                    }
                    match env_transfer::decode(&h, sample.payload(), self.run_hash) {
                        Ok(snap) => {
                            parts.insert(h.worker, (h.env_start as usize, snap));
                        }
                        Err(e) => return Err(format!("worker {}: {e}", h.worker)),
                    }
                }
                Ok(None) if Instant::now() < deadline => std::thread::sleep(Duration::from_millis(2)),
                Ok(None) => {
                    let silent: Vec<u32> = want.keys().filter(|w| !parts.contains_key(w)).copied().collect();
                    return Err(format!(
                        "no answer from worker(s) {silent:?} within {:.1} s",
                        self.hang_timeout().as_secs_f64()
                    ));
                }
                Err(e) => return Err(format!("snapshots: {e}")),
            }
        }
        CollectorSnapshot::join(parts.into_values().collect(), self.n_envs)
    }

    /// Hands a resumed run's envs (all of them, as they stood before the chunk of weights
    /// `version`) to the workers: each takes its range when it builds its first envs
    /// for a chunk of that version, whatever the split (history 1 reaches the late).
    pub fn publish_restore(&mut self, version: u64, snap: &CollectorSnapshot) -> anyhow::Result<()> {
        let bytes = env_transfer::encode(snap);
        let publisher = self
            .services
            .restore
            .publisher_builder()
            .initial_max_slice_len(bytes.len())
            .create()
            .with_context(|| format!("cannot create the restore publisher for {} bytes of envs", bytes.len()))?;
        let n_envs = u32::try_from(snap.envs.len()).context("too many envs to restore")?;
        let mut s = publisher.loan_slice_uninit(bytes.len()).context("cannot loan a sample for the resumed envs")?;
        *s.user_header_mut() = env_transfer::header(self.run_hash, Sender::Learner.id(), version, 0, n_envs, &bytes);
        s.write_from_slice(&bytes).send().context("cannot publish the resumed envs")?;
        self.restore_pub = Some(publisher);
        self.plan.restore = version;
        if self.plan.epoch > 0 {
            self.publish_plan()?;
        }
        Ok(())
    }

    fn publish_plan(&self) -> anyhow::Result<()> {
        let s = self.plan_pub.loan_uninit().context("cannot loan a sample for the plan")?;
        s.write_payload(self.plan).send().context("cannot publish the plan")?;
        self.control.notify(Control::Plan);
        Ok(())
    }

    /// The publisher of the learner's iteration records on `stats` (for monitors).
    pub fn stats_relay(&self) -> &StatsRelay {
        &self.stats_relay
    }

    /// Reads the `stats` records that arrived; keeps each live worker's newest.
    fn read_stats(&mut self) {
        while let Ok(Some(s)) = self.stats_sub.receive() {
            let r = *s.payload();
            if Sender::of(r.source) == Sender::Learner {
                continue;
            }
            if let Ok(w) = WorkerStats::from_record(&r, self.run_hash) {
                self.worker_stats.insert(r.source, (w, Instant::now()));
                self.heard.insert(r.source, Instant::now());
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

    /// Reads the node list: logs joins and leaves, cleans up after dead workers, starts
    /// replacements (with `respawn`), and re-splits the envs when the set changed.
    /// Returns whether the plan changed.
    pub fn refresh(&mut self) -> anyhow::Result<bool> {
        self.last_scan = Instant::now();
        // History (config, plan, weights) reaches a new subscriber only when the
        // publisher updates its connections.
        let _ = self.config_pub.update_connections();
        let _ = self.plan_pub.update_connections();
        if let Some(p) = &self.restore_pub {
            let _ = p.update_connections();
        }
        let _ = self.weights.update_connections();
        let peers = wire::scan(&self.run);
        // Reap children that exited.
        for (id, status) in &self.workers.reap() {
            if !peers.workers.contains(id) {
                tracing::info!("skein train: worker {id} exited ({status}){}", sigbus_hint(status));
            }
        }
        let now = self.responsive(&peers.workers);
        for w in now.difference(&self.live) {
            // Back in the plan (new, heard of again, or off the bench): stalls counted afresh.
            self.stalls.remove(w);
            tracing::info!("skein train: worker {w} joined");
            self.counters.joins += 1;
        }
        let gone: Vec<u32> = self.live.difference(&now).copied().collect();
        for w in &gone {
            if !self.hung.contains(w) {
                tracing::info!("skein train: worker {w} left");
                self.counters.leaves += 1;
            } else if self.opts.respawn {
                // A hung worker of ours is replaced like a dead one.
                self.workers.kill(*w);
            }
        }
        if self.opts.respawn {
            // Workers of other hosts come back by themselves when their link returns.
            let died = gone.iter().filter(|&&w| w < wire::REMOTE_WORKER_IDS && !self.workers.contains(w)).count();
            for _ in 0..died {
                let id = self.spawn()?;
                tracing::info!("skein train: started worker {id} in place of one that left");
            }
        }
        let changed = now != self.live;
        self.live = now;
        if changed || self.plan.epoch == 0 {
            self.resplit()?;
            return Ok(true);
        }
        Ok(false)
    }

    /// Splits the envs over the live workers and publishes it as a new plan (a new
    /// epoch, even where the split is the one before: a worker that missed the last
    /// plan, or whose bridge forwards only newer ones, gets this one).
    fn resplit(&mut self) -> anyhow::Result<()> {
        let mut ids: Vec<u32> = self.live.iter().copied().collect();
        if ids.len() > self.n_envs {
            // More workers (remote ones joining) than envs: the surplus waits, with no
            // envs, until a worker of the plan leaves.
            let idle = &ids[self.n_envs..];
            tracing::info!(
                "skein train: {} workers for {} envs: worker{} {idle:?} wait{} without envs",
                ids.len(),
                self.n_envs,
                if idle.len() == 1 { "" } else { "s" },
                if idle.len() == 1 { "s" } else { "" }
            );
            ids.truncate(self.n_envs);
        }
        let split = wire::split_envs(self.n_envs, &ids);
        self.plan.epoch += 1;
        self.received.clear();
        self.plan.n_workers = split.len() as u32;
        self.plan.workers = [wire::Assignment::default(); wire::MAX_WORKERS];
        self.plan.workers[..split.len()].copy_from_slice(&split);
        self.publish_plan()
    }

    /// The workers of the plan that have no chunk in `chunks` after the hang timeout
    /// since `since` (the plan or the wait began) and whose newest `stats` record, sent
    /// after `since` and within `IDLE_EVIDENCE`, says why: it holds another plan or
    /// weights the learner cannot use (an async worker collects with them), or
    /// its last chunk is the awaited one, or (a waiting worker's heartbeat, 12 s more)
    /// it holds both and does not collect. A collecting worker sends nothing until its
    /// chunk is done, so a slow one is never taken for a stalled one (a silent one is
    /// hung, see [`Self::responsive`]).
    fn stalled(
        &self,
        chunks: &BTreeMap<u32, (RolloutHeader, CheckedRollout, ChunkSample)>,
        since: Instant,
        version: u64,
    ) -> Vec<(u32, Stall)> {
        let waited = since.elapsed();
        let timeout = self.hang_timeout();
        if waited <= timeout {
            return Vec::new();
        }
        let delivered: BTreeSet<u32> = chunks.values().map(|(h, _, _)| h.worker).collect();
        let (epoch, version) = (self.plan.epoch as f64, version as f64);
        let mut out = Vec::new();
        for a in &self.plan.workers[..self.plan.n_workers as usize] {
            let Some((hb, at)) = self.worker_stats.get(&a.worker) else { continue };
            if delivered.contains(&a.worker) || at.elapsed() >= IDLE_EVIDENCE || *at <= since {
                continue;
            }
            let wv = hb.weights_version;
            let unusable = match self.opts.mode {
                TrainMode::Sync => wv != version,
                TrainMode::Async => wv < 0.0 || wv > version || version - wv > self.opts.max_policy_lag as f64,
            };
            let why = if hb.plan_epoch != epoch {
                Stall::OtherPlan(hb.plan_epoch)
            } else if unusable {
                Stall::OtherWeights(wv)
            } else if hb.done_epoch == epoch && hb.done_version == version {
                Stall::ChunkLost
            } else {
                Stall::Idle
            };
            let idle = hb.busy == 0.0;
            if why != Stall::Idle || (idle && waited > timeout + RESTORE_ALLOWANCE) {
                out.push((a.worker, why));
            }
        }
        out
    }

    /// Deals with workers that stalled (see [`Self::stalled`]). The first time, what it
    /// lacks goes out again: the weights, or the plan as a new epoch (which also makes it
    /// collect again where its chunk was lost). The second time in a row it is out of the
    /// plan (replaced, if it is ours and `respawn`) for `BENCH_FIRST`, doubling each
    /// time, or until a chunk of it arrives. Returns whether the plan changed (the
    /// iteration's chunks then start over).
    fn on_stalled(&mut self, stalled: &[(u32, Stall)], waited: Duration) -> anyhow::Result<bool> {
        let mut replan = false;
        for &(w, why) in stalled {
            let n = self.stalls.entry(w).or_insert(0);
            *n += 1;
            let cause = why.cause();
            if *n == 1 {
                let remedy = if matches!(why, Stall::OtherWeights(_)) {
                    self.resend_weights()?;
                    "sending the weights again"
                } else {
                    replan = true;
                    "sending the plan again"
                };
                tracing::info!(
                    "skein train: worker {w} reports but sent no rollouts in {:.1} s (timeout {:.1} s): {cause}; {remedy}",
                    waited.as_secs_f64(),
                    self.hang_timeout().as_secs_f64()
                );
                continue;
            }
            let times = self.benches.entry(w).or_insert(0);
            *times += 1;
            let out_for = BENCH_FIRST.saturating_mul(1 << (*times - 1).min(10)).min(BENCH_MAX);
            self.benched.insert(w, Instant::now() + out_for);
            self.hung.insert(w);
            self.counters.hangs += 1;
            replan = true;
            let replaced = self.opts.respawn && self.workers.contains(w);
            tracing::info!(
                "skein train: worker {w} reports but sent no rollouts again in {:.1} s ({cause}); it is out of the plan{}",
                waited.as_secs_f64(),
                if replaced {
                    ", and is replaced".to_string()
                } else {
                    format!(" for {:.0} s, or until a chunk of it arrives", out_for.as_secs_f64())
                }
            );
        }
        if replan && !self.refresh()? {
            self.resplit()?;
        }
        Ok(replan)
    }

    /// How long a live worker may stay silent before it counts as hung.
    fn hang_timeout(&self) -> Duration {
        self.opts.worker_timeout.unwrap_or_else(|| {
            if self.slowest_chunk_s > 0.0 {
                Duration::from_secs_f64(5.0 + 3.0 * self.slowest_chunk_s)
            } else {
                FIRST_CHUNK_TIMEOUT
            }
        })
    }

    /// The workers of the node list `alive` that are not hung: heard of within the
    /// timeout (a worker is heard of when it joins, sends a chunk or a stats record).
    /// Logs each worker that hangs and each that is heard of again.
    fn responsive(&mut self, alive: &BTreeSet<u32>) -> BTreeSet<u32> {
        self.read_stats();
        let timeout = self.hang_timeout();
        self.heard.retain(|w, _| alive.contains(w));
        self.hung.retain(|w| alive.contains(w));
        self.stalls.retain(|w, _| alive.contains(w));
        self.benched.retain(|w, _| alive.contains(w));
        self.benches.retain(|w, _| alive.contains(w));
        let mut out = BTreeSet::new();
        for &w in alive {
            if let Some(&until) = self.benched.get(&w) {
                if Instant::now() < until {
                    continue;
                }
                // Its stall count starts afresh in `refresh`, as it joins the plan again.
                self.benched.remove(&w);
                self.hung.remove(&w);
                tracing::info!("skein train: worker {w} is taken back into the plan, for another try");
            }
            let heard = *self.heard.entry(w).or_insert_with(Instant::now);
            let silent = heard.elapsed();
            if silent > timeout {
                if self.hung.insert(w) {
                    tracing::info!(
                        "skein train: worker {w} is hung: nothing from it for {:.1} s (timeout {:.1} s); its envs go to the others",
                        silent.as_secs_f64(),
                        timeout.as_secs_f64()
                    );
                    self.counters.hangs += 1;
                }
                continue;
            }
            if self.hung.remove(&w) {
                tracing::info!("skein train: worker {w} is heard of again; it rejoins with a new plan");
            }
            out.insert(w);
        }
        out
    }

    /// Waits for the chunks of policy `version` that cover every env once (sync), or
    /// for any chunks within the lag limit that cover every env (async). `None` when
    /// Ctrl-C or SIGTERM arrived meanwhile.
    pub fn gather(&mut self, version: u64) -> anyhow::Result<Option<Gathered>> {
        let mut chunks: BTreeMap<u32, (RolloutHeader, CheckedRollout, ChunkSample)> = BTreeMap::new();
        let mut waiting_since = Instant::now();
        // Since when the current plan's chunks of this version are awaited.
        let mut plan_since = Instant::now();
        loop {
            if self.last_scan.elapsed() >= MEMBERSHIP_PERIOD && self.refresh()? {
                // A new plan: chunks of the old split no longer tile the envs.
                self.counters.stale += chunks.len() as u64;
                chunks.clear();
                plan_since = Instant::now();
            }
            while let Some(sample) = self.rollouts.receive().context("receive")? {
                let h = *sample.user_header();
                // Taken out of its queue, whatever the checks below say (a queue is FIFO:
                // the newest is the last one taken, also for a restarted worker whose
                // seqs start again at 0).
                if h.magic == MAGIC
                    && h.run == self.run_hash
                    && h.plan_epoch == self.plan.epoch
                    && self.plan.assignment(h.worker).is_some()
                {
                    self.received.insert(h.worker, (h.plan_epoch, h.seq.saturating_add(1)));
                }
                if self.live.contains(&h.worker) || self.hung.contains(&h.worker) {
                    self.heard.insert(h.worker, Instant::now());
                }
                if self.benched.remove(&h.worker).is_some() {
                    tracing::info!("skein train: worker {} sends rollouts again; it rejoins with a new plan", h.worker);
                }
                let checked = match wire::check_rollout(&h, sample.payload().len(), self.run_hash, &self.per_env) {
                    Ok(c) => c,
                    Err(e) => {
                        self.counters.rejected += 1;
                        tracing::warn!("skein train: refused a chunk from worker {}: {e}", h.worker);
                        continue;
                    }
                };
                let lag = version.saturating_sub(h.policy_version);
                let current = h.plan_epoch == self.plan.epoch
                    && self
                        .plan
                        .assignment(h.worker)
                        .is_some_and(|a| a.env_start == h.env_start && a.n_envs == h.n_envs)
                    && checked.layout.n_steps == self.plan.n_steps as usize;
                let fresh = match self.opts.mode {
                    TrainMode::Sync => h.policy_version == version,
                    // (Weights newer than the learner's: a previous session's.)
                    TrainMode::Async => h.policy_version <= version && lag <= self.opts.max_policy_lag,
                };
                if !(current && fresh) {
                    self.counters.stale += 1;
                    if h.plan_epoch < self.plan.epoch {
                        // A worker that missed a re-split (it was hung, or the plan
                        // changed mid-chunk): its chunk tiles the old split, not this one.
                        tracing::info!(
                            "skein train: dropped a stale chunk of worker {} made under plan {} (the plan is now {})",
                            h.worker,
                            h.plan_epoch,
                            self.plan.epoch
                        );
                    }
                    continue;
                }
                if checked.sampled_in != self.precision && self.other_precision.insert(h.worker) {
                    tracing::warn!(
                        "skein train: worker {} computes its products in {} (this learner: {}; a host without oneDNN runs bf16 as f32): the learner recomputes the log-probabilities of its chunks{}",
                        h.worker,
                        checked.sampled_in.name(),
                        self.precision.name(),
                        if self.opts.mode == TrainMode::Async {
                            " made with the current weights; those made with older weights keep theirs"
                        } else {
                            ""
                        }
                    );
                }
                // It works again: stalls counted afresh, a bench starts at `BENCH_FIRST`.
                self.stalls.remove(&h.worker);
                self.benches.remove(&h.worker);
                chunks.insert(h.env_start, (h, checked, sample));
            }
            if !self.live.is_empty() && tiles(&chunks, self.n_envs) {
                break;
            }
            let stalled = self.stalled(&chunks, plan_since, version);
            if !stalled.is_empty() {
                if self.on_stalled(&stalled, plan_since.elapsed())? {
                    self.counters.stale += chunks.len() as u64;
                    chunks.clear();
                }
                plan_since = Instant::now();
            }
            if shared::services::stop_requested() {
                return Ok(None);
            }
            if let Some(b) = &mut self.bridge
                && let Ok(Some(status)) = b.try_wait()
            {
                self.bridge = None;
                if self.live.is_empty() && self.workers.is_empty() {
                    bail!("`skein bridge` exited ({status}) and no worker is alive here");
                }
                tracing::info!("skein train: `skein bridge` exited ({status}); workers of other hosts cannot join");
            }
            let remote = self.bridge.is_some();
            if self.live.is_empty() && self.workers.is_empty() && !self.opts.respawn && !remote {
                bail!("no worker is alive to collect rollouts (start one with `skein worker --run {}`)", self.run);
            }
            if waiting_since.elapsed() > Duration::from_secs(30) {
                tracing::info!("skein train: still waiting for rollouts ({} workers alive)", self.live.len());
                waiting_since = Instant::now();
            }
            // Asleep until a worker announces a chunk (or the next membership look).
            self.control.wait(MEMBERSHIP_PERIOD.saturating_sub(self.last_scan.elapsed()));
        }
        let mut frames_by_worker = BTreeMap::new();
        let mut max_lag = 0;
        for (h, c, _) in chunks.values() {
            *frames_by_worker.entry(h.worker).or_insert(0) += c.layout.n_steps * c.layout.n_envs;
            max_lag = max_lag.max(version.saturating_sub(h.policy_version));
        }
        Ok(Some(Gathered { chunks: chunks.into_values().collect(), frames_by_worker, max_lag, version }))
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

/// Do the chunks (by first env) cover envs 0..n exactly once?
fn tiles(chunks: &BTreeMap<u32, (RolloutHeader, CheckedRollout, ChunkSample)>, n: usize) -> bool {
    let mut next = 0usize;
    for (start, (_, c, _)) in chunks {
        if *start as usize != next {
            return false;
        }
        next += c.layout.n_envs;
    }
    next == n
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
