//! Helpers of the dense-network tests: configs and random scenes of the paper's team.

use shared::config::{Config, PAPER_TOML};
use shared::model::Features;
use shared::model::features::GraphArrays;
use sim::seeding::{Stream, env_rng, uniform};

/// The paper config with `sets` applied.
pub fn config(sets: &[&str]) -> Config {
    let sets: Vec<String> = sets.iter().map(|s| s.to_string()).collect();
    Config::from_toml_str_with(PAPER_TOML, "paper", &sets).expect("valid test config")
}

/// `frames` random scenes of the config's team: agents anywhere in a 10 m square (so
/// that some pairs are within r_c and some are not), random observations and velocities.
pub fn scenes(cfg: &Config, f: &Features, frames: usize, seed: u64) -> GraphArrays {
    let n = f.n_agents;
    let n_h = cfg.env.agents.n_holonomic as usize;
    let mut rng = env_rng(seed, 0, Stream::Policy);
    let mut u = |lo: f64, hi: f64| uniform(&mut rng, lo, hi) as f32;
    let obs: Vec<f32> = (0..frames * n * f.obs_dim).map(|_| u(-1.0, 1.0)).collect();
    let pos: Vec<f32> = (0..frames * n * 2).map(|_| u(-5.0, 5.0)).collect();
    let vel: Vec<f32> = (0..frames * n * 2).map(|_| u(-1.0, 1.0)).collect();
    let types: Vec<u8> = (0..frames * n).map(|k| (k % n >= n_h) as u8).collect();
    let rc = cfg.env.comm.comm_radius as f32;
    let mut adj = vec![0u8; frames * n * n];
    for fr in 0..frames {
        for i in 0..n {
            for j in 0..n {
                let (a, b) = (fr * n + i, fr * n + j);
                let d = (pos[2 * a] - pos[2 * b]).hypot(pos[2 * a + 1] - pos[2 * b + 1]);
                adj[(fr * n + i) * n + j] = (i != j && d <= rc) as u8;
            }
        }
    }
    f.build_arrays(frames, &obs, &pos, &vel, &adj, &types)
}

/// `len` coefficients in [-1, 1] from stream `seed`.
pub fn coefficients(len: usize, seed: u64) -> Vec<f32> {
    let mut rng = env_rng(seed, 1, Stream::Policy);
    (0..len).map(|_| uniform(&mut rng, -1.0, 1.0) as f32).collect()
}
