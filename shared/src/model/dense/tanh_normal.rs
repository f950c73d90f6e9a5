//! The TanhNormal log-probability of `model::tanh_normal` per agent, with its gradient
//! with respect to loc μ and scale σ: z ~ N(μ, σ), a = tanh(z),
//! log π(a) = Σ_a [-((z - μ)/σ)² / 2 - ln σ - ln(2π)/2 - ln(1 - tanh(z)²)].

/// ln(2π) / 2.
const HALF_LN_2PI: f32 = 0.918_938_5;

use super::kernels::{ln_positive, softplus, tanh};

/// ln(1 - tanh(z)²) = 2 (ln 2 - z - softplus(-2z)), stable for large |z|.
#[inline(always)]
fn log_jacobian(z: f32) -> f32 {
    2.0 * (std::f32::consts::LN_2 - z - softplus(-2.0 * z))
}

/// Σ_a ln(1 - tanh(z_a)²): the part of log π that does not depend on the parameters.
#[inline(always)]
pub fn log_jacobian_sum(z: &[f32]) -> f32 {
    z.iter().map(|&v| log_jacobian(v)).sum()
}

/// Σ_a [-((z - μ)/σ)² / 2 - ln σ - ln(2π)/2]: log π without the tanh Jacobian.
#[inline(always)]
pub fn log_prob_normal(loc: &[f32], scale: &[f32], z: &[f32]) -> f32 {
    let mut s = 0.0;
    for a in 0..z.len() {
        let u = (z[a] - loc[a]) / scale[a];
        s += -0.5 * u * u - ln_positive(scale[a]) - HALF_LN_2PI;
    }
    s
}

/// log π of the pre-tanh sample `z` (one agent's A entries).
#[inline(always)]
pub fn log_prob(loc: &[f32], scale: &[f32], z: &[f32]) -> f32 {
    log_prob_normal(loc, scale, z) - log_jacobian_sum(z)
}

/// [`log_prob`] of every agent-sample: `out[q]` for rows q of loc, scale, z [Q, A].
#[inline(always)]
pub fn log_probs_into(loc: &[f32], scale: &[f32], z: &[f32], a: usize, out: &mut [f32]) {
    for (q, lq) in out.iter_mut().enumerate() {
        let r = q * a..(q + 1) * a;
        *lq = log_prob(&loc[r.clone()], &scale[r.clone()], &z[r]);
    }
}

/// d_loc += g ∂log π(z)/∂μ = g (z - μ)/σ², d_scale += g ∂log π(z)/∂σ = g ((z - μ)²/σ³ - 1/σ).
#[inline(always)]
pub fn log_prob_backward(loc: &[f32], scale: &[f32], z: &[f32], g: f32, d_loc: &mut [f32], d_scale: &mut [f32]) {
    for a in 0..z.len() {
        let (d, s) = (z[a] - loc[a], scale[a]);
        d_loc[a] += g * d / (s * s);
        d_scale[a] += g * (d * d / (s * s * s) - 1.0 / s);
    }
}

/// log π of the reparameterised sample z = μ + σ ε (one agent), which is
/// Σ [-ε²/2 - ln σ - ln(2π)/2 - ln(1 - tanh(z)²)].
#[inline(always)]
pub fn log_prob_reparam(loc: &[f32], scale: &[f32], eps: &[f32]) -> f32 {
    let mut s = 0.0;
    for a in 0..eps.len() {
        let z = loc[a] + scale[a] * eps[a];
        s += -0.5 * eps[a] * eps[a] - ln_positive(scale[a]) - HALF_LN_2PI - log_jacobian(z);
    }
    s
}

/// The gradient of `log_prob_reparam` through z = μ + σ ε (d ln(1 - tanh²z)/dz = -2 tanh z):
/// d_loc += g 2 tanh z, d_scale += g (2 ε tanh z - 1/σ).
#[inline(always)]
pub fn log_prob_reparam_backward(
    loc: &[f32],
    scale: &[f32],
    eps: &[f32],
    g: f32,
    d_loc: &mut [f32],
    d_scale: &mut [f32],
) {
    for a in 0..eps.len() {
        let t = tanh(loc[a] + scale[a] * eps[a]);
        d_loc[a] += g * 2.0 * t;
        d_scale[a] += g * (2.0 * eps[a] * t - 1.0 / scale[a]);
    }
}
