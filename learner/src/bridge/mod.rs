//! `skein bridge`: relays one run's services between this host's iceoryx2 and a Zenoh
//! session, so that workers on other hosts join a training (DESIGN.md: "remote host:
//! workers <-> bridge <-- zenoh over TCP --> bridge <-> learner host").
//!
//! On the learner's host (`--listen`), the bridge
//! - publishes the chunks of remote workers on `rollouts`, header intact, one iceoryx2
//!   publisher per remote worker (the learner checks them exactly as local chunks);
//! - stands in for each remote worker with a node of the worker's name
//!   (`skein-<run>-worker-<id>`) while the worker host's liveliness token for it lives,
//!   so the learner's node list, its plan and `skein monitor` count remote workers like
//!   local ones; a cut link drops the tokens (after the Zenoh lease), the nodes go, and
//!   the learner re-splits the envs among the others;
//! - sends the learner's weights, plan, config and stats down, and answers queries for
//!   the newest of each.
//!
//! On a worker host (`--connect`), the bridge publishes what comes down on the local
//! services (weights and plans only forward in version order), stands in for the learner
//! with a node of its name while the link is up (and for `--patience` after it drops, so
//! the workers wait for the link instead of leaving), declares a liveliness token per
//! live local worker, and sends their chunks and stats up.
//!
//! Every frame from Zenoh is checked ([`shared::bridge::read_frame`]) before its payload
//! is read; refusals are counted by cause and logged. A chunk is published only once its
//! whole payload has been read, so a cut link never delivers half a chunk.

mod learner_end;
pub mod netns;
pub mod tls;
mod worker_end;

use learner_end::LearnerSide;
pub use tls::{LinkArgs, LinkSecurity};
use worker_end::WorkerSide;
pub use worker_end::remote_workers;

use crate::supervisor::{Attach, Supervisor};
use anyhow::{Context, bail};
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::port::update_connections::UpdateConnections;
use iceoryx2::prelude::*;
use serde::Serialize;
use shared::bridge::{self as frames, FrameKind, Refused};
use shared::config::Config;
use shared::rollout::ChunkLayout;
use shared::services::{Control, ControlPorts, RunServices, node, rollout_backpressure};
use shared::stats::{StatsKind, StatsRecord};
use shared::wire::{self, MAGIC, Plan, RolloutHeader, Sender, WeightsHeader};
use std::collections::{BTreeMap, VecDeque};
use std::io::Read;
use std::sync::mpsc::{Receiver, RecvTimeoutError};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use zenoh::Wait;
use zenoh::qos::CongestionControl;

/// Zenoh link lease (ms): a cut link is noticed, and the remote workers leave the plan,
/// this long after the last message (keep-alives go 4 times per lease).
pub const LINK_LEASE_MS: u64 = 2000;
/// How often the bridge reads the node list and refreshes its iceoryx2 connections.
const TICK: Duration = Duration::from_millis(100);
/// A worker host asks for the newest config, plan and weights this often until it has them.
const SYNC_PERIOD: Duration = Duration::from_millis(500);
/// After the link comes back, a worker host keeps asking (every [`SYNC_PERIOD`]) this
/// long: the plan that takes its workers back in, and the weights it needs, may have
/// been sent before the link carried frames again, and the learner sends them once.
const RESYNC_AFTER_RECONNECT: Duration = Duration::from_secs(5);
/// The bridge lingers this long after a stop plan, so that it reaches every side.
const STOP_LINGER: Duration = Duration::from_millis(1500);
/// After Ctrl-C, the learner's side relays at most this long for the learner's stop.
const INTERRUPT_LINGER: Duration = Duration::from_secs(60);
/// The learner's side leaves this long after its learner's node is gone.
const LEARNER_GRACE: Duration = Duration::from_secs(3);
/// The cause under which refused TLS handshakes are counted (`refused_by`).
pub const TLS_REFUSED: &str = "tls-handshake";
/// Relayed stats records remembered, so a record never travels back where it came from.
const ECHO_MEMORY: usize = 4096;

/// `skein bridge` options.
#[derive(Debug, Clone, clap::Args)]
pub struct BridgeArgs {
    /// The run to relay (printed by `skein train`).
    #[arg(long)]
    pub run: String,
    /// On the learner's host: accept worker hosts on this endpoint (tls/ADDR:PORT; tcp/ on
    /// loopback or with --insecure).
    #[arg(long, value_name = "ENDPOINT", conflicts_with = "connect", required_unless_present = "connect")]
    pub listen: Option<String>,
    /// On a worker host: connect to the learner host's bridge (tls/HOST:PORT).
    #[arg(long, value_name = "ENDPOINT")]
    pub connect: Option<String>,
    /// Seconds to wait for the run (listen) or the learner host (connect) at the start.
    #[arg(long, default_value_t = 30.0)]
    pub timeout: f64,
    /// Worker host: seconds the workers wait for a cut link to return before they leave.
    #[arg(long, default_value_t = 60.0)]
    pub patience: f64,
    /// Print the final counters as JSON on stdout.
    #[arg(long)]
    pub json: bool,
    /// How the link is secured.
    #[command(flatten)]
    pub link: LinkArgs,
}

/// What a bridge relayed and refused.
#[derive(Debug, Default, Clone, Serialize, PartialEq, Eq)]
pub struct BridgeCounters {
    /// Frames sent to Zenoh, and their bytes.
    pub frames_sent: u64,
    pub bytes_sent: u64,
    /// Frames from Zenoh published on this host, and their bytes.
    pub frames_received: u64,
    pub bytes_received: u64,
    /// Rollout chunks relayed (either way).
    pub chunks: u64,
    /// Chunks of local workers dropped because the link was down.
    pub chunks_dropped: u64,
    /// Frames from Zenoh refused, in all and by cause.
    pub refused: u64,
    pub refused_by: BTreeMap<String, u64>,
    /// Remote workers that joined and left (learner side), or link losses (worker side).
    pub joins: u64,
    pub leaves: u64,
}

/// Which host a bridge serves.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Side {
    /// The learner's host: listens on the endpoint.
    Learner { listen: String },
    /// A worker host: connects to the learner host's endpoint.
    Workers { connect: String },
}

enum Event {
    /// A frame on the key `skein/<run>/<dir>/<kind>` (kind: the last chunk).
    Frame { kind: String, bytes: zenoh::bytes::ZBytes },
    /// A liveliness token came (true) or went: its key's last chunk.
    Alive { what: String, put: bool },
    /// Something happened on this host's `control` service.
    Local,
}

/// The newest config, plan and weights frames (learner side), for queries.
#[derive(Default)]
struct Latest {
    frames: BTreeMap<&'static str, Arc<Vec<u8>>>,
}

/// Checks an endpoint: `tls/HOST:PORT` (mutual TLS) or `tcp/HOST:PORT` (plain).
pub fn check_endpoint(e: &str) -> anyhow::Result<()> {
    let rest = e.strip_prefix("tls/").or_else(|| e.strip_prefix("tcp/"));
    let Some((host, port)) = rest.and_then(|rest| rest.rsplit_once(':')) else {
        crate::usage_bail!("endpoint {e:?}: expected tls/HOST:PORT (or tcp/HOST:PORT)");
    };
    if host.is_empty() || port.parse::<u16>().is_err() {
        crate::usage_bail!("endpoint {e:?}: expected tls/HOST:PORT with a port from 0 to 65535");
    }
    Ok(())
}

/// The Zenoh settings of a bridge of `side`: peer mode, no multicast scouting, a short
/// lease, big receive buffers, the link secured by `security`; a worker host connects in
/// the background and reconnects.
pub fn zenoh_config(side: &Side, security: &LinkSecurity) -> anyhow::Result<zenoh::Config> {
    let mut c = zenoh::Config::default();
    tls::apply(&mut c, security)?;
    let set = |c: &mut zenoh::Config, k: &str, v: String| {
        c.insert_json5(k, &v).map_err(|e| anyhow::anyhow!("zenoh config {k} = {v}: {e}"))
    };
    set(&mut c, "mode", "\"peer\"".into())?;
    set(&mut c, "scouting/multicast/enabled", "false".into())?;
    set(&mut c, "transport/link/tx/lease", LINK_LEASE_MS.to_string())?;
    set(&mut c, "transport/link/tx/keep_alive", "4".into())?;
    // Chunks are megabytes: a bigger receive buffer and a large defragmentation limit.
    set(&mut c, "transport/link/rx/buffer_size", (1 << 20).to_string())?;
    match side {
        Side::Learner { listen } => {
            set(&mut c, "listen/endpoints", format!("[\"{listen}\"]"))?;
        }
        Side::Workers { connect } => {
            set(&mut c, "connect/endpoints", format!("[\"{connect}\"]"))?;
            // A peer listens on tcp/[::]:0 by default: a worker host listens nowhere.
            set(&mut c, "listen/endpoints", "[]".into())?;
            // Connect in the background and reconnect after a cut, every second at most.
            set(&mut c, "connect/timeout_ms", "-1".into())?;
            set(&mut c, "connect/exit_on_failure", "false".into())?;
            set(
                &mut c,
                "connect/retry",
                r#"{"period_init_ms":250,"period_max_ms":1000,"period_increase_factor":2}"#.into(),
            )?;
        }
    }
    Ok(c)
}

/// A running bridge: its iceoryx2 ports, its Zenoh session and its state.
pub struct Bridge {
    run: String,
    run_hash: u64,
    _node: Node<ipc::Service>,
    services: RunServices,
    control: ControlPorts,
    session: zenoh::Session,
    rx: Receiver<Event>,
    _keep: Vec<Box<dyn std::any::Any>>,
    wake_stop: Arc<std::sync::atomic::AtomicBool>,
    wake_thread: Option<std::thread::JoinHandle<()>>,
    stats_sub: Subscriber<ipc::Service, StatsRecord, ()>,
    stats_pub: Publisher<ipc::Service, StatsRecord, ()>,
    echo: VecDeque<u64>,
    /// Which end of the link this bridge is.
    role: Role,
    last_tick: Instant,
    stopping: Option<Instant>,
    /// What was relayed.
    pub counters: BridgeCounters,
}

/// A bridge's end of the link, with what only that end holds.
enum Role {
    /// On the learner's host (`--listen`).
    Learner(LearnerSide),
    /// On a worker host (`--connect`).
    Workers(WorkerSide),
}

impl Role {
    /// The Zenoh key direction this end sends on.
    fn sends(&self) -> &'static str {
        match self {
            Role::Learner(_) => "down",
            Role::Workers(_) => "up",
        }
    }
}

type RolloutPublisher = Publisher<ipc::Service, [f32], RolloutHeader>;
type WeightsPublisher = Publisher<ipc::Service, [f32], WeightsHeader>;

impl Bridge {
    /// Joins the run's services on this host and opens the Zenoh session.
    pub fn start(
        run: &str,
        side: Side,
        security: &LinkSecurity,
        timeout: Duration,
        patience: Duration,
    ) -> anyhow::Result<Self> {
        frames::check_run_id(run)?;
        let endpoint = match &side {
            Side::Learner { listen } => listen.clone(),
            Side::Workers { connect } => connect.clone(),
        };
        check_endpoint(&endpoint)?;
        let learner_side = matches!(side, Side::Learner { .. });
        let peers = wire::scan(run);
        if !learner_side && peers.learner {
            crate::usage_bail!(
                "the learner of run {run} runs on this host: start workers here with `skein worker --run {run}` (--remote and --connect are for other hosts)"
            );
        }
        let node_name = wire::bridge_node(run, learner_side);
        let own = node(&node_name)?;
        let services = RunServices::open_or_create(&own, run)?;
        let control = ControlPorts::new(&services)?;
        let stats_sub = services.stats.subscriber_builder().create().context("stats subscriber")?;
        let stats_pub = services.stats.publisher_builder().create().context("stats publisher")?;
        let run_hash = wire::run_hash(run);

        // The learner's side needs the run's config first (chunk sizes).
        let role = if learner_side {
            Role::Learner(LearnerSide::open(&services, run, timeout)?)
        } else {
            Role::Workers(WorkerSide::open(&services, run, patience)?)
        };
        let session = zenoh::open(zenoh_config(&side, security)?)
            .wait()
            .map_err(|e| anyhow::anyhow!("cannot open a Zenoh session on {endpoint}: {e}"))?;
        let (tx, rx) = std::sync::mpsc::channel();
        let keep = subscribe(&session, run, &role, &tx)?;
        let (wake_stop, wake_thread) = wake_on_control(run, &node_name, tx)?;
        let mut b = Bridge {
            run: run.to_string(),
            run_hash,
            _node: own,
            services,
            control,
            session,
            rx,
            _keep: keep,
            wake_stop,
            wake_thread: Some(wake_thread),
            stats_sub,
            stats_pub,
            echo: VecDeque::new(),
            role,
            last_tick: Instant::now() - TICK,
            stopping: None,
            counters: BridgeCounters::default(),
        };
        if !learner_side {
            b.wait_for_learner(&endpoint, timeout)?;
        }
        Ok(b)
    }

    /// Worker side: steps until the learner host's token and then the run's config
    /// arrived, or `timeout` passed.
    fn wait_for_learner(&mut self, endpoint: &str, timeout: Duration) -> anyhow::Result<()> {
        let run = self.run.clone();
        let t0 = Instant::now();
        while self.config_text().is_none() {
            if t0.elapsed() > timeout {
                let tls_hint = if endpoint.starts_with("tls/") {
                    "; over TLS the host in the endpoint must be a name in the learner host's certificate (`skein \
                     train --tls-name HOST` adds one) and --tls-dir must hold credentials issued from this run's CA \
                     (`skein credentials`)"
                } else {
                    ""
                };
                bail!(
                    "no learner of run {run} answered at {endpoint} within {:.0} s (is `skein bridge --run {run} --listen ...` running there?){tls_hint}",
                    timeout.as_secs_f64()
                );
            }
            if shared::services::stop_requested() {
                bail!("interrupted");
            }
            self.step(Duration::from_millis(50))?;
        }
        Ok(())
    }

    /// The worker-side bridge's config text, once it arrived.
    pub fn config_text(&self) -> Option<&str> {
        match &self.role {
            Role::Workers(w) => w.config.as_deref(),
            Role::Learner(_) => None,
        }
    }

    /// Whether the bridge is done: the learner stopped the run (and the stop had time to
    /// travel), the learner is gone, or a worker host waited past its patience.
    pub fn finished(&self) -> Option<String> {
        if self.stopping.is_some_and(|t| t.elapsed() > STOP_LINGER) {
            return Some("the learner stopped the run".into());
        }
        match &self.role {
            Role::Learner(l) if l.learner_seen.is_some_and(|t| t.elapsed() > LEARNER_GRACE) => {
                Some("the learner is gone".into())
            }
            Role::Workers(w) if w.learner_node.is_none() && w.lost_since.is_some() => {
                Some(format!("the learner host was unreachable for {:.0} s", w.patience.as_secs_f64()))
            }
            _ => None,
        }
    }

    /// Handles what arrives within `timeout` (returns earlier when something did).
    pub fn step(&mut self, timeout: Duration) -> anyhow::Result<()> {
        let wait = timeout.min(TICK.saturating_sub(self.last_tick.elapsed()));
        let first = match self.rx.recv_timeout(wait) {
            Ok(e) => Some(e),
            Err(RecvTimeoutError::Timeout) => None,
            Err(RecvTimeoutError::Disconnected) => bail!("the bridge's event sources ended"),
        };
        let mut events: Vec<Event> = first.into_iter().collect();
        events.extend(self.rx.try_iter().take(256));
        let mut local = false;
        for e in events {
            match e {
                Event::Frame { kind, bytes } => {
                    if let Err(r) = self.on_frame(&kind, &bytes) {
                        self.refuse(&kind, r);
                    }
                }
                Event::Alive { what, put } => self.on_alive(&what, put)?,
                Event::Local => local = true,
            }
        }
        if local || self.last_tick.elapsed() >= TICK {
            self.relay_local()?;
        }
        if self.last_tick.elapsed() >= TICK {
            self.last_tick = Instant::now();
            self.tick()?;
        }
        Ok(())
    }

    fn refuse(&mut self, key: &str, r: Refused) {
        self.counters.refused += 1;
        *self.counters.refused_by.entry(r.reason().to_string()).or_insert(0) += 1;
        // Log the first of each cause, then every 100th.
        let n = self.counters.refused_by[r.reason()];
        if n == 1 || n.is_multiple_of(100) {
            tracing::warn!("skein bridge: refused a frame on {key:?} ({n} so far of this cause): {r}");
        }
    }

    fn remember(&mut self, r: &StatsRecord) {
        self.echo.push_back(wire::fnv1a(bytemuck::bytes_of(r)));
        if self.echo.len() > ECHO_MEMORY {
            self.echo.pop_front();
        }
    }

    /// A frame from Zenoh: checked ([`frames::read_frame`]), then published on this
    /// host. Each end takes only its direction's kinds: chunks and stats up to the
    /// learner's host; weights, plans, the config and stats down to a worker host.
    fn on_frame(&mut self, key: &str, bytes: &zenoh::bytes::ZBytes) -> Result<(), Refused> {
        let kind = FrameKind::ALL
            .into_iter()
            .find(|k| k.name() == key)
            .ok_or(Refused::Kind { got: 0, expected: "a known key (rollouts, weights, plan, config, stats)" })?;
        let allowed = match (&self.role, kind) {
            (_, FrameKind::Stats) => true,
            (Role::Learner(_), k) => k == FrameKind::Rollout,
            (Role::Workers(_), k) => matches!(k, FrameKind::Weights | FrameKind::Plan | FrameKind::Config),
        };
        if !allowed {
            return Err(Refused::Kind { got: kind as u32, expected: "this direction" });
        }
        let total = bytes.len();
        let mut r = bytes.reader();
        let max = match (&self.role, kind) {
            (Role::Learner(l), FrameKind::Rollout) => 4 * l.max_chunk as u64,
            (_, FrameKind::Config) => shared::services::MAX_CONFIG_BYTES as u64,
            _ => frames::MAX_FRAME_PAYLOAD,
        };
        let head = frames::read_frame(&mut r, total, self.run_hash, kind, max)?;
        match kind {
            FrameKind::Rollout => self.on_rollout(&head, &mut r)?,
            FrameKind::Stats => self.on_stats(&head)?,
            FrameKind::Plan => self.on_plan(&head)?,
            FrameKind::Config => self.on_config(&head, &mut r)?,
            FrameKind::Weights => self.on_weights(&head, &mut r)?,
        }
        self.counters.frames_received += 1;
        self.counters.bytes_received += total as u64;
        Ok(())
    }

    /// Either side: a stats record of the run, published here and remembered so that it
    /// does not travel back.
    fn on_stats(&mut self, head: &frames::FrameHead) -> Result<(), Refused> {
        let rec: StatsRecord = head.header_as();
        if rec.magic != MAGIC || rec.run != self.run_hash {
            return Err(Refused::Content("a stats record of another run".into()));
        }
        self.remember(&rec);
        let _ = self.stats_pub.send_copy(rec);
        Ok(())
    }

    fn on_alive(&mut self, what: &str, put: bool) -> anyhow::Result<()> {
        match &mut self.role {
            Role::Learner(l) => l.on_worker_token(&self.run, &self.services, &mut self.counters, what, put)?,
            Role::Workers(w) => {
                if what != "learner" {
                    return Ok(());
                }
                w.learner_up = put;
                if put {
                    w.lost_since = None;
                    // The learner may be another session of the run (resumed within the
                    // patience): its plans start again at epoch 1 and its weights at the
                    // checkpoint's version, which the order check would drop for good.
                    // The newest of each comes with the catch-up below.
                    w.epoch = None;
                    w.version = None;
                    w.receipts = None;
                    if w.learner_node.is_none() {
                        w.learner_node = Some(node(&wire::learner_node(&self.run))?);
                    }
                    w.last_sync = Instant::now() - SYNC_PERIOD;
                    w.resync_until = Some(Instant::now() + RESYNC_AFTER_RECONNECT);
                    tracing::info!("skein bridge: connected to the learner of run {}", self.run);
                } else {
                    w.lost_since = Some(Instant::now());
                    self.counters.leaves += 1;
                    tracing::info!(
                        "skein bridge: lost the learner host; its workers wait up to {:.0} s",
                        w.patience.as_secs_f64()
                    );
                }
            }
        }
        Ok(())
    }

    fn put(&mut self, kind: FrameKind, bytes: Vec<u8>, block: bool) {
        let dir = self.role.sends();
        let n = bytes.len() as u64;
        let cc = if block { CongestionControl::Block } else { CongestionControl::Drop };
        match self.session.put(frames::key(&self.run, dir, kind), bytes).congestion_control(cc).wait() {
            Ok(()) => {
                self.counters.frames_sent += 1;
                self.counters.bytes_sent += n;
            }
            Err(e) => tracing::warn!("skein bridge: cannot send a {} frame: {e}", kind.name()),
        }
    }

    /// Sends what this host's services carry that the other side needs.
    fn relay_local(&mut self) -> anyhow::Result<()> {
        let run = self.run_hash;
        let mut out: Vec<(FrameKind, Vec<u8>, bool)> = Vec::new();
        if let Role::Learner(l) = &mut self.role {
            while let Some(s) = l.weights_sub.receive().context("weights")? {
                let f = frames::encode(
                    FrameKind::Weights,
                    run,
                    Sender::Learner.id(),
                    s.user_header(),
                    bytemuck::cast_slice(s.payload()),
                );
                out.push((FrameKind::Weights, f, true));
            }
            while let Some(s) = l.plan_sub.receive().context("plan")? {
                let p = *s.payload();
                if p.stop != 0 && self.stopping.is_none() {
                    self.stopping = Some(Instant::now());
                }
                out.push((FrameKind::Plan, frames::encode(FrameKind::Plan, run, Sender::Learner.id(), &p, &[]), true));
            }
            while let Some(s) = l.config_sub.receive().context("config")? {
                out.push((FrameKind::Config, frames::encode_config(run, s.payload()), true));
            }
            if let Ok(mut latest) = l.latest.lock() {
                for (k, f, _) in &out {
                    latest.frames.insert(k.name(), Arc::new(f.clone()));
                }
            }
        }
        if let Role::Workers(w) = &mut self.role {
            while let Some(s) = w.rollouts_sub.receive().context("rollouts")? {
                let h = *s.user_header();
                if !w.learner_up {
                    self.counters.chunks_dropped += 1;
                    continue;
                }
                out.push((
                    FrameKind::Rollout,
                    frames::encode(FrameKind::Rollout, run, h.worker, &h, bytemuck::cast_slice(s.payload())),
                    true,
                ));
                self.counters.chunks += 1;
            }
        }
        // Stats: everything local but what a bridge brought here and the per-step
        // live env (a monitor's view, too chatty for the link).
        while let Some(s) = self.stats_sub.receive().context("stats")? {
            let r = *s.payload();
            if r.kind == StatsKind::LiveEnv as u32 || self.echo.contains(&wire::fnv1a(bytemuck::bytes_of(&r))) {
                continue;
            }
            out.push((FrameKind::Stats, frames::encode(FrameKind::Stats, run, r.source, &r, &[]), false));
        }
        for (k, f, block) in out {
            self.put(k, f, block);
        }
        Ok(())
    }

    /// Every [`TICK`]: liveliness both ways, catching up, iceoryx2 connections.
    fn tick(&mut self) -> anyhow::Result<()> {
        // Connections refused by the TLS handshake, counted where zenoh logs them.
        let tls = crate::log::tls_refusals();
        let counted = self.counters.refused_by.get(TLS_REFUSED).copied().unwrap_or(0);
        if tls > counted {
            self.counters.refused += tls - counted;
            self.counters.refused_by.insert(TLS_REFUSED.to_string(), tls);
        }
        let peers = wire::scan(&self.run);
        let _ = self.stats_pub.update_connections();
        if let Role::Learner(l) = &mut self.role {
            if peers.learner {
                l.learner_seen = Some(Instant::now());
                if l.token.is_none() {
                    l.token = Some(declare_token(&self.session, format!("skein/{}/alive/learner", self.run))?);
                }
            } else {
                l.learner_seen.get_or_insert_with(Instant::now);
                l.token = None;
            }
        }
        if let Role::Workers(w) = &mut self.role {
            let _ = w.plan_pub.update_connections();
            let _ = w.config_pub.update_connections();
            if let Some((_, p)) = &w.weights_pub {
                let _ = p.update_connections();
            }
            // One token per live local worker (the stand-in learner node is ours).
            w.tokens.retain(|id, _| peers.workers.contains(id));
            for id in &peers.workers {
                if !w.tokens.contains_key(id) {
                    w.tokens
                        .insert(*id, declare_token(&self.session, format!("skein/{}/alive/worker/{id}", self.run))?);
                }
            }
            if w.lost_since.is_some_and(|t| t.elapsed() > w.patience) && w.learner_node.is_some() {
                tracing::warn!("skein bridge: the learner host stayed unreachable; the workers here leave");
                w.learner_node = None;
            }
            let behind = w.config.is_none() || w.version.is_none() || w.epoch.is_none();
            let reconnected = w.resync_until.is_some_and(|t| Instant::now() < t);
            if w.learner_up && (behind || reconnected) && w.last_sync.elapsed() >= SYNC_PERIOD {
                w.last_sync = Instant::now();
                self.sync()?;
            }
        }
        Ok(())
    }

    /// Asks the learner host for its newest config, plan and weights (worker side).
    fn sync(&mut self) -> anyhow::Result<()> {
        let replies = self
            .session
            .get(format!("skein/{}/latest/*", self.run))
            .timeout(Duration::from_secs(2))
            .wait()
            .map_err(|e| anyhow::anyhow!("zenoh query: {e}"))?;
        // Config first, then plan, then weights: the order a worker needs them.
        let mut got: Vec<(String, zenoh::bytes::ZBytes)> = Vec::new();
        while let Ok(reply) = replies.recv_timeout(Duration::from_secs(2)) {
            let Some(reply) = reply else { break };
            if let Ok(s) = reply.result() {
                let kind = s.key_expr().as_str().rsplit('/').next().unwrap_or("").to_string();
                got.push((kind, s.payload().clone()));
            }
        }
        let rank = |k: &str| ["config", "plan", "weights"].iter().position(|x| *x == k).unwrap_or(3);
        got.sort_by_key(|(k, _)| rank(k));
        for (kind, bytes) in got {
            if let Err(r) = self.on_frame(&kind, &bytes) {
                self.refuse(&kind, r);
            }
        }
        Ok(())
    }
}

/// The Zenoh subscriptions that feed `tx`: frames coming this way, the other side's
/// liveliness tokens, and (learner side) the queryable of the newest config, plan and
/// weights. Returns what must be kept alive.
fn subscribe(
    session: &zenoh::Session,
    run: &str,
    role: &Role,
    tx: &std::sync::mpsc::Sender<Event>,
) -> anyhow::Result<Vec<Box<dyn std::any::Any>>> {
    let mut keep: Vec<Box<dyn std::any::Any>> = Vec::new();
    let (dir, alive_key) = match role {
        Role::Learner(_) => ("up", format!("skein/{run}/alive/worker/*")),
        Role::Workers(_) => ("down", format!("skein/{run}/alive/learner")),
    };
    let frame_tx = tx.clone();
    let sub = session
        .declare_subscriber(format!("skein/{run}/{dir}/*"))
        .callback(move |s: zenoh::sample::Sample| {
            let kind = s.key_expr().as_str().rsplit('/').next().unwrap_or("").to_string();
            let _ = frame_tx.send(Event::Frame { kind, bytes: s.payload().clone() });
        })
        .wait()
        .map_err(|e| anyhow::anyhow!("zenoh subscriber: {e}"))?;
    keep.push(Box::new(sub));
    let alive_tx = tx.clone();
    let alive = session
        .liveliness()
        .declare_subscriber(alive_key)
        .history(true)
        .callback(move |s: zenoh::sample::Sample| {
            let what = s.key_expr().as_str().rsplit('/').next().unwrap_or("").to_string();
            let put = s.kind() == zenoh::sample::SampleKind::Put;
            let _ = alive_tx.send(Event::Alive { what, put });
        })
        .wait()
        .map_err(|e| anyhow::anyhow!("zenoh liveliness subscriber: {e}"))?;
    keep.push(Box::new(alive));
    if let Role::Learner(l) = role {
        let latest = l.latest.clone();
        let prefix = format!("skein/{run}/latest");
        let q = session
            .declare_queryable(format!("{prefix}/*"))
            .callback(move |q: zenoh::query::Query| {
                let frames: Vec<(&'static str, Arc<Vec<u8>>)> = match latest.lock() {
                    Ok(l) => l.frames.iter().map(|(k, v)| (*k, v.clone())).collect(),
                    Err(_) => Vec::new(),
                };
                for (k, v) in frames {
                    let _ = q.reply(format!("{prefix}/{k}"), v.as_slice().to_vec()).wait();
                }
            })
            .wait()
            .map_err(|e| anyhow::anyhow!("zenoh queryable: {e}"))?;
        keep.push(Box::new(q));
    }
    Ok(keep)
}

/// A thread with a node of its own (`<node_name>-wake`) that turns this host's
/// `control` events into `Event::Local` (iceoryx2 ports stay on the thread that made
/// them); it ends when the flag is set. Returns once its ports exist.
fn wake_on_control(
    run: &str,
    node_name: &str,
    tx: std::sync::mpsc::Sender<Event>,
) -> anyhow::Result<(Arc<std::sync::atomic::AtomicBool>, std::thread::JoinHandle<()>)> {
    let wake_stop = Arc::new(std::sync::atomic::AtomicBool::new(false));
    let (wake_run, wake_name, stop) = (run.to_string(), format!("{node_name}-wake"), wake_stop.clone());
    let (ready_tx, ready_rx) = std::sync::mpsc::channel::<anyhow::Result<()>>();
    let wake_thread = std::thread::Builder::new()
        .name("skein-bridge-wake".into())
        .spawn(move || {
            let ports = shared::services::node(&wake_name).and_then(|n| {
                let s = RunServices::open_or_create(&n, &wake_run)?;
                Ok((ControlPorts::new(&s)?, n))
            });
            let (ports, _n) = match ports {
                Ok(p) => {
                    let _ = ready_tx.send(Ok(()));
                    p
                }
                Err(e) => {
                    let _ = ready_tx.send(Err(e));
                    return;
                }
            };
            while !stop.load(std::sync::atomic::Ordering::Relaxed) {
                if ports.wait(TICK) && tx.send(Event::Local).is_err() {
                    return;
                }
            }
        })
        .context("cannot start the bridge's wake-up thread")?;
    ready_rx.recv().context("the bridge's wake-up thread ended")??;
    Ok((wake_stop, wake_thread))
}

fn wrong_end(kind: FrameKind) -> Refused {
    Refused::Kind { got: kind as u32, expected: "this direction" }
}

/// A liveliness token on `key` (undeclared when dropped, or when the link goes).
fn declare_token(session: &zenoh::Session, key: String) -> anyhow::Result<zenoh::liveliness::LivelinessToken> {
    session.liveliness().declare_token(key).wait().map_err(|e| anyhow::anyhow!("liveliness token: {e}"))
}

impl Drop for Bridge {
    fn drop(&mut self) {
        self.wake_stop.store(true, std::sync::atomic::Ordering::Relaxed);
        if let Some(t) = self.wake_thread.take() {
            let _ = t.join();
        }
    }
}

/// `skein bridge`: relays until the run ends, the learner goes, or Ctrl-C.
pub fn run(args: &BridgeArgs) -> anyhow::Result<BridgeCounters> {
    let side = match (&args.listen, &args.connect) {
        (Some(l), None) => Side::Learner { listen: l.clone() },
        (None, Some(c)) => Side::Workers { connect: c.clone() },
        _ => crate::usage_bail!("give exactly one of --listen (learner's host) and --connect (a worker host)"),
    };
    let secs = |s: f64, what: &str| {
        let max = shared::config::MAX_WORKER_TIMEOUT_S;
        if s.is_finite() && s > 0.0 && s <= max {
            Ok(Duration::from_secs_f64(s))
        } else {
            crate::usage_bail!("--{what} {s}: must be > 0 and at most {max:e} seconds")
        }
    };
    let (flag, endpoint) = match &side {
        Side::Learner { listen } => ("--listen", listen),
        Side::Workers { connect } => ("--connect", connect),
    };
    let security = args.link.security(flag, endpoint)?;
    let (timeout, patience) = (secs(args.timeout, "timeout")?, secs(args.patience, "patience")?);
    let mut b = Bridge::start(&args.run, side.clone(), &security, timeout, patience)?;
    match &side {
        Side::Learner { listen } => tracing::info!("skein bridge: relaying run {} on {listen}", args.run),
        Side::Workers { connect } => tracing::info!("skein bridge: relaying run {} to {connect}", args.run),
    }
    // Ctrl-C reaches a learner and its bridge together: the learner's side keeps
    // relaying until the learner's stop plan went out (or the learner is gone), so that
    // the worker hosts learn the run stopped instead of waiting out their patience.
    let mut interrupted: Option<Instant> = None;
    let reason = loop {
        if shared::services::stop_requested() && interrupted.is_none() {
            interrupted = Some(Instant::now());
        }
        let learner_side = matches!(side, Side::Learner { .. });
        if interrupted.is_some_and(|t| !learner_side || t.elapsed() > INTERRUPT_LINGER) {
            break "interrupted".to_string();
        }
        if let Some(r) = b.finished() {
            break r;
        }
        b.step(TICK)?;
    };
    b.tick()?;
    let c = b.counters.clone();
    let causes = c.refused_by.iter().map(|(k, n)| format!("{k} {n}")).collect::<Vec<_>>().join(", ");
    tracing::info!(
        "skein bridge: {reason}; sent {} frames ({:.1} MB), received {} ({:.1} MB), {} chunks, refused {}{}",
        c.frames_sent,
        c.bytes_sent as f64 / 1e6,
        c.frames_received,
        c.bytes_received as f64 / 1e6,
        c.chunks,
        c.refused,
        if causes.is_empty() { String::new() } else { format!(" ({causes})") }
    );
    if args.json {
        println!("{}", serde_json::to_string(&c)?);
    }
    Ok(c)
}
