//! What both sides of skein's wire agree on: the run config (`Config`), its TOML form,
//! the embedded paper config and validation with errors that name the field, the value
//! and the rule; and the candle networks of LEARNING.md (`model`).
//!
//! ```
//! let cfg = shared::config::Config::paper();
//! assert_eq!(cfg.env.agents.n_holonomic, 2);
//! let err = shared::config::Config::from_toml_str("[env.sensing]\nn_rays = 0\n", "inline").unwrap_err();
//! assert!(err.to_string().contains("env.sensing.n_rays = 0: must be >= 1"));
//! ```

pub mod bridge;
pub mod config;
pub mod metrics;
pub mod model;
pub mod rollout;
pub mod services;
pub mod shm;
pub mod stats;
pub mod wire;
