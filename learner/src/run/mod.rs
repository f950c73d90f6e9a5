//! One training run (`skein train`): the iteration loop, the run directory and its lock,
//! metrics, checkpoints, the log, the progress line and TensorBoard's event file.

pub mod checkpoint;
pub mod metrics;
pub mod options;
pub mod progress;
pub mod run_dir;
pub mod tensorboard;
pub mod train;
