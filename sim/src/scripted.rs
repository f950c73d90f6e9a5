//! Scripted policies for tests, benchmarks and baselines: they write actions in the
//! layout `VecEnv::step` takes (`[env][agent][2 + d_c]`, in [-1, 1]).

use crate::agent::{AgentKind, Vec2};
use crate::dynamics::wrap_angle;
use crate::layout::Layout;
use crate::seeding::{Stream, env_rng, uniform};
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

/// The greedy baseline of `skein eval --policy greedy`: each agent heads for the nearest
/// target its lidar sees (the shortest ray; the ray's angle is world-frame for holonomic
/// agents and relative to the heading for differential-drive ones), otherwise for an
/// exploration waypoint drawn uniformly in the arena (a new one once within 1 m of it).
/// Holonomic agents steer their velocity toward 2 m/s along the chosen direction;
/// differential-drive agents turn toward it and drive forward as they align. Messages
/// are zero. Actions go through the env's safety filter like any policy's.
#[derive(Debug, Clone)]
pub struct GreedyPolicy {
    rngs: Vec<Pcg64>,
    /// Exploration waypoint per [env][agent], m.
    waypoints: Vec<Option<Vec2>>,
    layout: Layout,
    half: f64,
    ranges: [f64; 2],
}

/// Cruise speed of a greedy holonomic agent, m/s.
const GREEDY_SPEED: f64 = 2.0;
/// Proportional gains: velocity error -> force (holonomic), heading error -> ω.
const GREEDY_GAIN: f64 = 2.0;

impl GreedyPolicy {
    /// For the envs with global indices `envs` of a run seeded with `seed`.
    pub fn new(seed: u64, envs: Range<u64>, cfg: &crate::EnvConfig) -> Self {
        let n = (envs.end - envs.start) as usize;
        let layout = Layout::new(cfg, n);
        GreedyPolicy {
            rngs: envs.map(|k| env_rng(seed, k, Stream::Policy)).collect(),
            waypoints: vec![None; n * layout.n_agents],
            layout,
            half: cfg.arena_size / 2.0,
            ranges: [cfg.sensing.range_holonomic, cfg.sensing.range_diff_drive],
        }
    }

    /// Fills `actions` (`[env][agent][act_dim]`) from the envs' state and their
    /// observations `obs` (`[env][agent][obs_dim]`, lidar first).
    pub fn act(&mut self, vec_env: &VecEnv, obs: &[f32], actions: &mut [f32]) {
        let lay = self.layout;
        assert_eq!(actions.len(), lay.actions_len(), "actions do not match the policy's envs");
        assert_eq!(vec_env.n_envs(), lay.n_envs, "the batch does not match the policy's envs");
        let (per_env, per_obs) = (lay.n_agents * lay.act_dim, lay.n_agents * lay.obs_dim);
        let (half, ranges) = (self.half, self.ranges);
        actions
            .par_chunks_mut(per_env)
            .zip(self.rngs.par_iter_mut())
            .zip(self.waypoints.par_chunks_mut(lay.n_agents))
            .enumerate()
            .with_min_len(16)
            .for_each(|(e, ((a, rng), wps))| {
                a.fill(0.0);
                let o = &obs[e * per_obs..(e + 1) * per_obs];
                for (i, me) in vec_env.env(e).agents().iter().enumerate() {
                    let lidar = &o[i * lay.obs_dim..i * lay.obs_dim + lay.n_rays];
                    let (k, reading) =
                        lidar.iter().enumerate().fold((0, 1.0f32), |b, (k, &r)| if r < b.1 { (k, r) } else { b });
                    let frame = if me.kind == AgentKind::DiffDrive { me.heading } else { 0.0 };
                    let range = ranges[usize::from(me.kind == AgentKind::DiffDrive)];
                    let (dir, dist) = if reading < 1.0 {
                        let ang = frame + 2.0 * std::f64::consts::PI * k as f64 / lay.n_rays as f64;
                        (Vec2::new(ang.cos(), ang.sin()), reading as f64 * range)
                    } else {
                        let inset = (half - 1.0).max(0.0);
                        let mut draw = || Vec2::new(uniform(rng, -inset, inset), uniform(rng, -inset, inset));
                        let wp = wps[i].filter(|w| (w - me.pos).norm() > 1.0).unwrap_or_else(&mut draw);
                        wps[i] = Some(wp);
                        let d = wp - me.pos;
                        let n = d.norm().max(1e-9);
                        (d / n, n)
                    };
                    let out = &mut a[i * lay.act_dim..i * lay.act_dim + 2];
                    match me.kind {
                        AgentKind::Holonomic => {
                            let v_des = dir * GREEDY_SPEED.min(dist.max(0.5));
                            let u = (v_des - me.vel) * GREEDY_GAIN;
                            out[0] = u.x.clamp(-1.0, 1.0) as f32;
                            out[1] = u.y.clamp(-1.0, 1.0) as f32;
                        }
                        AgentKind::DiffDrive => {
                            let err = wrap_angle(dir.y.atan2(dir.x) - me.heading);
                            out[0] = err.cos().max(0.0) as f32;
                            out[1] = (GREEDY_GAIN * err).clamp(-1.0, 1.0) as f32;
                        }
                    }
                }
            });
    }
}
