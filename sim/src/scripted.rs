//! Scripted policies for tests, benchmarks and baselines: they write actions in the
//! layout `VecEnv::step` takes (`[env][agent][2 + d_c]`, in [-1, 1]).

use crate::agent::{AgentKind, Vec2};
use crate::dynamics::wrap_angle;
use crate::layout::Layout;
use crate::seeding::{Stream, env_rng};
use crate::vec_env::VecEnv;
use rand::Rng;
use rand_pcg::Pcg64;
use rayon::prelude::*;
use std::ops::Range;

/// Every action entry uniform in [-1, 1], from a per-env stream (so it is the same
/// whatever the thread count or batch split).
#[derive(Debug, Clone)]
pub struct RandomPolicy {
    rngs: Vec<Pcg64>,
    per_env: usize,
}

impl RandomPolicy {
    /// For the envs with global indices `envs` of a run seeded with `seed`.
    pub fn new(seed: u64, envs: Range<u64>, layout: &Layout) -> Self {
        RandomPolicy {
            rngs: envs.map(|k| env_rng(seed, k, Stream::Policy)).collect(),
            per_env: layout.n_agents * layout.act_dim,
        }
    }

    /// For the envs of `vec_env`.
    pub fn for_vec_env(seed: u64, vec_env: &VecEnv) -> Self {
        let first = vec_env.first_env_index();
        Self::new(seed, first..first + vec_env.n_envs() as u64, &vec_env.layout())
    }

    /// Fills `actions` (`[env][agent][act_dim]`).
    pub fn act(&mut self, actions: &mut [f32]) {
        assert_eq!(actions.len(), self.rngs.len() * self.per_env, "actions do not match the policy's envs");
        actions.par_chunks_mut(self.per_env).zip(self.rngs.par_iter_mut()).with_min_len(32).for_each(|(a, rng)| {
            for pair in a.chunks_mut(2) {
                let x = rng.next_u64();
                // Two 24-bit uniforms from one draw, mapped to [-1, 1).
                let to_unit = |b: u64| (b & 0xFF_FFFF) as f32 * (2.0 / (1u32 << 24) as f32) - 1.0;
                pair[0] = to_unit(x);
                if pair.len() > 1 {
                    pair[1] = to_unit(x >> 32);
                }
            }
        });
    }
}

/// The adversarial script: every agent pushes at full force toward its nearest other
/// agent (holonomic: the larger axis saturated; differential drive: full speed ahead,
/// turning toward it at full rate until roughly aligned); messages zero.
pub fn adversarial_actions(vec_env: &VecEnv, actions: &mut [f32]) {
    let lay = vec_env.layout();
    let per_env = lay.n_agents * lay.act_dim;
    assert_eq!(actions.len(), lay.actions_len(), "actions do not match the batch");
    actions.par_chunks_mut(per_env).enumerate().with_min_len(32).for_each(|(e, a)| {
        let agents = vec_env.env(e).agents();
        a.fill(0.0);
        for (i, me) in agents.iter().enumerate() {
            let nearest = agents
                .iter()
                .enumerate()
                .filter(|(j, _)| *j != i)
                .map(|(_, b)| b.pos - me.pos)
                .min_by(|x, y| x.norm_squared().total_cmp(&y.norm_squared()));
            let Some(d) = nearest else { continue };
            let out = &mut a[i * lay.act_dim..i * lay.act_dim + 2];
            match me.kind {
                AgentKind::Holonomic => {
                    let m = d.abs().max();
                    if m > 0.0 {
                        let u: Vec2 = d / m;
                        out[0] = u.x as f32;
                        out[1] = u.y as f32;
                    }
                }
                AgentKind::DiffDrive => {
                    let err = wrap_angle(d.y.atan2(d.x) - me.heading);
                    out[0] = 1.0;
                    out[1] = (2.0 * err).clamp(-1.0, 1.0) as f32;
                }
            }
        }
    });
}
