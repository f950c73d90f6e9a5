//! The leader of a learner group (rank 0, the `skein train` process): it starts the
//! local ranks, publishes each iteration's job (its state where a rank needs it, then
//! the batch), trains as the first rank of the chain, then checks every rank's report:
//! a replica whose state hash differs from the leader's stops the run, naming it.
//!
//! Faults: the group shrinks. A rank that dies or stays silent past the timeout is
//! dropped (a local one is killed), the leader computes the rest of that iteration's
//! shards itself, bit for bit as the group would have, and the next job re-splits the
//! shards over the ranks left (and syncs any whose update failed part-way).

use super::exchange::Exchange;
use super::job;
use super::link::{GroupLink, ShmLink, zeroed};
use super::net::NetLink;
use super::services::{
    Done, GROUP_MAGIC, GroupServices, JobHeader, MAX_RANKS, RNG_BYTES, Svc, group_node, rank_node_name,
};
use crate::algo::mappo::{Batch, Mappo, StepStats};
use crate::supervisor::{Attach, Supervisor};
use anyhow::{Context, bail};
use iceoryx2::node::NodeView;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::update_connections::UpdateConnections;
use iceoryx2::prelude::*;
use shared::wire;
use std::collections::BTreeMap;
use std::time::{Duration, Instant};

/// How long the ranks of this host have to start and report ready.
const START_WAIT: Duration = Duration::from_secs(60);
/// How long ranks on other hosts have to join (a user starts them by hand).
const JOIN_WAIT: Duration = Duration::from_secs(300);
/// How long the leader waits at the end for the ranks on other hosts to take the stop.
const STOP_WAIT: Duration = Duration::from_secs(3);

/// A rank's numbers from its last report.
#[derive(Debug, Clone, PartialEq)]
pub struct RankReport {
    /// The rank.
    pub rank: u32,
    /// Its process id.
    pub pid: u32,
    /// Its host.
    pub host: String,
    /// Frames of each minibatch step it computed.
    pub rows_per_step: f64,
    /// Seconds computing its shards in the iteration.
    pub compute_s: f64,
    /// Seconds in the gradient exchange in the iteration.
    pub exchange_s: f64,
}

/// How a learner group is laid out.
#[derive(Debug, Clone)]
pub struct GroupShape {
    /// Ranks, the leader included.
    pub ranks: usize,
    /// Of those, ranks that join from other hosts (`skein learner-rank --remote`).
    pub remote: usize,
    /// Where the group talks over Zenoh (tls/ADDR:PORT, the leader listening); `None`:
    /// over this host's shared memory (every rank local).
    pub listen: Option<String>,
    /// How that link is secured (its flags are passed on to the local ranks).
    pub link: crate::bridge::LinkArgs,
    /// Learner threads of each.
    pub threads: usize,
    /// How long any wait of the exchange may take before the rank waited for is lost.
    pub timeout: Duration,
}

/// Rank 0's side of the group.
pub struct LearnerGroup {
    _node: Node<Svc>,
    run: String,
    run_hash: u64,
    /// The config for ranks on this host (shared memory; over Zenoh a rank gets it when it
    /// joins).
    config_pub: Option<Publisher<Svc, [u8], ()>>,
    exchange: Exchange,
    /// The ranks of the next job's chain, the leader first.
    members: Vec<u32>,
    /// Ranks holding the leader's state (their last update ran to its end).
    synced: Vec<bool>,
    shape: GroupShape,
    /// The last iteration's reports, by rank (the leader's own included).
    pub reports: BTreeMap<u32, RankReport>,
}

impl LearnerGroup {
    /// Starts ranks 1..shape.ranks of run `run` on this host with the config `config_toml`
    /// (the leader's, with the shards and threads of the group) and waits until each is
    /// ready; `counts` are the networks' parameter counts and `max_job_words` the largest
    /// job's words (the state and a whole batch).
    pub fn start(
        run: &str,
        config_toml: &str,
        shape: GroupShape,
        mappo: &Mappo,
        max_job_words: usize,
    ) -> anyhow::Result<Self> {
        anyhow::ensure!(
            (2..=MAX_RANKS).contains(&shape.ranks),
            "--learners {}: a learner group has 2 to {MAX_RANKS} ranks (1 is a lone learner)",
            shape.ranks
        );
        anyhow::ensure!(
            shape.remote < shape.ranks && (shape.remote == 0 || shape.listen.is_some()),
            "a learner group of {} ranks with {} on other hosts: they join at --learner-listen",
            shape.ranks,
            shape.remote
        );
        let run_hash = wire::run_hash(run);
        let node = group_node(&rank_node_name(run, 0))?;
        // Resources of a killed group of this run go first.
        let _ = wire::scan(run);
        let (na, nc) = mappo.parameter_counts();
        let (link, config_pub): (Box<dyn GroupLink>, _) = match &shape.listen {
            Some(listen) => {
                let security = shape.link.security("--learner-listen", listen)?;
                (Box::new(NetLink::lead(run, listen, &security, shape.ranks, shape.timeout, config_toml)?), None)
            }
            None => {
                let services = GroupServices::open_or_create(&node, run, shape.ranks)?;
                let config_pub = services
                    .config
                    .publisher_builder()
                    .initial_max_slice_len(config_toml.len())
                    .create()
                    .context("the group's config publisher")?;
                let s = config_pub.loan_slice_uninit(config_toml.len()).context("cannot loan the config sample")?;
                s.write_from_slice(config_toml.as_bytes()).send().context("cannot publish the group's config")?;
                (Box::new(ShmLink::new(&services, run, 0, na + nc, max_job_words)?), Some(config_pub))
            }
        };
        let mut exchange = Exchange::new(link, run_hash, 0, (na, nc), shape.timeout);
        let local = shape.ranks - shape.remote;
        let mut sup = Supervisor::new(run, Attach::PipedOwnGroup).with_notices_shown().of_ranks(
            shape.ranks,
            shape.threads,
            shape.timeout,
            shape.listen.as_deref().map(|l| (local_endpoint(l), shape.link.to_args())),
        );
        for r in 1..local as u32 {
            sup.spawn(r)?;
        }
        exchange.local_ranks = Some(sup);
        let mut group = LearnerGroup {
            _node: node,
            run: run.to_string(),
            run_hash,
            config_pub,
            exchange,
            members: (0..shape.ranks as u32).collect(),
            synced: vec![false; shape.ranks],
            shape: shape.clone(),
            reports: BTreeMap::new(),
        };
        group.synced[0] = true;
        if let Some(listen) = &shape.listen
            && shape.remote > 0
        {
            tracing::info!(
                "skein train: waiting for {} learner rank(s) from other hosts: start each with `skein learner-rank \
                 --run {run} --remote {listen}` (ADDR as that host reaches this one)",
                shape.remote
            );
        }
        group.wait_ready()?;
        tracing::info!(
            "skein train: a learner group of {} ranks x {} threads ({} on other hosts; {} shards per minibatch)",
            shape.ranks,
            shape.threads,
            shape.remote,
            mappo.shard_count()
        );
        Ok(group)
    }

    /// The ranks' pids, by rank (the leader's own at 0).
    pub fn pids(&self) -> Vec<(u32, u32)> {
        let mut out = vec![(0, std::process::id())];
        if let Some(sup) = &self.exchange.local_ranks {
            out.extend(self.members.iter().skip(1).filter_map(|&r| Some((r, sup.pid(r)?))));
        }
        out
    }

    /// Minibatch steps of the last update.
    pub fn steps_per_update(&self) -> u64 {
        self.exchange.steps
    }

    /// The ranks of the next iteration's chain.
    pub fn members(&self) -> &[u32] {
        &self.members
    }

    /// Waits for every rank's ready report.
    fn wait_ready(&mut self) -> anyhow::Result<()> {
        let t0 = Instant::now();
        let wait = if self.shape.remote > 0 { JOIN_WAIT } else { START_WAIT };
        let mut ready = vec![false; self.shape.ranks];
        ready[0] = true;
        while !ready.iter().all(|&r| r) {
            // A late subscriber gets the config's history only when the publisher
            // looks at its connections.
            if let Some(p) = &self.config_pub {
                let _ = p.update_connections();
            }
            while let Some(d) = self.exchange.link.receive_done()? {
                if d.magic == GROUP_MAGIC
                    && d.run == self.run_hash
                    && d.iteration == 0
                    && let Some(r) = ready.get_mut(d.rank as usize)
                {
                    *r = true;
                }
            }
            if let Some(sup) = &mut self.exchange.local_ranks
                && let Some((r, status)) = sup.reap().into_iter().next()
            {
                bail!("learner rank {r} exited while starting ({status}); its lines above say why");
            }
            // A rank from another host that left before the group started (its process
            // ended, its link was cut): its seat goes to the next rank that joins.
            for r in self.exchange.link.gone() {
                if let Some(was_ready) = ready.get_mut(r as usize)
                    && self.exchange.link.reopen_seat(r)
                {
                    *was_ready = false;
                    tracing::warn!(
                        "skein train: learner rank {r} left before the group started (its process ended or its link \
                         was cut); its seat is open again for the next `skein learner-rank --remote`"
                    );
                }
            }
            if t0.elapsed() > wait {
                let missing: Vec<usize> = (0..ready.len()).filter(|&r| !ready[r]).collect();
                bail!("learner ranks {missing:?} did not report ready within {wait:?}");
            }
            if shared::services::stop_requested() {
                bail!("interrupted while the learner group started");
            }
            self.exchange.sleep(Duration::from_millis(20));
        }
        Ok(())
    }

    /// One iteration's update of `batch` by the group, on the caller's pool (the
    /// leader's learner threads): the job out, the leader's part of the chain, the
    /// reports in and checked.
    pub fn update(&mut self, mappo: &mut Mappo, batch: &Batch, it: u64) -> anyhow::Result<(StepStats, StepStats)> {
        let t0 = Instant::now();
        self.publish_job(mappo, batch, it)?;
        let members = self.members.clone();
        self.exchange.begin(it, &members)?;
        let k = mappo.shard_count();
        let mine = crate::algo::mappo::ShardChain::shards(&self.exchange, k).len();
        let stats = mappo.update_in(&batch.rows(), &mut self.exchange)?;
        let exchange_s = self.exchange.exchange_s;
        if let Some(lost) = &self.exchange.lost {
            tracing::warn!(
                "skein train: iteration {it}: the learner group lost rank {} ({}); the leader computed the rest of the \
                 iteration itself",
                lost.rank,
                lost.why
            );
        }
        let hash = job::state_hash(mappo);
        let mb = mappo.minibatch_size().min(batch.frames) as f64;
        self.reports.clear();
        self.reports.insert(
            0,
            RankReport {
                rank: 0,
                pid: std::process::id(),
                host: shared::stats::host_name(),
                rows_per_step: mb * mine as f64 / k as f64,
                compute_s: t0.elapsed().as_secs_f64() - exchange_s,
                exchange_s,
            },
        );
        self.collect_reports(it, hash, &members)?;
        Ok(stats)
    }

    /// Publishes iteration `it`'s job: the leader's state if any rank of the chain needs
    /// it, then the batch's rows.
    fn publish_job(&mut self, mappo: &Mappo, batch: &Batch, it: u64) -> anyhow::Result<()> {
        if self.members.len() == 1 {
            return Ok(());
        }
        let sync = self.members.iter().any(|&r| !self.synced[r as usize]);
        let rows = batch.rows();
        let words = if sync { job::state_words(mappo) } else { 0 } + job::rows_words(mappo, batch.frames);
        let mut ranks = [0u32; MAX_RANKS];
        ranks[..self.members.len()].copy_from_slice(&self.members);
        let mut rng = [0u8; RNG_BYTES];
        let rng_len = job::encode_rng(&mappo.rng, &mut rng)?;
        let header = JobHeader {
            magic: GROUP_MAGIC,
            run: self.run_hash,
            iteration: it,
            frames: batch.frames as u64,
            sync: sync as u32,
            stop: 0,
            members: self.members.len() as u32,
            rng_len: rng_len as u32,
            ranks,
            adam_t: [mappo.actor_opt.t, mappo.critic_opt.t],
            rng,
        };
        self.exchange.link.send_job(header, words, &mut |out| job::write(zeroed(out), mappo, &rows, sync))
    }

    /// Reads the reports of iteration `it` from the chain's `members` (the leader's state
    /// hash is `hash`), drops the ranks that did not report in time, and checks the others'
    /// hashes.
    fn collect_reports(&mut self, it: u64, hash: u64, members: &[u32]) -> anyhow::Result<()> {
        let t0 = Instant::now();
        let mut got: BTreeMap<u32, Done> = BTreeMap::new();
        let want = members.len() - 1;
        while got.len() < want && t0.elapsed() < self.shape.timeout {
            while let Some(d) = self.exchange.link.receive_done()? {
                if d.magic == GROUP_MAGIC && d.run == self.run_hash && d.iteration == it && members.contains(&d.rank) {
                    got.insert(d.rank, d);
                }
            }
            if got.len() < want {
                if let Some(sup) = &mut self.exchange.local_ranks {
                    for (r, status) in sup.reap() {
                        if members.contains(&r) && !got.contains_key(&r) {
                            tracing::warn!("skein train: learner rank {r} exited ({status})");
                            self.drop_rank(r);
                        }
                    }
                }
                for r in self.exchange.link.gone() {
                    if members.contains(&r) && !got.contains_key(&r) && self.members.contains(&r) {
                        tracing::warn!("skein train: learner rank {r}'s link is gone (cut, or its process ended)");
                        self.drop_rank(r);
                    }
                }
                if members.iter().skip(1).all(|r| got.contains_key(r) || !self.members.contains(r)) {
                    break;
                }
                self.exchange.sleep(Duration::from_millis(5));
            }
        }
        for (r, verdict) in judge(it, hash, members, &got)? {
            match verdict {
                Verdict::Silent => {
                    if self.members.contains(&r) {
                        tracing::warn!(
                            "skein train: learner rank {r} did not report iteration {it} within {:?}; the group goes \
                             on without it",
                            self.shape.timeout
                        );
                        self.drop_rank(r);
                    }
                }
                Verdict::Failed(why) => {
                    tracing::warn!("skein train: learner rank {r} failed iteration {it}: {why}; it is synced next");
                    self.synced[r as usize] = false;
                }
                Verdict::Agrees(report) => {
                    self.synced[r as usize] = true;
                    self.reports.insert(r, report);
                }
            }
        }
        if self.members.len() < members.len() {
            tracing::warn!(
                "skein train: the learner group is now ranks {:?}: each minibatch's shards are re-split over them",
                self.members
            );
        }
        Ok(())
    }

    /// Leaves rank `r` out of every later chain (and kills it if it is local).
    fn drop_rank(&mut self, r: u32) {
        self.members.retain(|&m| m != r);
        self.synced[r as usize] = false;
        if let Some(sup) = &mut self.exchange.local_ranks {
            sup.kill(r);
        }
        clean_dead_nodes(&self.run);
    }

    /// Tells every rank to stop and waits for the local ones (killing those that hang).
    pub fn stop(mut self) {
        let stop = JobHeader { run: self.run_hash, stop: 1, ..JobHeader::default() };
        let _ = self.exchange.link.send_job(stop, 0, &mut |_| ());
        if let Some(mut sup) = self.exchange.local_ranks.take() {
            sup.stop(Duration::from_secs(5), "skein train", || std::thread::sleep(Duration::from_millis(10)));
        }
        // Ranks on other hosts: the stop reaches them before this process (and its
        // session) goes; each leaves as it takes it, and its token goes with it.
        let local = self.shape.ranks - self.shape.remote;
        let mut remote: Vec<u32> = self.members.iter().copied().filter(|&r| r as usize >= local).collect();
        let t0 = Instant::now();
        while !remote.is_empty() && t0.elapsed() < STOP_WAIT {
            let gone = self.exchange.link.gone();
            remote.retain(|r| !gone.contains(r));
            self.exchange.sleep(Duration::from_millis(20));
        }
    }
}

/// What the leader makes of one rank's report of an iteration.
#[derive(Debug, Clone, PartialEq)]
enum Verdict {
    /// No report in time: the rank is dropped.
    Silent,
    /// Its update failed part-way (the reason): it stays, and is synced next.
    Failed(String),
    /// Its state hash is the leader's: what it reported.
    Agrees(RankReport),
}

/// The verdict on each rank of the chain `members` but the leader, from the reports
/// `got` of iteration `it`; an error where a rank's state hash is not the leader's
/// `hash` (a replica that diverged stops the run, naming it).
fn judge(it: u64, hash: u64, members: &[u32], got: &BTreeMap<u32, Done>) -> anyhow::Result<Vec<(u32, Verdict)>> {
    let mut out = Vec::new();
    for &r in members.iter().skip(1) {
        let verdict = match got.get(&r) {
            None => Verdict::Silent,
            Some(d) if d.ok == 0 => Verdict::Failed(d.reason()),
            Some(d) if d.hash != hash => bail!(
                "learner rank {r}'s state after iteration {it} differs from the leader's (hash {:016x}, the leader's \
                 {hash:016x}): the group's replicas diverged, so the run stops; its last checkpoint resumes it",
                d.hash
            ),
            Some(d) => Verdict::Agrees(RankReport {
                rank: r,
                pid: d.pid,
                host: d.host(),
                rows_per_step: d.rows_per_step,
                compute_s: d.compute_s,
                exchange_s: d.exchange_s,
            }),
        };
        out.push((r, verdict));
    }
    Ok(out)
}

/// Where this host's ranks reach a leader listening on `listen`: the same address, or
/// the loopback one where it listens on every address.
pub fn local_endpoint(listen: &str) -> String {
    let Some((proto, rest)) = listen.split_once('/') else { return listen.to_string() };
    match rest.rsplit_once(':') {
        Some(("0.0.0.0", port)) => format!("{proto}/127.0.0.1:{port}"),
        Some(("[::]", port)) => format!("{proto}/[::1]:{port}"),
        _ => listen.to_string(),
    }
}

/// Removes the resources of run `run`'s dead nodes on this host (a killed rank's ports).
fn clean_dead_nodes(run: &str) {
    let prefix = format!("skein-{run}-");
    let _ = Node::<Svc>::list(iceoryx2::config::Config::global_config(), |state| {
        if let NodeState::Dead(view) = state
            && view.details().as_ref().is_some_and(|d| d.name().as_str().starts_with(&prefix))
        {
            let _ = view.try_remove_stale_resources();
        }
        CallbackProgression::Continue
    });
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::group::rank::report;

    fn done(rank: u32, hash: u64) -> Done {
        Done { hash, ..report(7, rank, 3) }
    }

    /// A rank whose state hash differs from the leader's stops the run, naming the rank
    /// and the iteration; the others are judged by their reports.
    #[test]
    fn a_replica_that_diverged_stops_the_run_naming_its_rank() {
        let got: BTreeMap<u32, Done> = [(1, done(1, 42)), (2, done(2, 41))].into();
        let e = judge(3, 42, &[0, 1, 2], &got).unwrap_err().to_string();
        assert!(e.contains("learner rank 2's state after iteration 3 differs"), "{e}");
        let got: BTreeMap<u32, Done> = [(1, done(1, 42)), (3, Done { ok: 0, ..done(3, 0) }.with_reason("why"))].into();
        let v = judge(3, 42, &[0, 1, 2, 3], &got).unwrap();
        assert!(matches!(v[0], (1, Verdict::Agrees(RankReport { rank: 1, .. }))), "{v:?}");
        assert_eq!(v[1], (2, Verdict::Silent));
        assert_eq!(v[2], (3, Verdict::Failed("why".into())));
    }
}
