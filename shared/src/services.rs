//! The run's iceoryx2 services, built with the same settings on every side (iceoryx2
//! refuses to open a service whose settings differ). See `wire` for what they carry.

use crate::shm::PubSubShape;
use crate::stats::StatsRecord;
use crate::wire::{self, EnvsHeader, Plan, RolloutHeader, WeightsHeader};
use anyhow::Context;
use iceoryx2::port::{BackpressureAction, BackpressureInfo};
use iceoryx2::prelude::*;
use iceoryx2::service::port_factory::publish_subscribe::PortFactory;
use std::time::Duration;

/// Workers one run may have at once (publishers of `rollouts`, subscribers of the rest).
pub const MAX_PEERS: usize = wire::MAX_WORKERS + 2;
/// Processes that may open one run's services at once: the peers (the learner, its
/// workers, a bridge) and the stats readers (`skein status`, `skein monitor`). iceoryx2's
/// default is 20 per publish-subscribe service, which refused the 19th worker.
pub const MAX_NODES: usize = MAX_PEERS + MAX_STATS_READERS;
/// Bytes of the largest config text the `config` service carries.
pub const MAX_CONFIG_BYTES: usize = 256 * 1024;
/// A rollout publisher retries this long for a full subscriber, then gives the chunk up
/// (a dead or stuck learner must never hold a worker forever).
pub const ROLLOUT_SEND_TIMEOUT: Duration = Duration::from_millis(1000);

/// The shape of `rollouts`: every worker publishes, only the learner subscribes.
pub const ROLLOUTS: PubSubShape = PubSubShape {
    max_publishers: MAX_PEERS,
    max_subscribers: 1,
    buffer: 2,
    borrowed: 2,
    history: 0,
    safe_overflow: false,
};
/// The shape of `weights`: the learner publishes, every worker subscribes.
pub const WEIGHTS: PubSubShape = PubSubShape {
    max_publishers: 2,
    max_subscribers: MAX_PEERS,
    buffer: 1,
    borrowed: 1,
    history: 1,
    safe_overflow: true,
};
/// The shape of `plan`.
pub const PLAN: PubSubShape = PubSubShape {
    max_publishers: 2,
    max_subscribers: MAX_PEERS,
    buffer: 1,
    borrowed: 2,
    history: 1,
    safe_overflow: true,
};
/// The shape of `config`.
pub const CONFIG: PubSubShape = PubSubShape {
    max_publishers: 2,
    max_subscribers: MAX_PEERS,
    buffer: 1,
    borrowed: 2,
    history: 1,
    safe_overflow: true,
};
/// The shape of `stats`.
pub const STATS: PubSubShape = PubSubShape {
    max_publishers: MAX_PEERS,
    max_subscribers: MAX_STATS_READERS,
    buffer: STATS_BUFFER,
    borrowed: 2,
    history: 1,
    safe_overflow: true,
};

/// The shape of `snapshots`: every worker answers a snapshot request, the learner reads.
pub const SNAPSHOTS: PubSubShape = PubSubShape {
    max_publishers: MAX_PEERS,
    max_subscribers: 1,
    buffer: 2,
    borrowed: 1,
    history: 0,
    safe_overflow: true,
};
/// The shape of `restore`: the learner publishes a resumed run's envs once (history 1).
pub const RESTORE: PubSubShape = PubSubShape {
    max_publishers: 2,
    max_subscribers: MAX_PEERS,
    buffer: 1,
    borrowed: 1,
    history: 1,
    safe_overflow: true,
};

/// The run's services, opened or created by one node.
pub struct RunServices {
    /// Rollout chunks, workers -> learner.
    pub rollouts: PortFactory<ipc::Service, [f32], RolloutHeader>,
    /// Actor weights, learner -> workers (history 1).
    pub weights: PortFactory<ipc::Service, [f32], WeightsHeader>,
    /// The work plan, learner -> workers (history 1).
    pub plan: PortFactory<ipc::Service, Plan, ()>,
    /// The resolved config as TOML, learner -> workers (history 1).
    pub config: PortFactory<ipc::Service, [u8], ()>,
    /// Throughput and iteration records, everyone -> the learner and any monitor.
    pub stats: PortFactory<ipc::Service, StatsRecord, ()>,
    /// Envs (JSON `CollectorSnapshot`s) answering a plan's snapshot request, workers ->
    /// the learner.
    pub snapshots: PortFactory<ipc::Service, [u8], EnvsHeader>,
    /// A resumed run's envs from its checkpoint, learner -> workers (history 1).
    pub restore: PortFactory<ipc::Service, [u8], EnvsHeader>,
    /// Wake-ups ([`Control`]): a new chunk, new weights, a new plan.
    pub control: iceoryx2::service::port_factory::event::PortFactory<ipc::Service>,
}

/// The events of the `control` service. A listener wakes on any of them and then looks
/// at the service the event names (events carry no data, only the wake-up).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(usize)]
pub enum Control {
    /// A worker published a rollout chunk.
    Rollout = 1,
    /// The learner published weights.
    Weights = 2,
    /// The learner published a plan (a new split, or stop).
    Plan = 3,
    /// A notifier's process died (iceoryx2 emits it when the dead node is cleaned up).
    PeerDied = 4,
}

impl Control {
    /// Its iceoryx2 event id.
    pub fn id(self) -> EventId {
        EventId::new(self as usize)
    }
}

/// Records a `stats` subscriber may hold before the oldest are overwritten.
pub const STATS_BUFFER: usize = 256;
/// Monitors (and the learner) that may read a run's stats at once.
pub const MAX_STATS_READERS: usize = 16;

static STOP: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(false);

/// Makes Ctrl-C and SIGTERM set the flag [`stop_requested`] reads instead of killing the
/// process, so that learner and workers can stop cleanly.
pub fn install_stop_handler() -> anyhow::Result<()> {
    ctrlc::set_handler(|| STOP.store(true, std::sync::atomic::Ordering::SeqCst))
        .context("cannot install the Ctrl-C handler")
}

/// Asks this process to stop as Ctrl-C would (a dashboard's `q`).
pub fn request_stop() {
    STOP.store(true, std::sync::atomic::Ordering::SeqCst);
}

/// Whether Ctrl-C or SIGTERM arrived.
pub fn stop_requested() -> bool {
    STOP.load(std::sync::atomic::Ordering::SeqCst)
}

/// Waits up to `timeout` for run `run`'s config on `sub` (the learner publishes it with
/// history 1): its TOML text and the parsed config. Gives up early on Ctrl-C.
pub fn receive_config(
    sub: &iceoryx2::port::subscriber::Subscriber<ipc::Service, [u8], ()>,
    run: &str,
    timeout: Duration,
) -> anyhow::Result<(String, crate::config::Config)> {
    let origin = wire::service(run, "config");
    let t0 = std::time::Instant::now();
    loop {
        if let Some(s) = sub.receive().context("config")? {
            let text = std::str::from_utf8(s.payload()).context("the run's config is not UTF-8")?.to_string();
            let cfg = crate::config::Config::from_toml_str(&text, &origin)?;
            return Ok((text, cfg));
        }
        if t0.elapsed() > timeout {
            anyhow::bail!("no training with run id {run} is running here (nothing on {origin})");
        }
        if stop_requested() {
            anyhow::bail!("interrupted while waiting for the config of run {run}");
        }
        std::thread::sleep(Duration::from_millis(5));
    }
}

/// Silences iceoryx2's "no config file" notice unless IOX2_LOG_LEVEL asks for more.
pub fn quiet_logs() {
    set_log_level_from_env_or(LogLevel::Error);
}

fn name(run: &str, what: &str) -> anyhow::Result<ServiceName> {
    let n = wire::service(run, what);
    ServiceName::new(&n).with_context(|| format!("{n} is not a valid service name"))
}

/// A node named `node_name`.
pub fn node(node_name: &str) -> anyhow::Result<Node<ipc::Service>> {
    let n = NodeName::new(node_name).with_context(|| format!("{node_name} is not a valid node name"))?;
    NodeBuilder::new().name(&n).create::<ipc::Service>().with_context(|| format!("cannot create node {node_name}"))
}

impl RunServices {
    /// Opens the services of `run`, creating those that do not exist yet.
    pub fn open_or_create(node: &Node<ipc::Service>, run: &str) -> anyhow::Result<Self> {
        let peers = MAX_PEERS;
        // One publish-subscribe service `what` of `run` with payload `$payload`, user
        // header `$header` and the settings of `$shape`.
        macro_rules! pubsub {
            ($what:literal, $payload:ty, $header:ty, $shape:expr) => {
                node.service_builder(&name(run, $what)?)
                    .publish_subscribe::<$payload>()
                    .user_header::<$header>()
                    .max_nodes(MAX_NODES)
                    .max_publishers($shape.max_publishers)
                    .max_subscribers($shape.max_subscribers)
                    .subscriber_max_buffer_size($shape.buffer)
                    .subscriber_max_borrowed_samples($shape.borrowed)
                    .history_size($shape.history)
                    .enable_safe_overflow($shape.safe_overflow)
                    .open_or_create()
                    .with_context(|| format!("cannot open {}", wire::service(run, $what)))?
            };
        }
        let rollouts = pubsub!("rollouts", [f32], RolloutHeader, ROLLOUTS);
        let weights = pubsub!("weights", [f32], WeightsHeader, WEIGHTS);
        let plan = pubsub!("plan", Plan, (), PLAN);
        let config = pubsub!("config", [u8], (), CONFIG);
        let stats = pubsub!("stats", StatsRecord, (), STATS);
        let snapshots = pubsub!("snapshots", [u8], EnvsHeader, SNAPSHOTS);
        let restore = pubsub!("restore", [u8], EnvsHeader, RESTORE);
        let control = node
            .service_builder(&name(run, "control")?)
            .event()
            .max_nodes(MAX_NODES)
            .max_notifiers(peers)
            .max_listeners(peers + MAX_STATS_READERS)
            .event_id_max_value(Control::PeerDied as usize)
            .notifier_dead_event(Control::PeerDied.id())
            .open_or_create()
            .with_context(|| format!("cannot open {}", wire::service(run, "control")))?;
        Ok(RunServices { rollouts, weights, plan, config, stats, snapshots, restore, control })
    }
}

/// The backpressure rule of rollout publishers: retry while the learner's buffer is full,
/// give the chunk up after [`ROLLOUT_SEND_TIMEOUT`].
pub fn rollout_backpressure(i: &BackpressureInfo) -> BackpressureAction {
    if i.elapsed_time > ROLLOUT_SEND_TIMEOUT {
        BackpressureAction::DiscardDataAndFail
    } else {
        BackpressureAction::Retry
    }
}

/// One process's ends of the `control` service: it wakes the others and waits for them.
pub struct ControlPorts {
    notifier: iceoryx2::port::notifier::Notifier<ipc::Service>,
    listener: iceoryx2::port::listener::Listener<ipc::Service>,
}

impl ControlPorts {
    /// Opens a notifier and a listener on `services.control`.
    pub fn new(services: &RunServices) -> anyhow::Result<Self> {
        let notifier = services.control.notifier_builder().create().context("control notifier")?;
        let listener = services.control.listener_builder().create().context("control listener")?;
        Ok(ControlPorts { notifier, listener })
    }

    /// Wakes every listener of the run (a lost wake-up costs a waiter one timeout, so a
    /// failure is not an error).
    pub fn notify(&self, what: Control) {
        let _ = self.notifier.notify_with_custom_event_id(what.id());
    }

    /// Sleeps until any event arrives or `timeout` passes; returns whether one came. A
    /// timeout under 1 µs only looks: iceoryx2's `timed_wait` turns it into a socket
    /// receive timeout of zero, which the kernel reads as "wait forever", so a learner
    /// whose membership look fell due just then slept until the next event and missed
    /// Ctrl-C.
    pub fn wait(&self, timeout: Duration) -> bool {
        if timeout < Duration::from_micros(1) {
            return self.listener.try_wait(|_| {}).is_ok_and(|n| n > 0);
        }
        self.listener.timed_wait(|_| {}, timeout).is_ok_and(|n| n > 0)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn run_id(name: &str) -> String {
        format!("svc-test-{}-{name}", std::process::id())
    }

    /// A zero timeout (a membership look that fell due just as the learner went to
    /// sleep) returns at once instead of blocking until the next event.
    #[test]
    fn a_wait_with_no_time_left_returns_at_once() {
        let (tx, rx) = std::sync::mpsc::channel();
        std::thread::spawn(move || {
            let node = node(&run_id("wait-node")).unwrap();
            let services = RunServices::open_or_create(&node, &run_id("wait")).unwrap();
            let ports = ControlPorts::new(&services).unwrap();
            for timeout in [Duration::ZERO, Duration::from_nanos(500), Duration::from_millis(5)] {
                ports.wait(timeout);
            }
            let _ = tx.send(());
        });
        assert!(rx.recv_timeout(Duration::from_secs(10)).is_ok(), "ControlPorts::wait(0) blocked");
    }

    /// As many processes as a run may have (the learner, MAX_WORKERS workers, a bridge
    /// and the stats readers) can open its services: iceoryx2's default of 20 nodes per
    /// service refused the 19th worker.
    #[test]
    fn every_peer_a_run_allows_can_open_its_services() {
        let run = run_id("nodes");
        let mut all = Vec::new();
        for i in 0..MAX_NODES {
            let n = node(&format!("{run}-{i}")).unwrap();
            let s = RunServices::open_or_create(&n, &run).unwrap_or_else(|e| panic!("node {i}: {e:#}"));
            all.push((n, s));
        }
    }
}
