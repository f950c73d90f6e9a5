//! The policy of `model::policy` (GATv2 over the r_c graph, ELU, one MLP head per agent
//! type, TanhNormal loc and scale) as dense code with a hand-written backward.
//!
//! Shapes: F frames of N agents, rows r = f N + i; pairs p = (f N + i) N + j (target i,
//! source j); K heads of H channels. The GATv2 of Brody et al. (2022):
//! s_ij = W_s x_j + W_t x_i + W_e e_ji, l_ij = LeakyReLU(s_ij), e_ij = a_k · l_ij,
//! α_ij = softmax_{j ∈ N(i)} e_ij, h_i = Σ_j α_ij W_s x_j + b, then ELU.

use super::kernels::{LinearSlot, elu_backward_inplace, elu_inplace, sized};
use super::mlp::{DenseMlp, MlpWork};
use super::params::FlatParams;
use crate::config::ModelConfig;
use crate::model::features::{EDGE_DIM, Features};
use crate::model::tanh_normal::softplus_bias;
use candle_core::Result;
use std::ops::Range;

/// The policy's layout inside its flat parameters.
#[derive(Debug, Clone)]
pub struct DensePolicy {
    n: usize,
    n_holonomic: usize,
    node_dim: usize,
    heads: usize,
    hidden: usize,
    slope: f32,
    act_dim: usize,
    w_s: LinearSlot,
    w_t: LinearSlot,
    w_e: LinearSlot,
    att: Range<usize>,
    bias: Range<usize>,
    type_heads: [Option<DenseMlp>; 2],
    scale_bias: f32,
    scale_min: f32,
}

/// One batch of graphs in the layout of `Features::build_arrays`.
#[derive(Debug, Clone, Copy)]
pub struct PolicyInput<'a> {
    /// Frames F.
    pub frames: usize,
    /// [F, N, node_dim].
    pub nodes: &'a [f32],
    /// [F, N(i), N(j), 5].
    pub edges: &'a [f32],
    /// [F, N(i), N(j)]: 1 where j sends to i; self-loops must be set.
    pub mask: &'a [u8],
}

/// Activations of one forward, the outputs, and the backward's scratch.
#[derive(Debug, Default, Clone)]
pub struct PolicyWork {
    src: Vec<f32>,
    tgt: Vec<f32>,
    pair: Vec<f32>,
    alpha: Vec<f32>,
    gat: Vec<f32>,
    head_in: [Vec<f32>; 2],
    head: [MlpWork; 2],
    /// TanhNormal loc [F, N, A] of the last forward.
    pub loc: Vec<f32>,
    /// TanhNormal scale [F, N, A] of the last forward.
    pub scale: Vec<f32>,
    d_gat: Vec<f32>,
    d_src: Vec<f32>,
    d_tgt: Vec<f32>,
    d_pair: Vec<f32>,
    d_out: Vec<f32>,
    d_head_in: Vec<f32>,
}

/// softplus(x) = ln(1 + e^x), stable for large |x|.
fn softplus(x: f32) -> f32 {
    x.max(0.0) + (-x.abs()).exp().ln_1p()
}

fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + (-x).exp())
}

impl DensePolicy {
    /// The layout of the policy that `model::Policy::new` builds with the same arguments,
    /// found by name in `p`.
    pub fn new(
        m: &ModelConfig,
        f: &Features,
        n_holonomic: usize,
        n_diff_drive: usize,
        act_dim: usize,
        p: &FlatParams,
    ) -> Result<Self> {
        let (k, h, nd) = (m.gat_heads, m.gat_hidden, f.node_dim());
        let kh = k * h;
        let lin = |name: &str, i: usize, bias: bool| -> Result<LinearSlot> {
            Ok(LinearSlot {
                w: p.range(&format!("gat.{name}.weight"), &[kh, i])?,
                b: if bias { Some(p.range(&format!("gat.{name}.bias"), &[kh])?) } else { None },
                in_dim: i,
                out_dim: kh,
            })
        };
        let dims: Vec<usize> = std::iter::once(kh).chain(m.head_hidden.iter().copied()).chain([2 * act_dim]).collect();
        let head = |present: bool, name: &str| present.then(|| DenseMlp::new(p, name, &dims, false)).transpose();
        Ok(DensePolicy {
            n: f.n_agents,
            n_holonomic,
            node_dim: nd,
            heads: k,
            hidden: h,
            slope: m.gat_negative_slope as f32,
            act_dim,
            w_s: lin("w_s", nd, true)?,
            w_t: lin("w_t", nd, true)?,
            w_e: lin("w_e", EDGE_DIM, false)?,
            att: p.range("gat.att", &[k, h])?,
            bias: p.range("gat.bias", &[kh])?,
            type_heads: [head(n_holonomic > 0, "head_holonomic")?, head(n_diff_drive > 0, "head_diff_drive")?],
            scale_bias: softplus_bias(m.scale_softplus_at_zero) as f32,
            scale_min: m.scale_min as f32,
        })
    }

    /// Action entries per agent.
    pub fn act_dim(&self) -> usize {
        self.act_dim
    }

    /// (first agent, agent count) of each type's head.
    fn type_rows(&self) -> [(usize, usize); 2] {
        [(0, self.n_holonomic), (self.n_holonomic, self.n - self.n_holonomic)]
    }

    fn check(&self, x: &PolicyInput<'_>) {
        let (f, n) = (x.frames, self.n);
        assert!(x.nodes.len() >= f * n * self.node_dim, "nodes too short for {f} frames");
        assert!(x.edges.len() >= f * n * n * EDGE_DIM, "edges too short for {f} frames");
        assert!(x.mask.len() >= f * n * n, "mask too short for {f} frames");
    }

    /// loc and scale of every agent into `work.loc` / `work.scale` ([F, N, A]).
    pub fn forward(&self, params: &[f32], x: &PolicyInput<'_>, work: &mut PolicyWork) {
        self.check(x);
        let (f, n, k, h) = (x.frames, self.n, self.heads, self.hidden);
        let (kh, rows, pairs) = (k * h, f * n, f * n * n);
        self.w_s.forward(params, x.nodes, rows, sized(&mut work.src, rows * kh));
        self.w_t.forward(params, x.nodes, rows, sized(&mut work.tgt, rows * kh));
        let pair = sized(&mut work.pair, pairs * kh);
        self.w_e.forward(params, x.edges, pairs, pair);
        let alpha = sized(&mut work.alpha, pairs * k);
        let att = &params[self.att.clone()];
        let slope = self.slope;
        for p in 0..pairs {
            if x.mask[p] == 0 {
                continue;
            }
            let (fi, j) = (p / n, p % n);
            let fj = (fi / n) * n + j;
            let row = &mut pair[p * kh..(p + 1) * kh];
            let (s, t) = (&work.src[fj * kh..(fj + 1) * kh], &work.tgt[fi * kh..(fi + 1) * kh]);
            for c in 0..kh {
                let v = row[c] + s[c] + t[c];
                row[c] = if v > 0.0 { v } else { slope * v };
            }
            for head in 0..k {
                let r = &row[head * h..(head + 1) * h];
                alpha[p * k + head] = r.iter().zip(&att[head * h..(head + 1) * h]).map(|(a, b)| a * b).sum();
            }
        }
        // Softmax over the sources j of each (frame, target, head).
        for fi in 0..rows {
            for head in 0..k {
                let at = |j: usize| (fi * n + j) * k + head;
                let mut max = f32::NEG_INFINITY;
                for j in 0..n {
                    if x.mask[fi * n + j] != 0 {
                        max = max.max(alpha[at(j)]);
                    }
                }
                let mut sum = 0.0;
                for j in 0..n {
                    let e = if x.mask[fi * n + j] != 0 { (alpha[at(j)] - max).exp() } else { 0.0 };
                    alpha[at(j)] = e;
                    sum += e;
                }
                let inv = if sum > 0.0 { 1.0 / sum } else { 0.0 };
                for j in 0..n {
                    alpha[at(j)] *= inv;
                }
            }
        }
        // h_i = Σ_j α_ij W_s x_j + b, then ELU.
        let gat = sized(&mut work.gat, rows * kh);
        let bias = &params[self.bias.clone()];
        for fi in 0..rows {
            let out = &mut gat[fi * kh..(fi + 1) * kh];
            out.copy_from_slice(bias);
            let f0 = (fi / n) * n;
            for j in 0..n {
                let p = fi * n + j;
                if x.mask[p] == 0 {
                    continue;
                }
                let s = &work.src[(f0 + j) * kh..(f0 + j + 1) * kh];
                for head in 0..k {
                    let a = alpha[p * k + head];
                    for c in head * h..(head + 1) * h {
                        out[c] += a * s[c];
                    }
                }
            }
        }
        elu_inplace(gat);
        // The heads, one per agent type, over that type's rows.
        let a_n = self.act_dim;
        let loc = sized(&mut work.loc, rows * a_n);
        let scale = sized(&mut work.scale, rows * a_n);
        for (t, (start, count)) in self.type_rows().into_iter().enumerate() {
            let Some(head) = &self.type_heads[t] else { continue };
            let hr = f * count;
            let hin = sized(&mut work.head_in[t], hr * kh);
            for fr in 0..f {
                for c in 0..count {
                    let r = fr * n + start + c;
                    hin[(fr * count + c) * kh..(fr * count + c + 1) * kh].copy_from_slice(&gat[r * kh..(r + 1) * kh]);
                }
            }
            let out = head.forward(params, hin, hr, &mut work.head[t]);
            for fr in 0..f {
                for c in 0..count {
                    let (r, q) = (fr * n + start + c, fr * count + c);
                    let o = &out[q * 2 * a_n..(q + 1) * 2 * a_n];
                    loc[r * a_n..(r + 1) * a_n].copy_from_slice(&o[..a_n]);
                    for a in 0..a_n {
                        scale[r * a_n + a] = softplus(o[a_n + a] + self.scale_bias).max(self.scale_min);
                    }
                }
            }
        }
    }

    /// Accumulates into `grads` the gradient of a loss whose gradients with respect to
    /// the last forward's loc and scale are `d_loc` and `d_scale` ([F, N, A]).
    pub fn backward(
        &self,
        params: &[f32],
        x: &PolicyInput<'_>,
        work: &mut PolicyWork,
        d_loc: &[f32],
        d_scale: &[f32],
        grads: &mut [f32],
    ) {
        self.check(x);
        let (f, n, k, h) = (x.frames, self.n, self.heads, self.hidden);
        let (kh, rows, pairs, a_n) = (k * h, f * n, f * n * n, self.act_dim);
        // Heads: d of [loc, scale pre-activation] per type, back to the GAT's output.
        let d_gat = sized(&mut work.d_gat, rows * kh);
        for (t, (start, count)) in self.type_rows().into_iter().enumerate() {
            let Some(head) = &self.type_heads[t] else { continue };
            let hr = f * count;
            let out = work.head[t].output(hr * 2 * a_n);
            let d_out = sized(&mut work.d_out, hr * 2 * a_n);
            for fr in 0..f {
                for c in 0..count {
                    let (r, q) = (fr * n + start + c, fr * count + c);
                    for a in 0..a_n {
                        d_out[q * 2 * a_n + a] = d_loc[r * a_n + a];
                        let z = out[q * 2 * a_n + a_n + a] + self.scale_bias;
                        let floored = softplus(z) <= self.scale_min;
                        d_out[q * 2 * a_n + a_n + a] = if floored { 0.0 } else { d_scale[r * a_n + a] * sigmoid(z) };
                    }
                }
            }
            let d_in = sized(&mut work.d_head_in, hr * kh);
            head.backward(params, &work.head_in[t], hr, &mut work.head[t], d_out, grads, Some(d_in));
            for fr in 0..f {
                for c in 0..count {
                    let (r, q) = (fr * n + start + c, fr * count + c);
                    d_gat[r * kh..(r + 1) * kh].copy_from_slice(&d_in[q * kh..(q + 1) * kh]);
                }
            }
        }
        elu_backward_inplace(d_gat, &work.gat[..rows * kh]);
        // h_i = Σ_j α_ij s_j + b.
        {
            let db = &mut grads[self.bias.clone()];
            for row in d_gat.chunks_exact(kh) {
                for (g, d) in db.iter_mut().zip(row) {
                    *g += d;
                }
            }
        }
        let d_src = sized(&mut work.d_src, rows * kh);
        d_src.fill(0.0);
        let d_tgt = sized(&mut work.d_tgt, rows * kh);
        d_tgt.fill(0.0);
        let alpha = &work.alpha[..pairs * k];
        // dα, then d_logit in place: [P, K] in the heads' (now free) output scratch.
        let d_logit = sized(&mut work.d_out, pairs * k);
        for p in 0..pairs {
            if x.mask[p] == 0 {
                d_logit[p * k..(p + 1) * k].fill(0.0);
                continue;
            }
            let (fi, j) = (p / n, p % n);
            let fj = (fi / n) * n + j;
            let dh = &d_gat[fi * kh..(fi + 1) * kh];
            let s = &work.src[fj * kh..(fj + 1) * kh];
            let ds = &mut d_src[fj * kh..(fj + 1) * kh];
            for head in 0..k {
                let a = alpha[p * k + head];
                let mut dot = 0.0;
                for c in head * h..(head + 1) * h {
                    dot += dh[c] * s[c];
                    ds[c] += a * dh[c];
                }
                d_logit[p * k + head] = dot;
            }
        }
        // Softmax backward: dlogit_j = α_j (dα_j - Σ_j' α_j' dα_j').
        for fi in 0..rows {
            for head in 0..k {
                let at = |j: usize| (fi * n + j) * k + head;
                let s: f32 = (0..n).map(|j| alpha[at(j)] * d_logit[at(j)]).sum();
                for j in 0..n {
                    d_logit[at(j)] = alpha[at(j)] * (d_logit[at(j)] - s);
                }
            }
        }
        // e = a · LeakyReLU(s), s = src_j + tgt_i + W_e e_ji.
        let att = &params[self.att.clone()];
        let d_pair = sized(&mut work.d_pair, pairs * kh);
        let a0 = self.att.start;
        for p in 0..pairs {
            let dp = &mut d_pair[p * kh..(p + 1) * kh];
            if x.mask[p] == 0 {
                dp.fill(0.0);
                continue;
            }
            let l = &work.pair[p * kh..(p + 1) * kh];
            let d_att = &mut grads[a0..a0 + kh];
            for head in 0..k {
                let dl = d_logit[p * k + head];
                for c in head * h..(head + 1) * h {
                    d_att[c] += dl * l[c];
                    let d = dl * att[c];
                    dp[c] = if l[c] > 0.0 { d } else { d * self.slope };
                }
            }
            let (fi, j) = (p / n, p % n);
            let fj = (fi / n) * n + j;
            for c in 0..kh {
                d_src[fj * kh + c] += dp[c];
                d_tgt[fi * kh + c] += dp[c];
            }
        }
        self.w_e.backward(params, x.edges, pairs, d_pair, grads, None);
        self.w_s.backward(params, x.nodes, rows, d_src, grads, None);
        self.w_t.backward(params, x.nodes, rows, d_tgt, grads, None);
    }
}
