//! The rollout chunk: one worker's envs x T steps in a fixed struct-of-arrays layout of
//! f32, the payload the `rollouts` service will carry. Both sides index it through
//! [`ChunkLayout`] only.
//!
//! State sections (`obs`, `pos`, `vel`, `adjacency`) hold T + 1 states: state t is the
//! one action t was chosen in, state T the one after the chunk (the bootstrap). Where an
//! episode ended at step t, `final_*[t]` hold its last state (before the reset) and
//! state t + 1 is the new episode's first.

use std::ops::Range;

/// The sections of a chunk, in payload order.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Section {
    /// Observations, `[T + 1][env][agent][obs_dim]`.
    Obs,
    /// World positions, m, `[T + 1][env][agent][2]`.
    Pos,
    /// World velocities, m/s, `[T + 1][env][agent][2]`.
    Vel,
    /// 1.0 where |p_i - p_j| <= r_c, i != j, `[T + 1][env][agent][agent]`.
    Adjacency,
    /// Pre-tanh action samples z, `[T][env][agent][act_dim]`.
    Z,
    /// Behaviour log π(a) of each agent's action, `[T][env][agent]`.
    LogProb,
    /// Rewards r_i, `[T][env][agent]`.
    Reward,
    /// 1.0 where the episode terminated at step t, `[T][env]`.
    Terminated,
    /// 1.0 where the episode was truncated at step t, `[T][env]`.
    Truncated,
    /// Last observation of an episode that ended at step t, `[T][env][agent][obs_dim]`.
    FinalObs,
    /// Its positions, `[T][env][agent][2]`.
    FinalPos,
    /// Its velocities, `[T][env][agent][2]`. (No final adjacency: only the critic,
    /// which sees no graph, evaluates final states.)
    FinalVel,
}

const SECTIONS: [Section; 12] = [
    Section::Obs,
    Section::Pos,
    Section::Vel,
    Section::Adjacency,
    Section::Z,
    Section::LogProb,
    Section::Reward,
    Section::Terminated,
    Section::Truncated,
    Section::FinalObs,
    Section::FinalPos,
    Section::FinalVel,
];

/// Shapes of a chunk.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ChunkLayout {
    /// Steps T.
    pub n_steps: usize,
    /// Envs.
    pub n_envs: usize,
    /// Agents per env.
    pub n_agents: usize,
    /// Observation stride.
    pub obs_dim: usize,
    /// Action entries per agent.
    pub act_dim: usize,
}

impl ChunkLayout {
    /// The layout of chunks of `n_envs` envs x `n_steps` steps of the team of `cfg`.
    pub fn for_config(cfg: &crate::config::Config, n_envs: usize, n_steps: usize) -> Self {
        let l = sim::Layout::new(&cfg.env, 1);
        ChunkLayout { n_steps, n_envs, n_agents: l.n_agents, obs_dim: l.obs_dim, act_dim: l.act_dim }
    }

    /// Values per step of a section (per state for the state sections).
    pub fn per_step(&self, s: Section) -> usize {
        let (e, n) = (self.n_envs, self.n_agents);
        match s {
            Section::Obs | Section::FinalObs => e * n * self.obs_dim,
            Section::Pos | Section::Vel | Section::FinalPos | Section::FinalVel => e * n * 2,
            Section::Adjacency => e * n * n,
            Section::Z => e * n * self.act_dim,
            Section::LogProb | Section::Reward => e * n,
            Section::Terminated | Section::Truncated => e,
        }
    }

    /// Steps a section holds: T + 1 for states, T otherwise.
    pub fn steps(&self, s: Section) -> usize {
        match s {
            Section::Obs | Section::Pos | Section::Vel | Section::Adjacency => self.n_steps + 1,
            _ => self.n_steps,
        }
    }

    /// Where a section lies in the payload.
    pub fn range(&self, s: Section) -> Range<usize> {
        let mut start = 0;
        for x in SECTIONS {
            let len = self.per_step(x) * self.steps(x);
            if x == s {
                return start..start + len;
            }
            start += len;
        }
        unreachable!("every section is listed")
    }

    /// Where step `t` of a section lies in the payload.
    pub fn step_range(&self, s: Section, t: usize) -> Range<usize> {
        assert!(t < self.steps(s), "step {t} of {s:?} beyond {} steps", self.steps(s));
        let r = self.range(s);
        let k = self.per_step(s);
        r.start + t * k..r.start + (t + 1) * k
    }

    /// Every section of `chunk` at once, mutably, in payload order (so that the sim and
    /// the policy can each write their part of a step in place).
    pub fn sections_mut<'a>(&self, chunk: &'a mut [f32]) -> [&'a mut [f32]; 12] {
        assert_eq!(chunk.len(), self.len(), "chunk of another layout");
        let mut rest = chunk;
        SECTIONS.map(|s| {
            let (head, tail) = std::mem::take(&mut rest).split_at_mut(self.range(s).len());
            rest = tail;
            head
        })
    }

    /// Values in a whole chunk.
    pub fn len(&self) -> usize {
        self.range(Section::FinalVel).end
    }

    /// [`len`](Self::len), or `None` where it overflows `usize` (a config of absurd
    /// sizes, refused rather than wrapped).
    pub fn checked_len(&self) -> Option<usize> {
        let one = ChunkLayout { n_envs: 1, n_steps: 0, ..*self };
        SECTIONS.iter().try_fold(0usize, |acc, &s| {
            // steps(s) of a 0-step layout: 1 for states (T + 1), 0 otherwise (T).
            let steps = self.n_steps.checked_add(one.steps(s))?;
            acc.checked_add(one.per_step(s).checked_mul(steps)?.checked_mul(self.n_envs)?)
        })
    }

    /// Whether a chunk holds nothing.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// A chunk's payload read through its layout, and how its log-probabilities were made.
#[derive(Debug, Clone, Copy)]
pub struct Chunk<'a> {
    pub layout: ChunkLayout,
    pub data: &'a [f32],
    /// The arithmetic of the products behind the chunk's log π (the sampling process's
    /// effective `train.precision`).
    pub sampled_in: crate::config::Precision,
    /// Weights versions between the ones the chunk was sampled with and the learner's
    /// current ones (0 in sync training).
    pub lag: u64,
}

impl<'a> Chunk<'a> {
    /// Step `t` of section `s`.
    pub fn step(&self, s: Section, t: usize) -> &'a [f32] {
        &self.data[self.layout.step_range(s, t)]
    }

    /// All of section `s`.
    pub fn section(&self, s: Section) -> &'a [f32] {
        &self.data[self.layout.range(s)]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn checked_len_is_len_and_refuses_overflow() {
        let cfg = crate::config::Config::paper();
        for (envs, steps) in [(1, 1), (600, 20), (7, 3)] {
            let l = ChunkLayout::for_config(&cfg, envs, steps);
            assert_eq!(l.checked_len(), Some(l.len()), "{envs} envs x {steps} steps");
        }
        assert_eq!(ChunkLayout::for_config(&cfg, 1_000_000, usize::MAX / 1000).checked_len(), None);
    }
}
