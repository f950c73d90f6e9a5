//! A learner group (`skein train --learners N`): N learner processes hold replicas of the
//! networks and optimisers; every minibatch's shards are split over them, each computes
//! its shards' gradients, the group sums them in shard order (a chain through shared
//! memory, [`exchange`]) and every rank takes the same Adam step. With the same shards,
//! a group ends every iteration with the weights one learner ends it with, bit for bit.
//!
//! The leader (rank 0, the `skein train` process) owns the run: collection, GAE, the
//! run directory, checkpoints, metrics and the progress bar. Each iteration it sends the
//! prepared batch to the ranks once, through shared memory they read in place
//! ([`job`]), and checks their state hashes after the update ([`leader`]). The other
//! ranks are `skein learner-rank` processes ([`rank`]). Transport ([`link`]): iceoryx2
//! on one host; Zenoh where ranks join from other hosts ([`net`]; ARCHITECTURE.md says
//! why).
//!
//! Departs from DESIGN.md ("one learner process learns") where `--learners` is above 1:
//! the learning is spread over processes; its result is one learner's, bit for bit.

pub mod exchange;
pub mod job;
pub mod leader;
pub mod link;
pub mod net;
pub mod rank;
pub mod services;

pub use leader::{GroupShape, LearnerGroup, RankReport};

use shared::config::Config;

/// The config every rank of a group of `ranks`, `local` of them on this host, trains
/// with: `cfg` with its learner threads (0: this host's cores / local ranks, at least 1)
/// and shards (0: one per thread of every rank) resolved, so that every rank splits each
/// minibatch alike.
pub fn group_config(cfg: &Config, local: usize, ranks: usize) -> Config {
    let mut c = cfg.clone();
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    if c.train.learner_threads == 0 {
        c.train.learner_threads = (cores / local.max(1)).max(1);
    }
    if c.train.learner_shards == 0 {
        c.train.learner_shards = c.train.learner_threads * ranks;
    }
    c
}
