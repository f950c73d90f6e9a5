//! Placement of agents and targets at every reset: uniform in the arena (inset by the
//! body's radius), rejection-sampled against the minimum gaps of `[env.spawn]`, with a
//! bounded number of draws so that an impossible layout fails instead of looping.

use crate::agent::{AgentKind, AgentState, Vec2};
use crate::config::EnvConfig;
use crate::seeding::{Stream, env_rng, uniform};
use rand_pcg::Pcg64;

/// A target disc.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Target {
    /// Centre, m.
    pub pos: Vec2,
    /// Whether it has been covered (it then leaves the episode).
    pub acquired: bool,
}

/// Spawning gave up.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error(
    "could not place {n_agents} agents and {n_targets} targets in a {arena} m arena with gaps \
     agent-agent {agent_gap} m, agent-target {agent_target_gap} m, target-target {target_gap} m \
     within {attempts} draws: enlarge env.arena_size or reduce env.spawn's gaps or counts"
)]
pub struct SpawnError {
    pub n_agents: usize,
    pub n_targets: usize,
    pub arena: f64,
    pub agent_gap: f64,
    pub agent_target_gap: f64,
    pub target_gap: f64,
    pub attempts: u32,
}

/// Draws before a partial layout is abandoned and started again.
const TRIES_PER_BODY: u32 = 200;

/// Places every agent (at rest; diff-drive heading uniform in (-π, π]) and every target
/// (unacquired) from `rng`.
pub fn spawn(
    cfg: &EnvConfig,
    rng: &mut Pcg64,
    agents: &mut [AgentState],
    targets: &mut [Target],
) -> Result<(), SpawnError> {
    let half = cfg.arena_size / 2.0;
    let s = &cfg.spawn;
    let mut budget = s.max_attempts;
    let (n_agents, n_targets) = (agents.len(), targets.len());
    let exhausted = || spawn_error(cfg, n_agents, n_targets);
    'layout: loop {
        for i in 0..agents.len() {
            let (done, rest) = agents.split_at_mut(i);
            let accept = |p: Vec2| done.iter().all(|a| (a.pos - p).norm() >= s.min_agent_gap);
            match place(rng, &mut budget, half - rest[0].radius, accept).ok_or_else(exhausted)? {
                Some(p) => rest[0].pos = p,
                None => continue 'layout,
            }
        }
        for g in 0..targets.len() {
            let accept = |p: Vec2| {
                agents.iter().all(|a| (a.pos - p).norm() >= s.min_agent_target_gap)
                    && targets[..g].iter().all(|t| (t.pos - p).norm() >= s.min_target_gap)
            };
            match place(rng, &mut budget, half - cfg.targets.radius, accept).ok_or_else(exhausted)? {
                Some(p) => targets[g] = Target { pos: p, acquired: false },
                None => continue 'layout,
            }
        }
        break;
    }
    for a in agents.iter_mut() {
        let heading = match a.kind {
            AgentKind::Holonomic => 0.0,
            // (-π, π]: flip the closed lower end of [-π, π).
            AgentKind::DiffDrive => {
                let h = uniform(rng, -std::f64::consts::PI, std::f64::consts::PI);
                if h == -std::f64::consts::PI { std::f64::consts::PI } else { h }
            }
        };
        *a = AgentState::at_rest(a.kind, a.radius, a.pos, heading);
    }
    Ok(())
}

/// Draws up to [`TRIES_PER_BODY`] uniform points in [-lim, lim]^2 until `accept` takes
/// one: `Some(Some(p))`; `Some(None)` when every try was refused (start the layout
/// again); `None` when the draw budget ran out.
fn place(rng: &mut Pcg64, budget: &mut u32, lim: f64, accept: impl Fn(Vec2) -> bool) -> Option<Option<Vec2>> {
    for _ in 0..TRIES_PER_BODY {
        *budget = budget.checked_sub(1)?;
        let p = Vec2::new(uniform(rng, -lim, lim), uniform(rng, -lim, lim));
        if accept(p) {
            return Some(Some(p));
        }
    }
    Some(None)
}

fn spawn_error(cfg: &EnvConfig, n_agents: usize, n_targets: usize) -> SpawnError {
    SpawnError {
        n_agents,
        n_targets,
        arena: cfg.arena_size,
        agent_gap: cfg.spawn.min_agent_gap,
        agent_target_gap: cfg.spawn.min_agent_target_gap,
        target_gap: cfg.spawn.min_target_gap,
        attempts: cfg.spawn.max_attempts,
    }
}

/// The agents of a config in id order (holonomic first), at the origin.
pub fn agent_roster(cfg: &EnvConfig) -> Vec<AgentState> {
    let a = &cfg.agents;
    (0..a.n_holonomic)
        .map(|_| AgentState::at_rest(AgentKind::Holonomic, a.radius_holonomic, Vec2::zeros(), 0.0))
        .chain(
            (0..a.n_diff_drive)
                .map(|_| AgentState::at_rest(AgentKind::DiffDrive, a.radius_diff_drive, Vec2::zeros(), 0.0)),
        )
        .collect()
}

/// Layouts tried by [`probe`].
const PROBE_LAYOUTS: u64 = 32;

/// Tries a few resets with fixed seeds, so that config validation refuses gaps that
/// cannot (or can only rarely) be met, rather than a run failing at some later reset.
pub fn probe(cfg: &EnvConfig) -> Result<(), SpawnError> {
    let mut agents = agent_roster(cfg);
    let mut targets = vec![Target { pos: Vec2::zeros(), acquired: false }; cfg.targets.n_targets as usize];
    for k in 0..PROBE_LAYOUTS {
        let mut rng = env_rng(0x5EED_u64, k, Stream::Spawn);
        spawn(cfg, &mut rng, &mut agents, &mut targets)?;
    }
    Ok(())
}
