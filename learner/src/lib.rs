//! skein's learner process and the `skein` command line: MAPPO, the cluster of worker
//! processes, checkpoints, metrics, evaluation, figures, the ablation, rendering,
//! benchmarks and the config commands.

pub mod ablate;
pub mod adam;
pub mod bench_bridge;
pub mod bench_dist;
pub mod bench_learner;
pub mod bench_sim;
pub mod bridge;
pub mod checkpoint;
pub mod cli;
pub mod cluster;
pub mod config_cmd;
pub mod divergence;
pub mod eval_cmd;
pub mod figures;
pub mod gae;
pub mod mappo;
pub mod monitor;
pub mod netns;
pub mod progress;
pub mod render;
pub mod report;
pub mod run_dir;
pub mod run_log;
pub mod tensorboard;
pub mod train;
