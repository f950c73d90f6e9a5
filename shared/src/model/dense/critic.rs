//! The DeepSets critic of `model::critic` as dense code with a hand-written backward:
//! φ on every agent's critic input, the mean over the env's N agents, ρ once per frame,
//! then V_i = w_ρ · ρ + w_φ · φ_i + b (`per_agent`) or V = w_ρ · ρ + b (`shared`).

use super::kernels::{Grads, simd, sized};
use super::mlp::{DenseMlp, MlpWork};
use super::params::FlatParams;
use crate::config::Precision;
use crate::config::{CriticOutput, ModelConfig};
use crate::model::critic::CriticDims;
use crate::model::features::Features;
use candle_core::Result;
use std::ops::Range;

/// The critic's layout inside its flat parameters.
#[derive(Debug, Clone)]
pub struct DenseCritic {
    n: usize,
    in_dim: usize,
    phi: DenseMlp,
    rho: DenseMlp,
    out_w: Range<usize>,
    out_b: Range<usize>,
    output: CriticOutput,
}

/// Activations of one forward, the values, and the backward's scratch.
#[derive(Debug, Default, Clone)]
pub struct CriticWork {
    phi: MlpWork,
    rho: MlpWork,
    pool: Vec<f32>,
    /// V of every agent [F, N] of the last forward.
    pub values: Vec<f32>,
    d_phi: Vec<f32>,
    d_rho: Vec<f32>,
    d_pool: Vec<f32>,
}

impl DenseCritic {
    /// The layout of the critic that `model::Critic::new` builds, found by name in `p`.
    pub fn new(m: &ModelConfig, f: &Features, p: &FlatParams) -> Result<Self> {
        let CriticDims { phi: phi_dims, rho: rho_dims, out_in } = CriticDims::new(m, f);
        Ok(DenseCritic {
            n: f.n_agents,
            in_dim: f.critic_dim(),
            phi: DenseMlp::new(p, "phi", &phi_dims, true)?,
            rho: DenseMlp::new(p, "rho", &rho_dims, true)?,
            out_w: p.range("out.weight", &[1, out_in])?,
            out_b: p.range("out.bias", &[1])?,
            output: m.critic_output,
        })
    }

    /// The same network with its products in `precision`.
    pub fn with_precision(mut self, precision: Precision) -> Self {
        self.phi.set_precision(precision);
        self.rho.set_precision(precision);
        self
    }

    /// V [F, N] of `critic_in` [F, N, C] into `work.values`.
    pub fn forward(&self, params: &[f32], critic_in: &[f32], frames: usize, work: &mut CriticWork) {
        simd(
            #[inline(always)]
            || {
                let (n, rows) = (self.n, frames * self.n);
                assert!(critic_in.len() >= rows * self.in_dim, "critic input too short for {frames} frames");
                let (po, ro) = (self.phi.out_dim(), self.rho.out_dim());
                let phi = self.phi.forward(params, critic_in, rows, &mut work.phi);
                let pool = sized(&mut work.pool, frames * po);
                pool.fill(0.0);
                let inv_n = 1.0 / n as f32;
                for (r, row) in phi.chunks_exact(po).enumerate() {
                    let dst = &mut pool[(r / n) * po..(r / n + 1) * po];
                    for (d, v) in dst.iter_mut().zip(row) {
                        *d += v * inv_n;
                    }
                }
                let rho = self.rho.forward(params, pool, frames, &mut work.rho);
                let w = &params[self.out_w.clone()];
                let b = params[self.out_b.start];
                let (w_rho, w_phi) = w.split_at(ro);
                let values = sized(&mut work.values, rows);
                for fr in 0..frames {
                    let shared: f32 = b + dot(w_rho, &rho[fr * ro..(fr + 1) * ro]);
                    for i in 0..n {
                        let r = fr * n + i;
                        values[r] = match self.output {
                            CriticOutput::PerAgent => shared + dot(w_phi, &phi[r * po..(r + 1) * po]),
                            CriticOutput::Shared => shared,
                        };
                    }
                }
            },
        )
    }

    /// Accumulates into `grads` the gradient of a loss whose gradient with respect to the
    /// last forward's values is `d_values` [F, N].
    pub fn backward(
        &self,
        params: &[f32],
        critic_in: &[f32],
        frames: usize,
        work: &mut CriticWork,
        d_values: &[f32],
        grads: &mut [f32],
    ) {
        simd(
            #[inline(always)]
            || {
                let mut grads = Grads::all(grads);
                let (n, rows) = (self.n, frames * self.n);
                let (po, ro) = (self.phi.out_dim(), self.rho.out_dim());
                let phi = work.phi.output(rows * po);
                let rho = work.rho.output(frames * ro);
                let w = &params[self.out_w.clone()];
                let (w_rho, w_phi) = w.split_at(ro);
                let d_rho = sized(&mut work.d_rho, frames * ro);
                let d_phi = sized(&mut work.d_phi, rows * po);
                {
                    let (gw, gb) = (self.out_w.clone(), self.out_b.clone());
                    for fr in 0..frames {
                        let dv = &d_values[fr * n..(fr + 1) * n];
                        let sum: f32 = dv.iter().sum();
                        grads.at(gb.clone())[0] += sum;
                        let rr = &rho[fr * ro..(fr + 1) * ro];
                        for (c, g) in grads.at(gw.start..gw.start + ro).iter_mut().enumerate() {
                            *g += sum * rr[c];
                        }
                        for (d, wv) in d_rho[fr * ro..(fr + 1) * ro].iter_mut().zip(w_rho) {
                            *d = sum * wv;
                        }
                        for i in 0..n {
                            let r = fr * n + i;
                            let dp = &mut d_phi[r * po..(r + 1) * po];
                            match self.output {
                                CriticOutput::PerAgent => {
                                    let pr = &phi[r * po..(r + 1) * po];
                                    for (c, g) in grads.at(gw.start + ro..gw.end).iter_mut().enumerate() {
                                        *g += dv[i] * pr[c];
                                    }
                                    for (d, wv) in dp.iter_mut().zip(w_phi) {
                                        *d = dv[i] * wv;
                                    }
                                }
                                CriticOutput::Shared => dp.fill(0.0),
                            }
                        }
                    }
                }
                let d_pool = sized(&mut work.d_pool, frames * po);
                self.rho.backward(params, &work.pool, frames, &mut work.rho, d_rho, &mut grads, Some(d_pool));
                let inv_n = 1.0 / n as f32;
                for (r, dp) in d_phi.chunks_exact_mut(po).enumerate() {
                    let src = &d_pool[(r / n) * po..(r / n + 1) * po];
                    for (d, s) in dp.iter_mut().zip(src) {
                        *d += s * inv_n;
                    }
                }
                self.phi.backward(params, critic_in, rows, &mut work.phi, d_phi, &mut grads, None);
            },
        )
    }
}

#[inline(always)]
fn dot(a: &[f32], b: &[f32]) -> f32 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

/// Frames per call of [`DenseCritic::values_blocked`].
pub const VALUE_BLOCK: usize = 256;

impl DenseCritic {
    /// V [F, N] of `critic_in`, `forward` in zero-padded blocks of [`VALUE_BLOCK`] frames
    /// (as `DensePolicy::forward_blocked`, so that a value does not depend on the
    /// number of frames evaluated with it).
    pub fn values_blocked(&self, params: &[f32], critic_in: &[f32], frames: usize, work: &mut CriticWork) -> Vec<f32> {
        let (n, w, b) = (self.n, self.n * self.in_dim, VALUE_BLOCK);
        let mut out = Vec::with_capacity(frames * n);
        let mut pad = Vec::new();
        for start in (0..frames).step_by(b) {
            let len = b.min(frames - start);
            let x = &critic_in[start * w..(start + len) * w];
            let x = if len == b {
                x
            } else {
                pad.clear();
                pad.extend_from_slice(x);
                pad.resize(b * w, 0.0);
                &pad
            };
            self.forward(params, x, b, work);
            out.extend_from_slice(&work.values[..len * n]);
        }
        out
    }
}
