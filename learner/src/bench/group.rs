//! `skein bench learner-group`: one iteration's update (the `epochs` passes of
//! minibatch steps that are ~99% of a paper iteration) by a learner group of 2 ranks x 1
//! core over iceoryx2, against 1 learner x 1 core and 1 learner x 2 threads, on one
//! batch collected for real. Each rank is pinned to its own core (`taskset`); the group
//! and the lone core use the same shards, and the bench checks they end with the same
//! weights.

use crate::algo::mappo::{Batch, Mappo};
use crate::bench::sim::median;
use crate::group::{GroupShape, LearnerGroup};
use crate::usage::ConfigArgs;
use actor::Collector;
use anyhow::Context;
use serde::Serialize;
use shared::config::Config;
use shared::rollout::Chunk;
use std::process::Command;
use std::time::{Duration, Instant};

/// Options of `skein bench learner-group`.
#[derive(Debug, clap::Args)]
pub struct BenchGroupArgs {
    #[command(flatten)]
    pub config: ConfigArgs,
    /// Timed updates per layout; the median is reported.
    #[arg(long, default_value_t = 3)]
    pub iterations: usize,
    /// Print one JSON object instead of a summary.
    #[arg(long)]
    pub json: bool,
}

#[derive(Serialize)]
struct GroupResult {
    bench: &'static str,
    cpu: String,
    frames_per_batch: usize,
    minibatch_steps_per_update: usize,
    /// Bytes one rank passes on per minibatch step (both networks' gradients, f32).
    exchange_bytes_per_step: usize,
    iterations: usize,
    /// Median seconds of one update, 1 learner x 1 core (pinned), the group's shards.
    one_core_s: f64,
    /// The same, 1 learner x 2 threads (unpinned), the same shards.
    two_threads_s: f64,
    /// The same, 2 ranks x 1 core each (pinned) over iceoryx2.
    two_ranks_s: f64,
    /// one_core_s / two_ranks_s (target >= 1.8).
    speedup_vs_one_core: f64,
    /// two_ranks_s / two_threads_s (target <= 1.10).
    ratio_vs_two_threads: f64,
    /// The leader's seconds in the exchange per update (waiting, folding, passing on).
    leader_exchange_s: f64,
    /// The other rank's.
    rank1_exchange_s: f64,
    /// Microseconds of exchange per minibatch step, the leader's.
    leader_exchange_us_per_step: f64,
    /// Whether the group's weights after its updates equal the lone core's, bit for bit.
    same_weights_as_one_learner: bool,
}

/// Pins every thread of process `pid` to `cpus` (a taskset list).
fn pin(pid: u32, cpus: &str) -> anyhow::Result<()> {
    let out = Command::new("taskset")
        .args(["-a", "-p", "-c", cpus, &pid.to_string()])
        .output()
        .context("cannot run taskset (util-linux)")?;
    anyhow::ensure!(out.status.success(), "taskset -apc {cpus} {pid}: {}", String::from_utf8_lossy(&out.stderr));
    Ok(())
}

/// A batch of `cfg`'s frames collected in this process with an untrained policy.
fn collect_batch(cfg: &Config) -> anyhow::Result<(Mappo, Batch)> {
    let steps = cfg.train.frames_per_batch / cfg.train.n_envs;
    let mut collector = Collector::new(cfg, 0..cfg.train.n_envs as u64, steps)?;
    let mut mappo = Mappo::new(cfg)?;
    let layout = collector.chunk_layout();
    let mut chunk = vec![0f32; layout.len()];
    collector.collect(mappo.policy(), &mut chunk)?;
    let batch = mappo.prepare(&[Chunk { layout, data: &chunk, sampled_in: mappo.precision(), lag: 0 }])?;
    Ok((mappo, batch))
}

/// Seconds of each of `n` updates of a fresh learner of `cfg` on `batch`, on `threads`.
fn lone(cfg: &Config, batch: &Batch, n: usize, threads: usize) -> anyhow::Result<(Vec<f64>, Mappo)> {
    let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build()?;
    let mut m = Mappo::new(cfg)?;
    let times = pool.install(|| -> anyhow::Result<Vec<f64>> {
        (0..n)
            .map(|_| {
                let t = Instant::now();
                m.update(batch)?;
                Ok(t.elapsed().as_secs_f64())
            })
            .collect()
    })?;
    Ok((times, m))
}

/// Runs the benchmark.
pub fn run(args: &BenchGroupArgs) -> anyhow::Result<()> {
    crate::usage_ensure!(args.iterations >= 1, "--iterations must be >= 1");
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    crate::usage_ensure!(cores >= 2, "the learner-group bench pins 2 ranks to 2 cores; this machine has {cores}");
    let mut cfg = args.config.resolve()?;
    cfg.train.learner_threads = 1;
    if cfg.train.learner_shards == 0 {
        cfg.train.learner_shards = 2;
    }
    let (probe, batch) = collect_batch(&cfg)?;
    let me = std::process::id();
    let n = args.iterations;
    // 1 learner x 2 threads, unpinned.
    let (two_threads, _) = lone(&cfg, &batch, n, 2)?;
    pin(me, "0")?;
    let (one_core, lone_m) = lone(&cfg, &batch, n, 1)?;
    // 2 ranks x 1 core: the leader here on core 0, rank 1 on core 1.
    let run = format!("bench-group-{me}");
    let shape = GroupShape { ranks: 2, threads: 1, timeout: Duration::from_secs(30) };
    let words = crate::group::job::state_words(&probe) + crate::group::job::rows_words(&probe, batch.frames);
    let mut leader_m = Mappo::new(&cfg)?;
    let mut group = LearnerGroup::start(&run, &cfg.to_toml()?, shape, &leader_m, words)?;
    let rank1 = group.pids().into_iter().find(|(r, _)| *r == 1).map(|(_, p)| p).context("rank 1 has no process")?;
    pin(rank1, "1")?;
    let pool = rayon::ThreadPoolBuilder::new().num_threads(1).build()?;
    let mut two_ranks = Vec::with_capacity(n);
    let (mut lead_x, mut rank_x) = (Vec::new(), Vec::new());
    let result = pool.install(|| -> anyhow::Result<()> {
        for it in 1..=n as u64 {
            let t = Instant::now();
            group.update(&mut leader_m, &batch, it)?;
            two_ranks.push(t.elapsed().as_secs_f64());
            lead_x.push(group.reports.get(&0).map_or(f64::NAN, |r| r.exchange_s));
            rank_x.push(group.reports.get(&1).map_or(f64::NAN, |r| r.exchange_s));
        }
        Ok(())
    });
    group.stop();
    pin(me, &format!("0-{}", cores - 1))?;
    result?;
    let steps = cfg.mappo.epochs * (batch.frames / cfg.mappo.minibatch_size.min(batch.frames));
    let (na, nc) = probe.parameter_counts();
    let same = lone_m.actor.data.iter().map(|x| x.to_bits()).eq(leader_m.actor.data.iter().map(|x| x.to_bits()))
        && lone_m.critic.data.iter().map(|x| x.to_bits()).eq(leader_m.critic.data.iter().map(|x| x.to_bits()));
    let (oc, tt, tr) = (median(one_core), median(two_threads), median(two_ranks));
    let lx = median(lead_x);
    let res = GroupResult {
        bench: "learner-group",
        cpu: crate::host::host_json(None)["cpu_model"].as_str().unwrap_or_default().to_string(),
        frames_per_batch: batch.frames,
        minibatch_steps_per_update: steps,
        exchange_bytes_per_step: 4 * (na + nc),
        iterations: n,
        one_core_s: oc,
        two_threads_s: tt,
        two_ranks_s: tr,
        speedup_vs_one_core: oc / tr,
        ratio_vs_two_threads: tr / tt,
        leader_exchange_s: lx,
        rank1_exchange_s: median(rank_x),
        leader_exchange_us_per_step: lx / steps as f64 * 1e6,
        same_weights_as_one_learner: same,
    };
    if args.json {
        println!("{}", serde_json::to_string(&res)?);
    } else {
        println!(
            "learner group, {} frames, {steps} steps per update: 1 core {oc:.2} s, 1 x 2 threads {tt:.2} s, 2 ranks x 1 core \
             {tr:.2} s ({:.2}x one core, {:.2} of 2 threads); exchange {:.0} us per step; same weights: {same}",
            batch.frames, res.speedup_vs_one_core, res.ratio_vs_two_threads, res.leader_exchange_us_per_step
        );
    }
    anyhow::ensure!(same, "the group's weights differ from one learner's with the same shards");
    Ok(())
}
