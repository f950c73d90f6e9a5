//! skein's learner process and the `skein` command line. For now it holds the CLI,
//! the config commands and the simulator benchmark; MAPPO joins in a later issue.

pub mod adam;
pub mod bench_learner;
pub mod bench_sim;
pub mod checkpoint;
pub mod cli;
pub mod cluster;
pub mod config_cmd;
pub mod gae;
pub mod mappo;
pub mod train;
