//! skein's learner process and the `skein` command line. The folders are its parts:
//!
//! - [`commands`]: the command line (clap), one adapter per subcommand, exit statuses;
//! - [`algo`]: MAPPO, GAE, Adam, the divergence checks;
//! - [`run`]: one training: its options, the iteration loop, the run directory, metrics,
//!   checkpoints, the log and the progress line, TensorBoard;
//! - [`cluster`]: the worker processes of one host (supervision, the plan, gathering);
//! - [`bridge`]: workers of other hosts over Zenoh;
//! - [`monitor`]: `skein monitor` / `skein status`;
//! - [`eval`], [`ablate`]: the paper's evaluation protocol and the R1-R4 ablation;
//!   [`host`]: the machine an evaluation ran on (`host.json`);
//! - [`plots`]: figures and the training figures; [`render`]: one episode drawn;
//! - [`bench`]: `skein bench ...`;
//! - [`group`]: learner groups (`--learners N`): the leader, the ranks, the exchange;
//! - [`supervisor`]: the child processes a host starts (workers, ranks);
//! - [`usage`]: usage errors, exit statuses and `--config`/`--set`, shared by every command.

pub mod ablate;
pub mod algo;
pub mod bench;
pub mod bridge;
pub mod cluster;
pub mod commands;
pub mod deploy;
pub mod eval;
pub mod export;
pub mod group;
pub mod host;
pub mod log;
pub mod monitor;
pub mod plots;
pub mod render;
pub mod run;
pub mod supervisor;
pub mod usage;
