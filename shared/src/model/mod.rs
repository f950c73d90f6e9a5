//! The networks of LEARNING.md, in candle: the GATv2 policy with one head per agent type
//! and a TanhNormal action distribution, and the DeepSets critic. Used by the actor for
//! inference and by the learner for training.

pub mod affine;
pub mod critic;
pub mod dense;
pub mod elu;
pub mod features;
pub mod gatv2;
pub mod mlp;
pub mod policy;
pub mod tanh_normal;

pub use critic::Critic;
pub use features::{Features, GraphBatch};
pub use policy::Policy;
