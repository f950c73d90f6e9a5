//! The target-acquisition environment of the paper (`shared/paper/paper.tex`, Section 2)
//! as `shared/spec/ENVIRONMENT.md` specifies it: holonomic UAVs and differential-drive
//! UGVs with lidar, messages over an r_c graph, the paper's and skein's safety filters,
//! and the R1..R4 rewards, batched over many envs.
//!
//! **Architecture invariant:** this crate knows nothing of networks, processes or files:
//! it takes actions and writes into caller-owned buffers.
//!
//! ```
//! use sim::{EnvConfig, StepOutput, VecEnv, scripted::RandomPolicy};
//!
//! let cfg = EnvConfig::default(); // the paper's values
//! let mut envs = VecEnv::new(&cfg, 8, 42).unwrap();
//! let mut out = StepOutput::new(envs.layout());
//! envs.observe(out.buffers()).unwrap();
//! let mut policy = RandomPolicy::for_vec_env(7, &envs);
//! let mut actions = vec![0.0; envs.layout().actions_len()];
//! for _ in 0..150 {
//!     policy.act(&mut actions);
//!     envs.step(&actions, out.buffers()).unwrap();
//! }
//! // Every env finished its 100-step first episode (or acquired every target earlier).
//! assert!((0..8).all(|e| envs.episodes_done(e) >= 1));
//! ```

pub mod agent;
pub mod config;
pub mod dynamics;
pub mod env;
pub mod layout;
pub mod lidar;
pub mod metrics;
pub mod safety_filter;
pub mod scripted;
pub mod seeding;
pub mod spawn;
pub mod vec_env;
pub mod vmas_world;

pub use agent::{AgentKind, AgentState, Vec2};
pub use config::{ConfigError, ConfigErrors, EnvConfig, FilterKind, RewardScheme};
pub use env::Env;
pub use layout::{Layout, N_TERMS, RewardTerm, StepBuffers, StepOutput};
pub use metrics::EpisodeMetrics;
pub use spawn::Target;
pub use vec_env::{SimError, VecEnv};
