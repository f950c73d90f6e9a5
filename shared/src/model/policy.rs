//! The actor: GATv2 over the r_c graph, ELU, then one MLP head per agent type producing
//! loc and scale of a TanhNormal over the 2 + d_c action entries.

use super::elu::elu;
use super::features::{EDGE_DIM, Features, GraphBatch};
use super::gatv2::GatV2;
use super::mlp::Mlp;
use super::tanh_normal::{scale_from, softplus_bias};
use crate::config::ModelConfig;
use candle_core::{D, Result, Tensor};
use candle_nn::VarBuilder;

/// The policy network, shared by all agents.
#[derive(Debug, Clone)]
pub struct Policy {
    gat: GatV2,
    /// Heads per type: [holonomic, differential drive]; None where the team has none.
    heads: [Option<Mlp>; 2],
    n_holonomic: usize,
    n_diff_drive: usize,
    act_dim: usize,
    scale_bias: f64,
    scale_min: f64,
}

impl Policy {
    /// Builds the parameters under `vb` (`gat.*`, `head_holonomic.*`, `head_diff_drive.*`).
    pub fn new(
        m: &ModelConfig,
        f: &Features,
        n_holonomic: usize,
        n_diff_drive: usize,
        act_dim: usize,
        vb: VarBuilder,
    ) -> Result<Self> {
        let width = m.gat_hidden * m.gat_heads;
        let gat = GatV2::new(f.node_dim(), EDGE_DIM, m.gat_hidden, m.gat_heads, m.gat_negative_slope, vb.pp("gat"))?;
        let dims: Vec<usize> =
            std::iter::once(width).chain(m.head_hidden.iter().copied()).chain([2 * act_dim]).collect();
        let head = |present: bool, name: &str| present.then(|| Mlp::new(&dims, false, vb.pp(name))).transpose();
        Ok(Policy {
            gat,
            heads: [head(n_holonomic > 0, "head_holonomic")?, head(n_diff_drive > 0, "head_diff_drive")?],
            n_holonomic,
            n_diff_drive,
            act_dim,
            scale_bias: softplus_bias(m.scale_softplus_at_zero),
            scale_min: m.scale_min,
        })
    }

    /// (loc, scale), each [B, N, act_dim], of the TanhNormal of every agent.
    pub fn forward(&self, g: &GraphBatch) -> Result<(Tensor, Tensor)> {
        let h = elu(&self.gat.forward(&g.nodes, &g.edges, &g.mask)?)?;
        let (b, _, width) = h.dims3()?;
        let mut parts = Vec::with_capacity(2);
        for (head, start, count) in
            [(&self.heads[0], 0, self.n_holonomic), (&self.heads[1], self.n_holonomic, self.n_diff_drive)]
        {
            if let Some(head) = head {
                let x = h.narrow(1, start, count)?.reshape((b * count, width))?;
                parts.push(head.forward(&x)?.reshape((b, count, 2 * self.act_dim))?);
            }
        }
        let out = Tensor::cat(&parts, 1)?;
        let loc = out.narrow(D::Minus1, 0, self.act_dim)?;
        let scale = scale_from(&out.narrow(D::Minus1, self.act_dim, self.act_dim)?, self.scale_bias, self.scale_min)?;
        Ok((loc, scale))
    }
}
