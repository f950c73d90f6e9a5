//! A run is identical whatever the thread count and however envs are split into batches.

use sim::scripted::RandomPolicy;
use sim::{EnvConfig, FilterKind, StepOutput, VecEnv};

const STEPS: usize = 250; // crosses at least two resets of every env

/// Every buffer of every step, per env, for the envs `range` of a run seeded `seed`.
fn trace(cfg: &EnvConfig, seed: u64, range: std::ops::Range<u64>, threads: usize) -> Vec<Vec<u8>> {
    let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
    pool.install(|| {
        let mut envs = VecEnv::with_env_range(cfg, seed, range.clone()).unwrap();
        let lay = envs.layout();
        let mut out = StepOutput::new(lay);
        let mut policy = RandomPolicy::new(seed + 1, range.clone(), &lay);
        let mut actions = vec![0.0; lay.actions_len()];
        let mut per_env = vec![Vec::new(); lay.n_envs];
        envs.observe(out.buffers()).unwrap();
        for _ in 0..STEPS {
            policy.act(&mut actions);
            envs.step(&actions, out.buffers()).unwrap();
            let (n, d) = (lay.n_agents, lay.obs_dim * lay.n_agents);
            for (e, bytes) in per_env.iter_mut().enumerate() {
                bytes.extend(out.obs[e * d..(e + 1) * d].iter().flat_map(|x| x.to_le_bytes()));
                bytes.extend(out.pos[e * n * 2..(e + 1) * n * 2].iter().flat_map(|x| x.to_le_bytes()));
                bytes.extend(out.reward_terms[e * n * 4..(e + 1) * n * 4].iter().flat_map(|x| x.to_le_bytes()));
                bytes.extend(out.alpha[e * n..(e + 1) * n].iter().flat_map(|x| x.to_le_bytes()));
                bytes.extend([out.done[e], out.terminated[e], out.truncated[e]]);
                if out.done[e] == 1 {
                    bytes.extend(out.final_obs[e * d..(e + 1) * d].iter().flat_map(|x| x.to_le_bytes()));
                }
            }
        }
        per_env
    })
}

fn cfg(filter: FilterKind) -> EnvConfig {
    let mut c = EnvConfig::default();
    c.safety.filter = filter;
    c.max_steps = 60;
    c
}

#[test]
fn same_run_on_one_two_and_three_threads() {
    for filter in [FilterKind::Paper, FilterKind::Braking] {
        let c = cfg(filter);
        let one = trace(&c, 5, 0..200, 1);
        assert_eq!(one, trace(&c, 5, 0..200, 2), "{filter:?}: 2 threads differ from 1");
        assert_eq!(one, trace(&c, 5, 0..200, 3), "{filter:?}: 3 threads differ from 1");
    }
}

#[test]
fn two_batches_of_300_equal_one_of_600_env_for_env() {
    let c = cfg(FilterKind::Paper);
    let whole = trace(&c, 11, 0..600, 2);
    let mut halves = trace(&c, 11, 0..300, 2);
    halves.extend(trace(&c, 11, 300..600, 1));
    assert_eq!(whole.len(), halves.len());
    for (e, (a, b)) in whole.iter().zip(&halves).enumerate() {
        assert!(a == b, "env {e} differs between one batch and two");
    }
    // And the seed matters: another seed gives another run.
    assert_ne!(whole[0], trace(&c, 12, 0..1, 1)[0]);
}
