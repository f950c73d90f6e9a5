//! `skein bench ...`: benchmarks that print JSON on `--json`.

pub mod bridge;
pub mod dist;
pub mod group;
pub mod learner;
pub mod sim;
