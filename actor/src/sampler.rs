//! Standard normal draws for the TanhNormal, from one stream per env so that sampling
//! is the same whatever the thread count or the split of envs between workers.

use rand_pcg::Pcg64;
use sim::seeding::{Stream, env_rng, fill_normal};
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
            fill_normal(rng, o);
        }
    }
}
