//! `skein bench transport` (one paper-sized rollout chunk through iceoryx2) and
//! `skein bench train` (whole iterations with worker processes).

use crate::bench::sim::median;
use crate::plots::report::read_rows;
use crate::run::options::{RunStart, TrainOptions};
use crate::run::train::run as train_run;
use crate::usage::ConfigArgs;
use anyhow::Context;
use serde::Serialize;
use shared::metrics::MetricsRow;
use shared::rollout::ChunkLayout;
use shared::services::{RunServices, node};
use shared::wire::{self, RolloutHeader};
use std::time::Instant;

/// Options of `skein bench transport`.
#[derive(Debug, clap::Args)]
pub struct BenchTransportArgs {
    #[command(flatten)]
    pub config: ConfigArgs,
    /// Workers the envs are split over (the chunk is one worker's share).
    #[arg(long, default_value_t = 2)]
    pub workers: usize,
    /// Chunks sent; the median is reported.
    #[arg(long, default_value_t = 50)]
    pub repeats: usize,
    /// One JSON object instead of a summary.
    #[arg(long)]
    pub json: bool,
}

#[derive(Serialize)]
struct TransportResult {
    bench: &'static str,
    chunk_bytes: usize,
    latency_us: f64,
    gb_per_s: f64,
    /// Publish-to-receive plus the receiver reading every value once, in place.
    read_all_latency_us: f64,
    read_all_gb_per_s: f64,
    repeats: usize,
}

/// Publish-to-receive of one chunk: loan, header, send; receive, read the header and
/// the last value in place, release.
pub fn transport(args: &BenchTransportArgs) -> anyhow::Result<()> {
    crate::usage_ensure!(args.repeats >= 1 && args.workers >= 1, "--repeats and --workers must be >= 1");
    let cfg = args.config.resolve()?;
    let steps = cfg.train.frames_per_batch / cfg.train.n_envs;
    let layout = ChunkLayout::for_config(&cfg, cfg.train.n_envs.div_ceil(args.workers), steps);
    let run = format!("bench-transport-{}", std::process::id());
    let pub_node = node(&format!("skein-{run}-bench-pub"))?;
    let sub_node = node(&format!("skein-{run}-bench-sub"))?;
    let ps = RunServices::open_or_create(&pub_node, &run)?;
    let ss = RunServices::open_or_create(&sub_node, &run)?;
    let publisher =
        ps.rollouts.publisher_builder().initial_max_slice_len(layout.len()).create().context("rollouts publisher")?;
    let subscriber = ss.rollouts.subscriber_builder().create().context("rollouts subscriber")?;
    let mut times = Vec::with_capacity(args.repeats);
    let mut read_times = Vec::with_capacity(args.repeats);
    let mut sink = 0f32;
    for k in 0..args.repeats + 3 {
        let mut s = publisher.loan_slice(layout.len()).context("cannot loan a chunk")?;
        s.payload_mut()[layout.len() - 1] = k as f32;
        *s.user_header_mut() = RolloutHeader { seq: k as u64, payload_len: layout.len() as u64, ..Default::default() };
        let t = Instant::now();
        s.send().context("cannot send a chunk")?;
        let got = loop {
            if let Some(r) = subscriber.receive().context("cannot receive a chunk")? {
                break r;
            }
        };
        sink += got.payload()[got.user_header().payload_len as usize - 1];
        let received = t.elapsed().as_secs_f64();
        sink += got.payload().iter().sum::<f32>();
        let read = t.elapsed().as_secs_f64();
        drop(got);
        if k >= 3 {
            times.push(received);
            read_times.push(read);
        }
    }
    std::hint::black_box(sink);
    let s = median(times);
    let r = median(read_times);
    let bytes = layout.len() * 4;
    let res = TransportResult {
        bench: "transport",
        chunk_bytes: bytes,
        latency_us: s * 1e6,
        gb_per_s: bytes as f64 / s / 1e9,
        read_all_latency_us: r * 1e6,
        read_all_gb_per_s: bytes as f64 / r / 1e9,
        repeats: args.repeats,
    };
    let _ = wire::scan(&run);
    if args.json {
        println!("{}", serde_json::to_string(&res)?);
    } else {
        println!(
            "transport: {} byte chunk, {:.1} us publish-to-receive, {:.1} GB/s (median of {})",
            res.chunk_bytes, res.latency_us, res.gb_per_s, res.repeats
        );
    }
    Ok(())
}

/// Options of `skein bench train`.
#[derive(Debug, clap::Args)]
pub struct BenchTrainArgs {
    #[command(flatten)]
    pub config: ConfigArgs,
    /// Worker processes.
    #[arg(long, default_value_t = 2)]
    pub workers: usize,
    /// Iterations; medians are reported.
    #[arg(long, default_value_t = 5)]
    pub iterations: u64,
    /// One JSON object instead of a summary.
    #[arg(long)]
    pub json: bool,
}

#[derive(Serialize)]
struct TrainResult {
    bench: &'static str,
    workers: usize,
    iterations: u64,
    s_per_iteration: f64,
    collection_s: f64,
    learner_s: f64,
    collection_frames_per_s: f64,
    /// Σ over workers of each one's frames/s while collecting its chunk (its own clock:
    /// sim + filter + inference, without waiting for weights or the learner).
    workers_frames_per_s: f64,
}

/// One value of every metrics row.
pub fn column(rows: &[MetricsRow], value: fn(&MetricsRow) -> f64) -> Vec<f64> {
    rows.iter().map(value).collect()
}

/// Trains `iterations` iterations into a temporary run directory and reports medians.
pub fn train(args: &BenchTrainArgs) -> anyhow::Result<()> {
    crate::usage_ensure!(args.iterations >= 1, "--iterations must be >= 1");
    let dir = std::env::temp_dir().join(format!("skein-bench-train-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let mut cfg = args.config.resolve()?;
    cfg.train.checkpoint_every = u64::MAX / 2;
    let opts = TrainOptions {
        iterations: Some(args.iterations),
        workers: Some(args.workers),
        ..TrainOptions::new(RunStart::New { config: Box::new(cfg), run_dir: Some(dir.clone()), force: false })
    };
    train_run(&opts)?;
    let rows = read_rows(&dir)?;
    let (c, l) = (column(&rows, |r| r.collect_s), column(&rows, |r| r.learn_s));
    let frames = rows.first().map_or(0.0, |r| r.frames as f64);
    let res = TrainResult {
        bench: "train",
        workers: args.workers,
        iterations: args.iterations,
        s_per_iteration: median(c.iter().zip(&l).map(|(a, b)| a + b).collect()),
        collection_s: median(c.clone()),
        learner_s: median(l),
        collection_frames_per_s: median(c.iter().map(|s| frames / s).collect()),
        workers_frames_per_s: median(column(&rows, MetricsRow::workers_frames_per_s)),
    };
    let _ = std::fs::remove_dir_all(&dir);
    if args.json {
        println!("{}", serde_json::to_string(&res)?);
    } else {
        println!(
            "train: {} workers, {:.2} s per iteration (collection {:.2} s, {:.0} frames/s; learner {:.2} s), medians of {}",
            res.workers,
            res.s_per_iteration,
            res.collection_s,
            res.collection_frames_per_s,
            res.learner_s,
            res.iterations
        );
    }
    Ok(())
}
