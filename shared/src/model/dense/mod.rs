//! The networks of `model` written as dense code over flat parameter vectors, with
//! hand-written backward passes: the learner's training path. candle's autograd spends
//! most of a minibatch step allocating and accumulating per-op gradients; here every
//! product goes through `gemm` into buffers that are reused from step to step, and the
//! element-wise work is fused into the loops around them. The candle networks stay the
//! reference: tests check that both give the same outputs and gradients.

pub mod critic;
pub mod kernels;
pub mod mlp;
pub mod onednn;
pub mod params;
pub mod policy;
pub mod tanh_normal;

pub use critic::{CriticWork, DenseCritic};
pub use params::FlatParams;
pub use policy::{BlockedPolicyWork, DensePolicy, HeadWork, PolicyInput, PolicyRef, PolicyWork};

use crate::config::Config;
use crate::model::{Critic, Features, Policy};
use candle_core::{DType, Device, Result};
use candle_nn::{VarBuilder, VarMap};

/// The policy of `cfg`: its parameters as the candle reference network names and shapes
/// them (values: candle's initialisation) and their layout, its products in
/// `train.precision` where this machine has it.
pub fn build_policy(cfg: &Config) -> Result<(FlatParams, DensePolicy)> {
    let f = Features::new(&cfg.env);
    let lay = sim::Layout::new(&cfg.env, 1);
    let (n_h, n_d) = (cfg.env.agents.n_holonomic as usize, cfg.env.agents.n_diff_drive as usize);
    let vm = VarMap::new();
    Policy::new(&cfg.model, &f, n_h, n_d, lay.act_dim, VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu))?;
    let p = FlatParams::from_varmap(&vm)?;
    let net = DensePolicy::new(&cfg.model, &f, n_h, n_d, lay.act_dim, &p)?
        .with_precision(kernels::effective_precision(cfg.train.precision));
    Ok((p, net))
}

/// The critic of `cfg`, as `build_policy`.
pub fn build_critic(cfg: &Config) -> Result<(FlatParams, DenseCritic)> {
    let f = Features::new(&cfg.env);
    let vm = VarMap::new();
    Critic::new(&cfg.model, &f, VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu))?;
    let p = FlatParams::from_varmap(&vm)?;
    let net = DenseCritic::new(&cfg.model, &f, &p)?.with_precision(kernels::effective_precision(cfg.train.precision));
    Ok((p, net))
}
