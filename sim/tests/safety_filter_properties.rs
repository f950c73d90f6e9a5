//! Properties of the safety filters over random scenes (proptest), each checked against
//! geometry computed here independently of the crate (exact unicycle arcs, convex
//! minimisation along each piece, the braking margins written out again).

mod common;
use common::*;
use proptest::prelude::*;
use sim::config::InfeasibleFallback;
use sim::env::Params;
use sim::safety_filter::{FilterOutcome, filter_action};
use sim::{AgentKind, AgentState, EnvConfig, FilterKind, Vec2};
use std::f64::consts::PI;

const DT: f64 = 0.1;
const V_MAX: f64 = 10.0;
const D_SAFE: f64 = 0.05;
const TOL: f64 = 1e-9;

/// Unicycle positions after k = 1..=5 substeps of Δt/5 under (v, ω), exact arcs.
fn arc_positions(a: &AgentState, v: f64, w: f64) -> Vec<Vec2> {
    (1..=5)
        .map(|k| {
            let t = DT * k as f64 / 5.0;
            if w.abs() < 1e-12 {
                a.pos + Vec2::new(a.heading.cos(), a.heading.sin()) * v * t
            } else {
                let th = a.heading + w * t;
                a.pos + Vec2::new(th.sin() - a.heading.sin(), -(th.cos() - a.heading.cos())) * (v / w)
            }
        })
        .collect()
}

/// min over s in [0, 1] of f(a + (b - a) s) for a convex f (golden-section search).
fn min_on_segment(f: &dyn Fn(Vec2) -> f64, a: Vec2, b: Vec2) -> f64 {
    let g = |s: f64| f(a + (b - a) * s);
    let (mut lo, mut hi) = (0.0, 1.0);
    let r = 0.618_033_988_75;
    for _ in 0..200 {
        let (m1, m2) = (hi - r * (hi - lo), lo + r * (hi - lo));
        if g(m1) < g(m2) { hi = m2 } else { lo = m1 }
    }
    g(0.0).min(g(1.0)).min(g(0.5 * (lo + hi)))
}

/// The ego's path under the paper filter for executed movement `u`: the start point
/// followed by the positions the filter checks.
fn paper_path(a: &AgentState, u: Vec2) -> Vec<Vec2> {
    match a.kind {
        AgentKind::Holonomic => vec![a.pos, a.pos + (a.vel + u * (DT / 2.0)) * DT],
        AgentKind::DiffDrive => std::iter::once(a.pos).chain(arc_positions(a, u.x, u.y)).collect(),
    }
}

/// Slack of the paper condition (>= 0 feasible) of `ego` moving by `u`, over neighbours.
fn paper_slack(agents: &[AgentState], ego: usize, nbrs: &[usize], u: Vec2) -> f64 {
    let me = &agents[ego];
    let path = paper_path(me, u);
    nbrs.iter()
        .map(|&j| {
            let nb = &agents[j];
            let size = V_MAX * DT + me.radius + nb.radius + D_SAFE;
            let metric: Box<dyn Fn(Vec2) -> f64> = match nb.kind {
                AgentKind::Holonomic => Box::new(move |x: Vec2| (x - nb.pos).x.abs().max((x - nb.pos).y.abs())),
                AgentKind::DiffDrive => Box::new(move |x: Vec2| (x - nb.pos).norm()),
            };
            let start = metric(path[0]);
            if start <= size {
                metric(*path.last().unwrap()) - start
            } else {
                path.windows(2).map(|w| min_on_segment(&*metric, w[0], w[1])).fold(f64::INFINITY, f64::min) - size
            }
        })
        .fold(f64::INFINITY, f64::min)
}

fn stop(s: f64) -> f64 {
    s * DT + s * s / 2.0
}

fn state_stop(a: &AgentState) -> f64 {
    if a.kind == AgentKind::Holonomic { stop(a.vel.norm()) } else { 0.0 }
}

/// The braking condition of a state for the pair (a, b), as ENVIRONMENT.md writes it.
fn braking_state_margin(a: &AgentState, b: &AgentState) -> f64 {
    (a.pos - b.pos).norm() - a.radius - b.radius - state_stop(a) - state_stop(b) - D_SAFE
}

/// The braking filter's speed bound of these tests' geometry (r_c = 4.5, radii 0.5,
/// d_safe 0.05, u_max = m = 1): 2 (S(s) + s dt) = 3.45 m.
fn speed_bound() -> f64 {
    (4.0 * DT * DT + 3.45f64).sqrt() - 2.0 * DT
}

/// Slack of the braking condition (>= 0 feasible) of `ego` under movement `u`
/// (paper integrator, m = 1, c_d = 0.25, u_max = 1, no walls in reach): the speed bound
/// (a holonomic ego with company ends at most at v*, or slower than it started), then
/// every neighbour.
fn braking_slack(agents: &[AgentState], ego: usize, nbrs: &[usize], u: Vec2) -> f64 {
    let me = &agents[ego];
    // A lone agent has no one to stop for: no bound.
    let speed = match me.kind {
        AgentKind::Holonomic if agents.len() >= 2 => {
            let v1 = (me.vel + (u - me.vel * 0.25) * DT).norm();
            (speed_bound() - v1).max(me.vel.norm() - v1)
        }
        _ => f64::INFINITY,
    };
    let worst_next = |nb: &AgentState| (nb.vel.norm() + 2f64.sqrt() * DT).min(speed_bound().max(nb.vel.norm()));
    speed.min(
        nbrs.iter()
            .map(|&j| {
                let nb = &agents[j];
                let r = me.radius + nb.radius;
                let (pj, spread, s_stop) = match nb.kind {
                    AgentKind::Holonomic => (nb.pos + nb.vel * DT, 0.0, stop(worst_next(nb))),
                    AgentKind::DiffDrive => (nb.pos, DT, 0.0),
                };
                let after = match me.kind {
                    AgentKind::Holonomic => {
                        let p1 = me.pos + me.vel * DT;
                        let v1 = me.vel + (u - me.vel * 0.25) * DT;
                        (p1 - pj).norm() - r - spread - stop(v1.norm()) - s_stop - D_SAFE
                    }
                    AgentKind::DiffDrive => {
                        let closest =
                            arc_positions(me, u.x, u.y).iter().map(|q| (q - pj).norm()).fold(f64::INFINITY, f64::min);
                        closest - r - spread - s_stop - D_SAFE
                    }
                };
                let before = braking_state_margin(me, nb);
                if before < 0.0 { after - before } else { after }
            })
            .fold(f64::INFINITY, f64::min),
    )
}

fn cfg_for(n_h: u32, n_d: u32, filter: FilterKind) -> EnvConfig {
    let mut c = open_cfg(n_h, n_d, 1);
    c.safety.filter = filter;
    c.comm.comm_radius = 4.5;
    c
}

prop_compose! {
    /// 2..=4 agents (holonomic first), positions in [-3, 3]^2, holonomic velocities up to
    /// 4 m/s per axis, any heading, and a nominal movement per agent.
    fn scene(max_speed: f64)(n_h in 1u32..=3, n_d in 0u32..=1)
        (n_h in Just(n_h), n_d in Just(n_d),
         pos in prop::collection::vec((-3.0..3.0f64, -3.0..3.0f64), (n_h + n_d) as usize),
         vel in prop::collection::vec((-max_speed..=max_speed, -max_speed..=max_speed), (n_h + n_d) as usize),
         heading in prop::collection::vec(-PI..PI, (n_h + n_d) as usize),
         u in prop::collection::vec((-1.0..=1.0f64, -1.0..=1.0f64), (n_h + n_d) as usize))
        -> (u32, u32, Vec<AgentState>, Vec<Vec2>)
    {
        let agents = (0..(n_h + n_d) as usize).map(|i| {
            let mut a = if (i as u32) < n_h { holo(pos[i].0, pos[i].1) } else { diff(pos[i].0, pos[i].1, heading[i]) };
            if a.kind == AgentKind::Holonomic { a.vel = Vec2::new(vel[i].0, vel[i].1); }
            a
        }).collect();
        (n_h, n_d, agents, u.into_iter().map(|(x, y)| Vec2::new(x, y)).collect())
    }
}

fn neighbours(agents: &[AgentState], i: usize, r_c: f64) -> (u64, Vec<usize>) {
    let list: Vec<usize> =
        (0..agents.len()).filter(|&j| j != i && (agents[i].pos - agents[j].pos).norm() <= r_c).collect();
    (list.iter().fold(0u64, |m, &j| m | (1 << j)), list)
}

/// Runs the filter for every agent and checks: the chosen alpha is feasible (unless the
/// fallback was used), no larger alpha is, and the fallback means no alpha was.
fn check_selection(
    filter: FilterKind,
    n_h: u32,
    n_d: u32,
    agents: &[AgentState],
    u: &[Vec2],
) -> Result<(), TestCaseError> {
    let cfg = cfg_for(n_h, n_d, filter);
    let params = Params::new(&cfg);
    let alphas = &cfg.safety.alphas;
    let mut scratch = vec![Vec2::zeros(); 5];
    for i in 0..agents.len() {
        let (mask, list) = neighbours(agents, i, cfg.comm.comm_radius);
        let out: FilterOutcome = filter_action(&params.filter, agents, i, mask, u[i], &mut scratch);
        let slack = |a: f64| match filter {
            FilterKind::Paper => paper_slack(agents, i, &list, u[i] * a),
            FilterKind::Braking => braking_slack(agents, i, &list, u[i] * a),
            FilterKind::Off => unreachable!(),
        };
        let larger: Vec<f64> = alphas.iter().copied().filter(|&a| out.infeasible || a > out.alpha).collect();
        for a in larger {
            prop_assert!(
                slack(a) <= TOL,
                "agent {i}: alpha {a} is feasible (slack {}) but {} was chosen",
                slack(a),
                out.alpha
            );
        }
        if !out.infeasible {
            prop_assert!(
                slack(out.alpha) >= -TOL,
                "agent {i}: chosen alpha {} infeasible, slack {}",
                out.alpha,
                slack(out.alpha)
            );
            prop_assert_eq!(out.u, u[i] * out.alpha);
        }
    }
    Ok(())
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 512, ..ProptestConfig::default() })]

    #[test]
    fn paper_filter_path_never_meets_a_set_it_started_outside((n_h, n_d, agents, u) in scene(4.0)) {
        let cfg = cfg_for(n_h, n_d, FilterKind::Paper);
        let params = Params::new(&cfg);
        let mut scratch = vec![Vec2::zeros(); 5];
        for i in 0..agents.len() {
            let (mask, list) = neighbours(&agents, i, cfg.comm.comm_radius);
            let out = filter_action(&params.filter, &agents, i, mask, u[i], &mut scratch);
            if out.infeasible { continue; }
            let me = &agents[i];
            let path = paper_path(me, out.u);
            for &j in &list {
                let nb = &agents[j];
                let size = V_MAX * DT + me.radius + nb.radius + D_SAFE;
                let inside = |x: Vec2| match nb.kind {
                    AgentKind::Holonomic => (x - nb.pos).x.abs().max((x - nb.pos).y.abs()) <= size,
                    AgentKind::DiffDrive => (x - nb.pos).norm() <= size,
                };
                if inside(path[0]) { continue; }
                // Dense samples along every piece (holonomic: the one segment; diff drive:
                // the five substep positions and the straight pieces between them).
                for w in path.windows(2) {
                    for k in 0..=400 {
                        let x = w[0] + (w[1] - w[0]) * (k as f64 / 400.0);
                        prop_assert!(!inside(x), "agent {i} ({:?}) enters the set of {j} at {x:?}", me.kind);
                    }
                }
            }
        }
    }

    #[test]
    fn paper_filter_picks_the_largest_feasible_alpha_and_falls_back_only_when_none_is((n_h, n_d, agents, u) in scene(4.0)) {
        check_selection(FilterKind::Paper, n_h, n_d, &agents, &u)?;
    }

    #[test]
    fn braking_filter_picks_the_largest_feasible_alpha_and_falls_back_only_when_none_is((n_h, n_d, agents, u) in scene(4.0)) {
        check_selection(FilterKind::Braking, n_h, n_d, &agents, &u)?;
    }

    #[test]
    fn paper_escape_rule_lets_an_agent_inside_a_set_move_out(
        kind_nb in prop::bool::ANY, diff_ego in prop::bool::ANY,
        gap in 1.05f64..2.0, angle in -PI..PI,
    ) {
        // The ego starts inside the neighbour's set (half-size 2.05 m) at rest and asks to
        // move straight away from it: full alpha, no fallback, and it ends farther out.
        let off = Vec2::new(angle.cos(), angle.sin()) * gap;
        let nb = if kind_nb { diff(0.0, 0.0, 0.0) } else { holo(0.0, 0.0) };
        let (ego, u) = if diff_ego {
            (diff(off.x, off.y, angle), Vec2::new(1.0, 0.0))
        } else {
            (holo(off.x, off.y), off / off.abs().max())
        };
        // The filter does not depend on the roster order, only on the agents given.
        let agents = vec![nb, ego];
        let (e, n) = (1, 0);
        let params = Params::new(&cfg_for(1, 1, FilterKind::Paper));
        let mut scratch = vec![Vec2::zeros(); 5];
        let out = filter_action(&params.filter, &agents, e, 1 << n, u, &mut scratch);
        prop_assert!(!out.infeasible && out.alpha == 1.0, "{out:?}");
        let end = *paper_path(&agents[e], out.u).last().unwrap();
        prop_assert!((end - agents[n].pos).norm() > (agents[e].pos - agents[n].pos).norm());
    }

    #[test]
    fn braking_filter_keeps_its_condition_for_one_step_of_every_agent(
        (n_h, n_d, agents, u) in scene(3.0),
        spread in 1.0f64..3.0,
    ) {
        // States that satisfy the condition for every pair; all pairs within r_c.
        let mut agents = agents;
        for a in &mut agents { a.pos *= spread; }
        let ok = |ag: &[AgentState]| (0..ag.len()).all(|i| (i + 1..ag.len()).all(|j| braking_state_margin(&ag[i], &ag[j]) >= 0.0));
        let mut tries = 0;
        while !ok(&agents) && tries < 12 {
            for a in &mut agents { a.vel *= 0.5; }
            tries += 1;
        }
        prop_assume!(ok(&agents));
        let mut cfg = cfg_for(n_h, n_d, FilterKind::Braking);
        cfg.comm.comm_radius = 100.0;
        cfg.safety.infeasible_fallback = InfeasibleFallback::Brake;
        let mut one = One::new(&cfg);
        one.scene(&agents, &[target(40.0, 40.0)]);
        let moves: Vec<[f32; 2]> = u.iter().map(|v| [v.x as f32, v.y as f32]).collect();
        one.step_moves(&moves);
        let after = one.env.agents();
        for i in 0..after.len() {
            for j in i + 1..after.len() {
                let m = braking_state_margin(&after[i], &after[j]);
                prop_assert!(m >= -TOL, "pair ({i}, {j}) margin {m} after one step");
                prop_assert!((after[i].pos - after[j].pos).norm() > after[i].radius + after[j].radius);
            }
        }
    }
}
