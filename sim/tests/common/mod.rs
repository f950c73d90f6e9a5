//! Helpers shared by the sim integration tests: one env with hand-built scenes.
#![allow(dead_code)]

use sim::env::{Env, Params};
use sim::seeding::{Stream, env_rng};
use sim::{AgentKind, AgentState, EnvConfig, Layout, StepOutput, Target, Vec2};

/// A single env of `cfg` with its params and owned buffers.
pub struct One {
    pub params: Params,
    pub env: Env,
    pub out: StepOutput,
}

impl One {
    pub fn new(cfg: &EnvConfig) -> Self {
        cfg.validate("env.").expect("test config is valid");
        let params = Params::new(cfg);
        let env = Env::new(&params, env_rng(1, 0, Stream::Spawn)).expect("spawn");
        let out = StepOutput::new(Layout::new(cfg, 1));
        One { params, env, out }
    }

    pub fn scene(&mut self, agents: &[AgentState], targets: &[Target]) {
        self.env.set_scene(agents, targets).expect("scene fits");
        self.env.observe(&self.params, &mut self.out.buffers());
    }

    /// Steps with per-agent movement `u` (in [-1, 1]) and zero messages.
    pub fn step_moves(&mut self, u: &[[f32; 2]]) {
        let lay = self.params.layout;
        let mut a = vec![0.0; lay.actions_len()];
        for (i, m) in u.iter().enumerate() {
            a[i * lay.act_dim] = m[0];
            a[i * lay.act_dim + 1] = m[1];
        }
        self.step(&a);
    }

    pub fn step(&mut self, actions: &[f32]) {
        self.env.step(&self.params, actions, &mut self.out.buffers()).expect("step");
    }

    pub fn obs(&self, agent: usize) -> &[f32] {
        let d = self.params.layout.obs_dim;
        &self.out.obs[agent * d..(agent + 1) * d]
    }

    pub fn terms(&self, agent: usize) -> [f32; 4] {
        self.out.reward_terms[agent * 4..agent * 4 + 4].try_into().unwrap()
    }
}

pub fn holo(x: f64, y: f64) -> AgentState {
    AgentState::at_rest(AgentKind::Holonomic, 0.5, Vec2::new(x, y), 0.0)
}

pub fn diff(x: f64, y: f64, heading: f64) -> AgentState {
    AgentState::at_rest(AgentKind::DiffDrive, 0.5, Vec2::new(x, y), heading)
}

pub fn target(x: f64, y: f64) -> Target {
    Target { pos: Vec2::new(x, y), acquired: false }
}

/// The paper config on the printed equations (`configs/paper-printed.toml`'s env):
/// eq:holo_dynamics, the kinematic unicycle and walls at the disc's edge, the rules these
/// tests compute by hand. (The default runs VMAS's; tests of those set
/// `dynamics = Dynamics::Vmas` themselves.)
pub fn printed() -> EnvConfig {
    let mut c = EnvConfig::default();
    c.dynamics = sim::config::Dynamics::Paper;
    c.agents.v_scale_holonomic = 4.0;
    c.agents.v_scale_diff_drive = 1.0;
    c
}

/// The printed-equations paper config with `n_h` holonomic and `n_d` diff-drive agents,
/// `n_t` targets, a large arena (walls far away), filter off, and small spawn gaps.
pub fn open_cfg(n_h: u32, n_d: u32, n_t: u32) -> EnvConfig {
    let mut c = printed();
    c.arena_size = 100.0;
    c.agents.n_holonomic = n_h;
    c.agents.n_diff_drive = n_d;
    c.targets.n_targets = n_t;
    c.safety.filter = sim::FilterKind::Off;
    c
}
