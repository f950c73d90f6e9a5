//! The networks of `model` written as dense code over flat parameter vectors, with
//! hand-written backward passes: the learner's training path. candle's autograd spends
//! most of a minibatch step allocating and accumulating per-op gradients; here every
//! product goes through `gemm` into buffers that are reused from step to step, and the
//! element-wise work is fused into the loops around them. The candle networks stay the
//! reference: tests check that both give the same outputs and gradients.

pub mod critic;
pub mod kernels;
pub mod mlp;
pub mod params;
pub mod policy;
pub mod tanh_normal;

pub use critic::{CriticWork, DenseCritic};
pub use params::FlatParams;
pub use policy::{DensePolicy, HeadWork, PolicyInput, PolicyRef, PolicyWork};
