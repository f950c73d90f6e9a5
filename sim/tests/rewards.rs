//! Every reward term on hand-built scenes (ENVIRONMENT.md, Rewards).

mod common;
use common::*;
use sim::{AgentState, RewardScheme, Vec2};

fn moving(mut a: AgentState, vx: f64, vy: f64) -> AgentState {
    a.vel = Vec2::new(vx, vy);
    a
}

#[test]
fn r_dist_is_positive_when_approaching_and_negative_when_leaving() {
    let mut one = One::new(&open_cfg(2, 0, 1));
    // Paper integrator: p' = p + v Δt, so the step's motion is v Δt = 0.1 m.
    one.scene(&[moving(holo(0.0, 0.0), 1.0, 0.0), moving(holo(0.0, 10.0), 0.0, 1.0)], &[target(5.0, 0.0)]);
    one.step_moves(&[[0.0, 0.0]; 2]);
    assert!((one.terms(0)[0] - 0.1).abs() < 1e-6, "closer by 0.1 m: +0.1, got {}", one.terms(0)[0]);
    let d0 = (25.0f64 + 100.0).sqrt();
    let d1 = (25.0f64 + 10.1 * 10.1).sqrt();
    assert!((one.terms(1)[0] as f64 - (d0 - d1)).abs() < 1e-5, "moving away pays D^{{t-1}} - D^t < 0");
    assert!(one.terms(1)[0] < 0.0);
}

#[test]
fn r_dist_uses_the_targets_open_at_the_start_of_the_step() {
    let mut one = One::new(&open_cfg(1, 0, 2));
    // Target 0 is acquired in this step; D^t still measures to it, not to target 1.
    one.scene(&[moving(holo(1.55, 0.0), -1.0, 0.0)], &[target(0.0, 0.0), target(6.0, 0.0)]);
    one.step_moves(&[[0.0, 0.0]]);
    assert!(one.env.targets()[0].acquired);
    assert!((one.terms(0)[0] - 0.1).abs() < 1e-6, "got {}", one.terms(0)[0]);
    // Next step the nearest open target is target 1.
    let v = one.env.agents()[0].vel.x; // -0.975 after one step of drag
    one.step_moves(&[[0.0, 0.0]]);
    assert!((one.terms(0)[0] as f64 - v * 0.1).abs() < 1e-6, "moving away from target 1");
}

#[test]
fn r_coll_is_paid_per_overlapping_neighbour() {
    let mut one = One::new(&open_cfg(3, 0, 1));
    one.scene(&[holo(0.0, 0.0), holo(0.8, 0.0), holo(-0.8, 0.0)], &[target(30.0, 30.0)]);
    one.step_moves(&[[0.0, 0.0]; 3]);
    assert_eq!(one.terms(0)[2], -16.0, "agent 0 overlaps both others");
    assert_eq!(one.terms(1)[2], -8.0);
    assert_eq!(one.terms(2)[2], -8.0, "1.6 m apart: no overlap between 1 and 2");
    let mut one = One::new(&open_cfg(2, 0, 1));
    one.scene(&[holo(0.0, 0.0), holo(1.0, 0.0)], &[target(30.0, 30.0)]);
    one.step_moves(&[[0.0, 0.0]; 2]);
    assert_eq!(one.terms(0)[2], 0.0, "touching (|p_i - p_j| = r_i + r_j) is not overlapping");
}

fn comm_terms(msgs: [[f32; 16]; 3]) -> [f32; 3] {
    let mut one = One::new(&open_cfg(3, 0, 1));
    one.scene(&[holo(0.0, 0.0), holo(5.0, 0.0), holo(10.0, 0.0)], &[target(30.0, 30.0)]);
    let lay = one.params.layout;
    let mut a = vec![0.0; lay.actions_len()];
    for (i, m) in msgs.iter().enumerate() {
        a[i * lay.act_dim + 2..(i + 1) * lay.act_dim].copy_from_slice(m);
    }
    one.step(&a);
    [one.terms(0)[3], one.terms(1)[3], one.terms(2)[3]]
}

#[test]
fn r_comm_is_the_sum_of_one_minus_cos_squared_with_zero_messages_orthogonal() {
    let mut e = [[0.0f32; 16]; 3];
    // All zero: every pair counts as orthogonal, 2 pairs x 1 x w_comm 0.1.
    let t = comm_terms(e);
    assert!(t.iter().all(|&x| (x - 0.2).abs() < 1e-6), "{t:?}");
    // Identical messages: cos² = 1, nothing paid.
    e = [[0.0; 16]; 3];
    for m in &mut e {
        m[0] = 0.7;
    }
    assert!(comm_terms(e).iter().all(|&x| x.abs() < 1e-6));
    // Opposite messages are not diverse either (cos² = 1).
    e[1][0] = -0.7;
    assert!(comm_terms(e).iter().all(|&x| x.abs() < 1e-6));
    // Agent 0 along e0, agent 1 along e1, agent 2 along (e0 + e1)/√2.
    e = [[0.0; 16]; 3];
    e[0][0] = 1.0;
    e[1][1] = 1.0;
    e[2][0] = 0.5;
    e[2][1] = 0.5;
    let t = comm_terms(e);
    assert!((t[0] - 0.1 * (1.0 + 0.5)).abs() < 1e-6, "{t:?}");
    assert!((t[2] - 0.1 * (0.5 + 0.5)).abs() < 1e-6, "{t:?}");
    // A message of norm < 1e-6 is orthogonal to everything.
    e[2] = [0.0; 16];
    e[2][3] = 1e-7;
    let t = comm_terms(e);
    assert!((t[2] - 0.2).abs() < 1e-6 && (t[0] - 0.2).abs() < 1e-6, "{t:?}");
}

#[test]
fn schemes_r1_to_r4_switch_terms_on_in_order_and_terms_sum_to_the_reward() {
    let expect = [
        (RewardScheme::R1, [true, false, false, false]),
        (RewardScheme::R2, [true, true, false, false]),
        (RewardScheme::R3, [true, true, true, false]),
        (RewardScheme::R4, [true, true, true, true]),
    ];
    for (scheme, on) in expect {
        let mut cfg = open_cfg(2, 0, 2);
        cfg.reward.scheme = scheme;
        let mut one = One::new(&cfg);
        // Approaching and covering target 0, overlapping each other, zero messages.
        one.scene(&[moving(holo(1.6, 0.0), -1.0, 0.0), holo(2.3, 0.0)], &[target(0.0, 0.0), target(30.0, 0.0)]);
        one.step_moves(&[[0.0, 0.0]; 2]);
        let t = one.terms(0);
        let raw = [0.1f32, 10.0, -8.0, 0.1];
        for k in 0..4 {
            let want = if on[k] { raw[k] } else { 0.0 };
            assert!((t[k] - want).abs() < 1e-5, "{scheme:?} term {k}: {} vs {want}", t[k]);
        }
        assert!((one.out.reward[0] - t.iter().sum::<f32>()).abs() < 1e-5);
    }
}
