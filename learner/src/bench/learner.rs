//! `skein bench learner-step`, `inference` and `collect`: the cost of one MAPPO
//! minibatch step and of one policy forward over a batch of envs, on real collected data.

use crate::algo::mappo::Mappo;
use crate::bench::sim::median;
use crate::usage::ConfigArgs;
use actor::Collector;
use anyhow::Context;
use serde::Serialize;
use shared::config::Precision;
use shared::model::Features;
use shared::model::dense::{BlockedPolicyWork, PolicyInput};
use shared::model::features::GraphArrays;
use shared::rollout::Chunk;
use std::time::Instant;

/// Options of the learner benchmarks.
#[derive(Debug, clap::Args)]
pub struct BenchLearnerArgs {
    #[command(flatten)]
    pub config: ConfigArgs,
    /// Timed repetitions; the median is reported.
    #[arg(long, default_value_t = 20)]
    pub steps: usize,
    /// Threads (learner-step: default `train.learner_threads` of the config; inference: 1).
    #[arg(long)]
    pub threads: Option<usize>,
    /// The networks' products (sets `train.precision`).
    #[arg(long, value_enum)]
    pub precision: Option<PrecisionArg>,
    /// Print one JSON object instead of a summary.
    #[arg(long)]
    pub json: bool,
}

/// `--precision`.
#[derive(Debug, Clone, Copy, clap::ValueEnum)]
pub enum PrecisionArg {
    F32,
    Bf16,
}

impl BenchLearnerArgs {
    /// The config, with `--precision` applied.
    fn config(&self) -> anyhow::Result<shared::config::Config> {
        let mut cfg = self.config.resolve()?;
        match self.precision {
            Some(PrecisionArg::F32) => cfg.train.precision = Precision::F32,
            Some(PrecisionArg::Bf16) => cfg.train.precision = Precision::Bf16,
            None => {}
        }
        Ok(cfg)
    }
}

/// The precision the products run in under `cfg` ("f32" or "bf16"), and oneDNN's
/// instruction set where it is loaded.
fn precision_of(cfg: &shared::config::Config) -> (&'static str, Option<String>) {
    let p = shared::model::dense::kernels::effective_precision(cfg.train.precision).name();
    (p, shared::model::dense::onednn::onednn().ok().map(|d| d.isa_name().to_string()))
}

fn pool(threads: usize) -> anyhow::Result<rayon::ThreadPool> {
    crate::usage_ensure!(threads >= 1, "--threads must be >= 1");
    Ok(rayon::ThreadPoolBuilder::new().num_threads(threads).build()?)
}

#[derive(Serialize)]
struct LearnerStepResult {
    bench: &'static str,
    frames_per_minibatch: usize,
    agents: usize,
    threads: usize,
    /// The precision the products ran in.
    precision: &'static str,
    /// oneDNN's instruction set, where it is loaded.
    onednn_isa: Option<String>,
    /// Median over the timed steps (ms).
    ms_per_step: f64,
    /// Mean over the timed steps (ms): it counts the steps that estimate the entropy
    /// (one per epoch's worth of steps), which the median passes over.
    ms_per_step_mean: f64,
    ms_per_step_min: f64,
    steps: usize,
}

/// One minibatch step of `mappo.minibatch_size` frames: forward, backward and Adam for
/// actor and critic.
pub fn learner_step(args: &BenchLearnerArgs) -> anyhow::Result<()> {
    crate::usage_ensure!(args.steps >= 1, "--steps must be >= 1");
    let mut cfg = args.config()?;
    if let Some(t) = args.threads {
        crate::usage_ensure!(t >= 1, "--threads must be >= 1");
        cfg.train.learner_threads = t;
    }
    let mb = cfg.mappo.minibatch_size;
    let steps_per_env = 20.min(mb);
    let envs = mb.div_ceil(steps_per_env);
    let threads = crate::algo::mappo::learner_threads(&cfg);
    let mut collector = Collector::new(&cfg, 0..envs as u64, steps_per_env)?;
    let mut mappo = Mappo::new(&cfg)?;
    let layout = collector.chunk_layout();
    let mut chunk = vec![0f32; layout.len()];
    collector.collect(mappo.policy(), &mut chunk)?;
    let batch = mappo.prepare(&[Chunk { layout, data: &chunk, sampled_in: mappo.precision(), lag: 0 }])?;
    let idx: Vec<u32> = (0..mb as u32).collect();
    // The steps estimate the entropy as an epoch's do (`Mappo::estimates_entropy`).
    let per_epoch = (cfg.train.frames_per_batch / mb).max(1);
    let times = pool(threads)?.install(|| -> anyhow::Result<Vec<f64>> {
        for i in 0..3 {
            mappo.minibatch_step(&batch, &idx, mappo.estimates_entropy(i % per_epoch))?;
        }
        let mut times = Vec::with_capacity(args.steps);
        for i in 0..args.steps {
            let t = Instant::now();
            mappo.minibatch_step(&batch, &idx, mappo.estimates_entropy(i % per_epoch))?;
            times.push(t.elapsed().as_secs_f64() * 1e3);
        }
        Ok(times)
    })?;
    let (precision, onednn_isa) = precision_of(&cfg);
    let res = LearnerStepResult {
        bench: "learner-step",
        frames_per_minibatch: mb,
        agents: layout.n_agents,
        threads,
        precision,
        onednn_isa,
        ms_per_step_min: times.iter().copied().fold(f64::INFINITY, f64::min),
        ms_per_step_mean: times.iter().sum::<f64>() / times.len() as f64,
        ms_per_step: median(times),
        steps: args.steps,
    };
    if args.json {
        println!("{}", serde_json::to_string(&res)?);
    } else {
        println!(
            "learner-step: {} frames x {} agents: {:.1} ms per minibatch step (median of {}, min {:.1}) on {} threads, {}",
            res.frames_per_minibatch,
            res.agents,
            res.ms_per_step,
            res.steps,
            res.ms_per_step_min,
            res.threads,
            res.precision
        );
    }
    Ok(())
}

#[derive(Serialize)]
struct InferenceResult {
    bench: &'static str,
    n_envs: usize,
    agents: usize,
    threads: usize,
    precision: &'static str,
    ms_per_forward: f64,
    frames_per_s: f64,
}

/// The policy forward for `train.n_envs` envs (features included), in the fixed-shape
/// blocks the collector uses.
pub fn inference(args: &BenchLearnerArgs) -> anyhow::Result<()> {
    crate::usage_ensure!(args.steps >= 1, "--steps must be >= 1");
    let cfg = args.config()?;
    let n_envs = cfg.train.n_envs;
    let envs = sim::VecEnv::new(&cfg.env, n_envs, cfg.train.seed)?;
    let mut out = sim::StepOutput::new(envs.layout());
    envs.observe(out.buffers())?;
    let mappo = Mappo::new(&cfg)?;
    let features = Features::new(&cfg.env);
    let threads = args.threads.unwrap_or(1);
    let (mut graph, mut work) = (GraphArrays::default(), BlockedPolicyWork::default());
    let policy = mappo.policy();
    let mut forward = || {
        features.build_into(n_envs, &out.obs, &out.pos, &out.vel, &out.adjacency, &out.agent_type, &mut graph);
        let input = PolicyInput { frames: n_envs, nodes: &graph.nodes, edges: &graph.edges, mask: &graph.mask };
        policy.net.forward_blocked(policy.params, &input, cfg.train.inference_block, &mut work);
    };
    let times = pool(threads)?.install(|| {
        forward();
        let mut times = Vec::with_capacity(args.steps);
        for _ in 0..args.steps {
            let t = Instant::now();
            forward();
            times.push(t.elapsed().as_secs_f64());
        }
        times
    });
    let s = median(times);
    let res = InferenceResult {
        bench: "inference",
        n_envs,
        agents: envs.layout().n_agents,
        threads,
        precision: precision_of(&cfg).0,
        ms_per_forward: s * 1e3,
        frames_per_s: n_envs as f64 / s,
    };
    if args.json {
        println!("{}", serde_json::to_string(&res)?);
    } else {
        println!(
            "inference: {} envs x {} agents: {:.2} ms per forward, {:.0} frames/s on {} threads",
            res.n_envs, res.agents, res.ms_per_forward, res.frames_per_s, res.threads
        );
    }
    Ok(())
}

/// Options of `skein bench collect`.
#[derive(Debug, clap::Args)]
pub struct BenchCollectArgs {
    #[command(flatten)]
    pub config: ConfigArgs,
    /// Envs of the one collector (default: train.n_envs / 2, one worker's share of two).
    #[arg(long)]
    pub envs: Option<usize>,
    /// Timed chunks; the median is reported.
    #[arg(long, default_value_t = 10)]
    pub chunks: usize,
    /// Stream env 0 to a subscribed reader of a `stats` service after every step, as a
    /// worker does while a monitor is attached.
    #[arg(long)]
    pub live: bool,
    /// Print one JSON object instead of a summary.
    #[arg(long)]
    pub json: bool,
}

#[derive(Serialize)]
struct CollectResult {
    bench: &'static str,
    n_envs: usize,
    n_steps: usize,
    chunks: usize,
    live: bool,
    s_per_chunk: f64,
    /// Seconds per chunk spent streaming the live env (measured around each record).
    live_s_per_chunk: f64,
    /// live_s_per_chunk / s_per_chunk.
    live_fraction: f64,
    frames_per_s: f64,
    us_per_frame: f64,
}

/// What one worker does per chunk, on one thread: sim, safety filter, features, policy
/// forward, sampling and log-probs, written into a chunk buffer.
pub fn collect(args: &BenchCollectArgs) -> anyhow::Result<()> {
    crate::usage_ensure!(args.chunks >= 1, "--chunks must be >= 1");
    let cfg = args.config.resolve()?;
    let n_envs = args.envs.unwrap_or((cfg.train.n_envs / 2).max(1));
    crate::usage_ensure!(n_envs >= 1, "--envs must be >= 1");
    let n_steps = actor::worker::steps_per_chunk(&cfg);
    let mappo = Mappo::new(&cfg)?;
    let mut col = Collector::new(&cfg, 0..n_envs as u64, n_steps)?;
    let mut chunk = vec![0f32; col.chunk_layout().len()];
    // A stats service with a reader (the monitor's part), when streaming.
    let run = format!("bench-live-{}", std::process::id());
    let node = shared::services::node(&format!("skein-{run}-bench"))?;
    let services = shared::services::RunServices::open_or_create(&node, &run)?;
    let publisher = services.stats.publisher_builder().create().context("stats publisher")?;
    let reader = services.stats.subscriber_builder().create().context("stats subscriber")?;
    let (arena, rc, hash) = (cfg.env.arena_size, cfg.env.comm.comm_radius, shared::wire::run_hash(&run));
    let (mut streamed, mut live_s) = (0u64, 0.0f64);
    let mut one = |col: &mut Collector, chunk: &mut [f32]| -> anyhow::Result<()> {
        col.collect_with(mappo.policy(), chunk, |_, envs| {
            let t = Instant::now();
            if args.live
                && let Some(r) = actor::worker::live_env_of(envs, arena, rc, 0).to_record(hash, 0)
            {
                let _ = publisher.send_copy(r);
                streamed += 1;
            }
            live_s += t.elapsed().as_secs_f64();
        })?;
        while let Ok(Some(_)) = reader.receive() {}
        Ok(())
    };
    // One thread, as in a worker process (whose iceoryx2 ports stay on its thread).
    let _ = rayon::ThreadPoolBuilder::new().num_threads(1).build_global();
    one(&mut col, &mut chunk)?;
    let mut times = Vec::with_capacity(args.chunks);
    for _ in 0..args.chunks {
        let t = Instant::now();
        one(&mut col, &mut chunk)?;
        times.push(t.elapsed().as_secs_f64());
    }
    crate::usage_ensure!(!args.live || streamed > 0, "--live streamed nothing");
    let live_s_per_chunk = live_s / (args.chunks + 1) as f64;
    let s = median(times);
    let frames = (n_envs * n_steps) as f64;
    let res = CollectResult {
        bench: "collect",
        n_envs,
        n_steps,
        chunks: args.chunks,
        live: args.live,
        s_per_chunk: s,
        live_s_per_chunk,
        live_fraction: live_s_per_chunk / s,
        frames_per_s: frames / s,
        us_per_frame: s / frames * 1e6,
    };
    if args.json {
        println!("{}", serde_json::to_string(&res)?);
    } else {
        println!(
            "collect: {} envs x {} steps: {:.1} ms per chunk, {:.0} frames/s ({:.1} us per frame) on 1 thread",
            res.n_envs,
            res.n_steps,
            res.s_per_chunk * 1e3,
            res.frames_per_s,
            res.us_per_frame
        );
    }
    Ok(())
}
