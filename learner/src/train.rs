//! `skein train`: collect with the in-process collector, update with MAPPO, log one row
//! per iteration to `metrics.csv` and `metrics.jsonl` in the run directory.

use crate::checkpoint;
use crate::cluster::{Cluster, ClusterOptions};
use crate::mappo::{Mappo, StepStats, explained_variance};
use actor::{Collector, EpisodeStats};
use anyhow::{Context, bail};
use serde::Serialize;
use shared::config::{Config, TrainMode};
use shared::rollout::Chunk;
use shared::stats::IterationStats;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

/// Options of `skein train`.
#[derive(Debug, Clone, Default, clap::Args)]
pub struct TrainArgs {
    /// Config file (default: the embedded paper config, reward scheme R4).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Override a config field, e.g. `--set env.safety.filter=braking` (repeatable).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub sets: Vec<String>,
    /// Run directory (default: runs/<unix time>).
    #[arg(long)]
    pub run_dir: Option<PathBuf>,
    /// Iterations to run in all (default: train.iterations of the config).
    #[arg(long)]
    pub iterations: Option<u64>,
    /// Continue the run in this directory from its last checkpoint (its own config).
    #[arg(long, value_name = "RUN_DIR", conflicts_with_all = ["config", "sets", "run_dir"])]
    pub resume: Option<PathBuf>,
    /// Worker processes on this machine (default: `workers` of
    /// configs/machines/<hostname>.toml, else the number of cores). 0 collects in the
    /// learner's own process (and checkpoints the envs, so a resume is exact).
    #[arg(long)]
    pub workers: Option<usize>,
    /// Envs per worker: sets train.n_envs to workers x this (frames_per_batch follows,
    /// keeping the steps per env).
    #[arg(long)]
    pub envs_per_worker: Option<usize>,
    /// Start a new worker in place of one that dies.
    #[arg(long)]
    pub respawn: bool,
    /// Also take workers from other hosts: start `skein bridge --listen ENDPOINT`
    /// (tcp/ADDR:PORT) for this run; worker hosts join with `skein worker --run RUN_ID
    /// --remote tcp/THIS_HOST:PORT`. With `--workers 0` every worker is remote.
    #[arg(long, value_name = "ENDPOINT")]
    pub listen: Option<String>,
    /// Show the `skein monitor` dashboard in this terminal instead of the progress bar
    /// (`q` stops the training cleanly, as Ctrl-C does). Needs worker processes.
    #[arg(long)]
    pub monitor: bool,
}

/// `configs/machines/<hostname>.toml`: how many workers this machine runs.
#[derive(Debug, serde::Deserialize)]
#[serde(deny_unknown_fields)]
struct MachineFile {
    /// Worker processes.
    workers: Option<usize>,
    /// Envs per worker.
    envs_per_worker: Option<usize>,
}

fn hostname() -> Option<String> {
    std::fs::read_to_string("/proc/sys/kernel/hostname").ok().map(|s| s.trim().to_string()).filter(|s| !s.is_empty())
}

/// This machine's `configs/machines/<hostname>.toml`, if it has one.
fn machine_file() -> anyhow::Result<Option<MachineFile>> {
    let Some(h) = hostname() else { return Ok(None) };
    let path = PathBuf::from("configs/machines").join(format!("{h}.toml"));
    if !path.exists() {
        return Ok(None);
    }
    let text = std::fs::read_to_string(&path).with_context(|| format!("cannot read {}", path.display()))?;
    let file = toml::from_str::<MachineFile>(&text)
        .with_context(|| format!("{} is not a machine file (fields: workers, envs_per_worker)", path.display()))?;
    Ok(Some(file))
}

/// Worker processes this machine runs: `flag`, else `workers` of its machine file, else
/// one per core.
pub fn machine_workers(flag: Option<usize>) -> anyhow::Result<usize> {
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    Ok(flag.or(machine_file()?.and_then(|f| f.workers)).unwrap_or(cores))
}

/// Workers and envs per worker: the flags, else the machine file, else one per core.
fn machine_plan(args: &TrainArgs) -> anyhow::Result<(usize, Option<usize>)> {
    let file = machine_file()?;
    let workers = machine_workers(args.workers)?;
    let envs = args.envs_per_worker.or(file.as_ref().and_then(|f| f.envs_per_worker));
    Ok((workers, envs))
}

/// One row of `metrics.csv` / `metrics.jsonl`.
#[derive(Debug, Clone, Serialize)]
pub struct MetricsRow {
    pub iteration: u64,
    pub frames: u64,
    pub episodes: u64,
    pub return_mean: f64,
    pub return_holonomic: f64,
    pub return_diff_drive: f64,
    pub return_dist: f64,
    pub return_goal: f64,
    pub return_coll: f64,
    pub return_comm: f64,
    pub targets_acquired: f64,
    pub collisions: f64,
    pub filter_interventions: f64,
    pub infeasible: f64,
    pub episode_length: f64,
    pub entropy_holonomic: f64,
    pub entropy_diff_drive: f64,
    pub policy_loss: f64,
    pub value_loss: f64,
    pub approx_kl: f64,
    pub clip_fraction: f64,
    pub explained_variance: f64,
    pub grad_norm_actor: f64,
    pub grad_norm_critic: f64,
    pub frames_per_s: f64,
    pub collect_s: f64,
    pub learn_s: f64,
    pub policy_lag: u64,
    /// Workers that contributed, and their frames: "id:frames;id:frames".
    pub frames_by_worker: String,
    /// Each worker's own frames/s over its last chunk (sim + filter + inference):
    /// "id:frames_per_s;...".
    pub worker_frames_per_s: String,
    /// Bytes of this iteration's rollout chunks.
    pub chunk_bytes: u64,
    /// Bytes the collectors copied into them from other buffers (the sim and the policy
    /// write everything else in place; the learner reads the chunks in place).
    pub collector_bytes_copied: u64,
}

impl MetricsRow {
    fn new(it: u64, frames: u64, ep: &EpisodeStats, s: &StepStats, ev: f64, time: IterationTime) -> Self {
        MetricsRow {
            iteration: it,
            frames,
            episodes: ep.episodes,
            return_mean: ep.mean(ep.return_sum),
            return_holonomic: ratio(ep.return_holonomic),
            return_diff_drive: ratio(ep.return_diff_drive),
            return_dist: ep.mean(ep.return_terms[0]),
            return_goal: ep.mean(ep.return_terms[1]),
            return_coll: ep.mean(ep.return_terms[2]),
            return_comm: ep.mean(ep.return_terms[3]),
            targets_acquired: ep.mean(ep.targets),
            collisions: ep.mean(ep.collisions),
            filter_interventions: ep.mean(ep.interventions),
            infeasible: ep.mean(ep.infeasible),
            episode_length: ep.mean(ep.length),
            entropy_holonomic: s.entropy[0],
            entropy_diff_drive: s.entropy[1],
            policy_loss: s.policy_loss,
            value_loss: s.value_loss,
            approx_kl: s.approx_kl,
            clip_fraction: s.clip_fraction,
            explained_variance: ev,
            grad_norm_actor: s.grad_norm[0],
            grad_norm_critic: s.grad_norm[1],
            frames_per_s: time.frames as f64 / (time.collect_s + time.learn_s),
            collect_s: time.collect_s,
            learn_s: time.learn_s,
            policy_lag: 0,
            frames_by_worker: String::new(),
            worker_frames_per_s: String::new(),
            chunk_bytes: 0,
            collector_bytes_copied: 0,
        }
    }
}

impl MetricsRow {
    /// The record the learner publishes on `stats` for monitors.
    fn iteration_stats(&self, iterations: u64, version: u64, live: usize, elapsed: Duration) -> IterationStats {
        IterationStats {
            iteration: self.iteration as f64,
            iterations: iterations as f64,
            frames: self.frames as f64,
            episodes: self.episodes as f64,
            return_mean: self.return_mean,
            return_holonomic: self.return_holonomic,
            return_diff_drive: self.return_diff_drive,
            return_dist: self.return_dist,
            return_goal: self.return_goal,
            return_coll: self.return_coll,
            return_comm: self.return_comm,
            targets_acquired: self.targets_acquired,
            collisions: self.collisions,
            filter_interventions: self.filter_interventions,
            infeasible: self.infeasible,
            entropy_holonomic: self.entropy_holonomic,
            entropy_diff_drive: self.entropy_diff_drive,
            policy_loss: self.policy_loss,
            value_loss: self.value_loss,
            approx_kl: self.approx_kl,
            clip_fraction: self.clip_fraction,
            frames_per_s: self.frames_per_s,
            collect_s: self.collect_s,
            learn_s: self.learn_s,
            policy_version: version as f64,
            policy_lag: self.policy_lag as f64,
            live_workers: live as f64,
            elapsed_s: elapsed.as_secs_f64(),
        }
    }
}

/// Where one iteration's time went.
#[derive(Debug, Clone, Copy)]
struct IterationTime {
    frames: usize,
    collect_s: f64,
    learn_s: f64,
}

fn ratio((s, c): (f64, u64)) -> f64 {
    if c == 0 { f64::NAN } else { s / c as f64 }
}

/// Appends rows to the CSV and JSONL files of a run.
struct MetricsWriter {
    csv: std::fs::File,
    jsonl: std::fs::File,
    header_written: bool,
}

impl MetricsWriter {
    fn create(dir: &Path) -> anyhow::Result<Self> {
        let open = |name: &str| {
            std::fs::File::create(dir.join(name)).with_context(|| format!("cannot create {}", dir.join(name).display()))
        };
        Ok(MetricsWriter { csv: open("metrics.csv")?, jsonl: open("metrics.jsonl")?, header_written: false })
    }

    /// Reopens a run's files keeping only the rows up to `iteration` (the checkpoint a
    /// resumed run continues from); rows written after it are dropped, then redone.
    fn resume(dir: &Path, iteration: u64) -> anyhow::Result<Self> {
        let keep = |name: &str,
                    is_header: &dyn Fn(&str) -> bool,
                    iter_of: &dyn Fn(&str) -> Option<u64>|
         -> anyhow::Result<bool> {
            let path = dir.join(name);
            let text = std::fs::read_to_string(&path).unwrap_or_default();
            let mut header = false;
            let kept: Vec<&str> = text
                .lines()
                .filter(|l| {
                    if is_header(l) {
                        header = true;
                        return true;
                    }
                    iter_of(l).is_some_and(|i| i <= iteration)
                })
                .collect();
            let mut body = kept.join("\n");
            if !body.is_empty() {
                body.push('\n');
            }
            std::fs::write(&path, body).with_context(|| format!("cannot rewrite {}", path.display()))?;
            Ok(header)
        };
        let header_written =
            keep("metrics.csv", &|l| l.starts_with("iteration,"), &|l| l.split(',').next()?.parse().ok())?;
        keep("metrics.jsonl", &|_| false, &|l| {
            serde_json::from_str::<serde_json::Value>(l).ok()?["iteration"].as_u64()
        })?;
        let open = |name: &str| {
            std::fs::OpenOptions::new()
                .append(true)
                .open(dir.join(name))
                .with_context(|| format!("cannot open {}", dir.join(name).display()))
        };
        Ok(MetricsWriter { csv: open("metrics.csv")?, jsonl: open("metrics.jsonl")?, header_written })
    }

    fn write(&mut self, row: &MetricsRow) -> anyhow::Result<()> {
        let v = serde_json::to_value(row)?;
        let obj = v.as_object().expect("a struct serialises to an object");
        if !self.header_written {
            writeln!(self.csv, "{}", obj.keys().cloned().collect::<Vec<_>>().join(","))?;
            self.header_written = true;
        }
        let cells: Vec<String> = obj.values().map(|x| if x.is_null() { "nan".into() } else { x.to_string() }).collect();
        writeln!(self.csv, "{}", cells.join(","))?;
        writeln!(self.jsonl, "{}", serde_json::to_string(row)?)?;
        self.csv.flush()?;
        self.jsonl.flush()?;
        Ok(())
    }
}

/// Runs `skein train`.
pub fn run(args: &TrainArgs) -> anyhow::Result<()> {
    let (mut cfg, run_dir) = match &args.resume {
        Some(dir) => {
            let cfg =
                Config::load(&dir.join("config.toml")).with_context(|| format!("cannot resume {}", dir.display()))?;
            (cfg, dir.clone())
        }
        None => {
            let cfg = Config::resolve(args.config.as_deref(), &args.sets)?;
            let dir = match &args.run_dir {
                Some(d) => d.clone(),
                None => {
                    let secs =
                        std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_secs());
                    PathBuf::from("runs").join(format!("run-{secs}"))
                }
            };
            (cfg, dir)
        }
    };
    let (workers, envs_per_worker) = machine_plan(args)?;
    if let (Some(e), true, None) = (envs_per_worker, workers > 0, &args.resume) {
        if e == 0 {
            bail!("--envs-per-worker must be >= 1");
        }
        let steps = cfg.train.frames_per_batch / cfg.train.n_envs;
        cfg.train.n_envs = workers * e;
        cfg.train.frames_per_batch = cfg.train.n_envs * steps;
    }
    let iterations = args.iterations.unwrap_or(cfg.train.iterations);
    if iterations == 0 {
        bail!("--iterations must be >= 1");
    }
    let ckpt_dir = run_dir.join("checkpoints");
    std::fs::create_dir_all(&ckpt_dir).with_context(|| format!("cannot create run directory {}", run_dir.display()))?;
    let config_toml = cfg.to_toml()?;

    let steps = cfg.train.frames_per_batch / cfg.train.n_envs;
    // `--workers 0` collects in this process, unless workers come from other hosts.
    let in_process = workers == 0 && args.listen.is_none();
    let mut collector = if in_process { Some(Collector::new(&cfg, 0..cfg.train.n_envs as u64, steps)?) } else { None };
    let mut mappo = Mappo::new(&cfg)?;
    let (mut start, mut frames) = (1u64, 0u64);
    let mut metrics = if args.resume.is_some() {
        let ckpt = checkpoint::latest(&ckpt_dir)?
            .with_context(|| format!("{} holds no checkpoint to resume from", ckpt_dir.display()))?;
        let meta = checkpoint::load(&ckpt, &mut mappo, collector.as_mut())?;
        if meta.config_toml != config_toml {
            bail!(
                "{}: the checkpoint was written with another config than {}",
                ckpt.display(),
                run_dir.join("config.toml").display()
            );
        }
        eprintln!("skein train: resuming {} from iteration {}", run_dir.display(), meta.iteration);
        start = meta.iteration + 1;
        frames = meta.frames;
        MetricsWriter::resume(&run_dir, meta.iteration)?
    } else {
        std::fs::write(run_dir.join("config.toml"), &config_toml).context("cannot write the resolved config")?;
        MetricsWriter::create(&run_dir)?
    };
    let (pa, pc) = mappo.parameter_counts();
    eprintln!(
        "skein train: {} envs x {} steps = {} frames per iteration, iterations {}..={}; policy {} parameters, critic {}; {}; run directory {}",
        cfg.train.n_envs,
        steps,
        cfg.train.frames_per_batch,
        start,
        iterations,
        pa,
        pc,
        match (in_process, &args.listen) {
            (true, _) => "collecting in this process".to_string(),
            (false, None) => format!("{workers} worker processes"),
            (false, Some(l)) => format!("{workers} worker processes here, more from other hosts via {l}"),
        },
        run_dir.display()
    );
    let learner_pool = rayon::ThreadPoolBuilder::new()
        .num_threads(crate::mappo::learner_threads(&cfg))
        .build()
        .context("cannot start the learner's threads")?;
    let mut cluster = if !in_process {
        let run_id = run_id_of(&run_dir);
        let opts = ClusterOptions {
            workers,
            respawn: args.respawn,
            mode: u32::from(cfg.train.mode == TrainMode::Async),
            max_policy_lag: cfg.train.max_policy_lag,
            listen: args.listen.clone(),
        };
        let schema = actor::worker::policy_schema(&mappo.actor);
        let c = Cluster::start(&cfg, &config_toml, &run_id, schema, mappo.actor.len(), opts)?;
        eprintln!("skein train: run id {run_id} (join with `skein worker --run {run_id}`)");
        c.publish_weights(start - 1, &mappo.actor.data)?;
        Some(c)
    } else {
        None
    };
    let mut chunk = collector.as_ref().map(|c| vec![0f32; c.chunk_layout().len()]).unwrap_or_default();
    if args.monitor && cluster.is_none() {
        bail!("--monitor shows the workers' stats: it needs worker processes (--workers >= 1)");
    }
    let dashboard_done = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let dashboard = match (&cluster, args.monitor) {
        (Some(_), true) => {
            let (run_id, done) = (run_id_of(&run_dir), dashboard_done.clone());
            Some(std::thread::Builder::new().name("skein-monitor".into()).spawn(move || {
                let r = crate::monitor::monitor_until(Some(&run_id), &done);
                if !done.load(std::sync::atomic::Ordering::SeqCst) {
                    // Leaving the dashboard stops the training, as Ctrl-C does.
                    shared::services::request_stop();
                }
                r
            })?)
        }
        _ => None,
    };
    let bar =
        if dashboard.is_some() { indicatif::ProgressBar::hidden() } else { indicatif::ProgressBar::new(iterations) };
    bar.set_position(start - 1);
    bar.set_style(
        indicatif::ProgressStyle::with_template("{bar:30} {pos}/{len} it  {msg}  ETA {eta}").expect("a valid template"),
    );
    let mut last_saved = start - 1;
    let mut completed = start - 1;
    let started = Instant::now();
    for it in start..=iterations {
        if shared::services::stop_requested() {
            break;
        }
        let t0 = Instant::now();
        let (batch, stats, episodes, by_worker, lag, copies, collect_s, learn_s) = match (&mut collector, &mut cluster)
        {
            (Some(col), _) => {
                let before = col.bytes_copied();
                let episodes = col.collect(mappo.policy(), &mut chunk)?;
                let copies = (col.bytes_copied() - before, 4 * chunk.len() as u64);
                let collect_s = t0.elapsed().as_secs_f64();
                let t1 = Instant::now();
                let layout = col.chunk_layout();
                let (batch, (stats, _)) = learner_pool.install(|| -> candle_core::Result<_> {
                    let batch = mappo.prepare(&[Chunk { layout, data: &chunk }])?;
                    let stats = mappo.update(&batch)?;
                    Ok((batch, stats))
                })?;
                (batch, stats, episodes, String::new(), 0, copies, collect_s, t1.elapsed().as_secs_f64())
            }
            (None, Some(cl)) => {
                let Some(gathered) = cl.gather(it - 1)? else { break };
                let collect_s = t0.elapsed().as_secs_f64();
                let t1 = Instant::now();
                let mut episodes = EpisodeStats::default();
                for (h, _, _) in &gathered.chunks {
                    episodes.merge(&EpisodeStats::from_array(&h.episodes));
                }
                let views = gathered.views();
                let (batch, (stats, _)) = learner_pool.install(|| -> candle_core::Result<_> {
                    let batch = mappo.prepare(&views)?;
                    let stats = mappo.update(&batch)?;
                    Ok((batch, stats))
                })?;
                let by_worker =
                    gathered.frames_by_worker.iter().map(|(w, f)| format!("{w}:{f}")).collect::<Vec<_>>().join(";");
                let lag = gathered.max_lag;
                let copies = gathered.copy_counts();
                drop(views);
                drop(gathered);
                cl.publish_weights(it, &mappo.actor.data)?;
                (batch, stats, episodes, by_worker, lag, copies, collect_s, t1.elapsed().as_secs_f64())
            }
            (None, None) => unreachable!("either collector or cluster"),
        };
        frames += batch.frames as u64;
        let ev = explained_variance(&batch.values, &batch.returns);
        let time = IterationTime { frames: batch.frames, collect_s, learn_s };
        let mut row = MetricsRow::new(it, frames, &episodes, &stats, ev, time);
        row.policy_lag = lag;
        row.frames_by_worker = by_worker;
        let throughput = cluster.as_mut().map(|c| c.worker_throughput()).unwrap_or_default();
        row.worker_frames_per_s =
            throughput.iter().map(|(w, s)| format!("{w}:{:.0}", s.frames_per_s)).collect::<Vec<_>>().join(";");
        (row.collector_bytes_copied, row.chunk_bytes) = copies;
        metrics.write(&row)?;
        completed = it;
        if it % cfg.train.checkpoint_every == 0 || it == iterations {
            checkpoint::save(&ckpt_dir, &mappo, collector.as_ref(), it, frames, &config_toml)?;
            last_saved = it;
        }
        let workers_msg = cluster.as_ref().map_or(String::new(), |c| {
            let each = throughput
                .iter()
                .map(|(w, s)| format!("w{w} {:.1}k/s", s.frames_per_s / 1e3))
                .collect::<Vec<_>>()
                .join(", ");
            format!("  workers {} [{each}]  lag {}", c.live_workers().len(), row.policy_lag)
        });
        if let Some(c) = &cluster {
            c.publish_iteration(&row.iteration_stats(iterations, it, c.live_workers().len(), started.elapsed()));
        }
        bar.set_message(format!(
            "{:.0} frames/s  return {:.2}  targets {:.2}{workers_msg}",
            row.frames_per_s, row.return_mean, row.targets_acquired
        ));
        bar.inc(1);
    }
    bar.finish();
    if let Some(mut c) = cluster {
        c.stop();
    }
    if let Some(d) = dashboard {
        dashboard_done.store(true, std::sync::atomic::Ordering::SeqCst);
        match d.join() {
            Ok(Err(e)) => eprintln!("skein train: the dashboard failed: {e:#}"),
            Err(_) => eprintln!("skein train: the dashboard thread panicked"),
            Ok(Ok(())) => {}
        }
    }
    // The training figures (`skein report` redraws them at any time).
    if completed >= start
        && let Err(e) = crate::report::training_figures(&run_dir)
    {
        eprintln!("skein train: could not draw the training figures: {e:#}");
    }
    if shared::services::stop_requested() {
        if completed > last_saved {
            checkpoint::save(&ckpt_dir, &mappo, collector.as_ref(), completed, frames, &config_toml)?;
        }
        eprintln!(
            "skein train: interrupted after iteration {completed}; `skein train --resume {}` continues",
            run_dir.display()
        );
        return Ok(());
    }
    eprintln!("skein train: done, {frames} frames; metrics in {}", run_dir.join("metrics.csv").display());
    Ok(())
}

/// The run id of a run directory: "<parent>-<name>" of its canonical path, reduced to
/// [A-Za-z0-9_-], its last 40 characters.
pub fn run_id_of(dir: &Path) -> String {
    // "<parent>-<name>": an ablation's DIR/R1 and another's OTHER/R1 do not meet.
    let path = dir.canonicalize().unwrap_or_else(|_| dir.to_path_buf());
    let part = |p: Option<&std::ffi::OsStr>| p.map(|n| n.to_string_lossy().into_owned());
    let name = part(path.file_name()).unwrap_or_else(|| "run".into());
    let full = match part(path.parent().and_then(Path::file_name)) {
        Some(parent) => format!("{parent}-{name}"),
        None => name,
    };
    let id: Vec<char> =
        full.chars().map(|c| if c.is_ascii_alphanumeric() || c == '-' || c == '_' { c } else { '_' }).collect();
    // The last 40 characters: the run's own name is the part that tells runs apart.
    let id: String = id[id.len().saturating_sub(40)..].iter().collect();
    if id.is_empty() { "run".into() } else { id }
}
