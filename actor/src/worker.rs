//! `skein worker`: an environment-worker process. It joins a run's services, takes the
//! config, the work plan and the weights the learner publishes, and publishes rollout
//! chunks: it loans each chunk's shared-memory sample first, and the sim and the policy
//! write straight into it (no copy on this side).

use crate::Collector;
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
    let config_sub =
        services.config.subscriber_builder().create().map_err(|e| anyhow::anyhow!("config subscriber: {e:?}"))?;
    let plan_sub =
        services.plan.subscriber_builder().create().map_err(|e| anyhow::anyhow!("plan subscriber: {e:?}"))?;
    let weights_sub =
        services.weights.subscriber_builder().create().map_err(|e| anyhow::anyhow!("weights subscriber: {e:?}"))?;
    let stats_pub =
        services.stats.publisher_builder().create().map_err(|e| anyhow::anyhow!("stats publisher: {e:?}"))?;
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
        .max_loaned_samples(1)
        .backpressure_strategy(BackpressureStrategy::RetryUntilDelivered)
        .set_backpressure_handler(rollout_backpressure)
        .create()
        .map_err(|e| anyhow::anyhow!("rollout publisher: {e:?}"))?;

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
        while let Some(s) = plan_sub.receive().map_err(|e| anyhow::anyhow!("plan: {e:?}"))? {
            let p = *s.payload();
            if p.magic == MAGIC && p.run == run_hash {
                plan = Some(p);
            } else {
                say(format!("skein worker {id}: refused a plan of another run or version"));
            }
        }
        while let Some(s) = weights_sub.receive().map_err(|e| anyhow::anyhow!("weights: {e:?}"))? {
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
        // Sync: one chunk per (plan, weights version). Async: never wait.
        if p.mode == 0 && last_done == Some((p.epoch, v)) {
            // Waiting for the learner to train: asleep until it publishes weights.
            control.wait(IDLE_WAIT);
            continue;
        }
        if collector.as_ref().is_none_or(|(ca, steps, _)| *ca != a || *steps != p.n_steps) {
            let range = a.env_start as u64..(a.env_start + a.n_envs) as u64;
            collector = Some((a, p.n_steps, Collector::new(&cfg, range, p.n_steps as usize)?));
        }
        let (_, _, col) = collector.as_mut().expect("just built");
        let layout = col.chunk_layout();
        let mut sample = publisher.loan_slice(layout.len()).map_err(|e| anyhow::anyhow!("loan: {e:?}"))?;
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
