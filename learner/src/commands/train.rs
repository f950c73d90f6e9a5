//! `skein train`: its flags, turned into [`TrainOptions`] for [`crate::run::train::run`].

use crate::run::options::{RunStart, TrainOptions};
use crate::run::train::Finish;
use crate::usage::ConfigArgs;
use std::path::PathBuf;

/// Options of `skein train`.
#[derive(Debug, Clone, Default, clap::Args)]
pub struct TrainArgs {
    #[command(flatten)]
    pub config: ConfigArgs,
    /// Run directory, new or empty (default: runs/run-<UTC date>-<time>).
    #[arg(long)]
    pub run_dir: Option<PathBuf>,
    /// Delete what a previous run wrote in --run-dir first (its config, metrics,
    /// checkpoints, logs, events, figures and evaluations; other files stay). Only in a
    /// skein run directory.
    #[arg(long, requires = "run_dir")]
    pub force: bool,
    /// Iterations to run in all (default: train.iterations of the config; for --resume,
    /// the iterations the run was started for).
    #[arg(long)]
    pub iterations: Option<u64>,
    /// Continue the run in this directory from its last checkpoint (its own config).
    #[arg(long, value_name = "RUN_DIR", conflicts_with_all = ["config", "sets", "run_dir", "force", "envs_per_worker"])]
    pub resume: Option<PathBuf>,
    /// Worker processes on this machine (default: for a resume, as many as the run's
    /// last session had; else `workers` of configs/machines/<hostname>.toml, else the
    /// number of cores). 0 collects in the learner's own process (and checkpoints the
    /// envs, so a resume is exact).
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
    /// (tls/ADDR:PORT: mutual TLS with the run's credentials, made in RUN_DIR/tls unless
    /// --tls-dir holds them; tcp/ on loopback or with --insecure) for this run; worker
    /// hosts join with `skein worker --run RUN_ID --remote tls/THIS_HOST:PORT --tls-dir
    /// DIR` (DIR from `skein credentials`). With `--workers 0` every worker is remote.
    #[arg(long, value_name = "ENDPOINT")]
    pub listen: Option<String>,
    /// Names and addresses worker hosts reach this host by, put in the certificate the
    /// run's credentials make for it (besides the --listen address, this hostname and
    /// loopback). Repeat for more.
    #[arg(long, value_name = "NAME")]
    pub tls_name: Vec<String>,
    /// How the links to other hosts (--listen, --learner-listen) are secured.
    #[command(flatten)]
    pub link: crate::bridge::LinkArgs,
    /// Learner processes on this machine: a learner group that splits every minibatch's
    /// shards over N processes (this one and N-1 `skein learner-rank`s) and sums their
    /// gradients, ending each iteration with the weights one learner would. Each gets
    /// train.learner_threads threads (0: the cores / N).
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u64).range(1..=16))]
    pub learners: u64,
    /// Learner ranks on other hosts: the group waits for them to join with `skein
    /// learner-rank --run RUN_ID --remote ENDPOINT` (ENDPOINT: --learner-listen's).
    #[arg(long, default_value_t = 0, requires = "learner_listen", value_parser = clap::value_parser!(u64).range(0..=15))]
    pub remote_learners: u64,
    /// The learner group talks over Zenoh with this process listening on ENDPOINT
    /// (tls/ADDR:PORT, as --listen), so that ranks on other hosts can join; this host's ranks join
    /// there too. Without it the group uses this host's shared memory.
    #[arg(long, value_name = "ENDPOINT")]
    pub learner_listen: Option<String>,
    /// How long a learner rank may keep the group waiting before it is dropped (e.g.
    /// 10s, 500ms).
    #[arg(long, value_name = "DURATION", default_value = "10s", value_parser = humantime::parse_duration)]
    pub learner_timeout: std::time::Duration,
    /// Show the `skein monitor` dashboard in this terminal instead of the progress bar
    /// (`q` stops the training cleanly, as Ctrl-C does). Needs worker processes.
    #[arg(long)]
    pub monitor: bool,
}

impl TrainArgs {
    /// The options these flags ask for (the config resolved: file, then `--set`s).
    pub fn options(&self) -> anyhow::Result<TrainOptions> {
        let start = match &self.resume {
            Some(dir) => RunStart::Resume(dir.clone()),
            None => RunStart::New {
                config: Box::new(self.config.resolve()?),
                run_dir: self.run_dir.clone(),
                force: self.force,
            },
        };
        Ok(TrainOptions {
            start,
            iterations: self.iterations,
            workers: self.workers,
            envs_per_worker: self.envs_per_worker,
            run_id: self.run_id.clone(),
            respawn: self.respawn,
            listen: self.listen.clone(),
            monitor: self.monitor,
            learners: self.learners as usize,
            learner_timeout: self.learner_timeout,
            remote_learners: self.remote_learners as usize,
            learner_listen: self.learner_listen.clone(),
            link: self.link.clone(),
            tls_names: self.tls_name.clone(),
        })
    }
}

/// Runs `skein train`.
pub fn run(args: &TrainArgs) -> anyhow::Result<Finish> {
    crate::run::train::run(&args.options()?)
}
