//! Running means over the episodes finished during one collection.

use sim::{AgentKind, EpisodeMetrics};

/// Sums over finished episodes; means on demand.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct EpisodeStats {
    /// Episodes finished.
    pub episodes: u64,
    /// Σ over episodes of the team's mean return per agent.
    pub return_sum: f64,
    /// Σ of the mean return of holonomic agents, and their episode count.
    pub return_holonomic: (f64, u64),
    /// Σ of the mean return of differential-drive agents, and their episode count.
    pub return_diff_drive: (f64, u64),
    /// Σ per term [dist, goal, coll, comm] of the per-agent mean.
    pub return_terms: [f64; 4],
    /// Σ targets acquired.
    pub targets: f64,
    /// Σ collisions (pair-steps).
    pub collisions: f64,
    /// Σ filter interventions (agent-steps).
    pub interventions: f64,
    /// Σ infeasible events (agent-steps).
    pub infeasible: f64,
    /// Σ episode lengths.
    pub length: f64,
    /// Σ invalid (non-finite) actions, agent-steps.
    pub invalid_actions: f64,
}

impl EpisodeStats {
    /// Adds one finished episode of a team with agents of `kinds`.
    pub fn add(&mut self, ep: &EpisodeMetrics, kinds: &[AgentKind]) {
        let n = ep.returns.len().max(1) as f64;
        self.episodes += 1;
        self.return_sum += ep.returns.iter().sum::<f64>() / n;
        for (kind, acc) in
            [(AgentKind::Holonomic, &mut self.return_holonomic), (AgentKind::DiffDrive, &mut self.return_diff_drive)]
        {
            let (s, c) = ep
                .returns
                .iter()
                .zip(kinds)
                .filter(|(_, k)| **k == kind)
                .fold((0.0, 0), |(s, c), (r, _)| (s + r, c + 1));
            if c > 0 {
                acc.0 += s / c as f64;
                acc.1 += 1;
            }
        }
        for k in 0..4 {
            self.return_terms[k] += ep.returns_per_term.iter().map(|t| t[k]).sum::<f64>() / n;
        }
        self.targets += ep.targets_acquired as f64;
        self.collisions += ep.collisions as f64;
        self.interventions += ep.interventions.iter().sum::<u32>() as f64;
        self.infeasible += ep.infeasible.iter().sum::<u32>() as f64;
        self.length += ep.length as f64;
        self.invalid_actions += ep.invalid_actions.iter().sum::<u32>() as f64;
    }

    /// Adds another accumulator.
    pub fn merge(&mut self, o: &EpisodeStats) {
        self.episodes += o.episodes;
        self.return_sum += o.return_sum;
        self.return_holonomic.0 += o.return_holonomic.0;
        self.return_holonomic.1 += o.return_holonomic.1;
        self.return_diff_drive.0 += o.return_diff_drive.0;
        self.return_diff_drive.1 += o.return_diff_drive.1;
        for k in 0..4 {
            self.return_terms[k] += o.return_terms[k];
        }
        self.targets += o.targets;
        self.collisions += o.collisions;
        self.interventions += o.interventions;
        self.infeasible += o.infeasible;
        self.length += o.length;
        self.invalid_actions += o.invalid_actions;
    }

    /// The sums as the numbers a rollout header carries (`shared::wire::EPISODE_FIELDS`).
    pub fn to_array(&self) -> [f64; shared::wire::EPISODE_FIELDS] {
        let t = &self.return_terms;
        [
            self.episodes as f64,
            self.return_sum,
            self.return_holonomic.0,
            self.return_holonomic.1 as f64,
            self.return_diff_drive.0,
            self.return_diff_drive.1 as f64,
            t[0],
            t[1],
            t[2],
            t[3],
            self.targets,
            self.collisions,
            self.interventions,
            self.infeasible,
            self.length,
            self.invalid_actions,
        ]
    }

    /// The inverse of `to_array`.
    pub fn from_array(a: &[f64; shared::wire::EPISODE_FIELDS]) -> Self {
        EpisodeStats {
            episodes: a[0] as u64,
            return_sum: a[1],
            return_holonomic: (a[2], a[3] as u64),
            return_diff_drive: (a[4], a[5] as u64),
            return_terms: [a[6], a[7], a[8], a[9]],
            targets: a[10],
            collisions: a[11],
            interventions: a[12],
            infeasible: a[13],
            length: a[14],
            invalid_actions: a[15],
        }
    }

    /// Mean of a sum over episodes (NaN with no episode).
    pub fn mean(&self, sum: f64) -> f64 {
        if self.episodes == 0 { f64::NAN } else { sum / self.episodes as f64 }
    }
}
