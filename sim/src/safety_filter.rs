//! The safety filters of ENVIRONMENT.md: each scales the nominal movement u by the
//! largest feasible alpha of the candidate set `A`, u~ = alpha u, checked against the
//! neighbours within r_c (their state is known through communication).
//!
//! - `"paper"` (Section 2.3): the ego's predicted trajectory over [0, Δt] must stay out
//!   of each neighbour's worst-case reachable set, inflated by r_i + r_j + d_safe.
//! - `"braking"` (skein's): after the step, ego and neighbour must both still be able to
//!   brake to a stop without touching, whatever the neighbour does in this step; and
//!   every holonomic agent keeps its speed within [`braking_speed_bound`], so that two
//!   agents that enter each other's range r_c can still both stop (the filter sees no
//!   agent beyond r_c).
//!
//! Predictions follow the configured dynamics (`env.dynamics`): under `"vmas"` an agent's
//! own step is VMAS's without contact forces ([`VmasWorld::predict`]), its path the
//! sub-step centres. They clamp positions to the walls exactly as the step does. A
//! non-finite nominal movement is treated as zero (the env counts it as an invalid action).
//!
//! Both share the escape rule (a trajectory that starts in violation is feasible iff it
//! does not deepen it) and the fallback when no alpha is feasible.

use crate::agent::{AgentKind, AgentState, Vec2};
use crate::config::{Dynamics, FilterKind, InfeasibleFallback};
use crate::dynamics::{HolonomicModel, clamp_to_walls, unicycle_rk4};
use crate::vmas_world::VmasWorld;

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
    /// Holonomic equations of motion (Δt, m, c_d, which dynamics).
    pub holo: HolonomicModel,
    /// VMAS's world, what both agent types follow under `holo.dynamics = Vmas`.
    pub world: VmasWorld,
    /// RK4 substeps of the differential-drive pose (under "paper").
    pub substeps: u32,
    /// Half the arena side d/2, m: predictions clamp centres to [-d/2 + r, d/2 - r] as
    /// the step does.
    pub wall_half: f64,
    /// The braking filter's holonomic speed bound v*, m/s ([`braking_speed_bound`];
    /// infinite for the other filters).
    pub speed_bound: f64,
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

/// The braking filter's holonomic speed bound v*, m/s: the largest speed s with
/// `2 (S(s) + s Δt) <= D`, D = r_c - (r_i + r_j)_max - d_safe, i.e.
/// s* = a_b (sqrt(4 Δt^2 + D / a_b) - 2 Δt) with a_b = u_max / m.
///
/// Why (ENVIRONMENT.md, "braking"): the filter sees neighbours within r_c only. Two
/// agents out of range are more than r_c apart at the start of a step; each travels at
/// most s* Δt in it (|v| Δt under "paper", at most max(|v|, |v'|) Δt under "vmas", whose
/// sub-step velocities lie between v (1 - c_d) and v'; both bounded by s*), so
/// when they enter range the braking margin d - (r_i + r_j) - d_safe - S(|v_i|) - S(|v_j|)
/// is at least D - 2 (s* Δt + S(s*)) = 0, and from a state with a non-negative margin the
/// filter keeps it non-negative. A differential-drive agent travels at most its step
/// reach plus its stopping distance ([`diff_drive_reach`]) <= D / 2 (checked by the
/// config). Drag only shortens stopping distances,
/// so it is left out; where u_max / (m c_d) is below s*, the bound never binds.
/// Returns 0 when D <= 0 (the config refuses that).
pub fn braking_speed_bound(comm_radius: f64, max_pair_radius: f64, d_safe: f64, u_max: f64, mass: f64, dt: f64) -> f64 {
    let d = comm_radius - max_pair_radius - d_safe;
    if d <= 0.0 {
        return 0.0;
    }
    let a_b = u_max / mass;
    a_b * ((4.0 * dt * dt + d / a_b).sqrt() - 2.0 * dt)
}

/// The braking filter's condition on a state, for the pair (i, j), left side minus right
/// side (>= 0: satisfied): |p_i - p_j| - (r_i + r_j) - S(|v_i|) - S(|v_j|) - d_safe,
/// where a differential-drive agent's stopping distance is [`diff_drive_stopping_distance`]
/// (0 under "paper": it stops at once).
/// This is the invariant the braking filter keeps for every pair (in range or not).
pub fn braking_state_margin(p: &FilterParams, a: &AgentState, b: &AgentState) -> f64 {
    (a.pos - b.pos).norm()
        - (a.radius + b.radius)
        - agent_stopping_distance(p, a)
        - agent_stopping_distance(p, b)
        - p.d_safe
}

/// The stopping distance of agent `x` at its current speed, m.
fn agent_stopping_distance(p: &FilterParams, x: &AgentState) -> f64 {
    match x.kind {
        AgentKind::Holonomic => stopping_distance(p, x.vel.norm()),
        AgentKind::DiffDrive => diff_drive_stopping_distance(p, x.vel.norm()),
    }
}

/// How far a differential-drive agent at `speed` still travels once it commands
/// (v, ω) = 0, m: 0 under "paper" (the kinematic unicycle stops at once); under "vmas",
/// [`VmasWorld::diff_drive_stopping_distance`] (drag acts on a velocity that the force
/// rule only cancels a step later).
#[inline]
pub fn diff_drive_stopping_distance(p: &FilterParams, speed: f64) -> f64 {
    match p.holo.dynamics {
        Dynamics::Paper => 0.0,
        Dynamics::Vmas => p.world.diff_drive_stopping_distance(speed),
    }
}

/// The most a differential-drive agent moves in one step plus what it needs to stop
/// after it, m (what the braking speed bound's argument needs <= D / 2 of a diff-drive
/// agent): u_max Δt under "paper"; under "vmas" s Δt + its stopping distance at
/// s = u_max / (1 - c_d), the highest speed the force rule reaches.
pub fn diff_drive_reach(p: &FilterParams) -> f64 {
    match p.holo.dynamics {
        Dynamics::Paper => p.u_max * p.holo.dt,
        Dynamics::Vmas => {
            let s = p.world.diff_drive_max_speed(p.u_max);
            s * p.holo.dt + p.world.diff_drive_stopping_distance(s)
        }
    }
}

/// What the braking filter assumes of a neighbour over the step.
#[derive(Debug, Clone, Copy)]
struct NeighbourForecast {
    /// Predicted position after the step (holonomic: zero-action prediction; diff
    /// drive: its current position under "paper", its zero-command prediction under "vmas").
    pos: Vec2,
    /// Position uncertainty: e_j for holonomic neighbours, u_max Δt for diff drive under
    /// "paper" (the command's reach under "vmas").
    spread: f64,
    /// S(s_j), the stopping distance at the worst next speed (0 for diff drive under "paper").
    stop: f64,
}

fn forecast(p: &FilterParams, nb: &AgentState) -> NeighbourForecast {
    let dt = p.holo.dt;
    match nb.kind {
        AgentKind::Holonomic => {
            // ENVIRONMENT.md writes p_j' = p_j + v_j Δt. That is exact under "paper" (the
            // step's position does not depend on its action); under "vmas" the position
            // also carries the drag of this step, so the prediction uses the integrator
            // with zero force, and e_j covers the force's effect. The wall clamp is a
            // projection, so the clamped truth stays within e_j of the clamped forecast.
            // Under "vmas" the force acts over the S sub-steps: it moves the centre by
            // a (S + 1) / (2 S) Δt^2 at most.
            let (pos, _) = predict_holonomic(p, nb, Vec2::zeros());
            let a_max = std::f64::consts::SQRT_2 * p.u_max / p.holo.mass;
            let spread = match p.holo.dynamics {
                Dynamics::Paper => 0.0,
                Dynamics::Vmas => p.world.holonomic_force_reach(a_max),
            };
            // Every agent runs this filter: its next speed is at most the bound (or its
            // current speed, where that is higher and falling).
            let s_j = (nb.vel.norm() + a_max * dt).min(p.speed_bound.max(nb.vel.norm()));
            NeighbourForecast { pos, spread, stop: stopping_distance(p, s_j) }
        }
        AgentKind::DiffDrive => match p.holo.dynamics {
            Dynamics::Paper => NeighbourForecast { pos: nb.pos, spread: p.u_max * dt, stop: 0.0 },
            Dynamics::Vmas => {
                // The step ends at Δ/Δt - c_d v, |Δ/Δt| <= u_max.
                let w = p.world.action_wrench(nb, Vec2::zeros());
                let pos = p.world.predict(nb, w, |_, _| {}).pos;
                let s_j = p.u_max + p.world.drag * nb.vel.norm();
                NeighbourForecast {
                    pos,
                    spread: p.world.diff_drive_command_reach(p.u_max),
                    stop: p.world.diff_drive_stopping_distance(s_j),
                }
            }
        },
    }
}

/// The position and velocity of holonomic agent `me` after one step under force `u`,
/// as the step computes them without contacts: the configured dynamics, then the walls.
pub fn predict_holonomic(p: &FilterParams, me: &AgentState, u: Vec2) -> (Vec2, Vec2) {
    match p.holo.dynamics {
        Dynamics::Paper => {
            let (pos, vel) = p.holo.step(me.pos, me.vel, u);
            clamp_prediction(p, pos, vel, me.radius)
        }
        Dynamics::Vmas => {
            let next = p.world.predict(me, p.world.action_wrench(me, u), |_, _| {});
            (next.pos, next.vel)
        }
    }
}

/// A predicted centre and velocity after the wall clamp of the step
/// (`dynamics::clamp_to_walls`, "paper").
#[inline]
fn clamp_prediction(p: &FilterParams, mut pos: Vec2, mut vel: Vec2, radius: f64) -> (Vec2, Vec2) {
    clamp_to_walls(&mut pos, &mut vel, p.wall_half, radius);
    (pos, vel)
}

/// Whether a holonomic agent's next speed `next` respects the braking filter's bound:
/// at most v*, or (from a state above it, which no run reaches) no higher than now.
#[inline]
fn within_speed_bound(p: &FilterParams, now: f64, next: f64) -> bool {
    next <= p.speed_bound || next <= now
}

/// Filters agent `ego`'s nominal movement `u` (already scaled to [-u_max, u_max]; a
/// non-finite `u` is taken as zero) with respect to the agents whose bits are set in
/// `neighbours`. `scratch` must hold at least
/// [`path_len`] entries (the predicted substep positions).
pub fn filter_action(
    p: &FilterParams,
    agents: &[AgentState],
    ego: usize,
    neighbours: u64,
    u: Vec2,
    scratch: &mut [Vec2],
) -> FilterOutcome {
    // The movement of a broken policy (NaN, infinity) is no movement.
    let u = if u.iter().all(|x| x.is_finite()) { u } else { Vec2::zeros() };
    // The braking filter also bounds the speed of an agent with no neighbour in range.
    let unconstrained = match p.kind {
        FilterKind::Off => true,
        FilterKind::Paper => neighbours == 0,
        FilterKind::Braking => neighbours == 0 && agents[ego].kind == AgentKind::DiffDrive,
    };
    if unconstrained {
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
        (FilterKind::Paper, _) => {
            let n = paper_ego_path(p, me, u_a, scratch);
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
            let (p1, v1) = predict_holonomic(p, me, u_a);
            if !within_speed_bound(p, me.vel.norm(), v1.norm()) {
                return false;
            }
            let own_stop = stopping_distance(p, v1.norm());
            bits(neighbours).all(|j| {
                let nb = &agents[j];
                let f = forecast(p, nb);
                let after = (p1 - f.pos).norm() - (me.radius + nb.radius) - f.spread - own_stop - f.stop - p.d_safe;
                after >= 0.0 || escapes(p, me, nb, after)
            })
        }
        (FilterKind::Braking, AgentKind::DiffDrive) => {
            let (n, speed) = predict_unicycle(p, me, u_a, scratch);
            let path = &scratch[..n];
            let own_stop = diff_drive_stopping_distance(p, speed);
            bits(neighbours).all(|j| {
                let nb = &agents[j];
                let f = forecast(p, nb);
                let closest = path.iter().map(|q| (q - f.pos).norm()).fold(f64::INFINITY, f64::min);
                let after = closest - (me.radius + nb.radius) - f.spread - own_stop - f.stop - p.d_safe;
                after >= 0.0 || escapes(p, me, nb, after)
            })
        }
    }
}

/// The braking filter's escape rule: where the pair already breaks the invariant
/// ([`braking_state_margin`] < 0: after a spawn closer than the filter keeps, or a
/// scene set by hand), a candidate whose condition `after` fails is still feasible iff
/// `after` is no smaller than that margin.
///
/// ENVIRONMENT.md compares with the condition itself evaluated before the step (with
/// e_j, S(s_j) and the diff-drive neighbour's u_max Δt). That margin is below the state
/// margin, so the rule would fire in states that keep the invariant, and accept a
/// candidate whose true margin after the step is negative: it would let the invariant
/// break. Comparing with the state margin never does (`after` bounds the true margin
/// after the step from below).
#[inline]
fn escapes(p: &FilterParams, me: &AgentState, nb: &AgentState, after: f64) -> bool {
    let before = braking_state_margin(p, me, nb);
    before < 0.0 && after >= before
}

/// Writes the substep positions of a differential-drive agent under (v, ω) = `u` into
/// `out`; returns how many ([`path_len`]) and its speed after the step (m/s).
/// "paper": the RK4 substeps; under "braking" each position is clamped to the walls as
/// the step clamps the end pose (the paper's filter predicts as the paper does).
/// "vmas": the centre after each of VMAS's sub-steps, clamped as the step clamps it.
pub fn predict_unicycle(p: &FilterParams, me: &AgentState, u: Vec2, out: &mut [Vec2]) -> (usize, f64) {
    match p.holo.dynamics {
        Dynamics::Paper => {
            let clamp = p.kind == FilterKind::Braking;
            unicycle_rk4(me.pos, me.heading, u.x, u.y, p.holo.dt, p.substeps, |k, q| {
                out[k as usize - 1] = if clamp { clamp_prediction(p, q, Vec2::zeros(), me.radius).0 } else { q };
            });
            (p.substeps as usize, u.x.abs())
        }
        Dynamics::Vmas => vmas_path(p, me, u, out),
    }
}

/// The centres after each of VMAS's sub-steps under movement `u` (no contacts) into
/// `out`; returns how many and the speed after the step.
fn vmas_path(p: &FilterParams, me: &AgentState, u: Vec2, out: &mut [Vec2]) -> (usize, f64) {
    let next = p.world.predict(me, p.world.action_wrench(me, u), |k, q| out[k as usize - 1] = q);
    (p.world.substeps as usize, next.vel.norm())
}

/// The points of the ego's predicted trajectory under the paper's filter into `out`
/// (straight pieces join the current centre and them, in order); returns how many.
/// Holonomic under "paper": the end of the paper's segment (eq:ego_traj); under "vmas"
/// the sub-step centres (the executed path, a polyline); differential drive: as
/// [`predict_unicycle`].
fn paper_ego_path(p: &FilterParams, me: &AgentState, u: Vec2, out: &mut [Vec2]) -> usize {
    match (me.kind, p.holo.dynamics) {
        (AgentKind::Holonomic, Dynamics::Paper) => {
            out[0] = paper_segment_end(p, me, u);
            1
        }
        (AgentKind::Holonomic, Dynamics::Vmas) => vmas_path(p, me, u, out).0,
        (AgentKind::DiffDrive, _) => predict_unicycle(p, me, u, out).0,
    }
}

/// How many path points a prediction writes at most (the scratch `filter_action` needs).
pub fn path_len(p: &FilterParams) -> usize {
    (p.substeps.max(p.world.substeps) as usize).max(1)
}
