//! `skein worker`: an environment-worker process. It joins a run's services, takes the
//! config, the work plan and the weights the learner publishes, and publishes rollout
//! chunks: it loans each chunk's shared-memory sample first, and the sim and the policy
//! write straight into it (no copy on this side).

use crate::Collector;
use anyhow::Context;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use shared::config::{Config, TrainMode};
use shared::model::dense::{PolicyRef, build_policy};
use shared::rollout::ChunkLayout;
use shared::services::{Control, ControlPorts, RunServices, node, rollout_backpressure};
use shared::stats::{LiveAgent, LiveEnv, LiveTarget, StatsRecord, WorkerStats};
use shared::wire::{self, MAGIC, Plan, RolloutHeader};
use std::time::{Duration, Instant};

/// How long a worker waits for a run's config before it gives up.
const JOIN_TIMEOUT: Duration = Duration::from_secs(10);
/// How often a worker looks at the node list for its learner.
const LIVENESS_PERIOD: Duration = Duration::from_millis(100);
/// A worker leaves this long after its learner's node stops being alive.
const LEARNER_GRACE: Duration = Duration::from_millis(1500);

/// The longest a waiting worker sleeps on the `control` service before it looks at the
/// plan, the weights and its learner's liveness again (an event wakes it sooner).
const IDLE_WAIT: Duration = LIVENESS_PERIOD;
/// A waiting worker publishes a heartbeat on `stats` this often.
const HEARTBEAT: Duration = Duration::from_secs(1);

/// What a worker did, for its last log line and for tests.
#[derive(Debug, Default, Clone, PartialEq, Eq)]
pub struct WorkerReport {
    /// Chunks published.
    pub chunks: u64,
    /// Bytes copied into chunks from other buffers (the u8 adjacency and flags).
    pub bytes_copied: u64,
    /// Why it stopped.
    pub reason: String,
}

/// Runs worker `id` of run `run` until the learner stops it or goes away.
pub fn run(run: &str, id: u32) -> anyhow::Result<WorkerReport> {
    // One thread per worker process (DESIGN.md, hot-path rules): a machine runs one
    // worker per core, and their sims must not compete for every core each.
    let _ = rayon::ThreadPoolBuilder::new().num_threads(1).build_global();
    Worker::join(run, id)?.serve()
}

/// A worker's iceoryx2 ports. Fields drop in order: the ports, then the services, then
/// the node they were made on.
struct Ports {
    plan_sub: Subscriber<ipc::Service, Plan, ()>,
    weights_sub: Subscriber<ipc::Service, [f32], wire::WeightsHeader>,
    restore_sub: Subscriber<ipc::Service, [u8], wire::EnvsHeader>,
    stats_pub: Publisher<ipc::Service, StatsRecord, ()>,
    rollouts_pub: Publisher<ipc::Service, [f32], RolloutHeader>,
    snapshot_pub: Publisher<ipc::Service, [u8], wire::EnvsHeader>,
    control: ControlPorts,
    services: RunServices,
    _node: Node<ipc::Service>,
}

/// One worker process: its ports, the run's config and policy, and what it has seen.
struct Worker {
    id: u32,
    run: String,
    run_hash: u64,
    ports: Ports,
    cfg: Config,
    /// The policy's layout and the newest weights taken (checked against `schema`).
    policy: shared::model::dense::DensePolicy,
    params: shared::model::dense::FlatParams,
    schema: u64,
    keep: EnvKeeper,
    started: Instant,
    /// The newest plan of this run, and the newest weights version.
    plan: Option<Plan>,
    version: Option<u64>,
    /// The collector of the current assignment (with its steps per chunk).
    collector: Option<(wire::Assignment, u32, Collector)>,
    /// (plan epoch, weights version) of the last chunk published.
    last_done: Option<(u64, u64)>,
    /// Async: its chunks the learner has not yet taken out of its queue.
    in_flight: wire::ChunksInFlight,
    report: WorkerReport,
    liveness: Liveness,
    seq: u64,
    stats: WorkerStats,
    last_stats: Instant,
}

/// What a worker knows of its learner's liveness (the node list).
struct Liveness {
    last_check: Instant,
    learner_seen: Instant,
    /// A bridge stands in for the learner (it reads `stats` too).
    learner_bridge: bool,
}

/// What the worker does next, once it has read what arrived.
enum Next {
    /// Sleep on `control` until something arrives (or `IDLE_WAIT`).
    Wait,
    /// Leave, for this reason.
    Leave(&'static str),
    /// Collect one chunk of assignment `a` with weights version `v` (under the newest
    /// plan).
    Collect { v: u64, a: wire::Assignment },
}

impl Worker {
    /// Joins run `run`: opens its services and ports, takes the config from the
    /// learner's history (waiting up to `JOIN_TIMEOUT`), builds the policy.
    fn join(run: &str, id: u32) -> anyhow::Result<Self> {
        let node = node(&wire::worker_node(run, id))?;
        let services = RunServices::open_or_create(&node, run)?;
        let config_sub = services.config.subscriber_builder().create().context("config subscriber")?;
        let (_, cfg) = shared::services::receive_config(&config_sub, run, JOIN_TIMEOUT)?;
        let (params, policy) = build_policy(&cfg)?;
        let schema = policy_schema(&params);
        let ports = Ports {
            plan_sub: services.plan.subscriber_builder().create().context("plan subscriber")?,
            weights_sub: services.weights.subscriber_builder().create().context("weights subscriber")?,
            restore_sub: services.restore.subscriber_builder().create().context("restore subscriber")?,
            stats_pub: services.stats.publisher_builder().create().context("stats publisher")?,
            rollouts_pub: rollouts_publisher(&services, &cfg)?,
            snapshot_pub: services
                .snapshots
                .publisher_builder()
                .initial_max_slice_len(SNAPSHOT_INITIAL_BYTES)
                .allocation_strategy(AllocationStrategy::PowerOfTwo)
                .max_loaned_samples(1)
                .create()
                .context("snapshots publisher")?,
            control: ControlPorts::new(&services)?,
            services,
            _node: node,
        };
        Ok(Worker {
            id,
            run: run.to_string(),
            run_hash: wire::run_hash(run),
            ports,
            cfg,
            policy,
            params,
            schema,
            keep: EnvKeeper::default(),
            started: Instant::now(),
            plan: None,
            version: None,
            collector: None,
            last_done: None,
            in_flight: wire::ChunksInFlight::default(),
            report: WorkerReport::default(),
            liveness: Liveness {
                last_check: Instant::now() - LIVENESS_PERIOD,
                learner_seen: Instant::now(),
                learner_bridge: false,
            },
            seq: 0,
            stats: WorkerStats::default(),
            last_stats: Instant::now() - HEARTBEAT,
        })
    }

    /// Follows the plan until the learner stops the worker or goes away.
    fn serve(mut self) -> anyhow::Result<WorkerReport> {
        loop {
            // Heartbeats only while it waits, after reading what arrived: what one says
            // it holds is what it waits with (the learner reads stalls from it).
            match self.next()? {
                Next::Leave(reason) => {
                    self.report.reason = reason.into();
                    return Ok(self.report);
                }
                Next::Wait => {
                    self.heartbeat();
                    self.ports.control.wait(IDLE_WAIT);
                }
                Next::Collect { v, a } => {
                    let p = self.plan.context("a plan to collect under")?;
                    if self.prepare_collector(p, v, a)? {
                        self.collect_and_publish(p, v, a)?;
                    } else {
                        self.heartbeat();
                        self.ports.control.wait(IDLE_WAIT);
                    }
                }
            }
        }
    }

    /// Reads what arrived and decides: leave, wait, or collect (answering a snapshot
    /// request of the plan first).
    fn next(&mut self) -> anyhow::Result<Next> {
        if shared::services::stop_requested() {
            return Ok(Next::Leave("interrupted"));
        }
        if !self.learner_alive() {
            return Ok(Next::Leave("the learner is gone"));
        }
        self.receive()?;
        let Some(p) = self.plan else { return Ok(Next::Wait) };
        if p.stop != 0 {
            return Ok(Next::Leave("stopped by the learner"));
        }
        let (Some(v), Some(a)) = (self.version, p.assignment(self.id)) else { return Ok(Next::Wait) };
        if p.mode() == TrainMode::Sync && p.snapshot != 0 && self.keep.answered != p.snapshot {
            self.answer_snapshot(p, a)?;
        }
        // Sync: one chunk per (plan, weights version). Async: whatever the weights (within
        // the lag limit the learner applies), while the learner's queue from it holds
        // fewer than it takes before it trains again; a chunk beyond would replace one
        // unused, or wait out the queue's full second and be given up.
        let waits = match p.mode() {
            TrainMode::Sync => self.last_done == Some((p.epoch, v)),
            TrainMode::Async => {
                self.in_flight.queued(p.epoch) >= wire::ChunksInFlight::limit(self.cfg.train.max_policy_lag)
            }
        };
        if waits {
            // Waiting for the learner to train: asleep until it publishes weights.
            return Ok(Next::Wait);
        }
        Ok(Next::Collect { v, a })
    }

    /// A heartbeat on `stats` every `HEARTBEAT` (not busy), saying which plan and weights
    /// it holds and which it last made a chunk for.
    fn heartbeat(&mut self) {
        if self.last_stats.elapsed() >= HEARTBEAT {
            self.stats.busy = 0.0;
            self.stats.plan_epoch = self.plan.map_or(-1.0, |p| p.epoch as f64);
            self.stats.weights_version = self.version.map_or(-1.0, |v| v as f64);
            (self.stats.done_epoch, self.stats.done_version) =
                self.last_done.map_or((-1.0, -1.0), |(e, v)| (e as f64, v as f64));
            self.stats.sent_unix_s = shared::stats::unix_now_s();
            let _ = self.ports.stats_pub.send_copy(self.stats.to_record(self.run_hash, self.id));
            self.last_stats = Instant::now();
        }
    }

    /// Whether the learner (or a bridge standing in for it) is in the node list, or left
    /// it less than `LEARNER_GRACE` ago; looked at every `LIVENESS_PERIOD`.
    fn learner_alive(&mut self) -> bool {
        let l = &mut self.liveness;
        if l.last_check.elapsed() >= LIVENESS_PERIOD {
            l.last_check = Instant::now();
            let peers = wire::scan(&self.run);
            l.learner_bridge = peers.learner_bridge;
            if peers.learner {
                l.learner_seen = Instant::now();
            } else if l.learner_seen.elapsed() > LEARNER_GRACE {
                return false;
            }
        }
        true
    }

    /// Takes the plans, weights (checked: run, schema, size, checksum) and resumed envs
    /// that arrived; refuses and logs the others.
    fn receive(&mut self) -> anyhow::Result<()> {
        let (id, run_hash) = (self.id, self.run_hash);
        while let Some(s) = self.ports.plan_sub.receive().context("plan")? {
            let p = *s.payload();
            if p.magic == MAGIC && p.run == run_hash {
                self.plan = Some(p);
                self.in_flight.forget();
            } else {
                tracing::warn!("skein worker {id}: refused a plan of another run or version");
            }
        }
        while let Some(s) = self.ports.weights_sub.receive().context("weights")? {
            let h = *s.user_header();
            let w = s.payload();
            let n = self.params.len();
            let ok = h.magic == MAGIC
                && h.run == run_hash
                && h.schema == self.schema
                && h.n_params as usize == n
                && w.len() == n
                && wire::checksum(w) == h.checksum;
            if ok {
                self.params.data.copy_from_slice(w);
                self.version = Some(h.version);
                if let Some(p) = &self.plan {
                    self.in_flight.taken(&h, p, id);
                }
            } else {
                tracing::warn!("skein worker {id}: refused weights (header {h:?}, {} values)", w.len());
            }
        }
        while let Some(s) = self.ports.restore_sub.receive().context("restore")? {
            match crate::env_transfer::decode(s.user_header(), s.payload(), run_hash) {
                Ok(snap) => self.keep.restore = Some((s.user_header().version, snap)),
                Err(e) => tracing::warn!("skein worker {id}: refused the resumed envs: {e}"),
            }
        }
        Ok(())
    }

    /// Answers plan `p`'s snapshot request with its envs of assignment `a` as they stand
    /// before the chunk of that version, or that it cannot.
    fn answer_snapshot(&mut self, p: Plan, a: wire::Assignment) -> anyhow::Result<()> {
        let id = self.id;
        self.keep.answered = p.snapshot;
        let current =
            self.collector.as_ref().filter(|(ca, steps, _)| *ca == a && *steps == p.n_steps).map(|(_, _, c)| c);
        let next = self.last_done.map(|(_, lv)| lv + 1);
        let snap = match (self.keep.envs_before(p.snapshot, a, current, next), current) {
            (Some(snap), _) => Some(snap),
            // No envs of this assignment yet: the next chunk starts from the envs it
            // is about to build.
            (None, None) => Some(self.keep.build(&self.cfg, a, p.n_steps, p.snapshot, id)?.snapshot()),
            (None, Some(_)) => None,
        };
        let sent = match &snap {
            Some(snap) => send_snapshot(&self.ports.snapshot_pub, self.run_hash, id, p.snapshot, a, Some(snap)),
            None => {
                tracing::warn!("skein worker {id}: its envs before version {} are not at hand", p.snapshot);
                send_snapshot(&self.ports.snapshot_pub, self.run_hash, id, p.snapshot, a, None)
            }
        };
        if let Err(e) = sent {
            tracing::warn!("skein worker {id}: could not answer the snapshot request {}: {e:#}", p.snapshot);
        }
        Ok(())
    }

    /// Makes sure a collector of assignment `a` (and the plan's steps) is at hand; a
    /// resumed run's first one waits for its envs (up to `RESTORE_WAIT`). Returns false
    /// while it waits.
    fn prepare_collector(&mut self, p: Plan, v: u64, a: wire::Assignment) -> anyhow::Result<bool> {
        if self.collector.as_ref().is_none_or(|(ca, steps, _)| *ca != a || *steps != p.n_steps) {
            let resumed = p.restore != 0 && p.restore == v;
            let pending = self.keep.restore.is_none();
            if self.collector.is_none() && resumed && pending && self.started.elapsed() < RESTORE_WAIT {
                return Ok(false);
            }
            if resumed && pending {
                tracing::warn!("skein worker {}: the resumed envs did not arrive; starting afresh", self.id);
            }
            self.collector = Some((a, p.n_steps, self.keep.build(&self.cfg, a, p.n_steps, v, self.id)?));
        }
        Ok(true)
    }

    /// Loans a chunk's sample, lets the collector write into it (streaming env 0 to a
    /// monitor that watches), fills its header and publishes it, then its throughput.
    fn collect_and_publish(&mut self, p: Plan, v: u64, a: wire::Assignment) -> anyhow::Result<()> {
        let (id, run_hash) = (self.id, self.run_hash);
        let (_, _, col) = self.collector.as_mut().context("a collector of the assignment")?;
        if p.mode() == TrainMode::Sync {
            self.keep.before = Some((v, a, col.snapshot()));
        }
        let layout = col.chunk_layout();
        let mut sample = self.ports.rollouts_pub.loan_slice(layout.len()).context("loan")?;
        let copied_before = col.bytes_copied();
        let t_collect = Instant::now();
        // A monitor besides the learner (or a worker host's bridge, which stands in for
        // it) and the learner host's bridge reads `stats`: stream env 0 of this worker's
        // range to it, step by step (nothing is sent while no monitor is attached).
        let readers = 1 + usize::from(self.liveness.learner_bridge);
        let watched = self.ports.services.stats.dynamic_config().number_of_subscribers() > readers;
        let (arena, comm_radius) = (self.cfg.env.arena_size, self.cfg.env.comm.comm_radius);
        let stats_pub = &self.ports.stats_pub;
        let policy = PolicyRef { net: &self.policy, params: &self.params.data };
        let episodes = col.collect_with(policy, sample.payload_mut(), |_, envs| {
            if watched && let Some(r) = live_env_of(envs, arena, comm_radius, v).to_record(run_hash, id) {
                let _ = stats_pub.send_copy(r);
            }
        })?;
        let copied = col.bytes_copied() - copied_before;
        *sample.user_header_mut() = RolloutHeader {
            magic: MAGIC,
            schema: wire::rollout_schema(&layout),
            run: run_hash,
            worker: id,
            n_steps: layout.n_steps as u32,
            seq: self.seq,
            policy_version: v,
            plan_epoch: p.epoch,
            env_start: a.env_start,
            n_envs: layout.n_envs as u32,
            n_agents: layout.n_agents as u32,
            obs_dim: layout.obs_dim as u32,
            act_dim: layout.act_dim as u32,
            bytes_copied: copied.min(u32::MAX as u64) as u32,
            precision: wire::precision_code(self.policy.precision()),
            reserved: 0,
            payload_len: layout.len() as u64,
            episodes: episodes.to_array(),
        };
        let collect_s = t_collect.elapsed().as_secs_f64();
        match sample.send() {
            // (Queued with no one: nothing to wait for.)
            Ok(0) => {}
            Ok(_) => self.in_flight.sent(p.epoch, self.seq),
            Err(e) => tracing::warn!("skein worker {id}: chunk {} not delivered ({e})", self.seq),
        }
        self.ports.control.notify(Control::Rollout);
        self.seq += 1;
        self.report.chunks += 1;
        self.report.bytes_copied += copied;
        let frames = (layout.n_envs * layout.n_steps) as f64;
        self.stats = WorkerStats {
            env_start: a.env_start as f64,
            n_envs: a.n_envs as f64,
            chunks: self.report.chunks as f64,
            frames: self.stats.frames + frames,
            collect_s,
            frames_per_s: frames / collect_s.max(1e-9),
            policy_version: v as f64,
            episodes: episodes.episodes as f64,
            busy: 1.0,
            sent_unix_s: shared::stats::unix_now_s(),
            plan_epoch: p.epoch as f64,
            weights_version: self.version.map_or(-1.0, |v| v as f64),
            done_epoch: p.epoch as f64,
            done_version: v as f64,
        };
        let _ = self.ports.stats_pub.send_copy(self.stats.to_record(run_hash, id));
        self.last_stats = Instant::now();
        self.last_done = Some((p.epoch, v));
        Ok(())
    }
}

/// The rollouts publisher, sized for the largest chunk a worker of this run can be
/// given (all envs); an error names the shared memory it needed and what is free.
fn rollouts_publisher(
    services: &RunServices,
    cfg: &Config,
) -> anyhow::Result<Publisher<ipc::Service, [f32], RolloutHeader>> {
    let max_chunk = ChunkLayout::for_config(cfg, cfg.train.n_envs, steps_per_chunk(cfg)).len();
    services
        .rollouts
        .publisher_builder()
        .initial_max_slice_len(max_chunk)
        .max_loaned_samples(shared::shm::ROLLOUT_LOANS)
        .backpressure_strategy(BackpressureStrategy::RetryUntilDelivered)
        .set_backpressure_handler(rollout_backpressure)
        .create()
        .map_err(|e| {
            let free = shared::shm::available(std::path::Path::new(shared::shm::SHM_DIR))
                .map_or_else(|e| format!("unknown ({e})"), shared::shm::human_bytes);
            anyhow::anyhow!(
                "cannot create the rollout publisher ({e}): its shared memory holds {} chunks of {} floats \
                 (train.n_envs = {} envs x {} steps) and {} has {free} free",
                shared::services::ROLLOUTS.samples(shared::shm::ROLLOUT_LOANS).unwrap_or(0),
                max_chunk,
                cfg.train.n_envs,
                steps_per_chunk(cfg),
                shared::shm::SHM_DIR
            )
        })
}

/// The first size of a worker's snapshot sample; it grows (powers of two) to fit.
pub const SNAPSHOT_INITIAL_BYTES: usize = 1 << 20;
/// How long a worker of a resumed run waits for its envs from the checkpoint.
const RESTORE_WAIT: Duration = Duration::from_secs(10);

/// What a worker keeps to answer the learner's snapshot requests and to take a resumed
/// run's envs.
#[derive(Default)]
struct EnvKeeper {
    /// Its envs as they stood before its newest chunk: (weights version, assignment, envs).
    before: Option<(u64, wire::Assignment, crate::collector::CollectorSnapshot)>,
    /// The newest request answered.
    answered: u64,
    /// A resumed run's envs (all of them) and the version they stand before.
    restore: Option<(u64, crate::collector::CollectorSnapshot)>,
}

impl EnvKeeper {
    /// The envs of assignment `a` before the chunk of weights `version`: those kept
    /// before the newest chunk if that was the one, else the live envs when the next
    /// chunk (`next`) would be the one.
    fn envs_before(
        &self,
        version: u64,
        a: wire::Assignment,
        live: Option<&Collector>,
        next: Option<u64>,
    ) -> Option<crate::collector::CollectorSnapshot> {
        match (&self.before, live) {
            (Some((bv, ba, snap)), _) if *bv == version && *ba == a => Some(snap.clone()),
            (_, Some(col)) if next == Some(version) => Some(col.snapshot()),
            _ => None,
        }
    }

    /// New envs of assignment `a` for chunks of `n_steps` steps, collected from weights
    /// `version`: a resumed run's from its checkpoint for the chunks of the version it
    /// resumed at (also after a re-split then: the old split's chunks are dropped),
    /// fresh from their seeds otherwise, or where the checkpoint's do not fit (said).
    fn build(
        &mut self,
        cfg: &Config,
        a: wire::Assignment,
        n_steps: u32,
        version: u64,
        id: u32,
    ) -> anyhow::Result<Collector> {
        let range = a.env_start as u64..(a.env_start + a.n_envs) as u64;
        let mut col = Collector::new(cfg, range, n_steps as usize)?;
        if self.restore.as_ref().is_some_and(|(rv, _)| *rv < version) {
            self.restore = None;
        }
        if let Some((_, snap)) = self.restore.as_ref().filter(|(rv, _)| *rv == version) {
            let restored = match snap.slice(a.env_start as usize, a.n_envs as usize) {
                Some(part) => col.restore(part).map_err(|e| e.to_string()),
                None => Err(format!(
                    "they hold {} envs, not envs {}..{}",
                    snap.envs.len(),
                    a.env_start,
                    a.env_start + a.n_envs
                )),
            };
            if let Err(e) = restored {
                tracing::warn!("skein worker {id}: the resumed envs do not fit ({e}); starting afresh");
                col = Collector::new(cfg, a.env_start as u64..(a.env_start + a.n_envs) as u64, n_steps as usize)?;
            }
        }
        Ok(col)
    }
}

/// Publishes envs `a` of this worker as they stand before the chunk of `version`, or
/// (`None`) that it cannot, so that the learner stops waiting at once.
fn send_snapshot(
    publisher: &Publisher<ipc::Service, [u8], wire::EnvsHeader>,
    run_hash: u64,
    id: u32,
    version: u64,
    a: wire::Assignment,
    snap: Option<&crate::collector::CollectorSnapshot>,
) -> anyhow::Result<()> {
    let bytes = snap.map(crate::env_transfer::encode).unwrap_or_default();
    let n_envs = if snap.is_some() { a.n_envs } else { 0 };
    let mut s = publisher
        .loan_slice_uninit(bytes.len())
        .with_context(|| format!("no shared memory for {} bytes of envs", bytes.len()))?;
    *s.user_header_mut() = crate::env_transfer::header(run_hash, id, version, a.env_start, n_envs, &bytes);
    s.write_from_slice(&bytes).send().context("cannot send the envs")?;
    Ok(())
}

/// Env 0 of `envs` as a monitor's live record.
pub fn live_env_of(envs: &sim::VecEnv, arena: f64, comm_radius: f64, policy_version: u64) -> LiveEnv {
    let env = envs.env(0);
    LiveEnv {
        env: envs.first_env_index(),
        t: env.t() as u64,
        arena,
        comm_radius,
        policy_version,
        agents: env
            .agents()
            .iter()
            .map(|a| LiveAgent {
                x: a.pos.x,
                y: a.pos.y,
                heading: a.heading,
                diff_drive: a.kind == sim::AgentKind::DiffDrive,
            })
            .collect(),
        targets: env.targets().iter().map(|g| LiveTarget { x: g.pos.x, y: g.pos.y, acquired: g.acquired }).collect(),
    }
}

/// The schema hash of the actor's weights.
pub fn policy_schema(p: &shared::model::dense::FlatParams) -> u64 {
    wire::weights_schema((0..p.names().len()).map(|k| (p.names()[k].as_str(), p.shape_of(k))))
}

/// Steps per env per chunk: frames_per_batch / n_envs.
pub fn steps_per_chunk(cfg: &Config) -> usize {
    cfg.train.frames_per_batch / cfg.train.n_envs
}
