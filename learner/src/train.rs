//! `skein train`: collect with the in-process collector, update with MAPPO, log one row
//! per iteration to `metrics.csv` and `metrics.jsonl` in the run directory.

use crate::checkpoint;
use crate::mappo::{Mappo, StepStats, explained_variance};
use actor::{Collector, EpisodeStats};
use anyhow::{Context, bail};
use serde::Serialize;
use shared::config::Config;
use shared::rollout::Chunk;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// Options of `skein train`.
#[derive(Debug, Clone, clap::Args)]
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
    let (cfg, run_dir) = match &args.resume {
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
    let iterations = args.iterations.unwrap_or(cfg.train.iterations);
    if iterations == 0 {
        bail!("--iterations must be >= 1");
    }
    let ckpt_dir = run_dir.join("checkpoints");
    std::fs::create_dir_all(&ckpt_dir).with_context(|| format!("cannot create run directory {}", run_dir.display()))?;
    let config_toml = cfg.to_toml()?;

    let steps = cfg.train.frames_per_batch / cfg.train.n_envs;
    let mut collector = Collector::new(&cfg, 0..cfg.train.n_envs as u64, steps)?;
    let mut mappo = Mappo::new(&cfg)?;
    let (mut start, mut frames) = (1u64, 0u64);
    let mut metrics = if args.resume.is_some() {
        let ckpt = checkpoint::latest(&ckpt_dir)?
            .with_context(|| format!("{} holds no checkpoint to resume from", ckpt_dir.display()))?;
        let meta = checkpoint::load(&ckpt, &mut mappo, &mut collector)?;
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
        "skein train: {} envs x {} steps = {} frames per iteration, iterations {}..={}; policy {} parameters, critic {}; run directory {}",
        cfg.train.n_envs,
        steps,
        cfg.train.frames_per_batch,
        start,
        iterations,
        pa,
        pc,
        run_dir.display()
    );
    let layout = collector.chunk_layout();
    let mut chunk = vec![0f32; layout.len()];
    let learner_pool = rayon::ThreadPoolBuilder::new()
        .num_threads(crate::mappo::learner_threads(&cfg))
        .build()
        .context("cannot start the learner's threads")?;
    let bar = indicatif::ProgressBar::new(iterations);
    bar.set_position(start - 1);
    bar.set_style(
        indicatif::ProgressStyle::with_template("{bar:30} {pos}/{len} it  {msg}  ETA {eta}").expect("a valid template"),
    );
    for it in start..=iterations {
        let t0 = Instant::now();
        let episodes = collector.collect(mappo.policy(), &mut chunk)?;
        let collect_s = t0.elapsed().as_secs_f64();
        let t1 = Instant::now();
        // Each learner thread takes a share of every minibatch.
        let (batch, (stats, _)) = learner_pool.install(|| -> candle_core::Result<_> {
            let batch = mappo.prepare(&[Chunk { layout, data: &chunk }])?;
            let stats = mappo.update(&batch)?;
            Ok((batch, stats))
        })?;
        let learn_s = t1.elapsed().as_secs_f64();
        frames += batch.frames as u64;
        let ev = explained_variance(&batch.values, &batch.returns);
        let time = IterationTime { frames: batch.frames, collect_s, learn_s };
        let row = MetricsRow::new(it, frames, &episodes, &stats, ev, time);
        metrics.write(&row)?;
        if it % cfg.train.checkpoint_every == 0 || it == iterations {
            checkpoint::save(&ckpt_dir, &mappo, &collector, it, frames, &config_toml)?;
        }
        bar.set_message(format!(
            "{:.0} frames/s  return {:.2}  targets {:.2}",
            row.frames_per_s, row.return_mean, row.targets_acquired
        ));
        bar.inc(1);
    }
    bar.finish();
    eprintln!("skein train: done, {frames} frames; metrics in {}", run_dir.join("metrics.csv").display());
    Ok(())
}
