//! `skein worker`: an environment-worker process. It joins a run's services, takes the
//! config, the work plan and the weights the learner publishes, and publishes rollout
//! chunks: it loans each chunk's shared-memory sample first, and the sim and the policy
//! write straight into it (no copy on this side).

use crate::Collector;
use anyhow::Context;
use iceoryx2::prelude::*;
use shared::config::Config;
use shared::model::dense::{PolicyRef, build_policy};
use shared::rollout::ChunkLayout;
use shared::services::{Control, ControlPorts, RunServices, node, rollout_backpressure};
use shared::stats::{LiveAgent, LiveEnv, LiveTarget, WorkerStats};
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
    let node = node(&wire::worker_node(run, id))?;
    let services = RunServices::open_or_create(&node, run)?;
    let config_sub = services.config.subscriber_builder().create().context("config subscriber")?;
    let plan_sub = services.plan.subscriber_builder().create().context("plan subscriber")?;
    let weights_sub = services.weights.subscriber_builder().create().context("weights subscriber")?;
    let stats_pub = services.stats.publisher_builder().create().context("stats publisher")?;
    let control = ControlPorts::new(&services)?;
    let run_hash = wire::run_hash(run);

    // The config, from the learner's history.
    let (_, cfg) = shared::services::receive_config(&config_sub, run, JOIN_TIMEOUT)?;
    let (mut params, policy) = build_policy(&cfg)?;
    let schema = policy_schema(&params);
    let max_chunk = ChunkLayout::for_config(&cfg, cfg.train.n_envs, steps_per_chunk(&cfg)).len();
    let publisher = services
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
                "cannot create the rollout publisher ({e:?}): its shared memory holds {} chunks of {} floats \
                 (train.n_envs = {} envs x {} steps) and {} has {free} free",
                shared::services::ROLLOUTS.samples(shared::shm::ROLLOUT_LOANS).unwrap_or(0),
                max_chunk,
                cfg.train.n_envs,
                steps_per_chunk(&cfg),
                shared::shm::SHM_DIR
            )
        })?;

    let snapshot_pub = services
        .snapshots
        .publisher_builder()
        .initial_max_slice_len(SNAPSHOT_INITIAL_BYTES)
        .allocation_strategy(AllocationStrategy::PowerOfTwo)
        .max_loaned_samples(1)
        .create()
        .context("snapshots publisher")?;
    let restore_sub = services.restore.subscriber_builder().create().context("restore subscriber")?;
    let mut keep = EnvKeeper::default();
    let started = Instant::now();

    let mut plan: Option<Plan> = None;
    let mut version: Option<u64> = None;
    let mut collector: Option<(wire::Assignment, u32, Collector)> = None;
    let mut last_done: Option<(u64, u64)> = None;
    let mut report = WorkerReport::default();
    let mut last_check = Instant::now() - LIVENESS_PERIOD;
    let mut learner_seen = Instant::now();
    let mut learner_bridge = false;
    let mut seq = 0u64;
    let mut stats = WorkerStats::default();
    let mut last_stats = Instant::now() - HEARTBEAT;
    loop {
        if last_stats.elapsed() >= HEARTBEAT {
            stats.busy = 0.0;
            stats.sent_unix_s = shared::stats::unix_now_s();
            let _ = stats_pub.send_copy(stats.to_record(run_hash, id));
            last_stats = Instant::now();
        }
        if shared::services::stop_requested() {
            report.reason = "interrupted".into();
            return Ok(report);
        }
        if last_check.elapsed() >= LIVENESS_PERIOD {
            last_check = Instant::now();
            let peers = wire::scan(run);
            learner_bridge = peers.learner_bridge;
            if peers.learner {
                learner_seen = Instant::now();
            } else if learner_seen.elapsed() > LEARNER_GRACE {
                report.reason = "the learner is gone".into();
                return Ok(report);
            }
        }
        while let Some(s) = plan_sub.receive().context("plan")? {
            let p = *s.payload();
            if p.magic == MAGIC && p.run == run_hash {
                plan = Some(p);
            } else {
                say(format!("skein worker {id}: refused a plan of another run or version"));
            }
        }
        while let Some(s) = weights_sub.receive().context("weights")? {
            let h = *s.user_header();
            let w = s.payload();
            let ok = h.magic == MAGIC
                && h.run == run_hash
                && h.schema == schema
                && h.n_params as usize == params.len()
                && w.len() == params.len()
                && wire::checksum(w) == h.checksum;
            if ok {
                params.data.copy_from_slice(w);
                version = Some(h.version);
            } else {
                say(format!("skein worker {id}: refused weights (header {h:?}, {} values)", w.len()));
            }
        }
        while let Some(s) = restore_sub.receive().context("restore")? {
            match crate::env_transfer::decode(s.user_header(), s.payload(), run_hash) {
                Ok(snap) => keep.restore = Some((s.user_header().version, snap)),
                Err(e) => say(format!("skein worker {id}: refused the resumed envs: {e}")),
            }
        }
        let Some(p) = plan else {
            control.wait(IDLE_WAIT);
            continue;
        };
        if p.stop != 0 {
            report.reason = "stopped by the learner".into();
            return Ok(report);
        }
        let (Some(v), Some(a)) = (version, p.assignment(id)) else {
            control.wait(IDLE_WAIT);
            continue;
        };
        if p.mode == 0 && p.snapshot != 0 && keep.answered != p.snapshot {
            keep.answered = p.snapshot;
            let current =
                collector.as_ref().filter(|(ca, steps, _)| *ca == a && *steps == p.n_steps).map(|(_, _, c)| c);
            let next = last_done.map(|(_, lv)| lv + 1);
            let snap = match (keep.envs_before(p.snapshot, a, current, next), current) {
                (Some(snap), _) => Some(snap),
                // No envs of this assignment yet: the next chunk starts from the envs it
                // is about to build.
                (None, None) => Some(keep.build(&cfg, a, p.n_steps, p.snapshot, id)?.snapshot()),
                (None, Some(_)) => None,
            };
            let sent = match &snap {
                Some(snap) => send_snapshot(&snapshot_pub, run_hash, id, p.snapshot, a, Some(snap)),
                None => {
                    say(format!("skein worker {id}: its envs before version {} are not at hand", p.snapshot));
                    send_snapshot(&snapshot_pub, run_hash, id, p.snapshot, a, None)
                }
            };
            if let Err(e) = sent {
                say(format!("skein worker {id}: could not answer the snapshot request {}: {e:#}", p.snapshot));
            }
        }
        // Sync: one chunk per (plan, weights version). Async: never wait.
        if p.mode == 0 && last_done == Some((p.epoch, v)) {
            // Waiting for the learner to train: asleep until it publishes weights.
            control.wait(IDLE_WAIT);
            continue;
        }
        if collector.as_ref().is_none_or(|(ca, steps, _)| *ca != a || *steps != p.n_steps) {
            // A resumed run's first envs come from its checkpoint: wait for them.
            let resumed = p.restore != 0 && p.restore == v;
            if collector.is_none() && resumed && keep.restore.is_none() && started.elapsed() < RESTORE_WAIT {
                control.wait(IDLE_WAIT);
                continue;
            }
            if resumed && keep.restore.is_none() {
                say(format!("skein worker {id}: the resumed envs did not arrive; starting afresh"));
            }
            collector = Some((a, p.n_steps, keep.build(&cfg, a, p.n_steps, v, id)?));
        }
        let (_, _, col) = collector.as_mut().expect("just built");
        if p.mode == 0 {
            keep.before = Some((v, a, col.snapshot()));
        }
        let layout = col.chunk_layout();
        let mut sample = publisher.loan_slice(layout.len()).context("loan")?;
        let copied_before = col.bytes_copied();
        let t_collect = Instant::now();
        // A monitor besides the learner (or a worker host's bridge, which stands in for
        // it) and the learner host's bridge reads `stats`: stream env 0 of this worker's
        // range to it, step by step (nothing is sent while no monitor is attached).
        let readers = 1 + usize::from(learner_bridge);
        let watched = services.stats.dynamic_config().number_of_subscribers() > readers;
        let (arena, comm_radius) = (cfg.env.arena_size, cfg.env.comm.comm_radius);
        let episodes =
            col.collect_with(PolicyRef { net: &policy, params: &params.data }, sample.payload_mut(), |_, envs| {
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
            seq,
            policy_version: v,
            plan_epoch: p.epoch,
            env_start: a.env_start,
            n_envs: layout.n_envs as u32,
            n_agents: layout.n_agents as u32,
            obs_dim: layout.obs_dim as u32,
            act_dim: layout.act_dim as u32,
            bytes_copied: copied.min(u32::MAX as u64) as u32,
            payload_len: layout.len() as u64,
            episodes: episodes.to_array(),
        };
        let collect_s = t_collect.elapsed().as_secs_f64();
        if let Err(e) = sample.send() {
            say(format!("skein worker {id}: chunk {seq} not delivered ({e:?})"));
        }
        control.notify(Control::Rollout);
        seq += 1;
        report.chunks += 1;
        report.bytes_copied += copied;
        let frames = (layout.n_envs * layout.n_steps) as f64;
        stats = WorkerStats {
            env_start: a.env_start as f64,
            n_envs: a.n_envs as f64,
            chunks: report.chunks as f64,
            frames: stats.frames + frames,
            collect_s,
            frames_per_s: frames / collect_s.max(1e-9),
            policy_version: v as f64,
            episodes: episodes.episodes as f64,
            busy: 1.0,
            sent_unix_s: shared::stats::unix_now_s(),
        };
        let _ = stats_pub.send_copy(stats.to_record(run_hash, id));
        last_stats = Instant::now();
        last_done = Some((p.epoch, v));
    }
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
                say(format!("skein worker {id}: the resumed envs do not fit ({e}); starting afresh"));
                col = Collector::new(cfg, a.env_start as u64..(a.env_start + a.n_envs) as u64, n_steps as usize)?;
            }
        }
        Ok(col)
    }
}

/// Publishes envs `a` of this worker as they stand before the chunk of `version`, or
/// (`None`) that it cannot, so that the learner stops waiting at once.
fn send_snapshot(
    publisher: &iceoryx2::port::publisher::Publisher<ipc::Service, [u8], wire::EnvsHeader>,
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
        .map_err(|e| anyhow::anyhow!("no shared memory for {} bytes of envs: {e:?}", bytes.len()))?;
    *s.user_header_mut() = crate::env_transfer::header(run_hash, id, version, a.env_start, n_envs, &bytes);
    s.write_from_slice(&bytes).send().map_err(|e| anyhow::anyhow!("{e:?}"))?;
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

/// One line on stderr. A worker's stderr is a pipe to the learner that started it (which
/// copies it to the run's train.log); when the learner is gone the write fails, and a
/// worker on its way out must not panic over that.
fn say(line: String) {
    use std::io::Write;
    let _ = writeln!(std::io::stderr(), "{line}");
}
