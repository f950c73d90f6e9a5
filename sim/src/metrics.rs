//! Per-episode metrics of ENVIRONMENT.md, accumulated by each env as it steps.

/// Index of each reward term in `[env][agent][term]` arrays and `returns_per_term`.
pub const TERM_NAMES: [&str; 4] = ["dist", "goal", "coll", "comm"];

/// What one finished (or running) episode did.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct EpisodeMetrics {
    /// Steps taken.
    pub length: u32,
    /// Ended because every target was acquired.
    pub terminated: bool,
    /// Ended at `max_steps` with targets left.
    pub truncated: bool,
    /// Return per agent: sum of its rewards r_i over the episode.
    pub returns: Vec<f64>,
    /// Return per agent per term [dist, goal, coll, comm], as they enter r_i (weighted,
    /// masked by the scheme), so each row sums to `returns`.
    pub returns_per_term: Vec<[f64; 4]>,
    /// Targets acquired in the episode.
    pub targets_acquired: u32,
    /// Per target: the step (1-based: the number of steps taken when it was covered)
    /// at which it was acquired, if it was.
    pub target_step: Vec<Option<u32>>,
    /// Per target: the lowest id among the agents that covered it in that step.
    pub target_agent: Vec<Option<u32>>,
    /// Targets each agent acquired (first-covering agent of each, as `target_agent`).
    pub targets_per_agent: Vec<u32>,
    /// Collisions: overlapping pairs, summed over steps.
    pub collisions: u32,
    /// Per agent: steps it ended overlapping some other agent.
    pub collisions_per_agent: Vec<u32>,
    /// Per agent: steps its filter scaled the action down (alpha < 1, fallback included).
    pub interventions: Vec<u32>,
    /// Per agent: steps no candidate alpha was feasible and the fallback was applied.
    pub infeasible: Vec<u32>,
    /// Per agent: steps its action held a non-finite entry (NaN, infinity) and was
    /// replaced by zero.
    #[serde(default)]
    pub invalid_actions: Vec<u32>,
    /// Smallest centre-to-centre distance between two agents at the end of any step, m
    /// (infinite with one agent, or before the first step; written as null).
    #[serde(with = "infinite_as_null")]
    pub min_pair_distance: f64,
}

impl EpisodeMetrics {
    /// Zeroed metrics for `n_agents` agents and `n_targets` targets.
    pub fn new(n_agents: usize, n_targets: usize) -> Self {
        EpisodeMetrics {
            length: 0,
            terminated: false,
            truncated: false,
            returns: vec![0.0; n_agents],
            returns_per_term: vec![[0.0; 4]; n_agents],
            targets_acquired: 0,
            target_step: vec![None; n_targets],
            target_agent: vec![None; n_targets],
            targets_per_agent: vec![0; n_agents],
            collisions: 0,
            collisions_per_agent: vec![0; n_agents],
            interventions: vec![0; n_agents],
            infeasible: vec![0; n_agents],
            invalid_actions: vec![0; n_agents],
            min_pair_distance: f64::INFINITY,
        }
    }

    /// Back to zero, keeping the allocations.
    pub fn clear(&mut self) {
        self.length = 0;
        self.terminated = false;
        self.truncated = false;
        self.returns.fill(0.0);
        self.returns_per_term.fill([0.0; 4]);
        self.targets_acquired = 0;
        self.target_step.fill(None);
        self.target_agent.fill(None);
        self.targets_per_agent.fill(0);
        self.collisions = 0;
        self.collisions_per_agent.fill(0);
        self.interventions.fill(0);
        self.infeasible.fill(0);
        self.invalid_actions.fill(0);
        self.min_pair_distance = f64::INFINITY;
    }

    /// Copies `src` into `self` reusing the allocations (derived `clone_from` would
    /// allocate a fresh copy of every vector).
    pub fn copy_from(&mut self, src: &EpisodeMetrics) {
        self.length = src.length;
        self.terminated = src.terminated;
        self.truncated = src.truncated;
        self.returns.clone_from(&src.returns);
        self.returns_per_term.clone_from(&src.returns_per_term);
        self.targets_acquired = src.targets_acquired;
        self.target_step.clone_from(&src.target_step);
        self.target_agent.clone_from(&src.target_agent);
        self.targets_per_agent.clone_from(&src.targets_per_agent);
        self.collisions = src.collisions;
        self.collisions_per_agent.clone_from(&src.collisions_per_agent);
        self.interventions.clone_from(&src.interventions);
        self.infeasible.clone_from(&src.infeasible);
        self.invalid_actions.clone_from(&src.invalid_actions);
        self.min_pair_distance = src.min_pair_distance;
    }

    /// Whether any two agents overlapped in the episode.
    pub fn collided(&self) -> bool {
        self.collisions > 0
    }
}

/// Serde for a distance that is +inf until measured (JSON has no infinity).
mod infinite_as_null {
    use serde::{Deserialize, Deserializer, Serializer};

    pub fn serialize<S: Serializer>(v: &f64, s: S) -> Result<S::Ok, S::Error> {
        if v.is_finite() { s.serialize_some(v) } else { s.serialize_none() }
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
        Ok(Option::<f64>::deserialize(d)?.unwrap_or(f64::INFINITY))
    }
}
