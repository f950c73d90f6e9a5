//! GATv2 (Brody et al. 2022) as PyG's `GATv2Conv` with `edge_dim`, dense over a batch
//! of small graphs: for target i and source j,
//! e_ij = a^T LeakyReLU(W_s x_j + W_t x_i + W_e e_ji), α_ij = softmax_{j ∈ N(i)} e_ij,
//! h_i = Σ_j α_ij W_s x_j + b, heads concatenated.

use super::affine::Affine;
use candle_core::{D, Result, Tensor};
use candle_nn::VarBuilder;

/// One GATv2 layer.
#[derive(Debug, Clone)]
pub struct GatV2 {
    w_s: Affine,
    w_t: Affine,
    w_e: Affine,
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
            w_s: Affine::new(in_dim, out, vb.pp("w_s"))?,
            w_t: Affine::new(in_dim, out, vb.pp("w_t"))?,
            w_e: Affine::no_bias(edge_dim, out, vb.pp("w_e"))?,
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
        let p = n * n;
        // Pairs p = i N + j (target i, source j) as rows, so that every step is a dense
        // op or a matrix product (candle's broadcasts reduce gradients slowly).
        let dev = x.device();
        let src_of: Vec<u32> = (0..p as u32).map(|q| q % n as u32).collect();
        let tgt_of: Vec<u32> = (0..p as u32).map(|q| q / n as u32).collect();
        let src = self.w_s.forward(x)?; // [B, N, KH]
        let tgt = self.w_t.forward(x)?;
        let src_p = src.index_select(&Tensor::new(src_of.as_slice(), dev)?, 1)?; // [B, P, KH]
        let tgt_p = tgt.index_select(&Tensor::new(tgt_of.as_slice(), dev)?, 1)?;
        let edge = self.w_e.forward(&edges.reshape((b, p, edges.dim(D::Minus1)?))?)?;
        let s = ((src_p + tgt_p)? + edge)?;
        // LeakyReLU(s) = (1 - slope) relu(s) + slope s (candle's leaky_relu is slow).
        let s = ((s.relu()? * (1.0 - self.negative_slope))? + (s * self.negative_slope)?)?;
        // e = a^T s per head: [K, B P, H] x [K, H, 1].
        let s = s.reshape((b * p, k, h))?.transpose(0, 1)?.contiguous()?;
        let logits = s.matmul(&self.att.reshape((k, h, 1))?)?; // [K, B P, 1]
        let logits = logits.reshape((k, b, n, n))?.transpose(0, 1)?.contiguous()?; // [B, K, N(i), N(j)]
        let mask = mask.unsqueeze(1)?.broadcast_as((b, k, n, n))?;
        let neg = Tensor::full(f32::NEG_INFINITY, (b, k, n, n), dev)?.to_dtype(x.dtype())?;
        let alpha = candle_nn::ops::softmax(&mask.where_cond(&logits, &neg)?, D::Minus1)?;
        // h_i = Σ_j α_ij W_s x_j + b.
        let src_h = src.reshape((b, n, k, h))?.transpose(1, 2)?.contiguous()?; // [B, K, N, H]
        let msg = alpha.matmul(&src_h)?.transpose(1, 2)?.contiguous()?.reshape((b * n, k * h))?;
        let ones = Tensor::ones((b * n, 1), x.dtype(), dev)?;
        (msg + ones.matmul(&self.bias.unsqueeze(0)?)?)?.reshape((b, n, k * h))
    }
}
