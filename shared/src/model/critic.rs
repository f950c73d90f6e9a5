//! The centralised DeepSets critic (Zaheer et al. 2017): phi on every agent, mean pool
//! over the env's agents, rho once per env, then either one value per agent
//! (V_i = w^T [rho(mean_j phi_j); phi_i] + b) or the paper's shared V(s).

use super::affine::Affine;
use super::features::Features;
use super::mlp::Mlp;
use crate::config::{CriticOutput, ModelConfig};
use candle_core::{D, Result, Tensor};
use candle_nn::VarBuilder;

/// The value network.
#[derive(Debug, Clone)]
pub struct Critic {
    phi: Mlp,
    rho: Mlp,
    out: Affine,
    output: CriticOutput,
}

/// The critic's layer widths: φ `[critic_dim, hidden..]`, ρ `[φ out, hidden..]`, and the
/// output layer's input width (ρ out, plus φ out for `per_agent`).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct CriticDims {
    /// φ's widths.
    pub phi: Vec<usize>,
    /// ρ's widths.
    pub rho: Vec<usize>,
    /// Inputs of the output layer.
    pub out_in: usize,
}

impl CriticDims {
    /// The widths of `m` over inputs of `f`.
    pub fn new(m: &ModelConfig, f: &Features) -> Self {
        let phi: Vec<usize> = std::iter::once(f.critic_dim()).chain(m.critic_phi_hidden.iter().copied()).collect();
        let phi_out = *phi.last().expect("validated non-empty");
        let rho: Vec<usize> = std::iter::once(phi_out).chain(m.critic_rho_hidden.iter().copied()).collect();
        let rho_out = *rho.last().expect("validated non-empty");
        let out_in = match m.critic_output {
            CriticOutput::PerAgent => rho_out + phi_out,
            CriticOutput::Shared => rho_out,
        };
        CriticDims { phi, rho, out_in }
    }
}

impl Critic {
    /// Builds the parameters under `vb` (`phi.*`, `rho.*`, `out.*`).
    pub fn new(m: &ModelConfig, f: &Features, vb: VarBuilder) -> Result<Self> {
        let CriticDims { phi: phi_dims, rho: rho_dims, out_in } = CriticDims::new(m, f);
        Ok(Critic {
            phi: Mlp::new(&phi_dims, true, vb.pp("phi"))?,
            rho: Mlp::new(&rho_dims, true, vb.pp("rho"))?,
            out: Affine::new(out_in, 1, vb.pp("out"))?,
            output: m.critic_output,
        })
    }

    /// Values [B, N] from the critic input [B, N, C].
    pub fn forward(&self, critic_in: &Tensor) -> Result<Tensor> {
        let (b, n, _) = critic_in.dims3()?;
        let phi = self.phi.forward(critic_in)?; // [B, N, P]
        let rho = self.rho.forward(&phi.mean(1)?)?; // [B, R]
        match self.output {
            CriticOutput::PerAgent => {
                let r = rho.unsqueeze(1)?.broadcast_as((b, n, rho.dim(1)?))?;
                self.out.forward(&Tensor::cat(&[&r, &phi], D::Minus1)?)?.squeeze(D::Minus1)
            }
            CriticOutput::Shared => self.out.forward(&rho)?.broadcast_as((b, n))?.contiguous(),
        }
    }
}
