//! One training session (`skein train`): takes the run directory, starts the workers (or
//! the in-process collector), then each iteration collects, updates with MAPPO, writes
//! the metrics row, reports progress and checkpoints; an interrupted session ends with a
//! final checkpoint.

use crate::algo::divergence;
use crate::algo::mappo::{Mappo, StepStats, explained_variance};
use crate::cluster::stats_relay::{RunBeacon, StatsRelay};
use crate::cluster::{Cluster, ClusterOptions};
use crate::group::{GroupShape, LearnerGroup};
use crate::log;
use crate::run::checkpoint;
use crate::run::metrics::{self, IterationTime, MetricsWriter};
use crate::run::options::{Resolved, RunStart, TrainOptions, check_run_id, resolve, run_id_of};
use crate::run::progress::{self, EpisodeWindow, IterationClock, IterationLine};
use crate::run::run_dir::{self, Outcome, RunInfo};
use actor::collector::CollectorSnapshot;
use actor::{Collector, EpisodeStats};
use anyhow::{Context, bail};
use shared::config::Config;
use shared::metrics::MetricsRow;
use shared::rollout::Chunk;
use shared::stats::WorkerStats;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

/// A usage error where a live training on this host has the run id `id` (its services
/// would meet ours).
fn refuse_taken_run_id(id: &str) -> anyhow::Result<()> {
    crate::usage_ensure!(
        !shared::wire::scan(id).learner,
        "run id {id} is taken: a live training on this host uses it (another run directory ending in the same \
         parent and name). Pick another with --run-id ID, or another directory name"
    );
    Ok(())
}

/// Runs `skein train`: resolves and validates everything, takes the run directory, then
/// trains, logging to its `train.log`.
pub fn run(opts: &TrainOptions) -> anyhow::Result<Finish> {
    crate::usage_ensure!(
        opts.group_ranks() == 1 || opts.learner_timeout >= Duration::from_millis(1),
        "--learner-timeout {:?}: a rank needs time to answer; give at least 1ms (default 10s)",
        opts.learner_timeout
    );
    if let Some(listen) = &opts.learner_listen {
        crate::usage_ensure!(
            opts.group_ranks() > 1,
            "--learner-listen {listen}: a lone learner has no group to listen for; give --learners N (N > 1) or \
             --remote-learners M"
        );
        crate::bridge::check_endpoint(listen)?;
        crate::run::options::early_security(opts, "--learner-listen", listen)?;
    }
    let resolved = resolve(opts)?;
    // A running training's directory is refused before anything is written: a new run
    // by claim_new (not empty), a resume by the lock.
    if let Some(id) = &opts.run_id {
        check_run_id(id)?;
    }
    // A run whose services no other process opens (collection in this process, one
    // learner) may share its id with a live one.
    let private = resolved.workers == 0 && opts.listen.is_none() && opts.group_ranks() == 1;
    // A taken run id is refused before `--force` empties the directory.
    if let (RunStart::New { run_dir: Some(dir), .. }, false) = (&opts.start, private) {
        let id = opts.run_id.clone().unwrap_or_else(|| run_id_of(dir));
        refuse_taken_run_id(&id)?;
    }
    let (run_dir, _lock) = match &opts.start {
        RunStart::Resume(dir) => (dir.clone(), run_dir::RunLock::take(dir)?),
        RunStart::New { run_dir, force, .. } => run_dir::claim_new(run_dir.as_deref(), *force)?,
    };
    let run_id = match (&opts.run_id, &resolved.info) {
        (Some(id), _) => id.clone(),
        (None, Some(info)) => info.run_id.clone(),
        (None, None) => run_id_of(&run_dir),
    };
    if !private && let Err(e) = refuse_taken_run_id(&run_id) {
        // Nothing of ours is in the directory yet but the lock of a new one.
        if resolved.resume.is_none() && std::fs::read_dir(&run_dir).is_ok_and(|d| d.count() == 1) {
            let _ = std::fs::remove_dir_all(&run_dir);
        }
        return Err(e);
    }
    log::open(&run_dir.join("train.log"))?;
    let result = crate::run::options::secure_links(opts, &run_dir, &run_id)
        .and_then(|opts| train(&opts, resolved, &run_dir, &run_id));
    if let Err(e) = &result {
        log::file_only(&format!("error: {e:#}"));
    }
    log::close();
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

/// The start of a resumed run that has no checkpoint: where it finished no iteration
/// (stopped while starting), iteration 1 with its own config, as the session that
/// stopped would have; where its metrics record iterations, a refusal (starting over
/// would delete them).
fn start_over(run_dir: &Path, ckpt_dir: &Path) -> anyhow::Result<Start> {
    let rows = metrics::recorded_iterations(run_dir)?;
    if rows > 0 {
        bail!(
            "{} holds no checkpoint to resume from, yet the run's metrics record {rows} iterations; to train it \
             again from the start (deleting those), run `skein train --config {d}/config.toml --run-dir {d} --force`",
            ckpt_dir.display(),
            d = run_dir.display()
        );
    }
    tracing::info!(
        "skein train: {} holds no checkpoint and the run finished no iteration: it starts at iteration 1",
        ckpt_dir.display()
    );
    Ok(Start { iteration: 1, frames: 0, metrics: MetricsWriter::resume(run_dir, 0)?, envs: None })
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
        // Synced before the first iteration: a resume trusts it (every key has a default,
        // so a truncated file would still parse).
        run_dir::write_atomic(&run_dir.join("config.toml"), config_toml).context("cannot write the resolved config")?;
        run_dir::write_atomic(&run_dir.join("config-diff.toml"), &run_dir::config_diff(cfg)?)
            .context("cannot write config-diff.toml")?;
        return Ok(Start { iteration: 1, frames: 0, metrics: MetricsWriter::create(run_dir)?, envs: None });
    }
    let Some(ckpt) = checkpoint::latest(&ckpt_dir)? else {
        return start_over(run_dir, &ckpt_dir);
    };
    let in_process = collector.is_some();
    let meta = checkpoint::load(&ckpt, mappo, collector)?;
    match (&meta.collector, in_process) {
        (Some(_), true) => tracing::info!("skein train: envs and sampling streams restored from {}", ckpt.display()),
        (Some(e), false) => {
            tracing::info!("skein train: the workers take their envs from {} ({} envs)", ckpt.display(), e.envs.len())
        }
        (None, _) => {
            tracing::info!("skein train: {} holds no envs: they start afresh from their seeds", ckpt.display())
        }
    }
    // The same config, not the same text: a field a later skein added (with its default)
    // does not make an older run's checkpoint foreign.
    let same = meta.config_toml == config_toml
        || Config::from_run_toml_with(&meta.config_toml, "the checkpoint's config", &[]).is_ok_and(|c| &c == cfg);
    if !same {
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
    /// Frames whose stored log π came from another arithmetic: (recomputed by the
    /// learner, kept as sampled).
    logp: (u64, u64),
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
    group: &mut Option<LearnerGroup>,
    mappo: &mut Mappo,
    pool: &rayon::ThreadPool,
) -> anyhow::Result<Option<IterationOutput>> {
    let t0 = Instant::now();
    // A policy that turned non-finite stops the run (crate::algo::divergence).
    let mut learn = |mappo: &mut Mappo, chunks: &[Chunk<'_>]| {
        pool.install(|| -> anyhow::Result<_> {
            let batch = mappo.prepare(chunks)?;
            let (n_agents, n_holonomic) = mappo.agent_counts();
            divergence::check_batch(it, &batch, n_agents, n_holonomic)?;
            let (stats, _) = match group.as_mut() {
                Some(g) => g.update(mappo, &batch, it)?,
                None => mappo.update(&batch)?,
            };
            divergence::check_parameters(it, "policy", &mappo.actor)?;
            divergence::check_parameters(it, "critic", &mappo.critic)?;
            let logp = (batch.logp_recomputed as u64, batch.logp_foreign as u64);
            Ok((batch.frames, stats, explained_variance(&batch.values, &batch.returns), logp))
        })
    };
    if let Some(col) = collector {
        let before = col.bytes_copied();
        let episodes = col.collect(mappo.policy(), chunk)?;
        let copies = (col.bytes_copied() - before, 4 * chunk.len() as u64);
        let collect_s = t0.elapsed().as_secs_f64();
        let t1 = Instant::now();
        let view = Chunk { layout: col.chunk_layout(), data: chunk, sampled_in: mappo.precision(), lag: 0 };
        let (frames, stats, ev, logp) = learn(mappo, &[view])?;
        let learn_s = t1.elapsed().as_secs_f64();
        return Ok(Some(IterationOutput {
            frames,
            stats,
            explained_variance: ev,
            episodes,
            frames_by_worker: String::new(),
            lag: 0,
            copies,
            logp,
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
    let (frames, stats, ev, logp) = learn(mappo, &gathered.views())?;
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
        logp,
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
        log::file_only(&format!("skein train: checkpoint {it:08} written; removed {removed:?}"));
        Ok(())
    }

    /// The final checkpoint of this session: the older ones are rotated first, so it is
    /// kept in addition to the newest `keep`.
    fn last(&mut self, mappo: &Mappo, envs: Option<CollectorSnapshot>, it: u64, frames: u64) -> anyhow::Result<()> {
        checkpoint::rotate(&self.dir, self.keep)?;
        checkpoint::save(&self.dir, mappo, envs, it, frames, self.config_toml)?;
        self.last_saved = it;
        log::file_only(&format!("skein train: final checkpoint {it:08} written"));
        Ok(())
    }
}

/// What every part of one training session reads.
struct Session<'a> {
    opts: &'a TrainOptions,
    cfg: &'a Config,
    /// With `--learners N`: the config of the group's ranks (shards and threads fixed).
    group_cfg: Option<&'a Config>,
    run_dir: &'a Path,
    config_toml: &'a str,
    run_id: &'a str,
    /// Collection in this process (`--workers 0` without workers of other hosts).
    in_process: bool,
}

/// What a session's iterations change.
struct Learning {
    mappo: Mappo,
    /// The in-process collector (`None` with worker processes).
    collector: Option<Collector>,
    /// Frames trained on so far.
    frames: u64,
    metrics: MetricsWriter,
}

/// The training itself, in a run directory that is ours.
fn train(opts: &TrainOptions, resolved: Resolved, run_dir: &Path, run_id: &str) -> anyhow::Result<Finish> {
    let Resolved { cfg, resume, info, workers, iterations } = resolved;
    let ckpt_dir = run_dir.join("checkpoints");
    std::fs::create_dir_all(&ckpt_dir).with_context(|| format!("cannot create {}", ckpt_dir.display()))?;
    let config_toml = cfg.to_toml()?;
    let steps = cfg.train.frames_per_batch / cfg.train.n_envs;
    // `--workers 0` collects in this process, unless workers come from other hosts.
    let in_process = workers == 0 && opts.listen.is_none();
    let mut collector = if in_process { Some(Collector::new(&cfg, 0..cfg.train.n_envs as u64, steps)?) } else { None };
    // A learner group's shards and threads are fixed before any rank builds its networks.
    let group_cfg =
        (opts.group_ranks() > 1).then(|| crate::group::group_config(&cfg, opts.learners, opts.group_ranks()));
    let mut mappo = Mappo::new(group_cfg.as_ref().unwrap_or(&cfg))?;
    let Start { iteration: start, frames, metrics, envs } =
        start_run(run_dir, resume.is_some(), &cfg, &config_toml, &mut mappo, collector.as_mut())?;
    if start > iterations {
        crate::usage_bail!(
            "{}: nothing to do, the run has {} of {iterations} iterations; give --iterations N above {} to train on",
            run_dir.display(),
            start - 1,
            start - 1
        );
    }
    let session = Session {
        opts,
        cfg: &cfg,
        group_cfg: group_cfg.as_ref(),
        run_dir,
        config_toml: &config_toml,
        run_id,
        in_process,
    };
    let mut info = session.record_start(info, start, iterations, workers)?;
    session.announce(&mappo, start, iterations, workers, steps);
    let mut learning = Learning { mappo, collector, frames, metrics };
    let result = session.iterate(Loop { start, iterations, workers, restore_envs: envs }, &mut learning);
    let (completed, outcome) = match &result {
        Ok(r) => (
            Some(r.completed).filter(|c| *c >= start),
            if r.interrupted { Outcome::Interrupted } else { Outcome::Done },
        ),
        // A session that failed (a full disk at a checkpoint, say) still finished the
        // iterations whose metrics rows it wrote.
        Err(_) => (learning.metrics.last_written(), Outcome::Failed),
    };
    info.end_session(completed, outcome);
    info.write(run_dir)?;
    let r = result?;
    if r.interrupted {
        tracing::info!(
            "skein train: interrupted after iteration {}; `skein train --resume {}` continues",
            r.completed,
            run_dir.display()
        );
        Ok(Finish::Interrupted)
    } else {
        tracing::info!(
            "skein train: done, {} frames; metrics in {}",
            learning.frames,
            run_dir.join("metrics.csv").display()
        );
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

/// The `skein monitor` dashboard drawn in this terminal on a thread of its own.
struct Dashboard {
    done: Arc<AtomicBool>,
    thread: std::thread::JoinHandle<anyhow::Result<()>>,
}

impl Dashboard {
    /// Starts it on run `run_id`; the log's lines then go to train.log only. Leaving it
    /// (`q`) stops the training, as Ctrl-C does.
    fn start(run_id: &str) -> anyhow::Result<Self> {
        let (run_id, done) = (run_id.to_string(), Arc::new(AtomicBool::new(false)));
        let flag = done.clone();
        log::set_terminal(false);
        let thread = std::thread::Builder::new().name("skein-monitor".into()).spawn(move || {
            let r = crate::monitor::monitor_until(Some(&run_id), &flag);
            if !flag.load(Ordering::SeqCst) {
                shared::services::request_stop();
            }
            r
        })?;
        Ok(Dashboard { done, thread })
    }

    /// Closes it and gives the terminal back to the log.
    fn stop(self) {
        self.done.store(true, Ordering::SeqCst);
        match self.thread.join() {
            Ok(Err(e)) => tracing::warn!("skein train: the dashboard failed: {e:#}"),
            Err(_) => tracing::warn!("skein train: the dashboard thread panicked"),
            Ok(Ok(())) => {}
        }
        log::set_terminal(true);
    }
}

/// The progress bar at iteration `start - 1` of `iterations` (hidden under a dashboard);
/// the log draws its lines above it.
fn progress_bar(start: u64, iterations: u64, hidden: bool) -> indicatif::ProgressBar {
    let bar = if hidden { indicatif::ProgressBar::hidden() } else { indicatif::ProgressBar::new(iterations) };
    bar.set_position(start - 1);
    bar.set_style(indicatif::ProgressStyle::with_template("{bar:30} {pos}/{len} it  {msg}").expect("a valid template"));
    bar.set_message(format!("starting; ETA - ({} iterations left)", iterations - start + 1));
    log::set_bar(Some(bar.clone()));
    bar
}

/// What the iteration lines and the monitors are told as iterations pass.
struct Progress {
    bar: indicatif::ProgressBar,
    window: EpisodeWindow,
    clock: IterationClock,
    started: Instant,
    iterations: u64,
}

impl Session<'_> {
    /// Adds this session to the run's `run.json` and `command.txt`.
    fn record_start(
        &self,
        info: Option<RunInfo>,
        start: u64,
        iterations: u64,
        workers: usize,
    ) -> anyhow::Result<RunInfo> {
        let threads = crate::algo::mappo::learner_threads(self.cfg);
        let mut info = info.unwrap_or(RunInfo {
            run_id: self.run_id.to_string(),
            seed: self.cfg.train.seed,
            iterations,
            sessions: vec![],
        });
        info.iterations = iterations;
        info.run_id = self.run_id.to_string();
        // This process holds the run's lock, so no earlier session is still running.
        for s in info.sessions.iter_mut().filter(|s| s.outcome == run_dir::Outcome::Running) {
            s.outcome = run_dir::Outcome::Died;
        }
        info.sessions.push(RunInfo::session(start, threads, if self.in_process { 0 } else { workers }));
        info.write(self.run_dir)?;
        run_dir::append_command(self.run_dir, info.sessions.last().context("the session just added")?)?;
        Ok(info)
    }

    /// The session's first lines: what is trained, how, by which build, where.
    fn announce(&self, mappo: &Mappo, start: u64, iterations: u64, workers: usize, steps: usize) {
        let cfg = self.cfg;
        if start > 1 {
            tracing::info!("skein train: resuming {} from iteration {}", self.run_dir.display(), start - 1);
        }
        let (pa, pc) = mappo.parameter_counts();
        tracing::info!(
            "skein train: {} envs x {} steps = {} frames per iteration, iterations {}..={}; policy {} parameters, critic {}; {}; seed {}; skein {} ({}); run directory {}",
            cfg.train.n_envs,
            steps,
            cfg.train.frames_per_batch,
            start,
            iterations,
            pa,
            pc,
            match (self.in_process, &self.opts.listen) {
                (true, _) => "collecting in this process".to_string(),
                (false, None) => format!("{workers} worker processes"),
                (false, Some(l)) => format!("{workers} worker processes here, more from other hosts via {l}"),
            },
            cfg.train.seed,
            run_dir::VERSION,
            run_dir::GIT_REVISION,
            self.run_dir.display()
        );
    }

    /// The worker processes (and the bridge), the resumed envs and the first weights.
    fn start_cluster(&self, lp: &Loop, mappo: &Mappo) -> anyhow::Result<Cluster> {
        let (cfg, run_id) = (self.cfg, self.run_id);
        let cluster_opts = ClusterOptions {
            workers: lp.workers,
            respawn: self.opts.respawn,
            mode: cfg.train.mode,
            max_policy_lag: cfg.train.max_policy_lag,
            listen: self.opts.listen.clone(),
            link: self.opts.link.clone(),
            worker_timeout: (cfg.train.worker_timeout_s > 0.0)
                .then(|| Duration::from_secs_f64(cfg.train.worker_timeout_s)),
        };
        let schema = actor::worker::policy_schema(&mappo.actor);
        let mut c = Cluster::start(cfg, self.config_toml, run_id, schema, mappo.actor.len(), cluster_opts)?;
        tracing::info!("skein train: run id {run_id} (join with `skein worker --run {run_id}`)");
        // Before the weights: a worker builds its first envs once it has both. Workers
        // of other hosts would never see them (the bridge does not carry them).
        match (&lp.restore_envs, &self.opts.listen) {
            (Some(envs), None) => c.publish_restore(lp.start - 1, envs)?,
            (Some(_), Some(_)) => {
                tracing::info!("skein train: workers of other hosts take part: the envs start afresh")
            }
            (None, _) => {}
        }
        c.publish_weights(lp.start - 1, &mappo.actor.data)?;
        Ok(c)
    }

    /// What makes a run that collects in this process visible to `skein status` and
    /// `skein monitor` on this machine, as a multi-process run is; none (said once) where
    /// a live training here holds the run id, or iceoryx2 cannot make its node: the run
    /// trains on, unseen by them.
    fn start_beacon(&self) -> Option<RunBeacon> {
        if let Err(e) = refuse_taken_run_id(self.run_id) {
            tracing::warn!("skein train: not visible to `skein status` and `skein monitor`: {e:#}");
            return None;
        }
        RunBeacon::start(self.run_id)
            .inspect(|_| {
                tracing::info!("skein train: run id {} (watch with `skein status` or `skein monitor`)", self.run_id)
            })
            .inspect_err(|e| {
                tracing::warn!(
                    "skein train: not visible to `skein status` and `skein monitor` (run {}): {e:#}",
                    self.run_id
                )
            })
            .ok()
    }

    /// Starts the learner group's other ranks on this host (`--learners N`) with the
    /// group's config `gcfg`.
    fn start_group(&self, gcfg: &Config, mappo: &Mappo) -> anyhow::Result<LearnerGroup> {
        let shape = GroupShape {
            ranks: self.opts.group_ranks(),
            remote: self.opts.remote_learners,
            listen: self.opts.learner_listen.clone(),
            link: self.opts.link.clone(),
            threads: crate::algo::mappo::learner_threads(gcfg),
            timeout: self.opts.learner_timeout,
        };
        let words =
            crate::group::job::state_words(mappo) + crate::group::job::rows_words(mappo, gcfg.train.frames_per_batch);
        LearnerGroup::start(self.run_id, &gcfg.to_toml()?, shape, mappo, words)
    }

    /// The workers, the dashboard or progress bar, and the iterations from `lp.start`.
    fn iterate(&self, lp: Loop, learning: &mut Learning) -> anyhow::Result<LoopEnd> {
        let (start, iterations) = (lp.start, lp.iterations);
        let learner_pool = rayon::ThreadPoolBuilder::new()
            .num_threads(crate::algo::mappo::learner_threads(self.group_cfg.unwrap_or(self.cfg)))
            .build()
            .context("cannot start the learner's threads")?;
        let mut cluster = if self.in_process { None } else { Some(self.start_cluster(&lp, &learning.mappo)?) };
        let beacon = if self.in_process { self.start_beacon() } else { None };
        let mut group = match self.group_cfg {
            Some(gcfg) => Some(self.start_group(gcfg, &learning.mappo)?),
            None => None,
        };
        let mut chunk = learning.collector.as_ref().map(|c| vec![0f32; c.chunk_layout().len()]).unwrap_or_default();
        let dashboard =
            if cluster.is_some() && self.opts.monitor { Some(Dashboard::start(self.run_id)?) } else { None };
        let mut progress = Progress {
            bar: progress_bar(start, iterations, dashboard.is_some()),
            window: EpisodeWindow::new(progress::EPISODE_WINDOW),
            clock: IterationClock::new(progress::TIME_WINDOW),
            started: Instant::now(),
            iterations,
        };
        let mut tb = crate::run::tensorboard::EventWriter::create(self.run_dir, start)?;
        let mut ckpts = Checkpoints {
            dir: self.run_dir.join("checkpoints"),
            keep: self.cfg.train.keep_checkpoints,
            config_toml: self.config_toml,
            last_saved: start - 1,
        };
        let mut completed = start - 1;
        let result = (|| -> anyhow::Result<()> {
            for it in start..=iterations {
                if shared::services::stop_requested() {
                    break;
                }
                let t0 = Instant::now();
                let Some(out) = collect_and_learn(
                    it,
                    &mut learning.collector,
                    &mut chunk,
                    &mut cluster,
                    &mut group,
                    &mut learning.mappo,
                    &learner_pool,
                )?
                else {
                    break;
                };
                learning.frames += out.frames as u64;
                let throughput = cluster.as_mut().map(|c| c.worker_throughput()).unwrap_or_default();
                let row = iteration_row(it, learning.frames, &out, &throughput);
                learning.metrics.write(&row)?;
                tb.write_row(&row)?;
                completed = it;
                let relay = cluster.as_ref().map(Cluster::stats_relay).or(beacon.as_ref().map(|b| &b.relay));
                progress.report(&row, &out.episodes, t0.elapsed(), &throughput, cluster.as_ref(), relay);
                if let (Some(g), Some(relay)) = (&group, relay) {
                    publish_ranks(g, it, relay);
                }
                let envs = |c: &mut Option<Cluster>| envs_now(learning.collector.as_ref(), c.as_mut(), it);
                if it == iterations {
                    ckpts.last(&learning.mappo, envs(&mut cluster), it, learning.frames)?;
                } else if it % self.cfg.train.checkpoint_every == 0 {
                    ckpts.periodic(&learning.mappo, envs(&mut cluster), it, learning.frames)?;
                }
            }
            Ok(())
        })();
        let interrupted = completed < iterations;
        progress.finish(interrupted, completed);
        // The workers' envs for the final checkpoint of an interrupted run, before they stop.
        let final_envs = (result.is_ok() && interrupted && completed > ckpts.last_saved && completed >= start)
            .then(|| envs_now(learning.collector.as_ref(), cluster.as_mut(), completed))
            .flatten();
        if let Some(mut c) = cluster {
            c.stop();
        }
        if let Some(g) = group {
            g.stop();
        }
        if let Some(d) = dashboard {
            d.stop();
        }
        result?;
        // The training figures (`skein report` redraws them at any time).
        if completed >= start
            && let Err(e) = crate::plots::report::training_figures(self.run_dir)
        {
            tracing::warn!("skein train: could not draw the training figures: {e:#}");
        }
        if interrupted && completed > ckpts.last_saved {
            ckpts.last(&learning.mappo, final_envs, completed, learning.frames)?;
        }
        Ok(LoopEnd { completed, interrupted })
    }
}

/// Tells `skein status` and the monitors where each rank of the learner group stands
/// after iteration `it`, and train.log.
fn publish_ranks(group: &LearnerGroup, it: u64, relay: &StatsRelay) {
    let steps = group.steps_per_update().max(1) as f64;
    let mut line = Vec::new();
    for r in group.reports.values() {
        let us = r.exchange_s / steps * 1e6;
        relay.publish_rank(
            &r.host,
            &shared::stats::RankStats {
                rank: r.rank as f64,
                pid: r.pid as f64,
                iteration: it as f64,
                rows_per_step: r.rows_per_step,
                compute_s: r.compute_s,
                exchange_s: r.exchange_s,
                exchange_us_per_step: us,
            },
        );
        line.push(format!(
            "rank {} {:.0} rows/step, compute {:.2} s, exchange {:.2} s ({us:.0} us/step)",
            r.rank, r.rows_per_step, r.compute_s, r.exchange_s
        ));
    }
    log::file_only(&format!("skein train: iteration {it}: learner group {}", line.join("; ")));
}

/// The metrics row of iteration `it` (`frames` so far) with its workers' columns.
fn iteration_row(it: u64, frames: u64, out: &IterationOutput, throughput: &[(u32, WorkerStats)]) -> MetricsRow {
    let time = IterationTime { frames: out.frames, collect_s: out.collect_s, learn_s: out.learn_s };
    let mut row = metrics::row_of(it, frames, &out.episodes, &out.stats, out.explained_variance, time);
    row.policy_lag = out.lag;
    row.frames_by_worker = out.frames_by_worker.clone();
    row.worker_frames_per_s =
        throughput.iter().map(|(w, s)| format!("{w}:{:.0}", s.frames_per_s)).collect::<Vec<_>>().join(";");
    (row.collector_bytes_copied, row.chunk_bytes) = out.copies;
    (row.logp_recomputed, row.logp_foreign) = out.logp;
    row
}

impl Progress {
    /// After an iteration that took `took`: the bar, the iteration's line (the log's, or
    /// train.log's only while the bar shows it), and the record for monitors.
    fn report(
        &mut self,
        row: &MetricsRow,
        episodes: &EpisodeStats,
        took: Duration,
        throughput: &[(u32, WorkerStats)],
        cluster: Option<&Cluster>,
        relay: Option<&StatsRelay>,
    ) {
        let it = row.iteration;
        self.clock.push(took.as_secs_f64());
        self.window.push(episodes.episodes, episodes.return_sum, episodes.targets);
        let eta = self.clock.eta(self.iterations - it);
        let workers_msg = match cluster {
            Some(c) => {
                let each = throughput
                    .iter()
                    .map(|(w, s)| format!("w{w} {:.1}k/s", s.frames_per_s / 1e3))
                    .collect::<Vec<_>>()
                    .join(", ");
                format!("  workers {} [{each}]  lag {}", c.live_workers().len(), row.policy_lag)
            }
            None => String::new(),
        };
        if let Some(relay) = relay {
            let eta_s = eta.map_or(f64::NAN, |d| d.as_secs_f64());
            let live = cluster.map_or(0, |c| c.live_workers().len());
            relay.publish(&metrics::iteration_stats(row, self.iterations, it, live, self.started.elapsed(), eta_s));
        }
        let line = IterationLine {
            iteration: it,
            iterations: self.iterations,
            frames_per_s: row.frames_per_s,
            collect_s: row.collect_s,
            learn_s: row.learn_s,
            episodes: row.episodes,
            return_mean: row.return_mean,
            targets: row.targets_acquired,
            entropy: [row.entropy_holonomic, row.entropy_diff_drive],
            window: self.window.mean(),
            eta,
        };
        self.bar.set_message(line.bar_message(&workers_msg));
        self.bar.inc(1);
        // The bar shows the iteration on a terminal; elsewhere (nohup, a pipe) the
        // summary line does.
        if log::bar_visible() {
            log::file_only(&line.summary(&workers_msg));
        } else {
            log::line(&line.summary(&workers_msg));
        }
    }

    /// Ends the bar (an interrupted run keeps its real position) and logs its last state.
    fn finish(&self, interrupted: bool, completed: u64) {
        if interrupted {
            self.bar.abandon()
        } else {
            self.bar.finish()
        }
        log::set_bar(None);
        log::file_only(&format!("{completed}/{} it  {}", self.iterations, self.bar.message()));
    }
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
