//! The learning algorithm: MAPPO over the dense networks, GAE, Adam, and the checks that
//! stop a run whose policy turned non-finite.

pub mod adam;
pub mod divergence;
pub mod gae;
pub mod mappo;
