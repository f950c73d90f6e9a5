//! Standard normal draws for the TanhNormal, from one stream per env so that sampling
//! is the same whatever the thread count or the split of envs between workers.

use rand::Rng;
use rand_pcg::Pcg64;
use sim::seeding::{Stream, env_rng};
use std::ops::Range;

/// Per-env normal samplers.
#[derive(Debug, Clone)]
pub struct Sampler {
    rngs: Vec<Pcg64>,
}

impl Sampler {
    /// For the envs `envs` of a run seeded `seed`.
    pub fn new(seed: u64, envs: Range<u64>) -> Self {
        Sampler { rngs: envs.map(|k| env_rng(seed, k, Stream::Policy)).collect() }
    }

    /// The generator states, for checkpoints.
    pub fn states(&self) -> &[Pcg64] {
        &self.rngs
    }

    /// Puts generator states back (one per env).
    pub fn restore(&mut self, rngs: Vec<Pcg64>) -> Result<(), String> {
        if rngs.len() != self.rngs.len() {
            return Err(format!("{} sampler states for {} envs", rngs.len(), self.rngs.len()));
        }
        self.rngs = rngs;
        Ok(())
    }

    /// Fills `out` ([env][per_env]) with N(0, 1) draws (Box-Muller).
    pub fn fill_normal(&mut self, out: &mut [f32], per_env: usize) {
        assert_eq!(out.len(), per_env * self.rngs.len(), "normal draws do not match the sampler's envs");
        for (rng, o) in self.rngs.iter_mut().zip(out.chunks_mut(per_env)) {
            for pair in o.chunks_mut(2) {
                let u1 = ((rng.next_u64() >> 11) as f64 + 1.0) * (1.0 / (1u64 << 53) as f64); // (0, 1]
                let u2 = (rng.next_u64() >> 11) as f64 * (1.0 / (1u64 << 53) as f64);
                let r = (-2.0 * u1.ln()).sqrt();
                let (s, c) = (std::f64::consts::TAU * u2).sin_cos();
                pair[0] = (r * c) as f32;
                if pair.len() > 1 {
                    pair[1] = (r * s) as f32;
                }
            }
        }
    }
}
