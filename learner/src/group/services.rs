//! The iceoryx2 services of a learner group, `skein/<run-id>/group-<name>`, built with the
//! same settings by every rank (iceoryx2 refuses to open a service whose settings
//! differ), and the headers they carry:
//! - `group-config`: the config the ranks train with, as TOML (history 1);
//! - `group-job`: one iteration's update, leader -> ranks: a [`JobHeader`] and `[f32]`
//!   words (the leader's state where the job syncs, then the batch's rows), read in
//!   place by every rank;
//! - `group-sum-<rank>`: one rank's running sum of a minibatch step's gradients,
//!   [`SumHeader`] + `[f32]` (actor then critic), for the next rank in the chain and,
//!   from the last rank, for all;
//! - `group-done`: each rank's [`Done`] report after an iteration's update;
//! - `group-wake`: events that wake a rank waiting for any of the above.
//!
//! Ports are `ipc_threadsafe`: the update runs on the learner's rayon pool, not on the
//! thread that opened them.

use anyhow::Context;
use iceoryx2::prelude::*;
use iceoryx2::service::port_factory::{event, publish_subscribe};
use shared::wire;

/// The service flavour of every group port (its ports are `Send`).
pub type Svc = ipc_threadsafe::Service;

/// First 8 bytes of every group header.
pub const GROUP_MAGIC: u64 = u64::from_le_bytes(*b"SKGRPv01");
/// Ranks one group may have.
pub const MAX_RANKS: usize = 16;
/// Bytes of a postcard-encoded `Pcg64` a job may carry (two u128 varints: at most 38).
pub const RNG_BYTES: usize = 48;
/// Bytes of the reason a failed rank gives in its [`Done`].
pub const REASON_BYTES: usize = 240;

/// One iteration's update, leader -> ranks.
#[derive(Debug, Clone, Copy, ZeroCopySend, bytemuck::Pod, bytemuck::Zeroable)]
#[repr(C)]
pub struct JobHeader {
    /// [`GROUP_MAGIC`].
    pub magic: u64,
    /// [`wire::run_hash`] of the run.
    pub run: u64,
    /// The training iteration (1-based).
    pub iteration: u64,
    /// Frames of the batch.
    pub frames: u64,
    /// 1: the payload starts with the leader's parameters and Adam moments, and the
    /// ranks take them (and `adam_t`, `rng`); 0: every rank keeps its own.
    pub sync: u32,
    /// 1: the run is over; every rank exits.
    pub stop: u32,
    /// Ranks taking part, in chain order (the leader, 0, first): `ranks[..members]`.
    pub members: u32,
    /// Bytes of `rng`.
    pub rng_len: u32,
    /// The ranks of this iteration's chain.
    pub ranks: [u32; MAX_RANKS],
    /// Adam's step counts, actor and critic.
    pub adam_t: [u64; 2],
    /// The learner's shuffling stream (postcard).
    pub rng: [u8; RNG_BYTES],
}

/// One rank's running sum of a minibatch step.
#[derive(Debug, Clone, Copy, ZeroCopySend, bytemuck::Pod, bytemuck::Zeroable)]
#[repr(C)]
pub struct SumHeader {
    /// [`GROUP_MAGIC`].
    pub magic: u64,
    /// [`wire::run_hash`] of the run.
    pub run: u64,
    /// The training iteration.
    pub iteration: u64,
    /// The minibatch step within the iteration's update (0-based).
    pub step: u64,
    /// The rank that sent it.
    pub rank: u32,
    /// 1: the whole minibatch's sum (the chain's last rank sent it).
    pub total: u32,
    /// The loss sums (`LossSums::to_words`).
    pub words: [f64; crate::algo::mappo::LossSums::WORDS],
}

/// A rank's report after an iteration's update (iteration 0: it is ready).
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend, bytemuck::Pod, bytemuck::Zeroable)]
#[repr(C)]
pub struct Done {
    /// [`GROUP_MAGIC`].
    pub magic: u64,
    /// [`wire::run_hash`] of the run.
    pub run: u64,
    /// The iteration updated (0: the rank is ready for its first job).
    pub iteration: u64,
    /// The rank.
    pub rank: u32,
    /// 1: the update ran to its end; 0: it failed (`reason`).
    pub ok: u32,
    /// [`super::job::state_hash`] of the rank's parameters and moments after the update.
    pub hash: u64,
    /// Seconds computing its shards.
    pub compute_s: f64,
    /// Seconds in the gradient exchange (waiting for and passing on sums).
    pub exchange_s: f64,
    /// Rows (frames) of each minibatch step this rank computed, on average.
    pub rows_per_step: f64,
    /// Process id.
    pub pid: u32,
    /// Bytes of `reason`.
    pub reason_len: u32,
    /// Why it failed (UTF-8).
    pub reason: [u8; REASON_BYTES],
    /// Its host's name, NUL-padded.
    pub host: [u8; shared::stats::HOST_BYTES],
}

impl Done {
    /// The reason of a failed report.
    pub fn reason(&self) -> String {
        String::from_utf8_lossy(&self.reason[..(self.reason_len as usize).min(REASON_BYTES)]).into_owned()
    }

    /// The host it names.
    pub fn host(&self) -> String {
        let end = self.host.iter().position(|&b| b == 0).unwrap_or(self.host.len());
        String::from_utf8_lossy(&self.host[..end]).into_owned()
    }

    /// `text` cut to fit.
    pub fn with_reason(mut self, text: &str) -> Self {
        let mut n = text.len().min(REASON_BYTES);
        while !text.is_char_boundary(n) {
            n -= 1;
        }
        self.reason[..n].copy_from_slice(&text.as_bytes()[..n]);
        self.reason_len = n as u32;
        self
    }
}

impl Default for JobHeader {
    fn default() -> Self {
        JobHeader {
            magic: GROUP_MAGIC,
            run: 0,
            iteration: 0,
            frames: 0,
            sync: 0,
            stop: 0,
            members: 0,
            rng_len: 0,
            ranks: [0; MAX_RANKS],
            adam_t: [0; 2],
            rng: [0; RNG_BYTES],
        }
    }
}

impl Default for SumHeader {
    fn default() -> Self {
        SumHeader {
            magic: GROUP_MAGIC,
            run: 0,
            iteration: 0,
            step: 0,
            rank: 0,
            total: 0,
            words: [0.0; crate::algo::mappo::LossSums::WORDS],
        }
    }
}

/// A group's services, opened or created by one rank.
pub struct GroupServices {
    /// The ranks' config (history 1).
    pub config: publish_subscribe::PortFactory<Svc, [u8], ()>,
    /// Jobs, leader -> ranks.
    pub job: publish_subscribe::PortFactory<Svc, [f32], JobHeader>,
    /// Each rank's sums, by rank.
    pub sums: Vec<publish_subscribe::PortFactory<Svc, [f32], SumHeader>>,
    /// Reports, ranks -> leader.
    pub done: publish_subscribe::PortFactory<Svc, Done, ()>,
    /// Wake-ups.
    pub wake: event::PortFactory<Svc>,
}

/// The node of rank `rank` of run `run`: `skein-<run>-rank-<rank>`.
pub fn rank_node_name(run: &str, rank: u32) -> String {
    format!("skein-{run}-rank-{rank}")
}

/// A node of the group's flavour named `name`.
pub fn group_node(name: &str) -> anyhow::Result<Node<Svc>> {
    let n = NodeName::new(name).with_context(|| format!("{name} is not a valid node name"))?;
    NodeBuilder::new().name(&n).create::<Svc>().with_context(|| format!("cannot create node {name}"))
}

fn name(run: &str, what: &str) -> anyhow::Result<ServiceName> {
    let n = wire::service(run, what);
    ServiceName::new(&n).with_context(|| format!("{n} is not a valid service name"))
}

impl GroupServices {
    /// Opens the services of a group of `ranks` ranks of run `run`, creating those that
    /// do not exist yet. Each rank's sum service preallocates samples for every other
    /// rank, so their count is the group's size.
    pub fn open_or_create(node: &Node<Svc>, run: &str, ranks: usize) -> anyhow::Result<Self> {
        anyhow::ensure!((1..=MAX_RANKS).contains(&ranks), "a learner group of {ranks} ranks: from 1 to {MAX_RANKS}");
        let nodes = ranks + 2;
        let open = |what: &str| anyhow::Ok(name(run, what)?);
        let config = node
            .service_builder(&open("group-config")?)
            .publish_subscribe::<[u8]>()
            .max_nodes(nodes)
            .max_publishers(1)
            .max_subscribers(ranks)
            .history_size(1)
            .subscriber_max_buffer_size(1)
            .subscriber_max_borrowed_samples(1)
            .enable_safe_overflow(true)
            .open_or_create()
            .with_context(|| format!("cannot open {}", wire::service(run, "group-config")))?;
        // A rank that stops reading (hung) has its oldest job overwritten: the leader
        // never waits on one.
        let job = node
            .service_builder(&open("group-job")?)
            .publish_subscribe::<[f32]>()
            .user_header::<JobHeader>()
            .max_nodes(nodes)
            .max_publishers(1)
            .max_subscribers(ranks)
            .history_size(0)
            .subscriber_max_buffer_size(1)
            .subscriber_max_borrowed_samples(1)
            .enable_safe_overflow(true)
            .open_or_create()
            .with_context(|| format!("cannot open {}", wire::service(run, "group-job")))?;
        let mut sums = Vec::with_capacity(ranks);
        for r in 0..ranks {
            let what = format!("group-sum-{r}");
            // At most two of a rank's sums are unread by another in a healthy chain;
            // safe overflow keeps a hung reader from holding the sender.
            sums.push(
                node.service_builder(&open(&what)?)
                    .publish_subscribe::<[f32]>()
                    .user_header::<SumHeader>()
                    .max_nodes(nodes)
                    .max_publishers(1)
                    .max_subscribers(ranks)
                    .history_size(0)
                    .subscriber_max_buffer_size(3)
                    .subscriber_max_borrowed_samples(1)
                    .enable_safe_overflow(true)
                    .open_or_create()
                    .with_context(|| format!("cannot open {}", wire::service(run, &what)))?,
            );
        }
        let done = node
            .service_builder(&open("group-done")?)
            .publish_subscribe::<Done>()
            .max_nodes(nodes)
            .max_publishers(ranks)
            .max_subscribers(1)
            .history_size(0)
            .subscriber_max_buffer_size(2 * ranks)
            .subscriber_max_borrowed_samples(1)
            .enable_safe_overflow(true)
            .open_or_create()
            .with_context(|| format!("cannot open {}", wire::service(run, "group-done")))?;
        let wake = node
            .service_builder(&open("group-wake")?)
            .event()
            .max_nodes(nodes)
            .max_notifiers(ranks)
            .max_listeners(ranks)
            .open_or_create()
            .with_context(|| format!("cannot open {}", wire::service(run, "group-wake")))?;
        Ok(GroupServices { config, job, sums, done, wake })
    }
}
