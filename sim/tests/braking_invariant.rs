//! The braking filter's guarantee as a property of one step (proptest): from any state
//! that keeps its invariant (every pair's braking margin >= 0 and every holonomic speed
//! within the bound v*, whether the pair is within r_c or not), one step of every agent
//! under any actions keeps it, and no two discs come closer than d_safe. States include
//! pairs beyond r_c at the highest speed allowed, and agents against walls.

mod common;
use common::*;
use proptest::prelude::*;
use proptest::strategy::ValueTree;
use sim::config::Dynamics;
use sim::env::Params;
use sim::safety_filter::{braking_speed_bound, braking_state_margin};
use sim::{AgentKind, AgentState, EnvConfig, FilterKind, Vec2};

const TOL: f64 = 1e-9;

/// The paper config under "braking" with `n_h` + `n_d` agents in an arena of side `d`.
fn braking_cfg(n_h: u32, n_d: u32, d: f64, dynamics: Dynamics) -> EnvConfig {
    let mut c = EnvConfig::default();
    c.agents.n_holonomic = n_h;
    c.agents.n_diff_drive = n_d;
    c.arena_size = d;
    c.dynamics = dynamics;
    c.safety.filter = FilterKind::Braking;
    c.spawn.min_agent_gap = 1.2;
    c.targets.n_targets = 1;
    c
}

/// The invariant's worst slack over all pairs and speeds (>= 0: kept).
fn invariant_slack(params: &Params, agents: &[AgentState]) -> f64 {
    let p = &params.filter;
    let mut worst = f64::INFINITY;
    for (i, a) in agents.iter().enumerate() {
        if a.kind == AgentKind::Holonomic {
            worst = worst.min(p.speed_bound - a.vel.norm());
        }
        for b in &agents[i + 1..] {
            worst = worst.min(braking_state_margin(p, a, b));
        }
    }
    worst
}

/// Smallest gap between two discs, m.
fn min_gap(agents: &[AgentState]) -> f64 {
    let mut g = f64::INFINITY;
    for (i, a) in agents.iter().enumerate() {
        for b in &agents[i + 1..] {
            g = g.min((a.pos - b.pos).norm() - a.radius - b.radius);
        }
    }
    g
}

/// One agent's raw draw: position in [0, 1]^2 of the free square, speed as a fraction
/// of v* (a third of them exactly at v*), direction, heading, action.
type Draw = ((f64, f64), f64, f64, f64, (f32, f32));

fn draw() -> impl Strategy<Value = Draw> {
    (
        (0.0..=1.0f64, 0.0..=1.0f64),
        prop_oneof![Just(1.0), Just(1.0), 0.0..=1.0f64],
        -std::f64::consts::PI..std::f64::consts::PI,
        -std::f64::consts::PI..std::f64::consts::PI,
        (
            prop_oneof![Just(-1.0f32), Just(1.0f32), -1.0..=1.0f32],
            prop_oneof![Just(-1.0f32), Just(1.0f32), -1.0..=1.0f32],
        ),
    )
}

/// The scene of `draws` in `cfg`'s arena; diff-drive agents move at their drawn share
/// of u_max along their heading.
fn scene(cfg: &EnvConfig, v_star: f64, draws: &[Draw]) -> Vec<AgentState> {
    let n_h = cfg.agents.n_holonomic as usize;
    draws
        .iter()
        .enumerate()
        .map(|(i, &((x, y), s, dir, heading, _))| {
            let r = 0.5;
            let lim = cfg.arena_size / 2.0 - r;
            let pos = Vec2::new(-lim + 2.0 * lim * x, -lim + 2.0 * lim * y);
            if i < n_h {
                let mut a = holo(pos.x, pos.y);
                a.vel = Vec2::new(dir.cos(), dir.sin()) * (s * v_star);
                a
            } else {
                let mut a = diff(pos.x, pos.y, heading);
                a.speed = s * cfg.agents.u_max;
                a.vel = Vec2::new(heading.cos(), heading.sin()) * a.speed;
                a
            }
        })
        .collect()
}

/// Checks one step from the scene of `draws`; `Ok(false)` when the drawn state breaks
/// the invariant (not a reachable state: skipped).
fn one_step_keeps_the_invariant(cfg: &EnvConfig, draws: &[Draw]) -> Result<bool, TestCaseError> {
    let mut one = One::new(cfg);
    let v_star = one.params.filter.speed_bound;
    let agents = scene(cfg, v_star, draws);
    if invariant_slack(&one.params, &agents) < 0.0 {
        return Ok(false);
    }
    // An agent within ρ_cov of the target would have acquired it (under "vmas" it could
    // otherwise start in contact with it, which no run reaches).
    if agents.iter().any(|a| a.pos.norm() <= cfg.targets.rho_cov) {
        return Ok(false);
    }
    one.scene(&agents, &[target(0.0, 0.0)]);
    let moves: Vec<[f32; 2]> = draws.iter().map(|d| [d.4.0, d.4.1]).collect();
    one.step_moves(&moves);
    if one.out.done[0] == 1 {
        return Ok(false); // the target was covered and the env reset
    }
    let after = one.env.agents();
    prop_assert!(
        invariant_slack(&one.params, after) >= -TOL,
        "invariant broken: slack {} after one step from {agents:?} to {after:?}",
        invariant_slack(&one.params, after)
    );
    prop_assert!(min_gap(after) >= cfg.safety.d_safe - TOL, "gap {} from {agents:?}", min_gap(after));
    Ok(true)
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 3000, ..ProptestConfig::default() })]

    #[test]
    fn paper_team_in_the_paper_arena(d in prop::collection::vec(draw(), 3)) {
        one_step_keeps_the_invariant(&braking_cfg(2, 1, 10.0, Dynamics::Paper), &d)?;
    }

    #[test]
    fn six_agents_in_7_m(d in prop::collection::vec(draw(), 6)) {
        one_step_keeps_the_invariant(&braking_cfg(4, 2, 7.0, Dynamics::Paper), &d)?;
    }

    #[test]
    fn holonomic_pairs_in_a_6_m_arena(d in prop::collection::vec(draw(), 3)) {
        one_step_keeps_the_invariant(&braking_cfg(3, 0, 6.0, Dynamics::Paper), &d)?;
    }

    #[test]
    fn the_vmas_integrator(d in prop::collection::vec(draw(), 3)) {
        one_step_keeps_the_invariant(&braking_cfg(2, 1, 10.0, Dynamics::Vmas), &d)?;
    }
}

/// Enough drawn states are reachable ones that the properties above test something.
#[test]
fn most_drawn_states_are_checked() {
    let cfg = braking_cfg(2, 1, 10.0, Dynamics::Paper);
    let mut runner = proptest::test_runner::TestRunner::deterministic();
    let (mut checked, n) = (0, 500);
    for _ in 0..n {
        let d = prop::collection::vec(draw(), 3).new_tree(&mut runner).unwrap().current();
        checked += one_step_keeps_the_invariant(&cfg, &d).unwrap() as usize;
    }
    assert!(checked * 4 >= n, "only {checked} of {n} drawn states keep the invariant");
}

#[test]
fn the_speed_bound_follows_from_r_c_u_max_and_m() {
    // D = 4.5 - 1.0 - 0.05 = 3.45 m; 2 (S(s) + s dt) = D at s = sqrt(0.04 + 3.45) - 0.2.
    let s = braking_speed_bound(4.5, 1.0, 0.05, 1.0, 1.0, 0.1);
    assert!((s - (3.49f64.sqrt() - 0.2)).abs() < 1e-12, "{s}");
    let stop = |v: f64| v * 0.1 + v * v / 2.0;
    assert!((2.0 * (stop(s) + s * 0.1) - 3.45).abs() < 1e-9);
    // A wider range or a stronger motor allows more; no room allows nothing.
    assert!(braking_speed_bound(9.0, 1.0, 0.05, 1.0, 1.0, 0.1) > s);
    assert!(braking_speed_bound(4.5, 1.0, 0.05, 2.0, 1.0, 0.1) > s);
    assert_eq!(braking_speed_bound(1.0, 1.0, 0.05, 1.0, 1.0, 0.1), 0.0);
    let params = Params::new(&braking_cfg(2, 1, 10.0, Dynamics::Paper));
    assert_eq!(params.filter.speed_bound, s);
    let mut paper = braking_cfg(2, 1, 10.0, Dynamics::Paper);
    paper.safety.filter = FilterKind::Paper;
    assert_eq!(Params::new(&paper).filter.speed_bound, f64::INFINITY, "the paper's filter has no bound");
}

#[test]
fn a_config_whose_range_leaves_no_room_to_stop_is_refused_under_braking() {
    let mut c = braking_cfg(2, 1, 10.0, Dynamics::Paper);
    c.comm.comm_radius = 1.0;
    let e = c.validate("env.").unwrap_err().to_string();
    assert!(e.contains("comm.comm_radius") && e.contains("room to stop"), "{e}");
    let mut c = braking_cfg(2, 1, 10.0, Dynamics::Paper);
    c.spawn.min_agent_gap = 1.0;
    let e = c.validate("env.").unwrap_err().to_string();
    assert!(e.contains("spawn.min_agent_gap"), "{e}");
    c.safety.filter = FilterKind::Paper;
    assert!(c.validate("env.").is_ok(), "only the braking filter needs these");
}

/// Agents driven along and into walls and corners toward a neighbour: the clamped
/// motion slides along the wall, and the filter's predictions slide with it.
#[test]
fn wall_and_corner_scenes_keep_the_gap() {
    let cfg = braking_cfg(2, 1, 10.0, Dynamics::Paper);
    let lim = 4.5 - 1e-3;
    let v = Params::new(&cfg).filter.speed_bound;
    let moving = |x: f64, y: f64, vx: f64, vy: f64| {
        let mut a = holo(x, y);
        a.vel = Vec2::new(vx, vy);
        a
    };
    // (agents, per-agent movement): each scene runs 60 steps.
    let scenes: Vec<(Vec<AgentState>, [[f32; 2]; 3])> = vec![
        // Along the top wall toward each other, pushing up into it.
        (
            vec![moving(-lim, lim, v, 0.0), moving(lim, lim, -v, 0.0), diff(0.0, -3.0, 0.0)],
            [[1.0, 1.0], [-1.0, 1.0], [0.0, 0.0]],
        ),
        // Into the top-right corner, one from the left, one from below.
        (
            vec![moving(1.5, lim, v, 0.0), moving(lim, 1.0, 0.0, v), diff(-3.0, -3.0, 0.0)],
            [[1.0, 1.0], [1.0, 1.0], [0.0, 0.0]],
        ),
        // Diagonally into a wall next to a diff-drive agent resting on it, which drives
        // along the wall toward the holonomic one.
        (
            vec![moving(-2.5, -lim + 0.6, 0.0, -v), holo(3.0, 3.0), diff(0.5, -lim, std::f64::consts::PI)],
            [[1.0, -1.0], [0.0, 0.0], [1.0, 0.0]],
        ),
        // Both holonomic agents slide down the left wall at full force.
        (
            vec![moving(-lim, 3.0, 0.0, -v), moving(-lim, -1.5, 0.0, 0.0), diff(3.0, 0.0, 0.0)],
            [[-1.0, -1.0], [-1.0, 1.0], [0.0, 0.0]],
        ),
    ];
    for (k, (agents, moves)) in scenes.iter().enumerate() {
        let mut one = One::new(&cfg);
        assert!(invariant_slack(&one.params, agents) >= 0.0, "scene {k} starts outside the invariant");
        one.scene(agents, &[target(0.0, 0.0)]);
        let mut smallest = f64::INFINITY;
        for t in 0..60 {
            one.step_moves(moves);
            if one.out.done[0] == 1 {
                break;
            }
            let after = one.env.agents();
            smallest = smallest.min(min_gap(after));
            assert!(
                min_gap(after) >= cfg.safety.d_safe - TOL,
                "scene {k}, step {t}: gap {} in {after:?}",
                min_gap(after)
            );
            assert!(invariant_slack(&one.params, after) >= -TOL, "scene {k}, step {t}: {after:?}");
        }
        assert!(smallest < 1.0, "scene {k} never brought the agents close ({smallest} m): it tests nothing");
    }
}

proptest! {
    /// The braking filter's prediction of a holonomic agent's step (which it also uses,
    /// with zero force, for neighbours) is what the step does, walls included: an agent
    /// driven into a wall slides along it in both.
    #[test]
    fn predictions_clamp_at_the_walls_as_the_step_does(
        at in (-1.0..=1.0f64, -1.0..=1.0f64),
        vel in (-2.0..=2.0f64, -2.0..=2.0f64),
        u in (-1.0..=1.0f32, -1.0..=1.0f32),
        integrator in prop_oneof![Just(Dynamics::Paper), Just(Dynamics::Vmas)],
    ) {
        let mut cfg = braking_cfg(2, 0, 10.0, integrator);
        cfg.safety.filter = FilterKind::Off;
        let lim = cfg.arena_size / 2.0 - 0.5;
        // Within 0.3 m of a wall or corner most of the time.
        let edge = |t: f64| t.signum() * (lim - 0.3 * (1.0 - t.abs()));
        let mut a = holo(edge(at.0), edge(at.1));
        a.vel = Vec2::new(vel.0, vel.1);
        let far = holo(if a.pos.x > 0.0 { -lim } else { lim }, if a.pos.y > 0.0 { -lim } else { lim });
        let mut one = One::new(&cfg);
        one.scene(&[a.clone(), far], &[target(0.0, 0.0)]);
        one.step_moves(&[[u.0, u.1], [0.0, 0.0]]);
        let force = Vec2::new(u.0 as f64, u.1 as f64) * cfg.agents.u_max;
        let (p, v) = sim::safety_filter::predict_holonomic(&one.params.filter, &a, force);
        let real = &one.env.agents()[0];
        prop_assert!((p - real.pos).norm() < 1e-12 && (v - real.vel).norm() < 1e-12, "{p:?} {v:?} vs {real:?}");
    }
}
