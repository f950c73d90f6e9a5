//! Adam (Kingma & Ba 2015) over a set of candle variables, with its moments exposed so
//! that checkpoints can hold them, and global gradient-norm clipping.

use candle_core::backprop::GradStore;
use candle_core::{Result, Tensor, Var};

/// One Adam optimiser.
pub struct Adam {
    vars: Vec<Var>,
    /// First moments m, one per var.
    pub m: Vec<Tensor>,
    /// Second moments v, one per var.
    pub v: Vec<Tensor>,
    /// Steps taken.
    pub t: u64,
    lr: f64,
    eps: f64,
    beta1: f64,
    beta2: f64,
}

impl Adam {
    /// β1 = 0.9, β2 = 0.999 (torch's defaults, as BenchMARL uses them).
    pub fn new(vars: Vec<Var>, lr: f64, eps: f64) -> Result<Self> {
        let m = vars.iter().map(|v| v.as_tensor().zeros_like()).collect::<Result<Vec<_>>>()?;
        let v2 = vars.iter().map(|v| v.as_tensor().zeros_like()).collect::<Result<Vec<_>>>()?;
        Ok(Adam { vars, m, v: v2, t: 0, lr, eps, beta1: 0.9, beta2: 0.999 })
    }

    /// The optimised variables.
    pub fn vars(&self) -> &[Var] {
        &self.vars
    }

    /// sqrt(Σ |g|²) over this optimiser's variables (missing gradients count as 0).
    pub fn grad_norm(&self, grads: &GradStore) -> Result<f64> {
        let mut sq = 0.0f64;
        for v in &self.vars {
            if let Some(g) = grads.get(v) {
                sq += g.sqr()?.sum_all()?.to_dtype(candle_core::DType::F64)?.to_scalar::<f64>()?;
            }
        }
        Ok(sq.sqrt())
    }

    /// One step with the gradients scaled by `scale` (the clip factor).
    pub fn step(&mut self, grads: &GradStore, scale: f64) -> Result<()> {
        self.t += 1;
        let bc1 = 1.0 - self.beta1.powi(self.t as i32);
        let bc2 = 1.0 - self.beta2.powi(self.t as i32);
        for (k, var) in self.vars.iter().enumerate() {
            let Some(g) = grads.get(var) else { continue };
            let g = (g * scale)?;
            self.m[k] = ((&self.m[k] * self.beta1)? + (&g * (1.0 - self.beta1))?)?;
            self.v[k] = ((&self.v[k] * self.beta2)? + (g.sqr()? * (1.0 - self.beta2))?)?;
            let m_hat = (&self.m[k] / bc1)?;
            let v_hat = (&self.v[k] / bc2)?;
            let update = (m_hat / (v_hat.sqrt()? + self.eps)?)?;
            var.set(&(var.as_tensor() - (update * self.lr)?)?)?;
        }
        Ok(())
    }
}

/// The factor that brings a gradient of norm `norm` down to `max_norm` (1 when below).
pub fn clip_factor(norm: f64, max_norm: f64) -> f64 {
    if norm > max_norm { max_norm / (norm + 1e-6) } else { 1.0 }
}
