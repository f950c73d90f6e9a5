//! Adam (Kingma & Ba 2015) over one flat parameter vector, as torch computes it, with
//! its moments exposed so that checkpoints can hold them, and global gradient-norm
//! clipping.

use shared::model::dense::kernels::simd;

/// One Adam optimiser; `m` and `v` share the layout of the parameters.
#[derive(Debug, Clone, PartialEq)]
pub struct Adam {
    /// First moments m.
    pub m: Vec<f32>,
    /// Second moments v.
    pub v: Vec<f32>,
    /// Steps taken.
    pub t: u64,
    lr: f64,
    eps: f64,
    beta1: f64,
    beta2: f64,
}

impl Adam {
    /// For `len` parameters; β1 = 0.9, β2 = 0.999 (torch's defaults, as BenchMARL uses them).
    pub fn new(len: usize, lr: f64, eps: f64) -> Self {
        Adam { m: vec![0.0; len], v: vec![0.0; len], t: 0, lr, eps, beta1: 0.9, beta2: 0.999 }
    }

    /// One step with the gradients scaled by `scale` (the clip factor): m ← β1 m + (1-β1) g,
    /// v ← β2 v + (1-β2) g², θ ← θ - (lr / (1-β1^t)) m / (sqrt(v) / sqrt(1-β2^t) + ε).
    pub fn step(&mut self, params: &mut [f32], grads: &[f32], scale: f64) {
        assert_eq!(params.len(), self.m.len(), "parameters of another size than the optimiser's");
        assert_eq!(grads.len(), self.m.len(), "gradients of another size than the optimiser's");
        self.t += 1;
        let bc1 = 1.0 - self.beta1.powi(self.t as i32);
        let bc2 = 1.0 - self.beta2.powi(self.t as i32);
        let (b1, b2) = (self.beta1 as f32, self.beta2 as f32);
        let step = (self.lr / bc1) as f32;
        let inv_sqrt_bc2 = (1.0 / bc2.sqrt()) as f32;
        let (eps, scale) = (self.eps as f32, scale as f32);
        let (ms, vs) = (&mut self.m, &mut self.v);
        simd(
            #[inline(always)]
            || {
                for (((p, &g), m), v) in params.iter_mut().zip(grads).zip(ms.iter_mut()).zip(vs.iter_mut()) {
                    let g = g * scale;
                    *m = b1 * *m + (1.0 - b1) * g;
                    *v = b2 * *v + (1.0 - b2) * g * g;
                    *p -= step * *m / (v.sqrt() * inv_sqrt_bc2 + eps);
                }
            },
        )
    }
}

/// sqrt(Σ g²), accumulated in f64 (in 8 lanes, so that it vectorises).
pub fn grad_norm(grads: &[f32]) -> f64 {
    simd(
        #[inline(always)]
        || {
            let mut lanes = [0f64; 8];
            let chunks = grads.chunks_exact(8);
            let tail: f64 = chunks.remainder().iter().map(|&g| (g as f64) * (g as f64)).sum();
            for c in chunks {
                for (l, &g) in lanes.iter_mut().zip(c) {
                    *l += (g as f64) * (g as f64);
                }
            }
            (lanes.iter().sum::<f64>() + tail).sqrt()
        },
    )
}

/// The factor that brings a gradient of norm `norm` down to `max_norm` (1 when below).
pub fn clip_factor(norm: f64, max_norm: f64) -> f64 {
    if norm > max_norm { max_norm / (norm + 1e-6) } else { 1.0 }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn first_step_moves_each_parameter_by_lr_against_its_gradient_sign() {
        // With bias correction, step 1 is lr * g / (|g| + eps).
        let mut adam = Adam::new(3, 0.1, 1e-8);
        let mut p = vec![1.0, 1.0, 1.0];
        adam.step(&mut p, &[2.0, -0.5, 0.0], 1.0);
        assert!((p[0] - 0.9).abs() < 1e-6 && (p[1] - 1.1).abs() < 1e-6 && p[2] == 1.0, "{p:?}");
        assert_eq!(adam.t, 1);
    }

    #[test]
    fn clipping_scales_to_the_max_norm() {
        assert_eq!(clip_factor(1.0, 5.0), 1.0);
        assert!((clip_factor(10.0, 5.0) * 10.0 - 5.0).abs() < 1e-6);
        assert!((grad_norm(&[3.0, 4.0]) - 5.0).abs() < 1e-12);
    }
}
