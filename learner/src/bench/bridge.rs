//! `skein bench bridge`: what crossing hosts costs. A worker host runs in a network
//! namespace behind a veth pair (loopback where namespaces are not available; the JSON
//! says which), and
//! - paper-sized rollout chunks go to it as bridge frames: each is encoded from a
//!   sample-like buffer, sent over Zenoh, checked and read into a buffer on the far side,
//!   which acknowledges it (the copies and checks both bridges make); the latency of one
//!   chunk and the throughput of chunks back to back;
//! - whole training iterations with one remote worker (`--workers 0 --listen` here,
//!   `skein worker --remote` there) against one local worker.

use crate::bench::dist::column;
use crate::bench::sim::median;
use crate::bridge::netns::{VethPair, iceoryx2_host_dir, iceoryx2_host_root};
use crate::bridge::{LinkSecurity, Side, zenoh_config};
use crate::plots::report::read_rows;
use crate::run::options::{RunStart, TrainOptions, run_id_of};
use crate::run::train::run as train_run;
use crate::usage::ConfigArgs;
use anyhow::{Context, bail};
use serde::Serialize;
use shared::bridge::{FrameKind, encode, read_frame};
use shared::rollout::ChunkLayout;
use shared::wire::{MAGIC, Plan, RolloutHeader, run_hash};
use std::io::Read;
use std::path::PathBuf;
use std::time::{Duration, Instant};
use zenoh::Wait;

/// Options of `skein bench bridge`.
#[derive(Debug, clap::Args)]
pub struct BenchBridgeArgs {
    #[command(flatten)]
    pub config: ConfigArgs,
    /// Workers the envs are split over (a chunk is one worker's share).
    #[arg(long, default_value_t = 2)]
    pub workers: usize,
    /// Chunks sent for the latency and for the throughput; medians are reported.
    #[arg(long, default_value_t = 20)]
    pub repeats: usize,
    /// Training iterations of each end-to-end run (0: no training runs).
    #[arg(long, default_value_t = 3)]
    pub iterations: u64,
    /// One JSON object instead of a summary.
    #[arg(long)]
    pub json: bool,
    /// The far end of the chunk measurement (started by the bench itself).
    #[arg(long, hide = true, value_name = "ENDPOINT")]
    pub peer: Option<String>,
    /// The far end's credentials, for a tls/ endpoint.
    #[arg(long, hide = true, value_name = "DIR")]
    pub peer_tls_dir: Option<PathBuf>,
}

#[derive(Serialize)]
struct BridgeResult {
    bench: &'static str,
    /// "veth" (two network namespaces) or "loopback".
    link: String,
    chunk_bytes: usize,
    /// A small frame (a plan) there and its acknowledgement back, median.
    small_rtt_ms: f64,
    /// One chunk: encoded, sent, checked and read on the far side, plus the small
    /// acknowledgement back, median.
    chunk_latency_ms: f64,
    /// What the bridges add to a chunk over iceoryx2 alone (whose own cost is microseconds).
    added_latency_ms: f64,
    /// Chunks back to back.
    gb_per_s: f64,
    /// From starting the far end until its session is seen here (process start, link
    /// and session handshake), plain TCP.
    connect_ms: f64,
    /// The same four over mutual TLS on the same link, and its throughput's ratio to
    /// plain TCP's.
    tls_gb_per_s: Option<f64>,
    tls_over_plain: Option<f64>,
    tls_chunk_latency_ms: Option<f64>,
    tls_small_rtt_ms: Option<f64>,
    /// As `connect_ms`, with the TLS handshake: the difference is what a reconnect's
    /// handshake adds.
    tls_connect_ms: Option<f64>,
    /// Why the TLS measurement failed, if it did.
    tls_error: Option<String>,
    repeats: usize,
    iterations: u64,
    /// Seconds per training iteration (medians), one local worker and one remote worker
    /// (over mutual TLS).
    local_s_per_iteration: Option<f64>,
    remote_s_per_iteration: Option<f64>,
    remote_over_local: Option<f64>,
    local_collection_s: Option<f64>,
    remote_collection_s: Option<f64>,
}

const KEY: &str = "skein/bench-bridge";

/// `skein bench bridge`.
pub fn run(args: &BenchBridgeArgs) -> anyhow::Result<()> {
    if let Some(endpoint) = &args.peer {
        let security = args.peer_tls_dir.clone().map_or(LinkSecurity::Plain, LinkSecurity::Tls);
        return peer(endpoint, &security);
    }
    crate::usage_ensure!(args.repeats >= 1, "--repeats must be >= 1");
    crate::usage_ensure!(args.workers >= 1, "--workers must be >= 1");
    let cfg = args.config.resolve()?;
    let steps = cfg.train.frames_per_batch / cfg.train.n_envs;
    let layout = ChunkLayout::for_config(&cfg, cfg.train.n_envs.div_ceil(args.workers), steps);
    let pair = VethPair::create("bb", false);
    let (link, ip_a) = match &pair {
        Ok(p) => ("veth".to_string(), p.ip_a.clone()),
        Err(e) => {
            tracing::info!("skein bench bridge: no network namespace ({e}); measuring over loopback");
            ("loopback".to_string(), "127.0.0.1".to_string())
        }
    };
    let port = 17_000 + std::process::id() % 1000;
    let exe = std::env::current_exe().context("cannot find the skein binary")?;
    let far = |program: &std::path::Path| match &pair {
        Ok(p) => p.command(false, program),
        Err(_) => std::process::Command::new(program),
    };

    // Chunks over the link: plain TCP, then mutual TLS on the same link.
    let creds = std::env::temp_dir().join(format!("skein-bench-bridge-tls-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&creds);
    crate::bridge::tls::make_run_credentials(&creds.join("learner"), "bench", std::slice::from_ref(&ip_a))?;
    crate::bridge::tls::issue(
        &creds.join("learner"),
        &creds.join("peer"),
        &["bench-peer".to_string()],
        crate::bridge::tls::DEFAULT_VALIDITY,
    )?;
    let over = |proto: &str, offset: u32, security: &LinkSecurity, peer_dir: Option<&std::path::Path>| {
        let endpoint = format!("{proto}/{ip_a}:{}", port + offset);
        let mut cmd = far(&exe);
        cmd.args(["bench", "bridge", "--peer", &endpoint]);
        if let Some(d) = peer_dir {
            cmd.args(["--peer-tls-dir", &d.to_string_lossy()]);
        }
        chunks_over(&endpoint, security, cmd, &layout, args.repeats)
    };
    let plain = over("tcp", 0, &LinkSecurity::Plain, None);
    let tls = over("tls", 2, &LinkSecurity::Tls(creds.join("learner")), Some(&creds.join("peer")));
    let plain = plain.context("over plain TCP")?;
    // A burst of chunks back to back over zenoh's TLS link sometimes stalls past zenoh's
    // blocking limit (it then closes the transport): said in the result, not fatal.
    let (tls, tls_error) = match tls {
        Ok(t) => (Some(t), None),
        Err(e) => (None, Some(format!("{e:#}"))),
    };

    // Training: one local worker, then one remote worker.
    let (mut local, mut remote) = (None, None);
    if args.iterations > 0 {
        let base = std::env::temp_dir().join(format!("skein-bench-bridge-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&base);
        let mut cfg = cfg.clone();
        cfg.train.checkpoint_every = u64::MAX / 2;
        let targs = |dir: PathBuf, workers: usize, listen: Option<String>| TrainOptions {
            iterations: Some(args.iterations),
            workers: Some(workers),
            listen,
            // The secure recipe: mutual TLS, with the credentials made above.
            link: crate::bridge::LinkArgs { tls_dir: Some(creds.join("learner")), insecure: false },
            ..TrainOptions::new(RunStart::New { config: Box::new(cfg.clone()), run_dir: Some(dir), force: false })
        };
        train_run(&targs(base.join("local"), 1, None))?;
        local = Some(timings(&base.join("local"))?);
        let run_dir = base.join("remote");
        std::fs::create_dir_all(&run_dir)?;
        let host = base.join("worker-host");
        iceoryx2_host_dir(&host, "bench")?;
        let endpoint = format!("tls/{ip_a}:{}", port + 1);
        let peer_creds = creds.join("peer").to_string_lossy().into_owned();
        let mut worker = far(&exe)
            .args(["worker", "--run", &run_id_of(&run_dir), "--remote", &endpoint, "--workers", "1"])
            .args(["--tls-dir", &peer_creds])
            .current_dir(&host)
            .spawn()
            .context("cannot start the remote worker host")?;
        let r = train_run(&targs(run_dir.clone(), 0, Some(endpoint)));
        let t = Instant::now();
        while t.elapsed() < Duration::from_secs(10) && matches!(worker.try_wait(), Ok(None)) {
            std::thread::sleep(Duration::from_millis(50));
        }
        let _ = worker.kill();
        let _ = worker.wait();
        r?;
        remote = Some(timings(&run_dir)?);
        let _ = std::fs::remove_dir_all(&base);
        let _ = std::fs::remove_dir_all(iceoryx2_host_root("bench"));
    }
    let _ = std::fs::remove_dir_all(&creds);
    let res = BridgeResult {
        bench: "bridge",
        link,
        chunk_bytes: layout.len() * 4,
        small_rtt_ms: plain.small_rtt_ms,
        chunk_latency_ms: plain.chunk_latency_ms,
        added_latency_ms: plain.chunk_latency_ms - plain.small_rtt_ms / 2.0,
        gb_per_s: plain.gb_per_s,
        connect_ms: plain.connect_ms,
        tls_gb_per_s: tls.as_ref().map(|t| t.gb_per_s),
        tls_over_plain: tls.as_ref().map(|t| t.gb_per_s / plain.gb_per_s),
        tls_chunk_latency_ms: tls.as_ref().map(|t| t.chunk_latency_ms),
        tls_small_rtt_ms: tls.as_ref().map(|t| t.small_rtt_ms),
        tls_connect_ms: tls.as_ref().map(|t| t.connect_ms),
        tls_error,
        repeats: args.repeats,
        iterations: args.iterations,
        local_s_per_iteration: local.map(|t| t.0),
        remote_s_per_iteration: remote.map(|t| t.0),
        remote_over_local: local.zip(remote).map(|(l, r)| r.0 / l.0),
        local_collection_s: local.map(|t| t.1),
        remote_collection_s: remote.map(|t| t.1),
    };
    if args.json {
        println!("{}", serde_json::to_string(&res)?);
    } else {
        println!(
            "bridge over {}: {:.1} MB chunk {:.2} ms (small frame round trip {:.2} ms), {:.2} GB/s; over mutual TLS {:?} ms, {:?} GB/s ({:?}x), connecting in {:?} ms against {:.0} {}; training over TLS {:?} s/it with a remote worker vs {:?} with a local one",
            res.link,
            res.chunk_bytes as f64 / 1e6,
            res.chunk_latency_ms,
            res.small_rtt_ms,
            res.gb_per_s,
            res.tls_chunk_latency_ms,
            res.tls_gb_per_s,
            res.tls_over_plain,
            res.tls_connect_ms,
            res.connect_ms,
            res.tls_error.as_deref().unwrap_or(""),
            res.remote_s_per_iteration,
            res.local_s_per_iteration
        );
    }
    Ok(())
}

/// What one link carried: medians of `repeats`.
struct ChunkTimes {
    small_rtt_ms: f64,
    chunk_latency_ms: f64,
    gb_per_s: f64,
    connect_ms: f64,
}

/// Listens on `endpoint` (secured by `security`), starts the far end with `far`, and
/// times small frames and chunks of `layout` to it and their acknowledgements back.
fn chunks_over(
    endpoint: &str,
    security: &LinkSecurity,
    mut far: std::process::Command,
    layout: &ChunkLayout,
    repeats: usize,
) -> anyhow::Result<ChunkTimes> {
    let session = zenoh::open(zenoh_config(&Side::Learner { listen: endpoint.to_string() }, security)?)
        .wait()
        .map_err(|e| anyhow::anyhow!("cannot listen on {endpoint}: {e}"))?;
    let acks = session
        .declare_subscriber(format!("{KEY}/ack"))
        .wait()
        .map_err(|e| anyhow::anyhow!("zenoh subscriber: {e}"))?;
    let t0 = Instant::now();
    let mut peer_proc = far.spawn().context("cannot start the peer")?;
    loop {
        let r = session.liveliness().get(format!("{KEY}/alive")).timeout(Duration::from_millis(500)).wait();
        if r.is_ok_and(|r| r.recv_timeout(Duration::from_millis(500)).is_ok_and(|x| x.is_some())) {
            break;
        }
        if t0.elapsed() > Duration::from_secs(30) || matches!(peer_proc.try_wait(), Ok(Some(_))) {
            let _ = peer_proc.kill();
            bail!("the peer never connected to {endpoint}");
        }
    }
    let connect_ms = t0.elapsed().as_secs_f64() * 1e3;
    let run = run_hash(KEY);
    let values: Vec<f32> = (0..layout.len()).map(|i| i as f32).collect();
    let h = RolloutHeader { magic: MAGIC, payload_len: values.len() as u64, ..Default::default() };
    let send =
        // Blocking, as the bridge sends: a dropped frame would leave its acknowledgement unsent.
        |kind: &str, f: Vec<u8>| {
            session
                .put(format!("{KEY}/{kind}"), f)
                .congestion_control(zenoh::qos::CongestionControl::Block)
                .wait()
                .map_err(|e| anyhow::anyhow!("{e}"))
        };
    let ack = || acks.recv_timeout(Duration::from_secs(30)).ok().flatten().context("no acknowledgement within 30 s");
    let mut small = Vec::new();
    for _ in 0..repeats {
        let t = Instant::now();
        send("plan", encode(FrameKind::Plan, run, 0, &Plan::default(), &[]))?;
        ack()?;
        small.push(t.elapsed().as_secs_f64() * 1e3);
    }
    let mut chunk = Vec::new();
    for _ in 0..repeats {
        let t = Instant::now();
        send("rollouts", encode(FrameKind::Rollout, run, 0, &h, bytemuck::cast_slice(&values)))?;
        ack()?;
        chunk.push(t.elapsed().as_secs_f64() * 1e3);
    }
    let t = Instant::now();
    for _ in 0..repeats {
        send("rollouts", encode(FrameKind::Rollout, run, 0, &h, bytemuck::cast_slice(&values)))?;
    }
    for _ in 0..repeats {
        ack()?;
    }
    let gb_per_s = (repeats * layout.len() * 4) as f64 / t.elapsed().as_secs_f64() / 1e9;
    send("stop", Vec::new())?;
    let _ = peer_proc.wait();
    drop(acks);
    let _ = session.close().wait();
    Ok(ChunkTimes { small_rtt_ms: median(small), chunk_latency_ms: median(chunk), gb_per_s, connect_ms })
}

/// Median seconds per iteration and collection seconds of a run's metrics.
fn timings(run_dir: &std::path::Path) -> anyhow::Result<(f64, f64)> {
    let rows = read_rows(run_dir)?;
    let (c, l) = (column(&rows, |r| r.collect_s), column(&rows, |r| r.learn_s));
    Ok((median(c.iter().zip(&l).map(|(a, b)| a + b).collect()), median(c)))
}

/// The far end: checks and reads every frame as a bridge does, acknowledges it.
fn peer(endpoint: &str, security: &LinkSecurity) -> anyhow::Result<()> {
    let session = zenoh::open(zenoh_config(&Side::Workers { connect: endpoint.to_string() }, security)?)
        .wait()
        .map_err(|e| anyhow::anyhow!("zenoh: {e}"))?;
    let frames = session.declare_subscriber(format!("{KEY}/*")).wait().map_err(|e| anyhow::anyhow!("{e}"))?;
    let _token =
        session.liveliness().declare_token(format!("{KEY}/alive")).wait().map_err(|e| anyhow::anyhow!("{e}"))?;
    let run = run_hash(KEY);
    let mut buf = Vec::new();
    while let Ok(Some(s)) = frames.recv_timeout(Duration::from_secs(120)) {
        let kind = match s.key_expr().as_str().rsplit('/').next() {
            Some("rollouts") => FrameKind::Rollout,
            Some("plan") => FrameKind::Plan,
            Some("stop") => break,
            _ => continue,
        };
        let mut r = s.payload().reader();
        let head = read_frame(&mut r, s.payload().len(), run, kind, u64::MAX).map_err(|e| anyhow::anyhow!("{e}"))?;
        buf.resize(head.frame.payload_len as usize, 0u8);
        r.read_exact(&mut buf)?;
        session
            .put(format!("{KEY}/ack"), vec![1u8; 8])
            .congestion_control(zenoh::qos::CongestionControl::Block)
            .wait()
            .map_err(|e| anyhow::anyhow!("{e}"))?;
    }
    let _ = session.close().wait();
    Ok(())
}
