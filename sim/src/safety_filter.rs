//! The safety filters of ENVIRONMENT.md: each scales the nominal movement u by the
//! largest feasible alpha of the candidate set `A`, u~ = alpha u, checked against the
//! neighbours within r_c (their state is known through communication).
//!
//! - `"paper"` (Section 2.3): the ego's predicted trajectory over [0, Δt] must stay out
//!   of each neighbour's worst-case reachable set, inflated by r_i + r_j + d_safe.
//! - `"braking"` (skein's): after the step, ego and neighbour must both still be able to
//!   brake to a stop without touching, whatever the neighbour does in this step.
//!
//! Both share the escape rule (a trajectory that starts in violation is feasible iff it
//! does not deepen it) and the fallback when no alpha is feasible.

use crate::agent::{AgentKind, AgentState, Vec2};
use crate::config::{FilterKind, InfeasibleFallback};
use crate::dynamics::{HolonomicModel, unicycle_rk4};

/// Everything a filter needs to know besides the agents.
#[derive(Debug, Clone)]
pub struct FilterParams {
    /// Which filter.
    pub kind: FilterKind,
    /// Candidate scales, strictly decreasing.
    pub alphas: Vec<f64>,
    /// `v_max`, neighbour per-axis speed bound of the paper's sets, m/s.
    pub v_max: f64,
    /// `d_safe`, m.
    pub d_safe: f64,
    /// `u_max`, per-component action bound.
    pub u_max: f64,
    /// Fallback when no alpha is feasible.
    pub fallback: InfeasibleFallback,
    /// Holonomic equations of motion (Δt, m, c_d, integrator).
    pub holo: HolonomicModel,
    /// RK4 substeps of the differential-drive pose.
    pub substeps: u32,
}

/// What the filter decided for one agent in one step.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FilterOutcome {
    /// The movement executed: force (N) for holonomic agents, (v, ω) for differential drive.
    pub u: Vec2,
    /// The executed scale; 0 when the fallback was used.
    pub alpha: f64,
    /// Whether no candidate was feasible and the fallback was applied.
    pub infeasible: bool,
}

/// A neighbour's collision set under the paper's filter (already inflated).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum CollisionSet {
    /// Axis-aligned square {x : |x - centre|_inf <= half}: a holonomic neighbour's
    /// reachable box R_j^+.
    Box { centre: Vec2, half: f64 },
    /// Disc {x : |x - centre| <= radius}: a differential-drive neighbour's D_j^+.
    Disc { centre: Vec2, radius: f64 },
}

impl CollisionSet {
    /// The paper's set of neighbour `nb` as seen by `ego`: half-size (or radius)
    /// v_max Δt + (r_i + r_j + d_safe), centred at p_j (v_min = -v_max).
    pub fn paper(p: &FilterParams, ego: &AgentState, nb: &AgentState) -> Self {
        let size = p.v_max * p.holo.dt + ego.radius + nb.radius + p.d_safe;
        match nb.kind {
            AgentKind::Holonomic => CollisionSet::Box { centre: nb.pos, half: size },
            AgentKind::DiffDrive => CollisionSet::Disc { centre: nb.pos, radius: size },
        }
    }

    /// The set's own distance from its centre: L-inf for a box, Euclidean for a disc.
    #[inline]
    pub fn depth_metric(&self, x: Vec2) -> f64 {
        match *self {
            CollisionSet::Box { centre, .. } => (x - centre).abs().max(),
            CollisionSet::Disc { centre, .. } => (x - centre).norm(),
        }
    }

    /// Whether the closed set contains `x`.
    #[inline]
    pub fn contains(&self, x: Vec2) -> bool {
        match *self {
            CollisionSet::Box { half, .. } => self.depth_metric(x) <= half,
            CollisionSet::Disc { radius, .. } => self.depth_metric(x) <= radius,
        }
    }

    /// Whether the segment a -> b meets the closed set (slabs for the box, closest
    /// point for the disc).
    #[inline]
    pub fn meets_segment(&self, a: Vec2, b: Vec2) -> bool {
        match *self {
            CollisionSet::Box { centre, half } => {
                let d = b - a;
                let (mut lo, mut hi) = (0.0_f64, 1.0_f64);
                for k in 0..2 {
                    let (min, max) = (centre[k] - half, centre[k] + half);
                    if d[k].abs() < 1e-300 {
                        if a[k] < min || a[k] > max {
                            return false;
                        }
                    } else {
                        let (t0, t1) = ((min - a[k]) / d[k], (max - a[k]) / d[k]);
                        let (t0, t1) = if t0 <= t1 { (t0, t1) } else { (t1, t0) };
                        lo = lo.max(t0);
                        hi = hi.min(t1);
                        if lo > hi {
                            return false;
                        }
                    }
                }
                true
            }
            CollisionSet::Disc { centre, radius } => {
                let d = b - a;
                let len2 = d.norm_squared();
                let s = if len2 > 0.0 { ((centre - a).dot(&d) / len2).clamp(0.0, 1.0) } else { 0.0 };
                (a + d * s - centre).norm_squared() <= radius * radius
            }
        }
    }
}

/// The holonomic ego's predicted trajectory under the paper's filter (eq:ego_traj):
/// p(τ) = p + (v + Δt/(2m) u) τ for τ in [0, Δt]; returns its end point.
#[inline]
pub fn paper_segment_end(p: &FilterParams, ego: &AgentState, u: Vec2) -> Vec2 {
    let dt = p.holo.dt;
    ego.pos + (ego.vel + u * (dt / (2.0 * p.holo.mass))) * dt
}

/// S(s) = s Δt + s^2 / (2 a_b): the stopping distance of a holonomic agent at speed s
/// that reacts one step late and then brakes at a_b = u_max / m.
#[inline]
pub fn stopping_distance(p: &FilterParams, s: f64) -> f64 {
    let a_b = p.u_max / p.holo.mass;
    s * p.holo.dt + s * s / (2.0 * a_b)
}

/// The braking filter's condition on a state, for the pair (i, j), left side minus right
/// side (>= 0: satisfied): |p_i - p_j| - (r_i + r_j) - S(|v_i|) - S(|v_j|) - d_safe,
/// where a differential-drive agent contributes no stopping distance (it stops at once).
pub fn braking_state_margin(p: &FilterParams, a: &AgentState, b: &AgentState) -> f64 {
    let stop = |x: &AgentState| match x.kind {
        AgentKind::Holonomic => stopping_distance(p, x.vel.norm()),
        AgentKind::DiffDrive => 0.0,
    };
    (a.pos - b.pos).norm() - (a.radius + b.radius) - stop(a) - stop(b) - p.d_safe
}

/// What the braking filter assumes of a neighbour over the step.
#[derive(Debug, Clone, Copy)]
struct NeighbourForecast {
    /// Predicted position after the step (holonomic: zero-action prediction; diff
    /// drive: its current position).
    pos: Vec2,
    /// Position uncertainty: e_j for holonomic neighbours, u_max Δt for diff drive.
    spread: f64,
    /// S(s_j), the stopping distance at the worst next speed (0 for diff drive).
    stop: f64,
}

fn forecast(p: &FilterParams, nb: &AgentState) -> NeighbourForecast {
    let dt = p.holo.dt;
    match nb.kind {
        AgentKind::Holonomic => {
            // ENVIRONMENT.md writes p_j' = p_j + v_j Δt. That is exact under "paper" (the
            // step's position does not depend on its action); under "vmas" the position
            // also carries the drag of this step, so the prediction uses the integrator
            // with zero force, and e_j covers the force's effect.
            let (pos, _) = p.holo.step(nb.pos, nb.vel, Vec2::zeros());
            let a_max = std::f64::consts::SQRT_2 * p.u_max / p.holo.mass;
            let spread = match p.holo.integrator {
                crate::config::HolonomicIntegrator::Paper => 0.0,
                crate::config::HolonomicIntegrator::Vmas => a_max * dt * dt,
            };
            let s_j = nb.vel.norm() + a_max * dt;
            NeighbourForecast { pos, spread, stop: stopping_distance(p, s_j) }
        }
        AgentKind::DiffDrive => NeighbourForecast { pos: nb.pos, spread: p.u_max * dt, stop: 0.0 },
    }
}

/// Filters agent `ego`'s nominal movement `u` (already scaled to [-u_max, u_max]) with
/// respect to the agents whose bits are set in `neighbours`. `scratch` must hold at least
/// `substeps` entries (the differential-drive substep positions).
pub fn filter_action(
    p: &FilterParams,
    agents: &[AgentState],
    ego: usize,
    neighbours: u64,
    u: Vec2,
    scratch: &mut [Vec2],
) -> FilterOutcome {
    if p.kind == FilterKind::Off || neighbours == 0 {
        return FilterOutcome { u, alpha: 1.0, infeasible: false };
    }
    for &alpha in &p.alphas {
        if is_feasible(p, agents, ego, neighbours, u * alpha, scratch) {
            return FilterOutcome { u: u * alpha, alpha, infeasible: false };
        }
    }
    let me = &agents[ego];
    let u = match (p.fallback, me.kind) {
        (InfeasibleFallback::Zero, _) | (InfeasibleFallback::Brake, AgentKind::DiffDrive) => Vec2::zeros(),
        (InfeasibleFallback::Brake, AgentKind::Holonomic) => p.holo.brake(me.vel, p.u_max),
    };
    FilterOutcome { u, alpha: 0.0, infeasible: true }
}

/// Iterates the indices of the set bits of `mask`.
#[inline]
pub(crate) fn bits(mut mask: u64) -> impl Iterator<Item = usize> {
    std::iter::from_fn(move || {
        if mask == 0 {
            None
        } else {
            let k = mask.trailing_zeros() as usize;
            mask &= mask - 1;
            Some(k)
        }
    })
}

/// Whether the candidate movement `u_a` (= alpha u) of agent `ego` is feasible with
/// respect to every neighbour in `neighbours` under filter `p.kind`.
pub fn is_feasible(
    p: &FilterParams,
    agents: &[AgentState],
    ego: usize,
    neighbours: u64,
    u_a: Vec2,
    scratch: &mut [Vec2],
) -> bool {
    let me = &agents[ego];
    match (p.kind, me.kind) {
        (FilterKind::Off, _) => true,
        (FilterKind::Paper, AgentKind::Holonomic) => {
            let end = paper_segment_end(p, me, u_a);
            bits(neighbours).all(|j| {
                let set = CollisionSet::paper(p, me, &agents[j]);
                if set.contains(me.pos) {
                    set.depth_metric(end) >= set.depth_metric(me.pos)
                } else {
                    !set.meets_segment(me.pos, end)
                }
            })
        }
        (FilterKind::Paper, AgentKind::DiffDrive) => {
            let n = predict_unicycle(p, me, u_a, scratch);
            let path = &scratch[..n];
            bits(neighbours).all(|j| {
                let set = CollisionSet::paper(p, me, &agents[j]);
                if set.contains(me.pos) {
                    set.depth_metric(path[n - 1]) >= set.depth_metric(me.pos)
                } else {
                    let mut from = me.pos;
                    path.iter().all(|&q| {
                        let ok = !set.meets_segment(from, q);
                        from = q;
                        ok
                    })
                }
            })
        }
        (FilterKind::Braking, AgentKind::Holonomic) => {
            let (p1, v1) = p.holo.step(me.pos, me.vel, u_a);
            let own_stop = stopping_distance(p, v1.norm());
            bits(neighbours).all(|j| {
                let nb = &agents[j];
                let f = forecast(p, nb);
                let after = (p1 - f.pos).norm() - (me.radius + nb.radius) - f.spread - own_stop - f.stop - p.d_safe;
                after >= 0.0 || {
                    let before = braking_state_margin(p, me, nb);
                    before < 0.0 && after >= before
                }
            })
        }
        (FilterKind::Braking, AgentKind::DiffDrive) => {
            let n = predict_unicycle(p, me, u_a, scratch);
            let path = &scratch[..n];
            bits(neighbours).all(|j| {
                let nb = &agents[j];
                let f = forecast(p, nb);
                let closest = path.iter().map(|q| (q - f.pos).norm()).fold(f64::INFINITY, f64::min);
                let after = closest - (me.radius + nb.radius) - f.spread - f.stop - p.d_safe;
                after >= 0.0 || {
                    let before = braking_state_margin(p, me, nb);
                    before < 0.0 && after >= before
                }
            })
        }
    }
}

/// Writes the RK4 substep positions of a differential-drive agent under (v, ω) = `u`
/// into `out`; returns how many (the configured substeps).
pub fn predict_unicycle(p: &FilterParams, me: &AgentState, u: Vec2, out: &mut [Vec2]) -> usize {
    unicycle_rk4(me.pos, me.heading, u.x, u.y, p.holo.dt, p.substeps, |k, q| out[k as usize - 1] = q);
    p.substeps as usize
}
