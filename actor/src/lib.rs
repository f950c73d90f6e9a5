//! skein's acting side: a `sim` VecEnv stepped with the policy, writing rollout chunks in
//! the layout of `shared::rollout`. For now the learner runs it in-process; the next
//! issue moves it into worker processes that publish chunks over iceoryx2.

pub mod collector;
pub mod episode_stats;
pub mod sampler;
pub mod worker;

pub use collector::Collector;
pub use episode_stats::EpisodeStats;
