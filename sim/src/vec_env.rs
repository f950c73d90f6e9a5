//! A batch of envs stepped with one call, in parallel over chunks of envs (rayon).
//!
//! Env k of a run seeded with s draws from its own stream (s, k), so a batch gives the
//! same envs whatever the thread count and however the env indices are split between
//! batches: `VecEnv::with_env_range(cfg, s, 0..300)` and `(300..600)` together step
//! exactly as `VecEnv::new(cfg, 600, s)`.

use crate::config::{ConfigErrors, EnvConfig};
use crate::env::{Env, Params};
use crate::layout::{Layout, LayoutError, StepBuffers};
use crate::metrics::EpisodeMetrics;
use crate::seeding::{Stream, env_rng};
use crate::spawn::SpawnError;
use std::ops::Range;

/// Why a batch could not be built or stepped.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum SimError {
    /// The config was refused.
    #[error("invalid env config:\n{0}")]
    Config(#[from] ConfigErrors),
    /// A caller's buffer does not fit the layout.
    #[error(transparent)]
    Layout(#[from] LayoutError),
    /// The actions slice has the wrong length.
    #[error("actions hold {got} values, the layout needs {expected} ([env][agent][2 + comm_dim])")]
    Actions { got: usize, expected: usize },
    /// The agents' filtered movements are not one per agent.
    #[error("{got} filtered movements, the envs have {expected} agents ([env][agent])")]
    Commands { got: usize, expected: usize },
    /// A reset could not place the bodies.
    #[error("env {env_index}: {source}")]
    Spawn { env_index: u64, source: SpawnError },
    /// A snapshot that does not fit this batch.
    #[error("cannot restore envs: {0}")]
    Snapshot(String),
    /// An empty batch.
    #[error("a batch needs at least one env")]
    NoEnvs,
}

/// Envs per leaf of the parallel split: large enough that a leaf's work (~30 us)
/// dwarfs rayon's cost of handing it to a thread.
const GRAIN: usize = 32;

/// A batch of envs.
#[derive(Debug, Clone)]
pub struct VecEnv {
    params: Params,
    envs: Vec<Env>,
    first_index: u64,
    layout: Layout,
}

impl VecEnv {
    /// Envs 0..n_envs of the run seeded with `seed`.
    pub fn new(cfg: &EnvConfig, n_envs: usize, seed: u64) -> Result<Self, SimError> {
        Self::with_env_range(cfg, seed, 0..n_envs as u64)
    }

    /// Envs with the given global indices of the run seeded with `seed`.
    pub fn with_env_range(cfg: &EnvConfig, seed: u64, range: Range<u64>) -> Result<Self, SimError> {
        cfg.validate("env.")?;
        if range.is_empty() {
            return Err(SimError::NoEnvs);
        }
        let params = Params::new(cfg);
        let envs = range
            .clone()
            .map(|k| {
                Env::new(&params, env_rng(seed, k, Stream::Spawn))
                    .map_err(|source| SimError::Spawn { env_index: k, source })
            })
            .collect::<Result<Vec<_>, _>>()?;
        let layout = Layout::new(cfg, envs.len());
        Ok(VecEnv { params, envs, first_index: range.start, layout })
    }

    /// The buffer shapes of this batch.
    pub fn layout(&self) -> Layout {
        self.layout
    }

    /// The config and derived constants.
    pub fn params(&self) -> &Params {
        &self.params
    }

    /// Envs in the batch.
    pub fn n_envs(&self) -> usize {
        self.envs.len()
    }

    /// Global index of the batch's first env.
    pub fn first_env_index(&self) -> u64 {
        self.first_index
    }

    /// Env `e` of the batch (0-based within it): agents, targets, for rendering.
    pub fn env(&self, e: usize) -> &Env {
        &self.envs[e]
    }

    /// Metrics of the episode running in env `e`.
    pub fn episode(&self, e: usize) -> &EpisodeMetrics {
        &self.envs[e].episode
    }

    /// Metrics of the last episode env `e` finished (valid once it has finished one:
    /// read it where `done` was set).
    pub fn last_episode(&self, e: usize) -> &EpisodeMetrics {
        &self.envs[e].last_episode
    }

    /// Episodes env `e` has finished.
    pub fn episodes_done(&self, e: usize) -> u64 {
        self.envs[e].episodes_done
    }

    /// Snapshots of every env, for checkpoints.
    pub fn snapshot(&self) -> Vec<crate::env::EnvSnapshot> {
        self.envs.iter().map(Env::snapshot).collect()
    }

    /// Restores every env from `snapshots` (one per env, from a batch of the same config
    /// and env range).
    pub fn restore(&mut self, snapshots: Vec<crate::env::EnvSnapshot>) -> Result<(), SimError> {
        if snapshots.len() != self.envs.len() {
            return Err(SimError::Snapshot(format!("{} env snapshots for {} envs", snapshots.len(), self.envs.len())));
        }
        for (k, (env, s)) in self.envs.iter_mut().zip(snapshots).enumerate() {
            env.restore(s).map_err(|e| SimError::Snapshot(format!("env {}: {e}", self.first_index + k as u64)))?;
        }
        Ok(())
    }

    /// Writes the current observations, positions, velocities, types and adjacency of
    /// every env (the state the first actions are chosen in).
    pub fn observe(&self, mut out: StepBuffers<'_>) -> Result<(), SimError> {
        out.check(&self.layout)?;
        for (e, env) in self.envs.iter().enumerate() {
            env.observe(&self.params, &mut out.env(e, &self.layout));
        }
        Ok(())
    }

    /// Steps every env once under `actions` (`[env][agent][2 + d_c]`, in [-1, 1]) and
    /// writes the results into `out`; finished envs are reset, their pre-reset state in
    /// `final_*`. Never allocates.
    pub fn step(&mut self, actions: &[f32], out: StepBuffers<'_>) -> Result<(), SimError> {
        out.check(&self.layout)?;
        if actions.len() != self.layout.actions_len() {
            return Err(SimError::Actions { got: actions.len(), expected: self.layout.actions_len() });
        }
        step_range(&self.params, &mut self.envs, self.first_index, actions, out)
    }

    /// [`Env::step_commanded`] for every env, in order: `commands` is `[env][agent]`,
    /// the movements the agents' own filters chose.
    pub fn step_commanded(
        &mut self,
        actions: &[f32],
        commands: &[crate::safety_filter::FilterOutcome],
        mut out: StepBuffers<'_>,
    ) -> Result<(), SimError> {
        out.check(&self.layout)?;
        if actions.len() != self.layout.actions_len() {
            return Err(SimError::Actions { got: actions.len(), expected: self.layout.actions_len() });
        }
        let n = self.layout.n_agents;
        if commands.len() != self.envs.len() * n {
            return Err(SimError::Commands { got: commands.len(), expected: self.envs.len() * n });
        }
        let per_env = n * self.layout.act_dim;
        for (e, env) in self.envs.iter_mut().enumerate() {
            let (a, c) = (&actions[e * per_env..(e + 1) * per_env], &commands[e * n..(e + 1) * n]);
            env.step_commanded(&self.params, a, c, &mut out.env(e, &self.layout))
                .map_err(|source| SimError::Spawn { env_index: self.first_index + e as u64, source })?;
        }
        Ok(())
    }
}

fn step_range(
    params: &Params,
    envs: &mut [Env],
    first: u64,
    actions: &[f32],
    mut out: StepBuffers<'_>,
) -> Result<(), SimError> {
    let lay = params.layout;
    let per_env = lay.n_agents * lay.act_dim;
    if envs.len() <= GRAIN {
        for (e, env) in envs.iter_mut().enumerate() {
            env.step(params, &actions[e * per_env..(e + 1) * per_env], &mut out.env(e, &lay))
                .map_err(|source| SimError::Spawn { env_index: first + e as u64, source })?;
        }
        return Ok(());
    }
    let mid = envs.len() / 2;
    let (ea, eb) = envs.split_at_mut(mid);
    let (aa, ab) = actions.split_at(mid * per_env);
    let (oa, ob) = out.split_at_env(mid, &lay);
    let (ra, rb) =
        rayon::join(|| step_range(params, ea, first, aa, oa), || step_range(params, eb, first + mid as u64, ab, ob));
    ra.and(rb)
}
