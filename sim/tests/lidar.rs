//! The range sensor on analytic scenes.

mod common;
use common::*;
use std::f64::consts::FRAC_PI_2;

const R_T: f32 = 0.25;

#[test]
fn target_straight_ahead_reads_distance_minus_radius() {
    let mut one = One::new(&open_cfg(1, 0, 1));
    one.scene(&[holo(0.0, 0.0)], &[target(2.0, 0.0)]);
    let o = one.obs(0);
    assert!((o[0] - (2.0 - R_T) / 3.0).abs() < 1e-6, "ray 0 (east) reads (D - r_t) / range: {}", o[0]);
    assert_eq!(o[8], 1.0, "the ray pointing away sees nothing");
    assert_eq!(o[4], 1.0, "the ray pointing north sees nothing");
    // Ray 2 (45°) passes at 2 sin(45°) = 1.41 m from the centre: a miss.
    assert_eq!(o[2], 1.0);
}

#[test]
fn target_beyond_range_reads_max() {
    let mut one = One::new(&open_cfg(1, 0, 1));
    one.scene(&[holo(0.0, 0.0)], &[target(3.3, 0.0)]);
    assert!(one.obs(0)[..16].iter().all(|&r| r == 1.0), "3.3 - 0.25 > 3.0 m: nothing in range");
    one.scene(&[holo(0.0, 0.0)], &[target(3.2, 0.0)]);
    assert!((one.obs(0)[0] - (3.2 - R_T) / 3.0).abs() < 1e-6, "just within range");
}

#[test]
fn diff_drive_rays_turn_with_the_heading_and_use_its_range() {
    let mut one = One::new(&open_cfg(0, 1, 1));
    one.scene(&[diff(0.0, 0.0, FRAC_PI_2)], &[target(0.0, 1.2)]);
    let o = one.obs(0).to_vec();
    assert!((o[0] - (1.2 - R_T) / 1.5).abs() < 1e-6, "ray 0 follows the heading (north): {}", o[0]);
    assert!(o[1..16].iter().all(|&r| r == 1.0));
    one.scene(&[diff(0.0, 0.0, 0.0)], &[target(0.0, 1.2)]);
    let o = one.obs(0);
    assert_eq!(o[0], 1.0, "heading east: ray 0 misses");
    assert!((o[4] - (1.2 - R_T) / 1.5).abs() < 1e-6, "ray 4 (+90° from heading) hits");
    // The diff-drive range is 1.5 m: a target 2 m ahead is unseen.
    one.scene(&[diff(0.0, 0.0, 0.0)], &[target(2.0, 0.0)]);
    assert_eq!(one.obs(0)[0], 1.0);
}

#[test]
fn acquired_targets_are_unseen() {
    let mut one = One::new(&open_cfg(1, 0, 2));
    let mut gone = target(2.0, 0.0);
    gone.acquired = true;
    one.scene(&[holo(0.0, 0.0)], &[gone, target(-30.0, -30.0)]);
    assert!(one.obs(0)[..16].iter().all(|&r| r == 1.0));
    // After covering it in a step, the lidar stops seeing it.
    let mut one = One::new(&open_cfg(1, 0, 2));
    one.scene(&[holo(0.0, 0.0)], &[target(1.0, 0.0), target(-30.0, -30.0)]);
    assert!(one.obs(0)[0] < 1.0);
    one.step_moves(&[[0.0, 0.0]]);
    assert!(one.env.targets()[0].acquired);
    assert!(one.obs(0)[..16].iter().all(|&r| r == 1.0));
}

#[test]
fn nearest_of_two_targets_on_a_ray_wins_and_agents_are_seen_only_when_configured() {
    let mut one = One::new(&open_cfg(2, 0, 2));
    one.scene(&[holo(0.0, 0.0), holo(0.0, 2.0)], &[target(2.5, 0.0), target(1.8, 0.0)]);
    assert!((one.obs(0)[0] - (1.8 - R_T) / 3.0).abs() < 1e-6);
    assert_eq!(one.obs(0)[4], 1.0, "agents are not sensed by default");
    let mut cfg = open_cfg(2, 0, 2);
    cfg.sensing.lidar_senses_agents = true;
    let mut one = One::new(&cfg);
    one.scene(&[holo(0.0, 0.0), holo(0.0, 2.0)], &[target(2.5, 0.0), target(1.8, 0.0)]);
    assert!((one.obs(0)[4] - (2.0 - 0.5) / 3.0).abs() < 1e-6, "the other agent's disc is hit");
}
