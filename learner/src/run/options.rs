//! What a training is asked to do ([`TrainOptions`], the library's form of `skein
//! train`'s flags) and what that resolves to before anything is written ([`resolve`]):
//! the config with every option applied and validated, the worker count (flags, this
//! machine's `configs/machines/<hostname>.toml`, the cores), the iterations, and the
//! checks that refuse a run up front (shared memory, the learner's memory, run ids).

use crate::run::run_dir::RunInfo;
use actor::Collector;
use anyhow::Context;
use shared::config::{Config, ConfigLoadError, TrainMode};
use shared::rollout::ChunkLayout;
use std::path::{Path, PathBuf};

/// Where a training's config and directory come from.
#[derive(Debug, Clone)]
pub enum RunStart {
    /// A new run of `config` into `run_dir` (default: `runs/run-<UTC date>-<time>`);
    /// `force` first empties a directory a previous skein run left.
    New { config: Box<Config>, run_dir: Option<PathBuf>, force: bool },
    /// The run in this directory, from its newest checkpoint, with its own config.
    Resume(PathBuf),
}

/// What one training session does: the library's form of `skein train`'s flags
/// (`commands::train::TrainArgs` documents each), built by that command, `skein ablate`
/// and the benchmarks.
#[derive(Debug, Clone)]
pub struct TrainOptions {
    /// A new run or a resume.
    pub start: RunStart,
    /// Iterations in all (default: train.iterations; for a resume, the run's own).
    pub iterations: Option<u64>,
    /// Worker processes on this machine (default: the machine file, else the cores; 0
    /// collects in the learner's process).
    pub workers: Option<usize>,
    /// Envs per worker (sets train.n_envs to workers x this).
    pub envs_per_worker: Option<usize>,
    /// The run's id (default: from the run directory; a resume keeps its own).
    pub run_id: Option<String>,
    /// Start a new worker in place of one that dies.
    pub respawn: bool,
    /// Take workers of other hosts through `skein bridge --listen` on this endpoint.
    pub listen: Option<String>,
    /// Show the dashboard in this terminal instead of the progress bar.
    pub monitor: bool,
    /// Learner processes on this machine (1: no group).
    pub learners: usize,
    /// How long a learner rank may keep the group waiting.
    pub learner_timeout: std::time::Duration,
    /// Learner ranks that join from other hosts (at `learner_listen`).
    pub remote_learners: usize,
    /// Where the learner group talks over Zenoh (tls/ADDR:PORT, this process listening).
    pub learner_listen: Option<String>,
    /// How the links to other hosts are secured (a tls/ endpoint without a `tls_dir`:
    /// the run's own credentials in RUN_DIR/tls, made when missing).
    pub link: crate::bridge::LinkArgs,
    /// Extra names for the learner host's certificate (`--tls-name`).
    pub tls_names: Vec<String>,
}

impl TrainOptions {
    /// Ranks of the learner group, this process included (1: a lone learner).
    pub fn group_ranks(&self) -> usize {
        self.learners + self.remote_learners
    }
}

impl TrainOptions {
    /// `start` with every other option at its default.
    pub fn new(start: RunStart) -> Self {
        TrainOptions {
            start,
            iterations: None,
            workers: None,
            envs_per_worker: None,
            run_id: None,
            respawn: false,
            listen: None,
            monitor: false,
            learners: 1,
            learner_timeout: std::time::Duration::from_secs(10),
            remote_learners: 0,
            learner_listen: None,
            link: crate::bridge::LinkArgs::default(),
            tls_names: Vec::new(),
        }
    }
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

/// Where this machine's file would be: `configs/machines/<hostname>.toml`.
fn machine_file_path() -> PathBuf {
    PathBuf::from("configs/machines").join(format!("{}.toml", shared::stats::host_name()))
}

/// This machine's `configs/machines/<hostname>.toml`, if it has one.
fn machine_file() -> anyhow::Result<Option<MachineFile>> {
    let path = machine_file_path();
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

/// Workers and envs per worker: the options, else (a resume) the worker processes of the
/// run's last session, else the machine file, else one per core.
fn machine_plan(opts: &TrainOptions, info: Option<&RunInfo>) -> anyhow::Result<(usize, Option<usize>)> {
    let file = machine_file()?;
    let last = info.and_then(|i| i.sessions.last()).map(|s| s.worker_processes);
    let workers = match (opts.workers, last) {
        (Some(w), _) => w,
        (None, Some(w)) => {
            tracing::info!(
                "skein train: {w} worker processes, as the run's last session (--workers N to change; 0 collects in this process)"
            );
            w
        }
        (None, None) => machine_workers(None)?,
    };
    let envs = opts.envs_per_worker.or(file.as_ref().and_then(|f| f.envs_per_worker));
    Ok((workers, envs))
}

/// What `skein train` will do, resolved from its flags and files before anything is
/// written: the effective config (flags applied, validated), the workers, the iterations.
pub(crate) struct Resolved {
    pub cfg: Config,
    /// The run directory of a resume.
    pub resume: Option<PathBuf>,
    /// The run's `run.json` (a resume of a run that has one).
    pub info: Option<RunInfo>,
    /// Worker processes on this machine (0: collection in the learner's process).
    pub workers: usize,
    /// The last iteration to run.
    pub iterations: u64,
}

/// Applies every option to the config and validates the result, creating nothing.
pub(crate) fn resolve(opts: &TrainOptions) -> anyhow::Result<Resolved> {
    let (mut cfg, info, resume) = match &opts.start {
        RunStart::Resume(dir) => {
            let cfg = Config::load_run(&dir.join("config.toml"))
                .with_context(|| format!("cannot resume {}", dir.display()))?;
            (cfg, RunInfo::read(dir)?, Some(dir.clone()))
        }
        RunStart::New { config, .. } => {
            let cfg = Config::clone(config);
            cfg.validate().map_err(|errors| ConfigLoadError::Invalid { origin: "the run's config".into(), errors })?;
            (cfg, None, None)
        }
    };
    let (mut workers, envs_per_worker) = machine_plan(opts, info.as_ref())?;
    let max = shared::wire::MAX_WORKERS;
    if opts.workers.is_some() {
        crate::usage_ensure!(workers <= max, "--workers {workers}: at most {max} workers per run");
    } else if workers > max {
        // One per core (or the machine file's, or the last session's) on a large host.
        tracing::info!(
            "skein train: {max} worker processes, the most a run takes (not {workers}; --workers N to change)"
        );
        workers = max;
    }
    if let Some(e) = opts.envs_per_worker {
        crate::usage_ensure!(
            workers > 0,
            "--envs-per-worker {e}: there are no worker processes (--workers 0); set the envs with --set train.n_envs=N"
        );
        crate::usage_ensure!(
            resume.is_none(),
            "--envs-per-worker {e}: a resumed run keeps its envs (train.n_envs = {})",
            cfg.train.n_envs
        );
    } else if let (Some(e), true, None) = (envs_per_worker, workers > 0, &resume) {
        tracing::info!(
            "skein train: {e} envs per worker from {} (train.n_envs becomes {workers} x {e}; --envs-per-worker to change)",
            machine_file_path().display()
        );
    }
    if let (Some(e), true, None) = (envs_per_worker, workers > 0, &resume) {
        crate::usage_ensure!(e >= 1, "--envs-per-worker must be >= 1");
        let steps = cfg.train.frames_per_batch / cfg.train.n_envs;
        let Some((n_envs, frames)) = workers.checked_mul(e).and_then(|n| Some((n, n.checked_mul(steps)?))) else {
            crate::usage_bail!("--workers {workers} x --envs-per-worker {e} x {steps} steps: too many frames to count");
        };
        cfg.train.n_envs = n_envs;
        cfg.train.frames_per_batch = frames;
        cfg.validate().map_err(|errors| ConfigLoadError::Invalid {
            origin: format!("--workers {workers} --envs-per-worker {e} (train.n_envs = {n_envs})"),
            errors,
        })?;
    }
    // Each worker needs an env of its own: a worker the plan gives none would only wait.
    let n_envs = cfg.train.n_envs;
    if workers > n_envs {
        crate::usage_ensure!(
            opts.workers.is_none(),
            "--workers {workers}: more workers than the run's {n_envs} envs (train.n_envs); each worker needs at least one"
        );
        tracing::info!(
            "skein train: {n_envs} worker processes, one per env (train.n_envs = {n_envs}; not {workers}; --workers N to change)"
        );
        workers = n_envs;
    }
    // A resume continues to the iterations the run was started for, unless told.
    let iterations = opts.iterations.or(info.as_ref().map(|i| i.iterations)).unwrap_or(cfg.train.iterations);
    crate::usage_ensure!(iterations >= 1, "--iterations must be >= 1");
    let in_process = workers == 0 && opts.listen.is_none();
    crate::usage_ensure!(
        !(opts.monitor && in_process),
        "--monitor shows the workers' stats: it needs worker processes (--workers >= 1)"
    );
    // Checked before the run directory is taken, so a mistyped flag leaves nothing behind.
    crate::usage_ensure!(
        !opts.monitor || std::io::IsTerminal::is_terminal(&std::io::stdout()),
        "--monitor draws a dashboard: it needs a terminal, and stdout is not one (watch this run from a terminal \
         with `skein monitor --run RUN_ID` instead)"
    );
    if let Some(endpoint) = &opts.listen {
        crate::bridge::check_endpoint(endpoint).context("--listen")?;
        early_security(opts, "--listen", endpoint)?;
    }
    let shm_bytes = if workers > 0 { shm_preflight(&cfg, workers, resume.is_some())? } else { 0 };
    ram_preflight(&cfg, in_process, shm_bytes)?;
    Ok(Resolved { cfg, resume, info, workers, iterations })
}

/// Refuses, before anything is written, a link the flags leave unsecured: plain TCP
/// off loopback without `--insecure`, or `--insecure` with a tls/ endpoint. A tls/
/// endpoint without `--tls-dir` is fine here: the run's own credentials are made.
pub fn early_security(opts: &TrainOptions, flag: &str, endpoint: &str) -> anyhow::Result<()> {
    let dir = match (&opts.link.tls_dir, endpoint.starts_with("tls/")) {
        (Some(d), _) => Some(d.clone()),
        (None, true) => Some(PathBuf::from("RUN_DIR/tls")),
        (None, false) => None,
    };
    crate::bridge::tls::security_of(flag, endpoint, dir.as_deref(), opts.link.insecure).map(|_| ())
}

/// `opts` with the credentials of its tls/ endpoints resolved: `--tls-dir`, else
/// `run_dir`/tls; the run's CA and this host's certificate are made there when the
/// directory holds none (a resumed run keeps its own).
pub fn secure_links(opts: &TrainOptions, run_dir: &Path, run_id: &str) -> anyhow::Result<TrainOptions> {
    let endpoints: Vec<&String> = opts.listen.iter().chain(opts.learner_listen.iter()).collect();
    let tls: Vec<&String> = endpoints.iter().copied().filter(|e| e.starts_with("tls/")).collect();
    if tls.is_empty() {
        return Ok(opts.clone());
    }
    let dir = opts.link.tls_dir.clone().unwrap_or_else(|| run_dir.join("tls"));
    if !dir.join(crate::bridge::tls::CA_CERT).exists() {
        let mut names = Vec::new();
        for e in &tls {
            let host = crate::bridge::tls::split_endpoint(e).map_or("", |(_, h)| h);
            names.extend(crate::bridge::tls::learner_names(host, &opts.tls_names));
        }
        names.dedup();
        crate::bridge::tls::make_run_credentials(&dir, run_id, &names)?;
        tracing::info!(
            "skein train: made the run's credentials in {} (a CA for run {run_id}, and this host's certificate for \
             {}); issue a worker host's with `skein credentials --tls-dir {} --out DIR`",
            dir.display(),
            names.join(", "),
            dir.display()
        );
    } else {
        crate::bridge::tls::check_dir(&dir)?;
    }
    let mut out = opts.clone();
    out.link.tls_dir = Some(dir);
    Ok(out)
}

/// Refuses (a usage error) a run whose workers would write more into shared memory
/// than `/dev/shm` has free (see `shared::shm::ShmNeed`: past it a worker dies of
/// SIGBUS mid-run), with the numbers and what to change. Where `/dev/shm` cannot be
/// read, nothing is checked. Returns the bytes the run writes there (tmpfs: memory).
fn shm_preflight(cfg: &Config, workers: usize, resuming: bool) -> anyhow::Result<u64> {
    use shared::shm::{self, human_bytes};
    let steps = cfg.train.frames_per_batch / cfg.train.n_envs;
    let share = cfg.train.n_envs.div_ceil(workers);
    let chunk = ChunkLayout::for_config(cfg, share, steps).checked_len();
    let asynchronous = cfg.train.mode == TrainMode::Async;
    let n_params = shared::model::dense::build_policy(cfg)?.0.len();
    let snapshot = snapshot_bytes(cfg, share, steps)?;
    // A resumed run's learner publishes every env once (`restore`).
    let restore = if resuming { snapshot_bytes(cfg, cfg.train.n_envs, steps)? } else { Some(0) };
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
    let Ok(free) = shm::available(Path::new(shm::SHM_DIR)) else {
        return Ok(need.total);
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
    Ok(need.total)
}

/// The learner's memory per byte of the iteration's rollout chunk (all `train.n_envs`
/// envs): the chunk, the batch and advantages built from it, and the envs where they run
/// in the learner's process. Measured with `/usr/bin/time -v skein train --workers 0
/// --iterations 1 --set mappo.epochs=1` at 12,000, 60,000 and 120,000 frames of the
/// paper team (20 steps per env): 5.6 kB per frame, 4.35 chunk bytes; rounded up.
const RAM_PER_CHUNK_BYTE: u64 = 5;
/// The learner's memory that does not grow with the batch (networks, Adam, the
/// minibatch's activations, the binary): ~100 MiB measured at the paper's networks and
/// minibatch, rounded up.
const RAM_FIXED: u64 = 128 << 20;

/// Refuses (a usage error) a run that would need more memory than this machine has
/// available: past it the kernel kills the process mid-run, or an allocation aborts it,
/// with nothing saying why. The need is an estimate: the learner's
/// ([`RAM_PER_CHUNK_BYTE`], [`RAM_FIXED`]) and `shm_bytes`, what the workers write into
/// /dev/shm (tmpfs, so memory too); it leaves out the workers' own envs (a few MB), the
/// chunks async mode holds beyond one, and activations of minibatches or networks much
/// larger than the paper's. Where the available memory cannot be read, nothing is checked.
fn ram_preflight(cfg: &Config, in_process: bool, shm_bytes: u64) -> anyhow::Result<()> {
    use shared::shm::human_bytes;
    let Some((free, source)) = crate::host::available_ram() else {
        return Ok(());
    };
    let steps = cfg.train.frames_per_batch / cfg.train.n_envs;
    let chunk = ChunkLayout::for_config(cfg, cfg.train.n_envs, steps).checked_len();
    let learner = chunk.and_then(|values| {
        (values as u64).checked_mul(std::mem::size_of::<f32>() as u64 * RAM_PER_CHUNK_BYTE)?.checked_add(RAM_FIXED)
    });
    let what = format!(
        "{} frames per iteration (train.n_envs = {} envs x {steps} steps){}",
        cfg.train.frames_per_batch,
        cfg.train.n_envs,
        if in_process { ", collected in the learner's process (--workers 0)" } else { "" }
    );
    let change = "lower train.n_envs or train.frames_per_batch";
    let Some(need) = learner.and_then(|l| l.checked_add(shm_bytes)) else {
        crate::usage_bail!("{what}: more memory than can be counted; {change}");
    };
    let shm = if shm_bytes > 0 {
        format!(" (with {} the workers write into /dev/shm)", human_bytes(shm_bytes))
    } else {
        String::new()
    };
    crate::usage_ensure!(
        need <= free,
        "the run needs about {} of memory{shm} for {what}, and this machine has {} available ({source}): {change}",
        human_bytes(need),
        human_bytes(free)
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

/// Checks a `--run-id`: 1 to 40 of [A-Za-z0-9_-] (it names shared-memory services).
pub(crate) fn check_run_id(id: &str) -> anyhow::Result<()> {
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
    // A directory not made yet names the same id as once it exists (its parent resolved).
    let path = dir.canonicalize().unwrap_or_else(|_| {
        let abs = std::path::absolute(dir).unwrap_or_else(|_| dir.to_path_buf());
        match (abs.parent().and_then(|p| p.canonicalize().ok()), abs.file_name()) {
            (Some(parent), Some(name)) => parent.join(name),
            _ => abs,
        }
    });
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
