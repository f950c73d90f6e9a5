//! The learner's iteration records for `skein status` and `skein monitor`, whatever the
//! run's layout: [`StatsRelay`] publishes them on the run's `stats` service from a thread
//! of its own, and [`RunBeacon`] makes a run that collects in the learner's own process
//! (`--workers 0`, which starts no cluster) visible on this machine as a multi-process one
//! is: its learner node is what `shared::wire::live_runs` lists.

use anyhow::Context;
use iceoryx2::port::update_connections::UpdateConnections;
use iceoryx2::prelude::*;
use shared::services::{RunServices, node};
use shared::stats::{IterationStats, RankStats, StatsRecord};
use shared::wire::{self, Sender};
use std::sync::mpsc;
use std::time::Duration;

/// The learner's `stats` publisher, on its own thread and node (`skein-<run>-learner-stats`;
/// iceoryx2 ports stay on the thread that made them): it publishes the iteration records
/// it receives and keeps its connections fresh every 100 ms, so a monitor or
/// `skein status` that attaches while the learner trains gets the newest record at once
/// (history 1) instead of after the iteration. The thread ends when the relay drops.
pub struct StatsRelay {
    tx: Option<mpsc::Sender<StatsRecord>>,
    thread: Option<std::thread::JoinHandle<()>>,
    run_hash: u64,
}

impl StatsRelay {
    /// Starts the relay of run `run`.
    pub fn start(run: &str) -> anyhow::Result<Self> {
        let (tx, rx) = mpsc::channel();
        let relay_run = run.to_string();
        let thread = std::thread::Builder::new()
            .name("skein-stats".into())
            .spawn(move || {
                if let Err(e) = relay(&relay_run, rx) {
                    tracing::info!("skein train: the stats relay stopped: {e:#}");
                }
            })
            .context("cannot start the stats relay thread")?;
        Ok(StatsRelay { tx: Some(tx), thread: Some(thread), run_hash: wire::run_hash(run) })
    }

    /// Publishes the summary of an iteration (never blocks).
    pub fn publish(&self, it: &IterationStats) {
        if let Some(tx) = &self.tx {
            let _ = tx.send(it.to_record(self.run_hash, Sender::Learner.id()));
        }
    }

    /// Publishes a learner group's rank (on `host`) after an iteration (never blocks).
    pub fn publish_rank(&self, host: &str, r: &RankStats) {
        if let Some(tx) = &self.tx {
            let _ = tx.send(r.to_record(self.run_hash, r.rank as u32).with_host(host));
        }
    }
}

impl Drop for StatsRelay {
    fn drop(&mut self) {
        self.tx = None;
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// The relay thread: publishes what arrives on `rx` until its sender drops.
fn relay(run: &str, rx: mpsc::Receiver<StatsRecord>) -> anyhow::Result<()> {
    let node = node(&format!("{}-stats", wire::learner_node(run)))?;
    let services = RunServices::open_or_create(&node, run)?;
    let publisher = services.stats.publisher_builder().create().context("stats publisher")?;
    loop {
        match rx.recv_timeout(Duration::from_millis(100)) {
            Ok(r) => {
                let _ = publisher.send_copy(r);
            }
            Err(mpsc::RecvTimeoutError::Timeout) => {}
            Err(mpsc::RecvTimeoutError::Disconnected) => return Ok(()),
        }
        let _ = publisher.update_connections();
    }
}

/// What makes a run that collects in the learner's process visible to `skein status` and
/// `skein monitor`: the learner's node under the run's id (`skein-<run>-learner`) and
/// the stats relay. It creates no other service: no worker can join such a run.
pub struct RunBeacon {
    _node: Node<ipc::Service>,
    /// The iteration records.
    pub relay: StatsRelay,
}

impl RunBeacon {
    /// The beacon of run `run` (whose id no live learner on this machine may hold:
    /// the caller checks, as for a multi-process run).
    pub fn start(run: &str) -> anyhow::Result<Self> {
        let node = node(&wire::learner_node(run))?;
        // Stale resources of a killed run with this id go first.
        let _ = wire::scan(run);
        Ok(RunBeacon { _node: node, relay: StatsRelay::start(run)? })
    }
}
