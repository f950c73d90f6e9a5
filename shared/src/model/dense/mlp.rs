//! The MLP of `model::mlp` (linear layers, ELU after every hidden layer and optionally
//! after the last) as dense code with its backward.

use super::kernels::{Grads, LinearSlot, elu_backward_inplace, sized};
use super::params::FlatParams;
use crate::config::Precision;
use candle_core::Result;

/// Layers `dims[0] -> ... -> dims[n]` named `<prefix>.l<k>.{weight,bias}`.
#[derive(Debug, Clone)]
pub struct DenseMlp {
    layers: Vec<LinearSlot>,
    elu_out: bool,
}

/// Activations of one forward (kept for the backward) and the backward's scratch.
#[derive(Debug, Default, Clone)]
pub struct MlpWork {
    acts: Vec<Vec<f32>>,
    /// Each layer's input rounded to bf16 by the forward, for the backward (bf16 only),
    /// and the forward they belong to (its input's address and rows).
    inputs16: Vec<Vec<u16>>,
    forward_of: (usize, usize),
    d_a: Vec<f32>,
    d_b: Vec<f32>,
}

impl MlpWork {
    /// The first `len` values of the last forward's output.
    pub fn output(&self, len: usize) -> &[f32] {
        &self.acts.last().expect("forward ran")[..len]
    }
}

impl DenseMlp {
    /// Finds the layers of `dims` under `prefix` in `p`.
    pub fn new(p: &FlatParams, prefix: &str, dims: &[usize], elu_out: bool) -> Result<Self> {
        let layers = dims
            .windows(2)
            .enumerate()
            .map(|(k, w)| {
                Ok(LinearSlot {
                    w: p.range(&format!("{prefix}.l{k}.weight"), &[w[1], w[0]])?,
                    b: Some(p.range(&format!("{prefix}.l{k}.bias"), &[w[1]])?),
                    in_dim: w[0],
                    out_dim: w[1],
                    precision: Precision::F32,
                })
            })
            .collect::<Result<Vec<_>>>()?;
        if layers.is_empty() {
            candle_core::bail!("an MLP needs at least one layer ({prefix})");
        }
        Ok(DenseMlp { layers, elu_out })
    }

    /// Every layer's products in `precision`.
    pub fn set_precision(&mut self, precision: Precision) {
        for l in &mut self.layers {
            l.precision = precision;
        }
    }

    /// The offsets of all its parameters (one contiguous range: they share a prefix).
    pub fn param_range(&self) -> std::ops::Range<usize> {
        let starts = self.layers.iter().flat_map(|l| [l.w.start].into_iter().chain(l.b.as_ref().map(|b| b.start)));
        let ends = self.layers.iter().flat_map(|l| [l.w.end].into_iter().chain(l.b.as_ref().map(|b| b.end)));
        starts.min().unwrap_or(0)..ends.max().unwrap_or(0)
    }

    /// Output width.
    pub fn out_dim(&self) -> usize {
        self.layers[self.layers.len() - 1].out_dim
    }

    fn elu_after(&self, k: usize) -> bool {
        k + 1 < self.layers.len() || self.elu_out
    }

    /// The output [rows, out_dim] for `x` [rows, dims[0]]; activations stay in `work`.
    pub fn forward<'w>(&self, params: &[f32], x: &[f32], rows: usize, work: &'w mut MlpWork) -> &'w [f32] {
        work.acts.resize_with(self.layers.len(), Vec::new);
        work.inputs16.resize_with(self.layers.len(), Vec::new);
        work.forward_of = (x.as_ptr() as usize, rows);
        for (k, l) in self.layers.iter().enumerate() {
            let (before, rest) = work.acts.split_at_mut(k);
            let input: &[f32] = if k == 0 { x } else { &before[k - 1] };
            let y = sized(&mut rest[0], rows * l.out_dim);
            l.forward_act_keeping(params, input, rows, y, self.elu_after(k), &mut work.inputs16[k]);
        }
        &work.acts[self.layers.len() - 1][..rows * self.out_dim()]
    }

    /// Accumulates the parameter gradients of the last `forward` (same `x`, `rows`) given
    /// `dy`, the gradient of its output, into `grads`; writes the input's gradient to `dx`
    /// when asked.
    #[allow(clippy::too_many_arguments)]
    pub fn backward(
        &self,
        params: &[f32],
        x: &[f32],
        rows: usize,
        work: &mut MlpWork,
        dy: &[f32],
        grads: &mut Grads<'_>,
        dx: Option<&mut [f32]>,
    ) {
        let mut cur = std::mem::take(&mut work.d_a);
        let mut next = std::mem::take(&mut work.d_b);
        sized(&mut cur, rows * self.out_dim()).copy_from_slice(&dy[..rows * self.out_dim()]);
        let mut dx = dx;
        // The forward's bf16 copies only if they are of this x and these rows (else each
        // layer rounds its input afresh).
        let kept = work.forward_of == (x.as_ptr() as usize, rows);
        for (k, l) in self.layers.iter().enumerate().rev() {
            let d = &mut cur[..rows * l.out_dim];
            if self.elu_after(k) {
                elu_backward_inplace(d, &work.acts[k][..rows * l.out_dim]);
            }
            let input: &[f32] = if k == 0 { x } else { &work.acts[k - 1] };
            let input = (input, work.inputs16.get(k).filter(|_| kept).map_or(&[][..], |v| &v[..]));
            if k > 0 {
                l.backward_kept(params, input, rows, d, grads, Some(sized(&mut next, rows * l.in_dim)));
                std::mem::swap(&mut cur, &mut next);
            } else {
                l.backward_kept(params, input, rows, d, grads, dx.take());
            }
        }
        work.d_a = cur;
        work.d_b = next;
    }
}
