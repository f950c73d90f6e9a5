//! GATv2 (Brody et al. 2022) as PyG's `GATv2Conv` with `edge_dim`, dense over a batch
//! of small graphs: for target i and source j,
//! e_ij = a^T LeakyReLU(W_s x_j + W_t x_i + W_e e_ji), α_ij = softmax_{j ∈ N(i)} e_ij,
//! h_i = Σ_j α_ij W_s x_j + b, heads concatenated.

use candle_core::{D, Result, Tensor};
use candle_nn::{Linear, Module, VarBuilder, linear, linear_no_bias};

/// One GATv2 layer.
#[derive(Debug, Clone)]
pub struct GatV2 {
    w_s: Linear,
    w_t: Linear,
    w_e: Linear,
    att: Tensor,
    bias: Tensor,
    heads: usize,
    hidden: usize,
    negative_slope: f64,
}

impl GatV2 {
    /// `in_dim` node features, `edge_dim` edge features, `heads` x `hidden` outputs.
    pub fn new(
        in_dim: usize,
        edge_dim: usize,
        hidden: usize,
        heads: usize,
        negative_slope: f64,
        vb: VarBuilder,
    ) -> Result<Self> {
        let out = hidden * heads;
        Ok(GatV2 {
            w_s: linear(in_dim, out, vb.pp("w_s"))?,
            w_t: linear(in_dim, out, vb.pp("w_t"))?,
            w_e: linear_no_bias(edge_dim, out, vb.pp("w_e"))?,
            att: vb.get_with_hints((heads, hidden), "att", candle_nn::init::DEFAULT_KAIMING_NORMAL)?,
            bias: vb.get_with_hints(out, "bias", candle_nn::Init::Const(0.0))?,
            heads,
            hidden,
            negative_slope,
        })
    }

    /// `x` [B, N, F] node features; `edges` [B, N(i), N(j), E] features of edge j -> i;
    /// `mask` [B, N(i), N(j)] 1 where j sends to i (self-loops included), else 0.
    /// Returns [B, N, heads * hidden] (before the activation).
    pub fn forward(&self, x: &Tensor, edges: &Tensor, mask: &Tensor) -> Result<Tensor> {
        let (b, n, _) = x.dims3()?;
        let (k, h) = (self.heads, self.hidden);
        let src = self.w_s.forward(x)?.reshape((b, 1, n, k, h))?; // x_j along dim 2
        let tgt = self.w_t.forward(x)?.reshape((b, n, 1, k, h))?; // x_i along dim 1
        let edge = self.w_e.forward(edges)?.reshape((b, n, n, k, h))?;
        let s = edge.broadcast_add(&src)?.broadcast_add(&tgt)?;
        // LeakyReLU(s) = (1 - slope) relu(s) + slope s (candle's leaky_relu is slow).
        let s = (s.relu()? * (1.0 - self.negative_slope))?.add(&(s * self.negative_slope)?)?;
        let logits = s.broadcast_mul(&self.att.reshape((1, 1, 1, k, h))?)?.sum(D::Minus1)?; // [B, N, N, K]
        let mask = mask.unsqueeze(D::Minus1)?.broadcast_as((b, n, n, k))?;
        let neg = Tensor::full(f32::NEG_INFINITY, (b, n, n, k), x.device())?.to_dtype(x.dtype())?;
        let logits = mask.where_cond(&logits, &neg)?;
        let alpha = candle_nn::ops::softmax(&logits, 2)?; // over sources j
        let msg = alpha.unsqueeze(D::Minus1)?.broadcast_mul(&src)?.sum(2)?; // [B, N, K, H]
        msg.reshape((b, n, k * h))?.broadcast_add(&self.bias)
    }
}
