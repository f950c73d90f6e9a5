//! The policy of `model::policy` (GATv2 over the r_c graph, ELU, one MLP head per agent
//! type, TanhNormal loc and scale) as dense code with a hand-written backward.
//!
//! Shapes: F frames of N agents, rows r = f N + i; pairs p = (f N + i) N + j (target i,
//! source j); K heads of H channels. The GATv2 of Brody et al. (2022):
//! s_ij = W_s x_j + W_t x_i + W_e e_ji, l_ij = LeakyReLU(s_ij), e_ij = a_k · l_ij,
//! α_ij = softmax_{j ∈ N(i)} e_ij, h_i = Σ_j α_ij W_s x_j + b, then ELU.

use super::kernels::{Grads, LinearSlot, elu_backward_inplace, elu_inplace, sigmoid, simd, sized, softplus};
use super::mlp::{DenseMlp, MlpWork};
use super::params::FlatParams;
use crate::config::ModelConfig;
use crate::config::Precision;
use crate::model::features::{EDGE_DIM, Features};
use crate::model::tanh_normal::softplus_bias;
use candle_core::Result;
use sim::AgentKind;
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

/// A policy ready to act: its layout and the values of its parameters.
#[derive(Debug, Clone, Copy)]
pub struct PolicyRef<'a> {
    /// Where each parameter lies.
    pub net: &'a DensePolicy,
    /// The flat parameter values.
    pub params: &'a [f32],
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

/// One type's head: its input rows, activations, outputs and gradients, in head-row
/// order q = f count + c for the type's agents c.
#[derive(Debug, Default, Clone)]
pub struct HeadWork {
    input: Vec<f32>,
    mlp: MlpWork,
    /// TanhNormal loc [F count, A].
    pub loc: Vec<f32>,
    /// TanhNormal scale [F count, A].
    pub scale: Vec<f32>,
    d_out: Vec<f32>,
    d_in: Vec<f32>,
}

/// Activations of one forward, the outputs, and the backward's scratch.
#[derive(Debug, Default, Clone)]
pub struct PolicyWork {
    src: Vec<f32>,
    tgt: Vec<f32>,
    pair: Vec<f32>,
    alpha: Vec<f32>,
    gat: Vec<f32>,
    /// Per type [holonomic, differential drive].
    pub heads: [HeadWork; 2],
    /// TanhNormal loc [F, N, A] of the last `forward`.
    pub loc: Vec<f32>,
    /// TanhNormal scale [F, N, A] of the last `forward`.
    pub scale: Vec<f32>,
    d_gat: Vec<f32>,
    d_src: Vec<f32>,
    d_tgt: Vec<f32>,
    d_pair: Vec<f32>,
    d_logit: Vec<f32>,
    d_loc_t: Vec<f32>,
    d_scale_t: Vec<f32>,
}

/// (agent row r = f N + start + c, head row q = f count + c) of every agent of one type,
/// frame by frame.
pub fn type_row_pairs(frames: usize, n: usize, start: usize, count: usize) -> impl Iterator<Item = (usize, usize)> {
    (0..frames).flat_map(move |fr| (0..count).map(move |c| (fr * n + start + c, fr * count + c)))
}

/// Row `dr` of `dst` = row `sr` of `src`, rows of `w` values.
fn copy_row(dst: &mut [f32], dr: usize, src: &[f32], sr: usize, w: usize) {
    dst[dr * w..(dr + 1) * w].copy_from_slice(&src[sr * w..(sr + 1) * w]);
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
                precision: Precision::F32,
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

    /// The same network with its products in `precision` (see
    /// [`super::kernels::effective_precision`]).
    pub fn with_precision(mut self, precision: Precision) -> Self {
        for slot in [&mut self.w_s, &mut self.w_t, &mut self.w_e] {
            slot.precision = precision;
        }
        for head in self.type_heads.iter_mut().flatten() {
            head.set_precision(precision);
        }
        self
    }

    /// The arithmetic of the network's products.
    pub fn precision(&self) -> Precision {
        self.w_s.precision
    }

    /// Action entries per agent.
    pub fn act_dim(&self) -> usize {
        self.act_dim
    }

    /// (first agent, agent count) of `kind`'s head (count 0: the team has none). The
    /// holonomic agents come first.
    pub fn type_rows(&self, kind: AgentKind) -> (usize, usize) {
        match kind {
            AgentKind::Holonomic => (0, self.n_holonomic),
            AgentKind::DiffDrive => (self.n_holonomic, self.n - self.n_holonomic),
        }
    }

    /// Splits a gradient vector into the GATv2's part and each head's, which the staged
    /// backward fills independently.
    pub fn split_grads<'a>(&self, grads: &'a mut [f32]) -> (Grads<'a>, [Option<Grads<'a>>; 2]) {
        let parts = [self.w_s.w.clone(), self.w_t.w.clone(), self.w_e.w.clone(), self.att.clone(), self.bias.clone()]
            .into_iter()
            .chain(self.w_s.b.clone())
            .chain(self.w_t.b.clone());
        let (lo, hi) = parts.fold((usize::MAX, 0), |(lo, hi), r| (lo.min(r.start), hi.max(r.end)));
        let gat = lo..hi;
        let ranges = [
            Some(gat),
            self.type_heads[0].as_ref().map(|h| h.param_range()),
            self.type_heads[1].as_ref().map(|h| h.param_range()),
        ];
        let [g, h0, h1] = Grads::all(grads).split_many(&ranges);
        (g.expect("the GATv2 has parameters"), [h0, h1])
    }

    fn check(&self, x: &PolicyInput<'_>) {
        let (f, n) = (x.frames, self.n);
        assert!(x.nodes.len() >= f * n * self.node_dim, "nodes too short for {f} frames");
        assert!(x.edges.len() >= f * n * n * EDGE_DIM, "edges too short for {f} frames");
        assert!(x.mask.len() >= f * n * n, "mask too short for {f} frames");
    }

    /// loc and scale of every agent into `work.loc` / `work.scale` ([F, N, A]).
    pub fn forward(&self, params: &[f32], x: &PolicyInput<'_>, work: &mut PolicyWork) {
        self.forward_graph(params, x, work);
        let (f, n, a_n) = (x.frames, self.n, self.act_dim);
        sized(&mut work.loc, f * n * a_n);
        sized(&mut work.scale, f * n * a_n);
        for kind in AgentKind::ALL {
            let (start, count) = self.type_rows(kind);
            if count == 0 {
                continue;
            }
            self.forward_head(kind, params, f, &mut work.heads[kind.index()]);
            let hw = &work.heads[kind.index()];
            for (r, q) in type_row_pairs(f, n, start, count) {
                copy_row(&mut work.loc, r, &hw.loc, q, a_n);
                copy_row(&mut work.scale, r, &hw.scale, q, a_n);
            }
        }
    }

    /// Accumulates into `grads` the gradient of a loss whose gradients with respect to
    /// the last `forward`'s loc and scale are `d_loc` and `d_scale` ([F, N, A]).
    pub fn backward(
        &self,
        params: &[f32],
        x: &PolicyInput<'_>,
        work: &mut PolicyWork,
        d_loc: &[f32],
        d_scale: &[f32],
        grads: &mut [f32],
    ) {
        let (f, n, a_n) = (x.frames, self.n, self.act_dim);
        let (mut g_gat, g_heads) = self.split_grads(grads);
        for (kind, g) in AgentKind::ALL.into_iter().zip(g_heads) {
            let Some(mut g) = g else { continue };
            let (start, count) = self.type_rows(kind);
            let dl = sized(&mut work.d_loc_t, f * count * a_n);
            let ds = sized(&mut work.d_scale_t, f * count * a_n);
            for (r, q) in type_row_pairs(f, n, start, count) {
                copy_row(dl, q, d_loc, r, a_n);
                copy_row(ds, q, d_scale, r, a_n);
            }
            self.backward_head(kind, params, f, &mut work.heads[kind.index()], dl, ds, &mut g);
        }
        self.backward_graph(params, x, work, &mut g_gat);
    }

    /// Stage 1 of `forward`: the GATv2 and its ELU, and each head's input rows.
    pub fn forward_graph(&self, params: &[f32], x: &PolicyInput<'_>, work: &mut PolicyWork) {
        simd(
            #[inline(always)]
            || {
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
                    for ((r, sv), tv) in row.iter_mut().zip(s).zip(t) {
                        let v = *r + sv + tv;
                        *r = if v > 0.0 { v } else { slope * v };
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
                        for ((head, o), sv) in out.chunks_exact_mut(h).enumerate().zip(s.chunks_exact(h)) {
                            let a = alpha[p * k + head];
                            for (ov, v) in o.iter_mut().zip(sv) {
                                *ov += a * v;
                            }
                        }
                    }
                }
                elu_inplace(gat);
                for kind in AgentKind::ALL {
                    let (start, count) = self.type_rows(kind);
                    let hin = sized(&mut work.heads[kind.index()].input, f * count * kh);
                    for (r, q) in type_row_pairs(f, n, start, count) {
                        copy_row(hin, q, gat, r, kh);
                    }
                }
            },
        )
    }

    /// Stage 2 of `forward`, one per type and independent of the other: `kind`'s head
    /// over the input rows `forward_graph` left in `hw`, into `hw.loc` / `hw.scale`.
    pub fn forward_head(&self, kind: AgentKind, params: &[f32], frames: usize, hw: &mut HeadWork) {
        simd(
            #[inline(always)]
            || {
                let Some(head) = &self.type_heads[kind.index()] else { return };
                let (a_n, rows) = (self.act_dim, frames * self.type_rows(kind).1);
                let out = head.forward(params, &hw.input, rows, &mut hw.mlp);
                let loc = sized(&mut hw.loc, rows * a_n);
                for q in 0..rows {
                    loc[q * a_n..(q + 1) * a_n].copy_from_slice(&out[q * 2 * a_n..q * 2 * a_n + a_n]);
                }
                let scale = sized(&mut hw.scale, rows * a_n);
                for q in 0..rows {
                    for a in 0..a_n {
                        scale[q * a_n + a] = softplus(out[q * 2 * a_n + a_n + a] + self.scale_bias).max(self.scale_min);
                    }
                }
            },
        )
    }

    /// Backward of `forward_head`: accumulates the head's parameter gradients into
    /// `grads` (its part, from `split_grads`) and leaves its input's gradient in `hw`.
    #[allow(clippy::too_many_arguments)]
    pub fn backward_head(
        &self,
        kind: AgentKind,
        params: &[f32],
        frames: usize,
        hw: &mut HeadWork,
        d_loc: &[f32],
        d_scale: &[f32],
        grads: &mut Grads<'_>,
    ) {
        simd(
            #[inline(always)]
            || {
                let Some(head) = &self.type_heads[kind.index()] else { return };
                let (a_n, rows, kh) = (self.act_dim, frames * self.type_rows(kind).1, self.heads * self.hidden);
                let out = hw.mlp.output(rows * 2 * a_n);
                let d_out = sized(&mut hw.d_out, rows * 2 * a_n);
                for q in 0..rows {
                    for a in 0..a_n {
                        d_out[q * 2 * a_n + a] = d_loc[q * a_n + a];
                        let z = out[q * 2 * a_n + a_n + a] + self.scale_bias;
                        // The forward's max(softplus(z), scale_min) took the floor (a NaN z
                        // does not: its gradient stays NaN, for the divergence check).
                        let floored = hw.scale[q * a_n + a] <= self.scale_min && !z.is_nan();
                        d_out[q * 2 * a_n + a_n + a] = if floored { 0.0 } else { d_scale[q * a_n + a] * sigmoid(z) };
                    }
                }
                let d_in = sized(&mut hw.d_in, rows * kh);
                head.backward(params, &hw.input, rows, &mut hw.mlp, d_out, grads, Some(d_in));
            },
        )
    }

    /// Stage 3, the backward of `forward_graph` once every head's backward has run:
    /// accumulates the GATv2's gradients into `grads` (its part, from `split_grads`).
    pub fn backward_graph(&self, params: &[f32], x: &PolicyInput<'_>, work: &mut PolicyWork, grads: &mut Grads<'_>) {
        simd(
            #[inline(always)]
            || {
                self.check(x);
                let (f, n, k, h) = (x.frames, self.n, self.heads, self.hidden);
                let (kh, rows, pairs) = (k * h, f * n, f * n * n);
                let d_gat = sized(&mut work.d_gat, rows * kh);
                for kind in AgentKind::ALL {
                    let (start, count) = self.type_rows(kind);
                    if self.type_heads[kind.index()].is_none() || count == 0 {
                        continue;
                    }
                    let d_in = &work.heads[kind.index()].d_in;
                    for (r, q) in type_row_pairs(f, n, start, count) {
                        copy_row(d_gat, r, d_in, q, kh);
                    }
                }
                elu_backward_inplace(d_gat, &work.gat[..rows * kh]);
                // h_i = Σ_j α_ij s_j + b.
                {
                    let db = grads.at(self.bias.clone());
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
                // dα, then d_logit in place.
                let d_logit = sized(&mut work.d_logit, pairs * k);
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
                        let c = head * h..(head + 1) * h;
                        let (dh, s, ds) = (&dh[c.clone()], &s[c.clone()], &mut ds[c]);
                        // The dot in order (as before); the update element-wise, vectorised.
                        let mut dot = 0.0;
                        for (d, sv) in dh.iter().zip(s) {
                            dot += d * sv;
                        }
                        for (dsv, d) in ds.iter_mut().zip(dh) {
                            *dsv += a * d;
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
                // A local: read through `self` inside the loop, LLVM reloads it after every
                // store and the loop below stays scalar.
                let slope = self.slope;
                let d_pair = sized(&mut work.d_pair, pairs * kh);
                for p in 0..pairs {
                    let dp = &mut d_pair[p * kh..(p + 1) * kh];
                    if x.mask[p] == 0 {
                        dp.fill(0.0);
                        continue;
                    }
                    let l = &work.pair[p * kh..(p + 1) * kh];
                    let d_att = grads.at(self.att.clone());
                    for head in 0..k {
                        let dl = d_logit[p * k + head];
                        let c = head * h..(head + 1) * h;
                        let (da, dp, l, att) = (&mut d_att[c.clone()], &mut dp[c.clone()], &l[c.clone()], &att[c]);
                        for (((dav, dpv), lv), av) in da.iter_mut().zip(dp.iter_mut()).zip(l).zip(att) {
                            *dav += dl * lv;
                            let d = dl * av;
                            *dpv = if *lv > 0.0 { d } else { d * slope };
                        }
                    }
                    let (fi, j) = (p / n, p % n);
                    let fj = (fi / n) * n + j;
                    for (d, v) in d_src[fj * kh..(fj + 1) * kh].iter_mut().zip(dp.iter()) {
                        *d += v;
                    }
                    for (d, v) in d_tgt[fi * kh..(fi + 1) * kh].iter_mut().zip(dp.iter()) {
                        *d += v;
                    }
                }
                self.w_e.backward(params, x.edges, pairs, d_pair, grads, None);
                self.w_s.backward(params, x.nodes, rows, d_src, grads, None);
                self.w_t.backward(params, x.nodes, rows, d_tgt, grads, None);
            },
        )
    }
}

/// Scratch and outputs of [`DensePolicy::forward_blocked`].
#[derive(Debug, Default, Clone)]
pub struct BlockedPolicyWork {
    work: PolicyWork,
    nodes: Vec<f32>,
    edges: Vec<f32>,
    mask: Vec<u8>,
    /// loc [F, N, A].
    pub loc: Vec<f32>,
    /// scale [F, N, A].
    pub scale: Vec<f32>,
}

impl DensePolicy {
    /// `forward` in blocks of `block` frames (`train.inference_block`), the last one zero-padded: every
    /// product then has the same shape whatever the number of frames, so an agent's
    /// result does not depend on how many envs a worker simulates (gemm's blocking, and
    /// with it the rounding, depends on the matrix sizes). Results in `out.loc`/`out.scale`.
    pub fn forward_blocked(&self, params: &[f32], x: &PolicyInput<'_>, block: usize, out: &mut BlockedPolicyWork) {
        let (n, a, b) = (self.n, self.act_dim, block.max(1));
        let (wn, we, wm) = (n * self.node_dim, n * n * EDGE_DIM, n * n);
        sized(&mut out.loc, x.frames * n * a);
        sized(&mut out.scale, x.frames * n * a);
        for start in (0..x.frames).step_by(b) {
            let len = b.min(x.frames - start);
            let block = start..start + len;
            let input = if len == b {
                PolicyInput {
                    frames: b,
                    nodes: &x.nodes[block.start * wn..block.end * wn],
                    edges: &x.edges[block.start * we..block.end * we],
                    mask: &x.mask[block.start * wm..block.end * wm],
                }
            } else {
                let nodes = sized(&mut out.nodes, b * wn);
                nodes.fill(0.0);
                nodes[..len * wn].copy_from_slice(&x.nodes[block.start * wn..block.end * wn]);
                let edges = sized(&mut out.edges, b * we);
                edges.fill(0.0);
                edges[..len * we].copy_from_slice(&x.edges[block.start * we..block.end * we]);
                out.mask.clear();
                out.mask.resize(b * wm, 0);
                out.mask[..len * wm].copy_from_slice(&x.mask[block.start * wm..block.end * wm]);
                PolicyInput { frames: b, nodes: &out.nodes, edges: &out.edges, mask: &out.mask }
            };
            self.forward(params, &input, &mut out.work);
            let r = block.start * n * a..block.end * n * a;
            out.loc[r.clone()].copy_from_slice(&out.work.loc[..len * n * a]);
            out.scale[r].copy_from_slice(&out.work.scale[..len * n * a]);
        }
    }
}
