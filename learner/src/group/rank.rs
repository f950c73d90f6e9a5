//! A rank of a learner group other than the leader: `skein learner-rank`, started by the
//! leader (`skein train --learners N`). It builds the networks from the group's config,
//! reports ready, then for each job: takes the leader's state where the job syncs, reads
//! the batch's rows in place, runs the update as one rank of the chain and reports the
//! hash of its state. It exits on a stop job, when it is left out of a job's chain, when
//! the leader is gone, or on Ctrl-C / SIGTERM. On the leader's host it talks over shared
//! memory; from another host (`--remote tcp/LEADER:PORT`) over Zenoh, and the leader
//! gives it its rank, the group's size, the timeout and the config.

use super::exchange::Exchange;
use super::job;
use super::link::{GroupLink, JobMsg, ShmLink};
use super::net::NetLink;
use super::services::{Done, GROUP_MAGIC, GroupServices, JobHeader, REASON_BYTES, Svc, group_node, rank_node_name};
use crate::algo::mappo::{Mappo, ShardChain};
use anyhow::{Context, bail};
use iceoryx2::node::NodeView;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use shared::config::Config;
use shared::wire;
use std::time::{Duration, Instant};

/// How long a rank waits for the group's config at its start.
const CONFIG_WAIT: Duration = Duration::from_secs(30);
/// How often a rank waiting for a job looks whether the leader is still alive.
const LEADER_LOOK: Duration = Duration::from_millis(500);

/// What `skein learner-rank` is told.
#[derive(Debug, Clone)]
pub struct RankOptions {
    /// The run id.
    pub run: String,
    /// This rank (1..ranks); over the network `None` takes any free rank.
    pub rank: Option<u32>,
    /// Ranks in the group (over the network: the leader says).
    pub ranks: Option<usize>,
    /// Learner threads of this rank.
    pub threads: usize,
    /// How long an exchange wait may take (over the network: the leader says).
    pub timeout: Duration,
    /// The leader's endpoint (tls/HOST:PORT) where the group talks over Zenoh; `None`:
    /// over this host's shared memory.
    pub remote: Option<String>,
    /// How that link is secured.
    pub link: crate::bridge::LinkArgs,
    /// How long to wait for the leader at the start (over the network).
    pub join_timeout: Duration,
}

/// A report of `rank` with every field but the outcome's.
pub fn report(run_hash: u64, rank: u32, iteration: u64) -> Done {
    Done {
        magic: GROUP_MAGIC,
        run: run_hash,
        iteration,
        rank,
        ok: 1,
        hash: 0,
        compute_s: 0.0,
        exchange_s: 0.0,
        rows_per_step: 0.0,
        pid: std::process::id(),
        reason_len: 0,
        reason: [0; REASON_BYTES],
        host: shared::stats::host_bytes(&shared::stats::host_name()),
    }
}

/// A rank's place in its group: its number, the exchange timeout, the config, the
/// learner built from it, and the link.
struct Seat {
    rank: u32,
    timeout: Duration,
    cfg: Config,
    mappo: Mappo,
    link: Box<dyn GroupLink>,
}

/// Joins the group over this host's shared memory.
fn seat_here(opts: &RankOptions) -> anyhow::Result<(Seat, Node<Svc>)> {
    let ranks = opts.ranks.unwrap_or(0);
    crate::usage_ensure!(
        (2..=super::services::MAX_RANKS).contains(&ranks),
        "--learners {ranks}: a learner group has 2 to {} ranks (on one host, give --rank and --learners; from \
         another host, --remote)",
        super::services::MAX_RANKS
    );
    let rank = opts.rank.unwrap_or(0);
    crate::usage_ensure!(
        rank >= 1 && (rank as usize) < ranks,
        "--rank {rank}: a learner group of {ranks} has ranks 1 to {} besides its leader (0)",
        ranks - 1
    );
    let node = group_node(&rank_node_name(&opts.run, rank))?;
    let services = GroupServices::open_or_create(&node, &opts.run, ranks)?;
    let config_sub = services.config.subscriber_builder().create().context("the group's config subscriber")?;
    let cfg = receive_config(&config_sub, &opts.run)?;
    let mappo = Mappo::new(&cfg)?;
    let (na, nc) = mappo.parameter_counts();
    let link = ShmLink::new(&services, &opts.run, rank, na + nc, 0)?;
    Ok((Seat { rank, timeout: opts.timeout, cfg, mappo, link: Box::new(link) }, node))
}

/// Joins the group of the leader at `endpoint` over Zenoh.
fn seat_remote(opts: &RankOptions, endpoint: &str) -> anyhow::Result<Seat> {
    let security = opts.link.security("--remote", endpoint)?;
    let (link, joined) = NetLink::join(&opts.run, endpoint, &security, opts.rank, opts.join_timeout)?;
    tracing::info!(
        "skein learner-rank: rank {} of a group of {} at {endpoint} (run {})",
        joined.rank,
        joined.ranks,
        opts.run
    );
    let mappo = Mappo::new(&joined.config)?;
    Ok(Seat { rank: joined.rank, timeout: joined.timeout, cfg: joined.config, mappo, link: Box::new(link) })
}

/// Runs the rank until the group stops it; `Ok` on a stop job or Ctrl-C.
pub fn run(opts: &RankOptions) -> anyhow::Result<()> {
    shared::bridge::check_run_id(&opts.run)?;
    let (seat, _node) = match &opts.remote {
        Some(endpoint) => (seat_remote(opts, endpoint)?, None),
        None => {
            let (seat, node) = seat_here(opts)?;
            (seat, Some(node))
        }
    };
    let Seat { rank, timeout, cfg, mut mappo, link } = seat;
    let run_hash = wire::run_hash(&opts.run);
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(opts.threads.max(1))
        .build()
        .context("cannot start the rank's learner threads")?;
    let mut ex = Exchange::new(link, run_hash, rank, mappo.parameter_counts(), timeout);
    ex.link.send_done(report(run_hash, rank, 0)).context("cannot report ready")?;
    tracing::debug!("learner rank {rank}: ready ({} threads)", opts.threads);
    let mut synced = false;
    loop {
        let Some(job) = wait_job(&mut ex, run_hash)? else { return Ok(()) };
        let h: JobHeader = *job.header();
        if h.stop == 1 {
            return Ok(());
        }
        let members = &h.ranks[..(h.members as usize).min(h.ranks.len())];
        if !members.contains(&rank) {
            bail!("the leader left this rank out of iteration {}: the group went on without it", h.iteration);
        }
        let t0 = Instant::now();
        let mut outcome = || -> anyhow::Result<f64> {
            let words = job.payload();
            let mut at = 0;
            if h.sync == 1 {
                let rng = &h.rng[..(h.rng_len as usize).min(h.rng.len())];
                at = job::load_state(&mut mappo, words, h.adam_t, rng)?;
                synced = true;
            } else if !synced {
                bail!("iteration {}: a job without the leader's state for a rank that has none", h.iteration);
            }
            let rows = job::read_rows(&mappo, &words[at..], h.frames as usize)?;
            mappo.check_rows(&rows)?;
            ex.begin(h.iteration, members)?;
            let k = crate::algo::mappo::learner_shards(&cfg);
            let mine = ex.shards(k).len();
            pool.install(|| mappo.update_in(&rows, &mut ex))?;
            Ok(cfg.mappo.minibatch_size.min(rows.frames) as f64 * mine as f64 / k as f64)
        };
        let result = outcome();
        drop(job);
        let mut done = report(run_hash, rank, h.iteration);
        done.exchange_s = ex.exchange_s;
        done.compute_s = t0.elapsed().as_secs_f64() - ex.exchange_s;
        match result {
            Ok(rows) => {
                done.hash = job::state_hash(&mappo);
                done.rows_per_step = rows;
            }
            Err(e) => {
                // The state is part-way through an update: the leader syncs it next time.
                synced = false;
                tracing::warn!("learner rank {rank}: iteration {} failed: {e:#}", h.iteration);
                done = Done { ok: 0, ..done }.with_reason(&format!("{e:#}"));
            }
        }
        ex.link.send_done(done).context("cannot send the rank's report")?;
    }
}

/// The group's config, as the leader published it (history 1).
fn receive_config(sub: &Subscriber<Svc, [u8], ()>, run: &str) -> anyhow::Result<Config> {
    let origin = wire::service(run, "group-config");
    let t0 = Instant::now();
    loop {
        if let Some(s) = sub.receive().context("the group's config")? {
            let text = std::str::from_utf8(s.payload()).context("the group's config is not UTF-8")?;
            return Ok(Config::from_toml_str(text, &origin)?);
        }
        if t0.elapsed() > CONFIG_WAIT {
            bail!("no learner group of run {run} is running here (nothing on {origin} within {CONFIG_WAIT:?})");
        }
        if shared::services::stop_requested() {
            bail!("interrupted while waiting for the config of run {run}");
        }
        std::thread::sleep(Duration::from_millis(5));
    }
}

/// The next job of this run; `None` on Ctrl-C. Fails when the leader is gone.
fn wait_job(ex: &mut Exchange, run_hash: u64) -> anyhow::Result<Option<JobMsg>> {
    let mut last_look = Instant::now();
    loop {
        while let Some(s) = ex.link.receive_job()? {
            let h = s.header();
            if h.magic == GROUP_MAGIC && h.run == run_hash {
                return Ok(Some(s));
            }
            tracing::warn!("a job of another run or version on the group's service: ignored");
        }
        if shared::services::stop_requested() {
            return Ok(None);
        }
        if last_look.elapsed() >= LEADER_LOOK {
            last_look = Instant::now();
            if !ex.link.leader_alive() {
                bail!("the group's leader is gone (its process ended, or the link to it was cut)");
            }
        }
        ex.sleep(Duration::from_millis(50));
    }
}

/// Whether a live node is named `name` on this host.
pub fn node_alive(name: &str) -> bool {
    let mut alive = false;
    let _ = Node::<Svc>::list(iceoryx2::config::Config::global_config(), |state| {
        if let NodeState::Alive(view) = state
            && view.details().as_ref().is_some_and(|d| d.name().as_str() == name)
        {
            alive = true;
            return CallbackProgression::Stop;
        }
        CallbackProgression::Continue
    });
    alive
}
