//! skein's acting side: a `sim` VecEnv stepped with the policy, writing rollout chunks in
//! the layout of `shared::rollout` (in-process, or in `skein worker` processes that
//! publish them over iceoryx2), and policy evaluation (`eval`), which is acting too.

pub mod collector;
pub mod env_transfer;
pub mod episode_stats;
pub mod eval;
pub mod policy_entropy;
pub mod sampler;
pub mod worker;

pub use collector::Collector;
pub use episode_stats::EpisodeStats;
