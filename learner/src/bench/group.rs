//! `skein bench learner-group`: one iteration's update (the `epochs` passes of
//! minibatch steps that are ~99% of a paper iteration) by a learner group of 2 ranks x 1
//! core over iceoryx2 (and with `--zenoh`, over Zenoh between two network namespaces
//! with `--delay-ms` of added latency each way), against 1 learner x 1 core and 1
//! learner x 2 threads, on one batch collected for real. Each rank is pinned to its own
//! core (`taskset`); the group and the lone core use the same shards, and the bench
//! checks they end with the same weights.

use crate::algo::mappo::{Batch, Mappo};
use crate::bench::sim::median;
use crate::bridge::netns::VethPair;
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
    /// Also time the group over Zenoh, the second rank in a network namespace of its own
    /// joined by a veth pair (root, iproute2, tc).
    #[arg(long)]
    pub zenoh: bool,
    /// With --zenoh: milliseconds of latency `tc netem` adds on each end of the link.
    #[arg(long, default_value_t = 0.2, requires = "zenoh")]
    pub delay_ms: f64,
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
    /// With --zenoh: the same group over Zenoh between two namespaces.
    #[serde(skip_serializing_if = "Option::is_none")]
    zenoh: Option<ZenohResult>,
}

#[derive(Serialize)]
struct ZenohResult {
    /// Latency asked for on each end of the veth link (ms).
    delay_ms: f64,
    /// Whether `tc netem` added it (false: this kernel has no netem, and the link had none).
    netem: bool,
    /// Median seconds of one update, 2 ranks x 1 core over Zenoh, as measured.
    two_ranks_s: f64,
    /// The same with the delay: measured with netem, else the measurement plus the
    /// model's 2 x delay per minibatch step.
    two_ranks_with_delay_s: f64,
    /// one_core_s / two_ranks_with_delay_s (target >= 1.6 with 0.2 ms).
    speedup_vs_one_core: f64,
    /// The leader's exchange per update (s) and per minibatch step (us).
    leader_exchange_s: f64,
    leader_exchange_us_per_step: f64,
    /// The other rank's exchange per update (s).
    rank1_exchange_s: f64,
    same_weights_as_one_learner: bool,
}

/// Medians of a group's timed updates: update s, the leader's and rank 1's exchange s.
struct Timed {
    update_s: f64,
    leader_exchange_s: f64,
    rank1_exchange_s: f64,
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
    let words = crate::group::job::state_words(&probe) + crate::group::job::rows_words(&probe, batch.frames);
    let shm = time_group(&cfg, &batch, n, words, None);
    let net =
        if args.zenoh && shm.is_ok() { Some(time_over_zenoh(&cfg, &batch, n, words, args.delay_ms)) } else { None };
    pin(me, &format!("0-{}", cores - 1))?;
    let (shm, leader_m) = shm?;
    let steps = cfg.mappo.epochs * (batch.frames / cfg.mappo.minibatch_size.min(batch.frames));
    let (oc, tt) = (median(one_core), median(two_threads));
    let zenoh = match net {
        Some(r) => {
            let (t, m, netem) = r?;
            // Without netem: the delay's share as the cost model has it, 2 hops a step.
            let with_delay = t.update_s + if netem { 0.0 } else { 2.0 * args.delay_ms * 1e-3 * steps as f64 };
            Some(ZenohResult {
                delay_ms: args.delay_ms,
                netem,
                two_ranks_s: t.update_s,
                two_ranks_with_delay_s: with_delay,
                speedup_vs_one_core: oc / with_delay,
                leader_exchange_s: t.leader_exchange_s,
                leader_exchange_us_per_step: t.leader_exchange_s / steps as f64 * 1e6,
                rank1_exchange_s: t.rank1_exchange_s,
                same_weights_as_one_learner: same_weights(&lone_m, &m),
            })
        }
        None => None,
    };
    let (na, nc) = probe.parameter_counts();
    let same = same_weights(&lone_m, &leader_m);
    let (tr, lx) = (shm.update_s, shm.leader_exchange_s);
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
        rank1_exchange_s: shm.rank1_exchange_s,
        leader_exchange_us_per_step: lx / steps as f64 * 1e6,
        same_weights_as_one_learner: same,
        zenoh,
    };
    if args.json {
        println!("{}", serde_json::to_string(&res)?);
    } else {
        println!(
            "learner group, {} frames, {steps} steps per update: 1 core {oc:.2} s, 1 x 2 threads {tt:.2} s, 2 ranks x 1 core \
             {tr:.2} s ({:.2}x one core, {:.2} of 2 threads); exchange {:.0} us per step; same weights: {same}",
            batch.frames, res.speedup_vs_one_core, res.ratio_vs_two_threads, res.leader_exchange_us_per_step
        );
        if let Some(z) = &res.zenoh {
            println!(
                "over Zenoh between two namespaces: {:.2} s measured{}, {:.2} s with +{} ms each way ({:.2}x one core); \
                 exchange {:.0} us per step; same weights: {}",
                z.two_ranks_s,
                if z.netem { " with netem" } else { " (no netem in this kernel)" },
                z.two_ranks_with_delay_s,
                z.delay_ms,
                z.speedup_vs_one_core,
                z.leader_exchange_us_per_step,
                z.same_weights_as_one_learner
            );
        }
    }
    anyhow::ensure!(same, "the group's weights differ from one learner's with the same shards");
    anyhow::ensure!(
        res.zenoh.as_ref().is_none_or(|z| z.same_weights_as_one_learner),
        "the group's weights over Zenoh differ from one learner's with the same shards"
    );
    Ok(())
}

/// Whether two learners hold the same weights, bit for bit.
fn same_weights(a: &Mappo, b: &Mappo) -> bool {
    let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
    bits(&a.actor.data) == bits(&b.actor.data) && bits(&a.critic.data) == bits(&b.critic.data)
}

/// `n` timed updates of `batch` by a fresh group of 2 ranks: the leader in this process
/// (pinned to core 0 by the caller), rank 1 pinned to core 1. `net`: over Zenoh, the
/// leader listening on the endpoint and rank 1 already started (its pid).
fn time_group(
    cfg: &Config,
    batch: &Batch,
    n: usize,
    words: usize,
    net: Option<(String, u32)>,
) -> anyhow::Result<(Timed, Mappo)> {
    let run = format!("bench-group-{}", std::process::id());
    let shape = GroupShape {
        ranks: 2,
        remote: net.is_some() as usize,
        listen: net.as_ref().map(|(e, _)| e.clone()),
        // The bench's own veth pair: nobody else is on it.
        link: crate::bridge::LinkArgs { tls_dir: None, insecure: true },
        threads: 1,
        timeout: Duration::from_secs(30),
    };
    let mut leader_m = Mappo::new(cfg)?;
    let mut group = LearnerGroup::start(&run, &cfg.to_toml()?, shape, &leader_m, words)?;
    let rank1 = match &net {
        Some((_, pid)) => *pid,
        None => group.pids().into_iter().find(|(r, _)| *r == 1).map(|(_, p)| p).context("rank 1 has no process")?,
    };
    pin(rank1, "1")?;
    let pool = rayon::ThreadPoolBuilder::new().num_threads(1).build()?;
    let (mut updates, mut lead_x, mut rank_x) = (Vec::new(), Vec::new(), Vec::new());
    let result = pool.install(|| -> anyhow::Result<()> {
        for it in 1..=n as u64 {
            let t = Instant::now();
            group.update(&mut leader_m, batch, it)?;
            updates.push(t.elapsed().as_secs_f64());
            lead_x.push(group.reports.get(&0).map_or(f64::NAN, |r| r.exchange_s));
            rank_x.push(group.reports.get(&1).map_or(f64::NAN, |r| r.exchange_s));
        }
        anyhow::ensure!(group.members().len() == 2, "the group lost rank 1 during the bench");
        Ok(())
    });
    group.stop();
    result?;
    let timed =
        Timed { update_s: median(updates), leader_exchange_s: median(lead_x), rank1_exchange_s: median(rank_x) };
    Ok((timed, leader_m))
}

/// [`time_group`] over Zenoh: rank 1 in a network namespace of its own, `delay_ms` of
/// latency on each end of the veth link.
/// Also whether netem added the delay.
fn time_over_zenoh(
    cfg: &Config,
    batch: &Batch,
    n: usize,
    words: usize,
    delay_ms: f64,
) -> anyhow::Result<(Timed, Mappo, bool)> {
    crate::usage_ensure!(
        delay_ms.is_finite() && (0.0..=1000.0).contains(&delay_ms),
        "--delay-ms {delay_ms}: expected 0 to 1000"
    );
    let pair = VethPair::create("lg", false).map_err(|e| anyhow::anyhow!("the bench's namespace (needs root): {e}"))?;
    let mut netem = false;
    if delay_ms > 0.0 {
        match pair.delay(delay_ms) {
            Ok(()) => netem = true,
            // A kernel built without sch_netem: measured without the delay, and the
            // delay's share added by the cost model (2 hops per step with 2 ranks).
            Err(e) if e.contains("unknown") => {
                tracing::warn!("skein bench: this kernel has no netem ({e}); the link gets no added latency")
            }
            Err(e) => anyhow::bail!("tc netem: {e}"),
        }
    }
    let endpoint = format!("tcp/{}:{}", pair.ip_a, 17_000 + std::process::id() % 20_000);
    let run = format!("bench-group-{}", std::process::id());
    let exe = std::env::current_exe().context("cannot find the skein binary")?;
    let mut rank = pair
        .command(false, &exe)
        .args(["learner-rank", "--run", &run, "--remote", &endpoint, "--rank", "1", "--threads", "1", "--insecure"])
        .stdout(std::process::Stdio::null())
        .spawn()
        .context("cannot start learner rank 1 in the namespace")?;
    let out = time_group(cfg, batch, n, words, Some((endpoint, rank.id())));
    if out.is_err() {
        let _ = rank.kill();
    }
    let _ = rank.wait();
    out.map(|(t, m)| (t, m, netem))
}
