//! The learner's ends of a run's iceoryx2 services ([`Ports`]), opened once by the
//! cluster: what it publishes to the workers and what it reads from them.

use anyhow::Context;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use shared::services::{ControlPorts, RunServices, node};
use shared::stats::StatsRecord;
use shared::wire::{self, EnvsHeader, Plan, RolloutHeader, WeightsHeader};

/// The learner's node and ports on the run's services.
pub(super) struct Ports {
    pub(super) _node: Node<ipc::Service>,
    pub(super) services: RunServices,
    pub(super) control: ControlPorts,
    /// Weights out, with their version.
    pub(super) weights: Publisher<ipc::Service, [f32], WeightsHeader>,
    pub(super) plan_pub: Publisher<ipc::Service, Plan, ()>,
    pub(super) config_pub: Publisher<ipc::Service, [u8], ()>,
    /// The workers' chunks.
    pub(super) rollouts: Subscriber<ipc::Service, [f32], RolloutHeader>,
    pub(super) stats_sub: Subscriber<ipc::Service, StatsRecord, ()>,
    /// The workers' answers to snapshot requests.
    pub(super) snapshots_sub: Subscriber<ipc::Service, [u8], EnvsHeader>,
    /// A resumed run's envs for the workers (made when there are some).
    pub(super) restore_pub: Option<Publisher<ipc::Service, [u8], EnvsHeader>>,
}

impl Ports {
    /// The learner's node of run `run` and its ports, for weights of `n_params` numbers;
    /// the stale resources of a killed run with this id go first.
    pub(super) fn open(run: &str, n_params: usize) -> anyhow::Result<Self> {
        let node = node(&wire::learner_node(run))?;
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
        let stats_sub = services.stats.subscriber_builder().create().context("stats subscriber")?;
        let snapshots_sub = services.snapshots.subscriber_builder().create().context("snapshots subscriber")?;
        let control = ControlPorts::new(&services)?;
        Ok(Ports {
            _node: node,
            services,
            control,
            weights,
            plan_pub,
            config_pub,
            rollouts,
            stats_sub,
            snapshots_sub,
            restore_pub: None,
        })
    }
}
