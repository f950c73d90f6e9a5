//! `skein train`: collect with the in-process collector, update with MAPPO, log one row
//! per iteration to `metrics.csv` and `metrics.jsonl` in the run directory.

use crate::algo::divergence;
use crate::algo::mappo::{Mappo, StepStats, explained_variance};
use crate::cluster::{Cluster, ClusterOptions};
use crate::run::checkpoint;
use crate::run::progress::{self, EpisodeWindow, IterationClock, IterationLine};
use crate::run::run_dir::{self, Outcome, RunInfo};
use crate::run::run_log;
use crate::say;
use actor::collector::CollectorSnapshot;
use actor::{Collector, EpisodeStats};
use anyhow::{Context, bail};
use serde::Serialize;
use shared::config::{Config, TrainMode};
use shared::rollout::{Chunk, ChunkLayout};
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
    /// Run directory, new or empty (default: runs/run-<UTC date>-<time>).
    #[arg(long)]
    pub run_dir: Option<PathBuf>,
    /// Delete what a previous run left in --run-dir first (only a skein run directory).
    #[arg(long, requires = "run_dir")]
    pub force: bool,
    /// Iterations to run in all (default: train.iterations of the config; for --resume,
    /// the iterations the run was started for).
    #[arg(long)]
    pub iterations: Option<u64>,
    /// Continue the run in this directory from its last checkpoint (its own config).
    #[arg(long, value_name = "RUN_DIR", conflicts_with_all = ["config", "sets", "run_dir", "force"])]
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
    /// The run's id: the name of its shared-memory services, for `skein worker --run` and
    /// `skein monitor --run` (default: the run directory's parent and name; a resume
    /// keeps the id the run had). Letters, digits, '-' and '_', at most 40.
    #[arg(long, value_name = "ID")]
    pub run_id: Option<String>,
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

/// This machine's `configs/machines/<hostname>.toml`, if it has one.
fn machine_file() -> anyhow::Result<Option<MachineFile>> {
    let h = shared::stats::host_name();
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
    /// Non-finite actions per episode (agent-steps, replaced by zero).
    pub invalid_actions: f64,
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
            invalid_actions: ep.mean(ep.invalid_actions),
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
    fn iteration_stats(
        &self,
        iterations: u64,
        version: u64,
        live: usize,
        elapsed: Duration,
        eta_s: f64,
    ) -> IterationStats {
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
            invalid_actions: self.invalid_actions,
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
            eta_s,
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
    /// resumed run continues from); rows written after it (before a crash) are cut back,
    /// atomically, then redone. Both files must then hold iterations 1..=iteration, each
    /// once and in order: metrics that do not belong to the checkpoint are refused.
    fn resume(dir: &Path, iteration: u64) -> anyhow::Result<Self> {
        let (csv, jsonl) = (dir.join("metrics.csv"), dir.join("metrics.jsonl"));
        // Both files are checked before either is changed.
        let (header_written, csv_body) =
            cut_back(&csv, iteration, Some("iteration,"), &|l| l.split(',').next()?.parse().ok())?;
        let (_, jsonl_body) = cut_back(&jsonl, iteration, None, &|l| {
            serde_json::from_str::<serde_json::Value>(l).ok()?["iteration"].as_u64()
        })?;
        for (path, body) in [(&csv, csv_body), (&jsonl, jsonl_body)] {
            if let Some(body) = body {
                replace_atomically(path, &body)?;
            }
        }
        let open = |name: &str| {
            std::fs::OpenOptions::new()
                .append(true)
                .open(dir.join(name))
                .with_context(|| format!("cannot open {}", dir.join(name).display()))
        };
        Ok(MetricsWriter { csv: open("metrics.csv")?, jsonl: open("metrics.jsonl")?, header_written })
    }

    /// Appends `row`; returns it as JSON (for the TensorBoard file).
    fn write(&mut self, row: &MetricsRow) -> anyhow::Result<serde_json::Value> {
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
        Ok(v)
    }
}

/// What `skein train` will do, resolved from its flags and files before anything is
/// written: the effective config (flags applied, validated), the workers, the iterations.
struct Resolved {
    cfg: Config,
    /// The run directory of a `--resume`.
    resume: Option<PathBuf>,
    /// The run's `run.json` (a resume of a run that has one).
    info: Option<RunInfo>,
    workers: usize,
    iterations: u64,
}

/// Applies every flag to the config and validates the result, creating nothing.
fn resolve(args: &TrainArgs) -> anyhow::Result<Resolved> {
    let (mut cfg, info) = match &args.resume {
        Some(dir) => {
            let cfg =
                Config::load(&dir.join("config.toml")).with_context(|| format!("cannot resume {}", dir.display()))?;
            (cfg, RunInfo::read(dir)?)
        }
        None => (Config::resolve(args.config.as_deref(), &args.sets)?, None),
    };
    let (workers, envs_per_worker) = machine_plan(args)?;
    crate::usage_ensure!(
        workers <= shared::wire::MAX_WORKERS,
        "--workers {workers}: at most {} workers per run",
        shared::wire::MAX_WORKERS
    );
    if let (Some(e), true, None) = (envs_per_worker, workers > 0, &args.resume) {
        crate::usage_ensure!(e >= 1, "--envs-per-worker must be >= 1");
        let steps = cfg.train.frames_per_batch / cfg.train.n_envs;
        let Some((n_envs, frames)) = workers.checked_mul(e).and_then(|n| Some((n, n.checked_mul(steps)?))) else {
            crate::usage_bail!("--workers {workers} x --envs-per-worker {e} x {steps} steps: too many frames to count");
        };
        cfg.train.n_envs = n_envs;
        cfg.train.frames_per_batch = frames;
        cfg.validate().map_err(|errors| shared::config::ConfigLoadError::Invalid {
            origin: format!("--workers {workers} --envs-per-worker {e} (train.n_envs = {n_envs})"),
            errors,
        })?;
    }
    // A resume continues to the iterations the run was started for, unless told.
    let iterations = args.iterations.or(info.as_ref().map(|i| i.iterations)).unwrap_or(cfg.train.iterations);
    crate::usage_ensure!(iterations >= 1, "--iterations must be >= 1");
    let in_process = workers == 0 && args.listen.is_none();
    crate::usage_ensure!(
        !(args.monitor && in_process),
        "--monitor shows the workers' stats: it needs worker processes (--workers >= 1)"
    );
    if workers > 0 {
        shm_preflight(&cfg, workers, args.resume.is_some())?;
    }
    Ok(Resolved { cfg, resume: args.resume.clone(), info, workers, iterations })
}

/// Refuses (a usage error) a run whose workers would write more into shared memory
/// than `/dev/shm` has free (see `shared::shm::ShmNeed`: past it a worker dies of
/// SIGBUS mid-run), with the numbers and what to change. Where `/dev/shm` cannot be
/// read, nothing is checked.
fn shm_preflight(cfg: &Config, workers: usize, resuming: bool) -> anyhow::Result<()> {
    use shared::shm::{self, human_bytes};
    let steps = cfg.train.frames_per_batch / cfg.train.n_envs;
    let share = cfg.train.n_envs.div_ceil(workers);
    let chunk = ChunkLayout::for_config(cfg, share, steps).checked_len();
    let asynchronous = cfg.train.mode == TrainMode::Async;
    let n_params = shared::model::dense::build_policy(cfg)?.0.len();
    let snapshot = snapshot_bytes(cfg, share, steps)?;
    // A resumed run's learner publishes every env once (`restore`).
    let restore = if resuming { snapshot_bytes(cfg, cfg.train.n_envs, steps)? } else { Some(0) };
    let Ok(free) = shm::available(Path::new(shm::SHM_DIR)) else {
        return Ok(());
    };
    let change =
        "lower train.n_envs or train.frames_per_batch, or enlarge /dev/shm (mount -o remount,size=SIZE /dev/shm)";
    let need = chunk.and_then(|c| {
        let mut need = shm::run_need(workers, c, asynchronous, n_params, snapshot?)?;
        need.learner = need.learner.checked_add(restore?)?;
        need.total = need.total.checked_add(restore?)?;
        Some(need)
    });
    let Some(need) = need else {
        crate::usage_bail!(
            "train.n_envs = {} x {steps} steps per chunk with --workers {workers}: more shared memory than can be \
             counted; {change}",
            cfg.train.n_envs
        );
    };
    crate::usage_ensure!(
        need.total <= free,
        "the run writes {} into shared memory and {} has {} free: each of the {workers} worker processes writes \
         {} chunk(s) of {} at a time ({share} of train.n_envs = {} envs x {steps} steps{}), the learner {}. \
         To fit: {change}",
        human_bytes(need.total),
        shm::SHM_DIR,
        human_bytes(free),
        need.in_flight,
        human_bytes(need.chunk_bytes),
        cfg.train.n_envs,
        match (asynchronous, snapshot) {
            (true, _) => ", async mode".to_string(),
            (false, Some(b)) => format!("; and its envs for checkpoints, {}", human_bytes(b)),
            (false, None) => String::new(),
        },
        human_bytes(need.learner)
    );
    Ok(())
}

/// The bytes a worker of `envs` envs writes when a checkpoint asks for its envs: the
/// JSON of one fresh env twice over (numbers grow longer than a fresh env's as episodes
/// run: 2.5 kB per env measured mid-run for the paper team) per env, and the first
/// sample of its snapshots publisher. `None` on overflow.
fn snapshot_bytes(cfg: &Config, envs: usize, steps: usize) -> anyhow::Result<Option<u64>> {
    let one = actor::env_transfer::encode(&Collector::new(cfg, 0..1, steps)?.snapshot()).len() as u64;
    Ok(one
        .checked_mul(2)
        .and_then(|b| b.checked_mul(envs as u64)?.checked_add(actor::worker::SNAPSHOT_INITIAL_BYTES as u64)))
}

/// A metrics file cut back to the rows of iterations 1..=`iteration`: whether it has its
/// header line (`header`: the prefix of one, for the CSV), and its new text where that
/// differs. Refuses a file whose rows up to the checkpoint are not exactly
/// 1..=iteration, or that holds a line that is no row. Changes nothing.
fn cut_back(
    path: &Path,
    iteration: u64,
    header: Option<&str>,
    iter_of: &dyn Fn(&str) -> Option<u64>,
) -> anyhow::Result<(bool, Option<String>)> {
    let text = match std::fs::read_to_string(path) {
        Ok(t) => t,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound && iteration == 0 => String::new(),
        Err(e) => return Err(e).with_context(|| format!("cannot read {} to resume", path.display())),
    };
    let mut kept: Vec<&str> = Vec::new();
    let mut iterations = Vec::new();
    let mut has_header = false;
    for (n, line) in text.lines().enumerate() {
        if n == 0 && header.is_some_and(|h| line.starts_with(h)) {
            has_header = true;
            kept.push(line);
            continue;
        }
        let Some(i) = iter_of(line) else {
            bail!("{} line {}: not a metrics row: the file is damaged; resume refused", path.display(), n + 1);
        };
        if i <= iteration {
            kept.push(line);
            iterations.push(i);
        }
    }
    if iterations.iter().copied().ne(1..=iteration) {
        bail!(
            "{}: holds iterations {} up to the checkpoint's iteration {iteration}, not 1..={iteration} once each: \
             these metrics do not belong to that checkpoint; resume refused (nothing was changed)",
            path.display(),
            ranges(&iterations)
        );
    }
    let mut body = kept.join("\n");
    if !body.is_empty() {
        body.push('\n');
    }
    Ok((has_header, (body != text).then_some(body)))
}

/// Replaces `path` by `body`: a temporary file, synced, renamed over it.
fn replace_atomically(path: &Path, body: &str) -> anyhow::Result<()> {
    let tmp = path.with_extension("tmp");
    std::fs::write(&tmp, body).with_context(|| format!("cannot write {}", tmp.display()))?;
    std::fs::File::open(&tmp).and_then(|f| f.sync_all()).with_context(|| format!("cannot sync {}", tmp.display()))?;
    std::fs::rename(&tmp, path).with_context(|| format!("cannot replace {}", path.display()))
}

/// `1-3, 6-8` for [1, 2, 3, 6, 7, 8]; `none` for [].
fn ranges(its: &[u64]) -> String {
    let mut out: Vec<String> = Vec::new();
    let mut k = 0;
    while k < its.len() {
        let start = its[k];
        while k + 1 < its.len() && its[k + 1] == its[k] + 1 {
            k += 1;
        }
        out.push(if its[k] == start { start.to_string() } else { format!("{start}-{}", its[k]) });
        k += 1;
    }
    if out.is_empty() { "none".into() } else { out.join(", ") }
}

/// Runs `skein train`: resolves and validates everything, takes the run directory, then
/// trains, logging to its `train.log`.
pub fn run(args: &TrainArgs) -> anyhow::Result<Finish> {
    let resolved = resolve(args)?;
    // A running training's directory is refused before anything is written: a new run
    // by claim_new (not empty), a resume by the lock.
    if let Some(id) = &args.run_id {
        check_run_id(id)?;
    }
    let (run_dir, _lock) = match &resolved.resume {
        Some(dir) => (dir.clone(), run_dir::RunLock::take(dir)?),
        None => run_dir::claim_new(args.run_dir.as_deref(), args.force)?,
    };
    let run_id = match (&args.run_id, &resolved.info) {
        (Some(id), _) => id.clone(),
        (None, Some(info)) => info.run_id.clone(),
        (None, None) => run_id_of(&run_dir),
    };
    let in_process = resolved.workers == 0 && args.listen.is_none();
    if !in_process && shared::wire::scan(&run_id).learner {
        // Nothing of ours is in the directory yet but the lock of a new one.
        if resolved.resume.is_none() && std::fs::read_dir(&run_dir).is_ok_and(|d| d.count() == 1) {
            let _ = std::fs::remove_dir_all(&run_dir);
        }
        crate::usage_bail!(
            "run id {run_id} is taken: a live training on this host uses it (another run directory ending in the \
             same parent and name). Pick another with --run-id ID, or another directory name"
        );
    }
    run_log::open(&run_dir.join("train.log"))?;
    let result = train(args, resolved, &run_dir, &run_id);
    if let Err(e) = &result {
        run_log::file_only(&format!("error: {e:#}"));
    }
    run_log::close();
    result
}

/// Where a run's iterations start: 1 and 0 frames, or after its newest checkpoint.
struct Start {
    iteration: u64,
    frames: u64,
    metrics: MetricsWriter,
    /// The checkpoint's envs, for the workers of a resumed multi-process run.
    envs: Option<CollectorSnapshot>,
}

/// Loads the newest checkpoint of a resumed run (and its envs, in process) and cuts its
/// metrics back to it; writes a new run's config files.
fn start_run(
    run_dir: &Path,
    resumed: bool,
    cfg: &Config,
    config_toml: &str,
    mappo: &mut Mappo,
    collector: Option<&mut Collector>,
) -> anyhow::Result<Start> {
    let ckpt_dir = run_dir.join("checkpoints");
    if !resumed {
        std::fs::write(run_dir.join("config.toml"), config_toml).context("cannot write the resolved config")?;
        std::fs::write(run_dir.join("config-diff.toml"), run_dir::config_diff(cfg)?)
            .context("cannot write config-diff.toml")?;
        return Ok(Start { iteration: 1, frames: 0, metrics: MetricsWriter::create(run_dir)?, envs: None });
    }
    let ckpt = checkpoint::latest(&ckpt_dir)?
        .with_context(|| format!("{} holds no checkpoint to resume from", ckpt_dir.display()))?;
    let in_process = collector.is_some();
    let meta = checkpoint::load(&ckpt, mappo, collector)?;
    match (&meta.collector, in_process) {
        (Some(_), true) => say!("skein train: envs and sampling streams restored from {}", ckpt.display()),
        (Some(e), false) => {
            say!("skein train: the workers take their envs from {} ({} envs)", ckpt.display(), e.envs.len())
        }
        (None, _) => say!("skein train: {} holds no envs: they start afresh from their seeds", ckpt.display()),
    }
    if meta.config_toml != config_toml {
        bail!(
            "{}: the checkpoint was written with another config than {}",
            ckpt.display(),
            run_dir.join("config.toml").display()
        );
    }
    Ok(Start {
        iteration: meta.iteration + 1,
        frames: meta.frames,
        metrics: MetricsWriter::resume(run_dir, meta.iteration)?,
        envs: if in_process { None } else { meta.collector },
    })
}

/// One iteration's collection and update.
struct IterationOutput {
    frames: usize,
    stats: StepStats,
    explained_variance: f64,
    episodes: EpisodeStats,
    frames_by_worker: String,
    lag: u64,
    /// (bytes the collectors copied, chunk bytes).
    copies: (u64, u64),
    collect_s: f64,
    learn_s: f64,
}

/// Collects iteration `it` (in process, or gathered from the workers) and updates the
/// networks; `None` when the workers are gone or a stop was asked for while waiting.
fn collect_and_learn(
    it: u64,
    collector: &mut Option<Collector>,
    chunk: &mut [f32],
    cluster: &mut Option<Cluster>,
    mappo: &mut Mappo,
    pool: &rayon::ThreadPool,
) -> anyhow::Result<Option<IterationOutput>> {
    let t0 = Instant::now();
    // A policy that turned non-finite stops the run (crate::algo::divergence).
    let learn = |mappo: &mut Mappo, chunks: &[Chunk<'_>]| {
        pool.install(|| -> anyhow::Result<_> {
            let batch = mappo.prepare(chunks)?;
            let (n_agents, n_holonomic) = mappo.agent_counts();
            divergence::check_batch(it, &batch, n_agents, n_holonomic)?;
            let (stats, _) = mappo.update(&batch)?;
            divergence::check_parameters(it, "policy", &mappo.actor)?;
            divergence::check_parameters(it, "critic", &mappo.critic)?;
            Ok((batch.frames, stats, explained_variance(&batch.values, &batch.returns)))
        })
    };
    if let Some(col) = collector {
        let before = col.bytes_copied();
        let episodes = col.collect(mappo.policy(), chunk)?;
        let copies = (col.bytes_copied() - before, 4 * chunk.len() as u64);
        let collect_s = t0.elapsed().as_secs_f64();
        let t1 = Instant::now();
        let (frames, stats, ev) = learn(mappo, &[Chunk { layout: col.chunk_layout(), data: chunk }])?;
        let learn_s = t1.elapsed().as_secs_f64();
        return Ok(Some(IterationOutput {
            frames,
            stats,
            explained_variance: ev,
            episodes,
            frames_by_worker: String::new(),
            lag: 0,
            copies,
            collect_s,
            learn_s,
        }));
    }
    let cl = cluster.as_mut().context("neither an in-process collector nor workers")?;
    let Some(gathered) = cl.gather(it - 1)? else { return Ok(None) };
    let collect_s = t0.elapsed().as_secs_f64();
    let t1 = Instant::now();
    let mut episodes = EpisodeStats::default();
    for (h, _, _) in &gathered.chunks {
        episodes.merge(&EpisodeStats::from_array(&h.episodes));
    }
    let (frames, stats, ev) = learn(mappo, &gathered.views())?;
    let frames_by_worker =
        gathered.frames_by_worker.iter().map(|(w, f)| format!("{w}:{f}")).collect::<Vec<_>>().join(";");
    let (lag, copies) = (gathered.max_lag, gathered.copy_counts());
    drop(gathered);
    cl.publish_weights(it, &mappo.actor.data)?;
    let learn_s = t1.elapsed().as_secs_f64();
    Ok(Some(IterationOutput {
        frames,
        stats,
        explained_variance: ev,
        episodes,
        frames_by_worker,
        lag,
        copies,
        collect_s,
        learn_s,
    }))
}

/// Writes checkpoints and keeps `train.keep_checkpoints` of them.
struct Checkpoints<'a> {
    dir: PathBuf,
    keep: usize,
    config_toml: &'a str,
    /// The newest iteration saved.
    last_saved: u64,
}

impl Checkpoints<'_> {
    /// A periodic checkpoint: written, then all but the newest `keep` removed.
    fn periodic(&mut self, mappo: &Mappo, envs: Option<CollectorSnapshot>, it: u64, frames: u64) -> anyhow::Result<()> {
        checkpoint::save(&self.dir, mappo, envs, it, frames, self.config_toml)?;
        self.last_saved = it;
        let removed = checkpoint::rotate(&self.dir, self.keep)?;
        run_log::file_only(&format!("skein train: checkpoint {it:08} written; removed {removed:?}"));
        Ok(())
    }

    /// The final checkpoint of this session: the older ones are rotated first, so it is
    /// kept in addition to the newest `keep`.
    fn last(&mut self, mappo: &Mappo, envs: Option<CollectorSnapshot>, it: u64, frames: u64) -> anyhow::Result<()> {
        checkpoint::rotate(&self.dir, self.keep)?;
        checkpoint::save(&self.dir, mappo, envs, it, frames, self.config_toml)?;
        self.last_saved = it;
        run_log::file_only(&format!("skein train: final checkpoint {it:08} written"));
        Ok(())
    }
}

/// The training itself, in a run directory that is ours.
fn train(args: &TrainArgs, resolved: Resolved, run_dir: &Path, run_id: &str) -> anyhow::Result<Finish> {
    let Resolved { cfg, resume, info, workers, iterations } = resolved;
    let ckpt_dir = run_dir.join("checkpoints");
    std::fs::create_dir_all(&ckpt_dir).with_context(|| format!("cannot create {}", ckpt_dir.display()))?;
    let config_toml = cfg.to_toml()?;
    let steps = cfg.train.frames_per_batch / cfg.train.n_envs;
    // `--workers 0` collects in this process, unless workers come from other hosts.
    let in_process = workers == 0 && args.listen.is_none();
    let mut collector = if in_process { Some(Collector::new(&cfg, 0..cfg.train.n_envs as u64, steps)?) } else { None };
    let mut mappo = Mappo::new(&cfg)?;
    let Start { iteration: start, mut frames, mut metrics, envs } =
        start_run(run_dir, resume.is_some(), &cfg, &config_toml, &mut mappo, collector.as_mut())?;
    if start > iterations {
        crate::usage_bail!(
            "{}: nothing to do, the run has {} of {iterations} iterations; give --iterations N above {} to train on",
            run_dir.display(),
            start - 1,
            start - 1
        );
    }
    let threads = crate::algo::mappo::learner_threads(&cfg);
    let mut info =
        info.unwrap_or(RunInfo { run_id: run_id.to_string(), seed: cfg.train.seed, iterations, sessions: vec![] });
    info.iterations = iterations;
    info.run_id = run_id.to_string();
    info.sessions.push(RunInfo::session(start, threads, if in_process { 0 } else { workers }));
    info.write(run_dir)?;
    run_dir::append_command(run_dir, info.sessions.last().context("the session just added")?)?;
    if start > 1 {
        say!("skein train: resuming {} from iteration {}", run_dir.display(), start - 1);
    }
    let (pa, pc) = mappo.parameter_counts();
    say!(
        "skein train: {} envs x {} steps = {} frames per iteration, iterations {}..={}; policy {} parameters, critic {}; {}; seed {}; skein {} ({}); run directory {}",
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
        cfg.train.seed,
        run_dir::VERSION,
        run_dir::GIT_REVISION,
        run_dir.display()
    );
    let result = iterate(
        args,
        &cfg,
        run_dir,
        &config_toml,
        Loop { start, iterations, workers, in_process, restore_envs: envs },
        &mut mappo,
        &mut collector,
        &mut frames,
        &mut metrics,
        run_id,
    );
    let (completed, outcome) = match &result {
        Ok(r) => (
            Some(r.completed).filter(|c| *c >= start),
            if r.interrupted { Outcome::Interrupted } else { Outcome::Done },
        ),
        Err(_) => (None, Outcome::Failed),
    };
    info.end_session(completed, outcome);
    info.write(run_dir)?;
    let r = result?;
    if r.interrupted {
        say!(
            "skein train: interrupted after iteration {}; `skein train --resume {}` continues",
            r.completed,
            run_dir.display()
        );
        Ok(Finish::Interrupted)
    } else {
        say!("skein train: done, {frames} frames; metrics in {}", run_dir.join("metrics.csv").display());
        Ok(Finish::Done)
    }
}

/// How a `skein train` session ended without an error.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Finish {
    /// Every asked-for iteration ran.
    Done,
    /// Stopped early by Ctrl-C / SIGINT / SIGTERM, after a final checkpoint.
    Interrupted,
}

/// The iterations one session runs.
struct Loop {
    start: u64,
    iterations: u64,
    workers: usize,
    in_process: bool,
    /// A resumed run's envs for its workers.
    restore_envs: Option<CollectorSnapshot>,
}

/// How the iterations ended.
struct LoopEnd {
    /// The last iteration completed (start - 1 if none).
    completed: u64,
    /// Stopped before the last iteration (Ctrl-C, the dashboard, the workers gone).
    interrupted: bool,
}

/// The workers, the dashboard or progress bar, and the iterations from `lp.start`.
#[allow(clippy::too_many_arguments)]
fn iterate(
    args: &TrainArgs,
    cfg: &Config,
    run_dir: &Path,
    config_toml: &str,
    lp: Loop,
    mappo: &mut Mappo,
    collector: &mut Option<Collector>,
    frames: &mut u64,
    metrics: &mut MetricsWriter,
    run_id: &str,
) -> anyhow::Result<LoopEnd> {
    let Loop { start, iterations, workers, in_process, restore_envs } = lp;
    let learner_pool = rayon::ThreadPoolBuilder::new()
        .num_threads(crate::algo::mappo::learner_threads(cfg))
        .build()
        .context("cannot start the learner's threads")?;
    let mut cluster = if !in_process {
        let opts = ClusterOptions {
            workers,
            respawn: args.respawn,
            mode: u32::from(cfg.train.mode == TrainMode::Async),
            max_policy_lag: cfg.train.max_policy_lag,
            listen: args.listen.clone(),
            worker_timeout: (cfg.train.worker_timeout_s > 0.0)
                .then(|| Duration::from_secs_f64(cfg.train.worker_timeout_s)),
        };
        let schema = actor::worker::policy_schema(&mappo.actor);
        let mut c = Cluster::start(cfg, config_toml, run_id, schema, mappo.actor.len(), opts)?;
        say!("skein train: run id {run_id} (join with `skein worker --run {run_id}`)");
        // Before the weights: a worker builds its first envs once it has both. Workers
        // of other hosts would never see them (the bridge does not carry them).
        match (&restore_envs, &args.listen) {
            (Some(envs), None) => c.publish_restore(start - 1, envs)?,
            (Some(_), Some(_)) => say!("skein train: workers of other hosts take part: the envs start afresh"),
            (None, _) => {}
        }
        c.publish_weights(start - 1, &mappo.actor.data)?;
        Some(c)
    } else {
        None
    };
    let mut chunk = collector.as_ref().map(|c| vec![0f32; c.chunk_layout().len()]).unwrap_or_default();
    let dashboard_done = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let dashboard = match (&cluster, args.monitor) {
        (Some(_), true) => {
            let (run_id, done) = (run_id.to_string(), dashboard_done.clone());
            // The dashboard owns the terminal: lines go to train.log only.
            run_log::set_terminal(false);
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
    bar.set_style(indicatif::ProgressStyle::with_template("{bar:30} {pos}/{len} it  {msg}").expect("a valid template"));
    bar.set_message(format!("starting; ETA - ({} iterations left)", iterations - start + 1));
    run_log::set_bar(Some(bar.clone()));
    let mut tb = crate::run::tensorboard::EventWriter::create(run_dir, start)?;
    let mut ckpts = Checkpoints {
        dir: run_dir.join("checkpoints"),
        keep: cfg.train.keep_checkpoints,
        config_toml,
        last_saved: start - 1,
    };
    let mut window = EpisodeWindow::new(progress::EPISODE_WINDOW);
    let mut clock = IterationClock::new(progress::TIME_WINDOW);
    let mut completed = start - 1;
    let started = Instant::now();
    let result = (|| -> anyhow::Result<()> {
        for it in start..=iterations {
            if shared::services::stop_requested() {
                break;
            }
            let t0 = Instant::now();
            let Some(out) = collect_and_learn(it, collector, &mut chunk, &mut cluster, mappo, &learner_pool)? else {
                break;
            };
            *frames += out.frames as u64;
            let time = IterationTime { frames: out.frames, collect_s: out.collect_s, learn_s: out.learn_s };
            let mut row = MetricsRow::new(it, *frames, &out.episodes, &out.stats, out.explained_variance, time);
            row.policy_lag = out.lag;
            row.frames_by_worker = out.frames_by_worker;
            let throughput = cluster.as_mut().map(|c| c.worker_throughput()).unwrap_or_default();
            row.worker_frames_per_s =
                throughput.iter().map(|(w, s)| format!("{w}:{:.0}", s.frames_per_s)).collect::<Vec<_>>().join(";");
            (row.collector_bytes_copied, row.chunk_bytes) = out.copies;
            let json = metrics.write(&row)?;
            tb.write_row(it, &json)?;
            completed = it;
            clock.push(t0.elapsed().as_secs_f64());
            window.push(out.episodes.episodes, out.episodes.return_sum, out.episodes.targets);
            let eta = clock.eta(iterations - it);
            let workers_msg = cluster.as_ref().map_or(String::new(), |c| {
                let each = throughput
                    .iter()
                    .map(|(w, s)| format!("w{w} {:.1}k/s", s.frames_per_s / 1e3))
                    .collect::<Vec<_>>()
                    .join(", ");
                format!("  workers {} [{each}]  lag {}", c.live_workers().len(), row.policy_lag)
            });
            if let Some(c) = &cluster {
                let eta_s = eta.map_or(f64::NAN, |d| d.as_secs_f64());
                c.publish_iteration(&row.iteration_stats(
                    iterations,
                    it,
                    c.live_workers().len(),
                    started.elapsed(),
                    eta_s,
                ));
            }
            let line = IterationLine {
                iteration: it,
                iterations,
                frames_per_s: row.frames_per_s,
                collect_s: row.collect_s,
                learn_s: row.learn_s,
                episodes: row.episodes,
                return_mean: row.return_mean,
                targets: row.targets_acquired,
                entropy: [row.entropy_holonomic, row.entropy_diff_drive],
                window: window.mean(),
                eta,
            };
            bar.set_message(line.bar_message(&workers_msg));
            bar.inc(1);
            // The bar shows the iteration on a terminal; elsewhere (nohup, a pipe) the
            // summary line does.
            if run_log::bar_visible() {
                run_log::file_only(&line.summary(&workers_msg));
            } else {
                run_log::line(&line.summary(&workers_msg));
            }
            if it == iterations {
                ckpts.last(mappo, envs_now(collector.as_ref(), cluster.as_mut(), it), it, *frames)?;
            } else if it % cfg.train.checkpoint_every == 0 {
                ckpts.periodic(mappo, envs_now(collector.as_ref(), cluster.as_mut(), it), it, *frames)?;
            }
        }
        Ok(())
    })();
    let interrupted = completed < iterations;
    // An interrupted run keeps its real position on the bar.
    if interrupted {
        bar.abandon()
    } else {
        bar.finish()
    }
    run_log::set_bar(None);
    run_log::file_only(&format!("{completed}/{iterations} it  {}", bar.message()));
    // The workers' envs for the final checkpoint of an interrupted run, before they stop.
    let final_envs = (result.is_ok() && interrupted && completed > ckpts.last_saved && completed >= start)
        .then(|| envs_now(collector.as_ref(), cluster.as_mut(), completed))
        .flatten();
    if let Some(mut c) = cluster {
        c.stop();
    }
    if let Some(d) = dashboard {
        dashboard_done.store(true, std::sync::atomic::Ordering::SeqCst);
        match d.join() {
            Ok(Err(e)) => say!("skein train: the dashboard failed: {e:#}"),
            Err(_) => say!("skein train: the dashboard thread panicked"),
            Ok(Ok(())) => {}
        }
        run_log::set_terminal(true);
    }
    result?;
    // The training figures (`skein report` redraws them at any time).
    if completed >= start
        && let Err(e) = crate::plots::report::training_figures(run_dir)
    {
        say!("skein train: could not draw the training figures: {e:#}");
    }
    if interrupted && completed > ckpts.last_saved {
        ckpts.last(mappo, final_envs, completed, *frames)?;
    }
    Ok(LoopEnd { completed, interrupted })
}

/// Every env and sampling stream as they stand before the chunk of iteration `it + 1`:
/// this process's, or the workers' (see [`Cluster::env_snapshot`]).
fn envs_now(collector: Option<&Collector>, cluster: Option<&mut Cluster>, it: u64) -> Option<CollectorSnapshot> {
    match (collector, cluster) {
        (Some(c), _) => Some(c.snapshot()),
        (None, Some(c)) => c.env_snapshot(it),
        (None, None) => None,
    }
}

/// Checks a `--run-id`: 1 to 40 of [A-Za-z0-9_-] (it names shared-memory services).
fn check_run_id(id: &str) -> anyhow::Result<()> {
    crate::usage_ensure!(
        !id.is_empty() && id.len() <= 40 && id.chars().all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_'),
        "--run-id {id:?}: expected 1 to 40 letters, digits, '-' or '_'"
    );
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
