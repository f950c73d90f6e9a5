//! Per-env random streams: env k of a run with seed s always draws from the same stream,
//! whatever the thread count or the way envs are split into batches.

use rand_pcg::Pcg64;

/// What a stream is used for, so that spawning and a scripted policy never share draws.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u64)]
pub enum Stream {
    /// Resets of the environment.
    Spawn = 1,
    /// A scripted or sampling policy acting in the environment.
    Policy = 2,
}

/// SplitMix64's finaliser: decorrelates nearby seeds.
fn mix(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// The generator of env `env_index` of a run seeded with `seed`, for `stream`.
pub fn env_rng(seed: u64, env_index: u64, stream: Stream) -> Pcg64 {
    let hi = mix(seed ^ (stream as u64).rotate_left(32));
    let lo = mix(hi ^ 0xD1B5_4A32_D192_ED03);
    Pcg64::new(((hi as u128) << 64) | lo as u128, ((stream as u128) << 64) | env_index as u128)
}

/// A uniform draw in [lo, hi).
#[inline]
pub fn uniform(rng: &mut Pcg64, lo: f64, hi: f64) -> f64 {
    use rand::Rng;
    let u = (rng.next_u64() >> 11) as f64 * (1.0 / (1u64 << 53) as f64);
    lo + (hi - lo) * u
}

/// Two independent N(0, 1) draws (Box-Muller on two uniforms).
#[inline]
pub fn normal_pair(rng: &mut Pcg64) -> (f64, f64) {
    use rand::Rng;
    let u1 = ((rng.next_u64() >> 11) as f64 + 1.0) * (1.0 / (1u64 << 53) as f64); // (0, 1]
    let u2 = (rng.next_u64() >> 11) as f64 * (1.0 / (1u64 << 53) as f64);
    let r = (-2.0 * u1.ln()).sqrt();
    let (s, c) = (std::f64::consts::TAU * u2).sin_cos();
    (r * c, r * s)
}

/// Fills `out` with N(0, 1) draws from `rng`.
pub fn fill_normal(rng: &mut Pcg64, out: &mut [f32]) {
    for pair in out.chunks_mut(2) {
        let (a, b) = normal_pair(rng);
        pair[0] = a as f32;
        if pair.len() > 1 {
            pair[1] = b as f32;
        }
    }
}
