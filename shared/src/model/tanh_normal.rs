//! The TanhNormal action distribution as BenchMARL uses it: z ~ N(loc, scale) with
//! scale = max(softplus(x + b), scale_min), b chosen so that softplus(b) = 1
//! ("biased_softplus_1.0"), action = tanh(z).

use candle_core::{D, Result, Tensor};

/// ln(2π) / 2.
const HALF_LN_2PI: f64 = 0.918_938_533_204_672_8;

/// b with softplus(b) = `target`: b = ln(e^target - 1).
pub fn softplus_bias(target: f64) -> f64 {
    target.exp_m1().ln()
}

/// softplus(x) = ln(1 + e^x), computed as relu(x) + ln(1 + e^{-|x|}).
pub fn softplus(x: &Tensor) -> Result<Tensor> {
    x.relu()? + (x.abs()?.neg()?.exp()? + 1.0)?.log()?
}

/// scale = max(softplus(x + bias), min).
pub fn scale_from(x: &Tensor, bias: f64, min: f64) -> Result<Tensor> {
    softplus(&(x + bias)?)?.maximum(min)
}

/// log π(a) with a = tanh(z), summed over the last dimension:
/// Σ [-(z - loc)² / (2 scale²) - ln scale - ln(2π)/2 - ln(1 - tanh(z)²)],
/// ln(1 - tanh(z)²) = 2 (ln 2 - z - softplus(-2z)).
pub fn log_prob(loc: &Tensor, scale: &Tensor, z: &Tensor) -> Result<Tensor> {
    let standard = ((z - loc)? / scale)?;
    let normal = ((standard.sqr()? * -0.5)? - scale.log()?)?;
    let normal = (normal - HALF_LN_2PI)?;
    // ln(1 - tanh(z)^2) = 2 (ln 2 - z - softplus(-2 z)), stable for large |z|.
    let sp = softplus(&(z * -2.0)?)?;
    let jac = (((sp + z)?.neg()? + std::f64::consts::LN_2)? * 2.0)?;
    (normal - jac)?.sum(D::Minus1)
}
