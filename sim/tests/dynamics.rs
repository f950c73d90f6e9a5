//! Equations of motion: eq:holo_dynamics, the VMAS rule, RK4 unicycle, walls.

mod common;
use common::*;
use sim::Vec2;
use sim::config::Dynamics;
use sim::dynamics::unicycle_rk4;

#[test]
fn holonomic_integration_follows_eq_holo_dynamics_over_many_steps() {
    let cfg = open_cfg(1, 0, 1);
    let mut one = One::new(&cfg);
    one.scene(&[holo(0.0, 0.0)], &[target(40.0, 40.0)]);
    let (m, c_d, dt) = (1.0, 0.25, 0.1);
    let (mut p, mut v) = (Vec2::zeros(), Vec2::zeros());
    for k in 0..90 {
        // A force that changes over time, both signs, within u_max.
        let u = [((k as f32) * 0.3).sin(), ((k as f32) * 0.17).cos() * 0.8];
        one.step_moves(&[u]);
        let uf = Vec2::new(u[0] as f64, u[1] as f64);
        let p1 = p + v * dt;
        v += (uf / m - v * c_d) * dt;
        p = p1;
        let a = &one.env.agents()[0];
        assert!((a.pos - p).norm() < 1e-9, "step {k}: {:?} vs {:?}", a.pos, p);
        assert!((a.vel - v).norm() < 1e-9, "step {k}: {:?} vs {:?}", a.vel, v);
    }
    // Terminal speed u_max / (m c_d) = 4 m/s per axis under constant full force.
    let mut cfg = cfg;
    cfg.arena_size = 1000.0;
    let mut one = One::new(&cfg);
    one.scene(&[holo(-400.0, 0.0)], &[target(400.0, 400.0)]);
    for _ in 0..500 {
        // Keep the episode from truncating: restart it at the current state.
        one.env.set_scene(&[one.env.agents()[0].clone()], &[target(400.0, 400.0)]).unwrap();
        one.step_moves(&[[1.0, 0.0]]);
    }
    assert!((one.env.agents()[0].vel.x - 4.0).abs() < 1e-3);
}

#[test]
fn vmas_holonomic_rule_drags_once_then_integrates_each_substep() {
    for substeps in [1u32, 2, 4] {
        let mut cfg = open_cfg(1, 0, 1);
        cfg.dynamics = Dynamics::Vmas;
        cfg.vmas.substeps = substeps;
        let mut one = One::new(&cfg);
        one.scene(&[holo(0.0, 0.0)], &[target(40.0, 40.0)]);
        let (mut p, mut v) = (Vec2::zeros(), Vec2::new(0.0, 0.0));
        let h = 0.1 / substeps as f64;
        for k in 0..60 {
            let u = [0.9 * ((k as f32) * 0.2).cos(), -0.5];
            one.step_moves(&[u]);
            v *= 1.0 - 0.25;
            for _ in 0..substeps {
                v += Vec2::new(u[0] as f64, u[1] as f64) * h;
                p += v * h;
            }
            let a = &one.env.agents()[0];
            assert!((a.pos - p).norm() < 1e-12 && (a.vel - v).norm() < 1e-12, "S = {substeps}, step {k}");
        }
    }
    // Terminal speed u_max Δt / (m c_d) = 0.4 m/s per axis, whatever S.
    let mut cfg = open_cfg(1, 0, 1);
    cfg.dynamics = Dynamics::Vmas;
    let mut one = One::new(&cfg);
    one.scene(&[holo(-40.0, 0.0)], &[target(40.0, 40.0)]);
    for _ in 0..99 {
        one.step_moves(&[[1.0, 1.0]]);
    }
    let v = one.env.agents()[0].vel;
    assert!((v.x - 0.4).abs() < 1e-9 && (v.y - 0.4).abs() < 1e-9, "{v:?}");
}

#[test]
fn vmas_diff_drive_is_a_force_under_drag_and_reaches_0_8_m_per_s() {
    let mut cfg = open_cfg(0, 1, 1);
    cfg.dynamics = Dynamics::Vmas;
    let mut one = One::new(&cfg);
    one.scene(&[diff(-40.0, 0.0, 0.0)], &[target(40.0, 40.0)]);
    for _ in 0..99 {
        one.step_moves(&[[1.0, 0.0]]);
    }
    // v_new = Δ/Δt - c_d v_cur: the fixed point is 1 / (1 + c_d) = 0.8 m/s.
    let a = &one.env.agents()[0];
    assert!((a.vel.x - 0.8).abs() < 1e-9 && a.vel.y.abs() < 1e-12, "{:?}", a.vel);
    // A turn: θ follows the angular velocity the torque rule gives (ω_new = ω_cmd - c_d ω).
    let mut one = One::new(&cfg);
    one.scene(&[diff(0.0, 0.0, 0.0)], &[target(40.0, 40.0)]);
    let (mut theta, mut w) = (0.0_f64, 0.0_f64);
    for _ in 0..20 {
        one.step_moves(&[[0.0, 0.5]]);
        // Two sub-steps: ω <- ω (1 - c_d); then twice ω += (0.5 Δt - ω_cur Δt) / Δt^2 Δt / 2.
        let w0 = w;
        w *= 0.75;
        for _ in 0..2 {
            w += (0.5 - w0) / 2.0;
            theta += w * 0.05;
        }
    }
    let a = &one.env.agents()[0];
    assert!((a.heading - theta).abs() < 1e-12 && (a.omega - w).abs() < 1e-12, "{} {}", a.heading, theta);
    assert!(a.pos.norm() < 1e-12, "no forward command, no motion");
}

#[test]
fn vmas_walls_clamp_the_centre_at_half_the_side_and_keep_the_velocity() {
    let mut cfg = open_cfg(1, 0, 1);
    cfg.arena_size = 10.0;
    cfg.dynamics = Dynamics::Vmas;
    let mut one = One::new(&cfg);
    one.scene(&[holo(4.0, 0.0)], &[target(-3.0, -3.0)]);
    for _ in 0..60 {
        one.step_moves(&[[1.0, 0.0]]);
    }
    let a = &one.env.agents()[0];
    assert_eq!(a.pos.x, 5.0, "VMAS clamps the centre to x_semidim, not the disc's edge");
    assert!(a.vel.x > 0.39, "and keeps the velocity: {}", a.vel.x);
}

#[test]
fn vmas_contacts_push_a_holonomic_agent_back_from_a_diff_drive_one() {
    // ENVIRONMENT.md, as tried against VMAS in float64 at substeps = 2: a holonomic agent
    // driving +x into a diff-drive agent driving -x is pushed back; both end at x < 0.
    let mut cfg = open_cfg(1, 1, 1);
    cfg.dynamics = Dynamics::Vmas;
    let mut one = One::new(&cfg);
    one.scene(&[holo(-0.6, 0.0), diff(0.6, 0.0, std::f64::consts::PI)], &[target(40.0, 40.0)]);
    for _ in 0..50 {
        one.step_moves(&[[1.0, 0.0], [1.0, 0.0]]);
    }
    let (h, d) = (&one.env.agents()[0], &one.env.agents()[1]);
    assert!(h.pos.x < 0.0 && d.pos.x < 0.0, "{:?} {:?}", h.pos, d.pos);
    assert!(d.pos.x - h.pos.x > 0.9, "contact keeps the discs from passing through: {:?} {:?}", h.pos, d.pos);
    // Without contacts they pass through each other.
    cfg.vmas.agents_collide = false;
    let mut one = One::new(&cfg);
    one.scene(&[holo(-0.6, 0.0), diff(0.6, 0.0, std::f64::consts::PI)], &[target(40.0, 40.0)]);
    for _ in 0..50 {
        one.step_moves(&[[1.0, 0.0], [1.0, 0.0]]);
    }
    assert!(one.env.agents()[0].pos.x > one.env.agents()[1].pos.x);
}

#[test]
fn walls_clamp_the_centre_and_zero_the_outward_velocity() {
    let mut cfg = open_cfg(1, 0, 1);
    cfg.arena_size = 10.0;
    let mut one = One::new(&cfg);
    one.scene(&[holo(4.0, 0.0)], &[target(-3.0, -3.0)]);
    for _ in 0..40 {
        one.step_moves(&[[1.0, 0.3]]);
        let a = &one.env.agents()[0];
        assert!(a.pos.x <= 4.5 + 1e-12, "centre stays within d/2 - r");
    }
    let a = &one.env.agents()[0];
    assert_eq!(a.pos.x, 4.5, "pressed against the wall");
    assert_eq!(a.vel.x, 0.0, "outward velocity zeroed");
    assert!(a.vel.y > 0.0, "tangential velocity kept");
    // Pulling away from the wall works at once.
    one.step_moves(&[[-1.0, 0.0]]);
    one.step_moves(&[[-1.0, 0.0]]);
    assert!(one.env.agents()[0].pos.x < 4.5);
}

#[test]
fn diff_drive_rk4_matches_the_exact_arc_within_1e_6_over_one_second() {
    for &(v, w, theta0) in &[(1.0, 1.0, 0.3), (0.7, -1.0, -2.9), (-1.0, 0.4, 3.1), (1.0, 0.0, 1.0), (0.2, 1.0, -0.5)] {
        let (mut p, mut th) = (Vec2::new(0.5, -1.0), theta0);
        for _ in 0..10 {
            (p, th) = unicycle_rk4(p, th, v, w, 0.1, 5, |_, _| {});
        }
        let t = 1.0;
        let exact = if w == 0.0 {
            Vec2::new(0.5, -1.0) + Vec2::new(theta0.cos(), theta0.sin()) * v * t
        } else {
            let th1 = theta0 + w * t;
            Vec2::new(0.5 + v / w * (th1.sin() - theta0.sin()), -1.0 - v / w * (th1.cos() - theta0.cos()))
        };
        let err = (p - exact).norm();
        assert!(err < 1e-6, "v={v} w={w}: error {err}");
        let dth = sim::dynamics::wrap_angle(th - (theta0 + w * t));
        assert!(dth.abs() < 1e-12);
        assert!(th > -std::f64::consts::PI && th <= std::f64::consts::PI, "heading wrapped");
    }
}

#[test]
fn diff_drive_agent_in_env_drives_the_arc_and_reports_world_velocity() {
    let cfg = open_cfg(0, 1, 1);
    let mut one = One::new(&cfg);
    one.scene(&[diff(0.0, 0.0, 0.0)], &[target(40.0, 40.0)]);
    for _ in 0..10 {
        one.step_moves(&[[1.0, 1.0]]);
    }
    let a = &one.env.agents()[0];
    let exact = Vec2::new(1.0f64.sin(), 1.0 - 1.0f64.cos());
    assert!((a.pos - exact).norm() < 1e-6);
    assert!((a.heading - 1.0).abs() < 1e-12);
    assert!((a.vel - Vec2::new(1.0f64.cos(), 1.0f64.sin())).norm() < 1e-12);
    let o = one.obs(0);
    let base = 16 + 16;
    assert!((o[base] as f64 - 1.0f64.cos()).abs() < 1e-6, "world-frame v / v_scale");
    assert!((o[base + 2] as f64 - 1.0f64.cos()).abs() < 1e-6 && (o[base + 3] as f64 - 1.0f64.sin()).abs() < 1e-6);
    assert_eq!(o[base + 4], 1.0, "omega");
}
