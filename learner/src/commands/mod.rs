//! The `skein` command line (clap).

pub mod config;
pub mod train;

use crate::usage::exit_status;
use clap::{Parser, Subcommand};
use std::io::Write;
use std::path::PathBuf;
use std::process::ExitCode;

/// Exit statuses, as `--help` states them.
const EXIT_STATUS_HELP: &str = "Exit status:
  0  success; also a training stopped by Ctrl-C, SIGTERM or SIGHUP once its final
     checkpoint is written (run.json's session outcome says \"interrupted\"; --resume
     continues it)
  1  a failure while running (a worker or file that failed, no such run alive, ...)
  2  a usage error: a bad flag or flag combination, a bad --set, a bad config";

/// skein: safe heterogeneous multi-robot teams trained with MAPPO.
#[derive(Debug, Parser)]
#[command(name = "skein", version, about, after_help = EXIT_STATUS_HELP)]
pub struct Cli {
    /// More lines on the terminal (-v debug, -vv trace); the log file always has info.
    #[arg(short, long, global = true, action = clap::ArgAction::Count, conflicts_with = "quiet")]
    pub verbose: u8,
    /// Only warnings and errors on the terminal (train.log still gets every line).
    #[arg(short, long, global = true)]
    pub quiet: bool,
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Debug, Subcommand)]
pub enum Command {
    /// Train the team with MAPPO (default: the embedded paper config, R4).
    Train(crate::commands::train::TrainArgs),
    /// An environment worker: joins the run RUN_ID on this machine and collects rollouts
    /// for it until the learner stops it or goes away.
    Worker {
        /// The run to join (printed by `skein train`).
        #[arg(long)]
        run: String,
        /// Worker id (default: this process's id).
        #[arg(long, conflicts_with = "remote")]
        worker_id: Option<u32>,
        /// The learner is on another host: relay to its `skein bridge --listen` at this
        /// endpoint (tls/HOST:PORT, with --tls-dir) with a bridge of this host, and run
        /// `--workers` worker processes here.
        #[arg(long, value_name = "ENDPOINT")]
        remote: Option<String>,
        /// With --remote: worker processes on this host (default: `workers` of
        /// configs/machines/<hostname>.toml, else the number of cores).
        #[arg(long, requires = "remote")]
        workers: Option<usize>,
        /// With --remote: how the link is secured.
        #[command(flatten)]
        link: crate::bridge::LinkArgs,
    },
    /// A rank of a learner group: started by `skein train --learners N`, not by hand.
    #[command(hide = true)]
    LearnerRank {
        /// The run (its id).
        #[arg(long)]
        run: String,
        /// This rank (1 to N-1; the leader is 0). With --remote: any free rank if left out.
        #[arg(long, required_unless_present = "remote")]
        rank: Option<u32>,
        /// Ranks in the group (N), on the leader's host (with --remote the leader says).
        #[arg(long, required_unless_present = "remote", conflicts_with = "remote")]
        learners: Option<usize>,
        /// Learner threads of this rank.
        #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u64).range(1..=1024))]
        threads: u64,
        /// Milliseconds a wait of the gradient exchange may take (with --remote the leader
        /// says).
        #[arg(long, default_value_t = 10_000, conflicts_with = "remote")]
        timeout_ms: u64,
        /// Join from another host: the leader's `skein train --learner-listen` endpoint
        /// (tls/LEADER_HOST:PORT, with --tls-dir), over Zenoh.
        #[arg(long, value_name = "ENDPOINT")]
        remote: Option<String>,
        /// With --remote: seconds to wait for the leader at the start.
        #[arg(long, default_value_t = 60.0, requires = "remote")]
        join_timeout: f64,
        /// With --remote: how the link is secured.
        #[command(flatten)]
        link: crate::bridge::LinkArgs,
    },
    /// Issue a worker host's credentials (its certificate and key, and the run's CA
    /// certificate) from the CA of a run that listens on a tls/ endpoint. Run it on the
    /// learner's host and copy OUT to the worker host.
    Credentials(crate::bridge::tls::CredentialsArgs),
    /// Relay a run between hosts over Zenoh: `--listen` on the learner's host,
    /// `--connect` on a worker host (`skein worker --remote` starts one itself).
    Bridge(crate::bridge::BridgeArgs),
    /// Evaluate a trained run (or the random / greedy baseline) with the paper's protocol.
    Eval(crate::eval::EvalArgs),
    /// Export a trained run's actor as ONNX (one graph per agent type, one agent with its
    /// neighbours) and policy.json, which says what every entry means.
    Export(crate::export::ExportArgs),
    /// Run the team decentralised, as on robots: a world process playing the sensors and
    /// one process per agent with its own exported policy and safety filter, over Zenoh.
    Deploy(crate::deploy::DeployArgs),
    /// One robot of `skein deploy` (the world starts them; start one by hand with the
    /// line `skein deploy --external` prints). Prints its radio's counts as JSON.
    DeployAgent(crate::deploy::agent::AgentArgs),
    /// The paper's reward ablation: train, evaluate and compare R1-R4 (and the baselines).
    Ablate(crate::ablate::AblateArgs),
    /// Draw one evaluation episode: an animated GIF or an SVG of the whole episode.
    Render(crate::render::RenderArgs),
    /// A live dashboard of a running training: curves, workers, one env's arena.
    Monitor {
        /// The run to watch (default: the only one alive here; else they are listed).
        #[arg(long)]
        run: Option<String>,
    },
    /// A one-shot summary of a running training (iteration, throughput, workers).
    Status {
        /// The run (default: the only one alive here).
        #[arg(long)]
        run: Option<String>,
        /// Print JSON.
        #[arg(long)]
        json: bool,
    },
    /// Redraw a run's training figures from its metrics (also while it trains).
    Report {
        /// The run directory.
        run_dir: PathBuf,
    },
    /// Keep only what evaluation needs of a finished run: its newest checkpoint becomes
    /// policy-only (the actor's parameters, ~0.9 MB for the paper's networks) and the
    /// older ones are deleted. `skein eval`, `render` and `report` read it; the run can
    /// no longer be resumed.
    Slim {
        /// The run directory.
        run_dir: PathBuf,
    },
    /// Benchmarks that print machine-readable results.
    Bench {
        #[command(subcommand)]
        what: BenchCommand,
    },
    /// Validate or print configs.
    Config {
        #[command(subcommand)]
        what: ConfigCommand,
    },
}

#[derive(Debug, Subcommand)]
pub enum BenchCommand {
    /// Env-steps per second of the batched simulator with random actions.
    Sim(crate::bench::sim::BenchSimArgs),
    /// One MAPPO minibatch step (forward, backward, Adam for actor and critic).
    LearnerStep(crate::bench::learner::BenchLearnerArgs),
    /// One policy forward over train.n_envs envs.
    Inference(crate::bench::learner::BenchLearnerArgs),
    /// One worker's chunk collection (sim, filter, inference, sampling) on one thread.
    Collect(crate::bench::learner::BenchCollectArgs),
    /// One rollout chunk (a worker's share of the config) through iceoryx2.
    Transport(crate::bench::dist::BenchTransportArgs),
    /// Whole training iterations with worker processes.
    Train(crate::bench::dist::BenchTrainArgs),
    /// Rollout chunks between hosts through bridge frames over Zenoh, and training with a
    /// remote worker against a local one.
    Bridge(crate::bench::bridge::BenchBridgeArgs),
    /// One iteration's update by a learner group of 2 ranks x 1 core against 1 learner x
    /// 1 core and x 2 threads.
    LearnerGroup(crate::bench::group::BenchGroupArgs),
}

#[derive(Debug, Subcommand)]
pub enum ConfigCommand {
    /// Validate FILE: print the resolved config, or every error (exit code 1).
    Check {
        /// A TOML config; fields left out take the paper's values.
        file: PathBuf,
    },
    /// Print the resolved config of FILE (default: the embedded paper config) as TOML.
    Show {
        /// A TOML config; without it, the embedded paper config.
        file: Option<PathBuf>,
    },
}

/// Runs a parsed command line.
pub fn run(cli: Cli) -> anyhow::Result<ExitCode> {
    match cli.command {
        Command::Train(args) => crate::commands::train::run(&args).map(|_| ExitCode::SUCCESS),
        Command::Worker { run, remote: Some(endpoint), workers, link, .. } => {
            let security = link.security("--remote", &endpoint)?;
            let n = crate::run::options::machine_workers(workers)?;
            crate::bridge::remote_workers(&run, &endpoint, &security, n).map(|_| ExitCode::SUCCESS)
        }
        Command::Credentials(args) => crate::bridge::tls::credentials(&args).map(|_| ExitCode::SUCCESS),
        Command::Bridge(args) => crate::bridge::run(&args).map(|_| ExitCode::SUCCESS),
        Command::LearnerRank { run, rank, learners, threads, timeout_ms, remote, join_timeout, link } => {
            crate::usage_ensure!(
                join_timeout.is_finite() && join_timeout > 0.0,
                "--join-timeout {join_timeout}: expected seconds above 0"
            );
            let opts = crate::group::rank::RankOptions {
                run,
                rank,
                ranks: learners,
                threads: threads as usize,
                timeout: std::time::Duration::from_millis(timeout_ms),
                remote,
                link,
                join_timeout: std::time::Duration::from_secs_f64(join_timeout.min(86_400.0)),
            };
            crate::group::rank::run(&opts).map(|_| ExitCode::SUCCESS)
        }
        Command::Worker { link, remote: None, .. } if link != crate::bridge::LinkArgs::default() => {
            crate::usage_bail!(
                "--tls-dir and --insecure secure the link to a learner on another host: they go with --remote"
            )
        }
        Command::Worker { run, worker_id, remote: None, .. } => {
            let id = worker_id.unwrap_or_else(std::process::id);
            crate::usage_ensure!(
                id != shared::wire::Sender::LEARNER_ID,
                "--worker-id {id}: that id stands for the learner on the wire; pick another"
            );
            let report = actor::worker::run(&run, id)?;
            tracing::info!("skein worker {id}: {} chunks; {}", report.chunks, report.reason);
            Ok(ExitCode::SUCCESS)
        }
        Command::Eval(args) => crate::eval::run(&args).map(|_| ExitCode::SUCCESS),
        Command::Export(args) => {
            for f in crate::export::run(&args)? {
                println!("{}", f.display());
            }
            Ok(ExitCode::SUCCESS)
        }
        // (It prints its report itself, before the trace is written.)
        Command::Deploy(args) => crate::deploy::run(&args).map(|_| ExitCode::SUCCESS),
        Command::DeployAgent(args) => {
            let counts = crate::deploy::agent::run(&args)?;
            println!("{}", serde_json::to_string(&counts)?);
            Ok(ExitCode::SUCCESS)
        }
        Command::Ablate(args) => crate::ablate::run(&args).map(|_| ExitCode::SUCCESS),
        Command::Render(args) => crate::render::run(&args).map(|_| ExitCode::SUCCESS),
        Command::Monitor { run } => crate::monitor::monitor(run.as_deref()).map(|_| ExitCode::SUCCESS),
        Command::Status { run, json } => {
            crate::monitor::status(run.as_deref(), json, std::time::Duration::from_secs(5)).map(|_| ExitCode::SUCCESS)
        }
        Command::Report { run_dir } => {
            let files = crate::plots::report::training_figures(&run_dir)?;
            tracing::info!("skein report: {} files in {}", files.len(), run_dir.join("figures").display());
            Ok(ExitCode::SUCCESS)
        }
        Command::Slim { run_dir } => {
            // Held for the rewrite: a training of the run (or a second slim) is refused.
            let _lock = crate::run::run_dir::RunLock::take(&run_dir)?;
            let (ckpt, before, after) = crate::run::checkpoint::slim(&run_dir)?;
            println!(
                "skein slim: {} is policy-only; checkpoints {:.2} MB -> {:.2} MB",
                ckpt.display(),
                before as f64 / 1e6,
                after as f64 / 1e6
            );
            Ok(ExitCode::SUCCESS)
        }
        Command::Bench { what: BenchCommand::Sim(args) } => crate::bench::sim::run(&args).map(|_| ExitCode::SUCCESS),
        Command::Bench { what: BenchCommand::LearnerStep(args) } => {
            crate::bench::learner::learner_step(&args).map(|_| ExitCode::SUCCESS)
        }
        Command::Bench { what: BenchCommand::Inference(args) } => {
            crate::bench::learner::inference(&args).map(|_| ExitCode::SUCCESS)
        }
        Command::Bench { what: BenchCommand::Collect(args) } => {
            crate::bench::learner::collect(&args).map(|_| ExitCode::SUCCESS)
        }
        Command::Bench { what: BenchCommand::Transport(args) } => {
            crate::bench::dist::transport(&args).map(|_| ExitCode::SUCCESS)
        }
        Command::Bench { what: BenchCommand::Train(args) } => {
            crate::bench::dist::train(&args).map(|_| ExitCode::SUCCESS)
        }
        Command::Bench { what: BenchCommand::Bridge(args) } => {
            crate::bench::bridge::run(&args).map(|_| ExitCode::SUCCESS)
        }
        Command::Bench { what: BenchCommand::LearnerGroup(args) } => {
            crate::bench::group::run(&args).map(|_| ExitCode::SUCCESS)
        }
        Command::Config { what: ConfigCommand::Check { file } } => crate::commands::config::check(&file),
        Command::Config { what: ConfigCommand::Show { file } } => crate::commands::config::show(file.as_deref()),
    }
}

/// The whole `skein` program: parse the command line, run it, print an error and exit
/// with [`exit_status`] on failure (clap exits 2 for flags it refuses itself). The `skein` binary is this function (and so is the test crate's copy).
pub fn main() -> ExitCode {
    shared::services::quiet_logs();
    let cli = Cli::parse();
    crate::log::init(if cli.quiet { -1 } else { cli.verbose.min(2) as i8 });
    if let Err(e) = shared::services::install_stop_handler() {
        tracing::warn!("{e:#}");
    }
    match run(cli) {
        Ok(code) => code,
        Err(e) => {
            // A worker's stderr may be a pipe whose reader (the learner) is gone.
            let _ = writeln!(std::io::stderr(), "error: {e:#}");
            ExitCode::from(exit_status(&e))
        }
    }
}
