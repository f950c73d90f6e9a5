//! Coverage, acquisition, termination, truncation and auto-reset.

mod common;
use common::*;
use sim::Vec2;

#[test]
fn covering_a_target_acquires_it_and_pays_r_goal_to_every_coverer() {
    let mut one = One::new(&open_cfg(3, 0, 2));
    // Agents 0 and 1 are within ρ_cov = 1.5 of target 0; agent 2 is far.
    one.scene(&[holo(1.0, 0.0), holo(-1.4, 0.0), holo(20.0, 20.0)], &[target(0.0, 0.0), target(-30.0, 30.0)]);
    one.step_moves(&[[0.0, 0.0]; 3]);
    assert!(one.env.targets()[0].acquired && !one.env.targets()[1].acquired);
    assert_eq!(one.terms(0)[1], 10.0);
    assert_eq!(one.terms(1)[1], 10.0, "two agents covering in one step both receive r_goal");
    assert_eq!(one.terms(2)[1], 0.0);
    let ep = one.env.episode();
    assert_eq!(ep.targets_acquired, 1);
    assert_eq!(ep.target_step, vec![Some(1), None]);
    assert_eq!(ep.target_agent, vec![Some(0), None]);
    assert_eq!(one.out.done[0], 0);
    // An acquired target pays no more.
    one.step_moves(&[[0.0, 0.0]; 3]);
    assert_eq!(one.terms(0)[1], 0.0);
}

#[test]
fn coverage_is_inclusive_at_rho_cov() {
    let mut one = One::new(&open_cfg(1, 0, 2));
    one.scene(&[holo(1.5, 0.0)], &[target(0.0, 0.0), target(30.0, 30.0)]);
    one.step_moves(&[[0.0, 0.0]]);
    assert!(one.env.targets()[0].acquired, "|p_i - p_g| <= ρ_cov covers");
    let mut one = One::new(&open_cfg(1, 0, 2));
    one.scene(&[holo(1.5001, 0.0)], &[target(0.0, 0.0), target(30.0, 30.0)]);
    one.step_moves(&[[0.0, 0.0]]);
    assert!(!one.env.targets()[0].acquired);
}

#[test]
fn acquiring_every_target_terminates_and_resets_keeping_the_final_observation() {
    let mut one = One::new(&open_cfg(1, 0, 1));
    one.scene(&[holo(1.0, 0.0)], &[target(0.0, 0.0)]);
    let mut a = vec![0.0f32; one.params.layout.actions_len()];
    a[2] = 0.5; // a message, so the final observation differs from a fresh one
    one.step(&a);
    assert_eq!((one.out.done[0], one.out.terminated[0], one.out.truncated[0]), (1, 1, 0));
    let d = one.params.layout.obs_dim;
    let final_obs = &one.out.final_obs[..d];
    assert_eq!(final_obs[16], 0.5, "the pre-reset observation carries the last message");
    assert!(final_obs[..16].iter().all(|&r| r == 1.0), "the acquired target is gone from the final lidar");
    assert_eq!(&one.out.final_pos[..2], &[1.0, 0.0]);
    assert_eq!(one.obs(0)[16], 0.0, "the new episode starts with zero messages");
    assert_eq!(one.env.t(), 0);
    let last = one.env.last_episode();
    assert!(last.terminated && !last.truncated && last.length == 1 && last.targets_acquired == 1);
    assert_eq!(last.returns[0], 10.0 + 0.0, "r_goal, no distance change at rest");
    assert!(!one.env.targets()[0].acquired, "new targets were spawned");
    // Positions come from the new spawn (the paper arena is 100 m here).
    assert_ne!(one.env.agents()[0].pos, Vec2::new(1.0, 0.0));
}

#[test]
fn max_steps_truncates() {
    let mut cfg = open_cfg(1, 0, 1);
    cfg.max_steps = 5;
    let mut one = One::new(&cfg);
    one.scene(&[holo(0.0, 0.0)], &[target(30.0, 0.0)]);
    for k in 1..=5 {
        one.step_moves(&[[0.0, 0.0]]);
        let expect = (k == 5) as u8;
        assert_eq!((one.out.done[0], one.out.truncated[0], one.out.terminated[0]), (expect, expect, 0), "step {k}");
    }
    let last = one.env.last_episode();
    assert!(last.truncated && !last.terminated && last.length == 5 && last.targets_acquired == 0);
    assert_eq!(one.env.t(), 0);
}

#[test]
fn collisions_and_min_distance_are_counted() {
    let mut one = One::new(&open_cfg(3, 0, 1));
    one.scene(&[holo(0.0, 0.0), holo(0.9, 0.0), holo(10.0, 0.0)], &[target(30.0, 30.0)]);
    one.step_moves(&[[0.0, 0.0]; 3]);
    one.step_moves(&[[0.0, 0.0]; 3]);
    let ep = one.env.episode();
    assert_eq!(ep.collisions, 2, "one overlapping pair for two steps");
    assert_eq!(ep.collisions_per_agent, vec![2, 2, 0]);
    assert!((ep.min_pair_distance - 0.9).abs() < 1e-12);
}

/// NaN and infinite actions are replaced by zero (movement and message) and counted per
/// agent; finite ones outside [-1, 1] are clipped, not counted.
#[test]
fn non_finite_actions_are_counted_and_act_as_zero() {
    let cfg = open_cfg(2, 1, 1);
    let mut one = One::new(&cfg);
    one.scene(&[holo(0.0, 0.0), holo(10.0, 0.0), diff(-10.0, 0.0, 0.0)], &[target(30.0, 30.0)]);
    let lay = one.params.layout;
    let mut a = vec![0.0f32; lay.actions_len()];
    a[0] = f32::NAN; // agent 0's movement
    a[1] = 1.0;
    a[lay.act_dim + 2] = f32::INFINITY; // agent 1's message
    a[lay.act_dim] = 1.0;
    a[2 * lay.act_dim] = 1e30; // agent 2: finite, clipped to full speed
    one.step(&a);
    assert_eq!(one.env.episode().invalid_actions, vec![1, 1, 0]);
    let agents = one.env.agents();
    assert_eq!(agents[0].vel, sim::Vec2::zeros(), "an invalid action moves nothing");
    assert_eq!(agents[1].vel, sim::Vec2::zeros(), "the whole action is replaced, movement too");
    assert_eq!(agents[2].speed, cfg.agents.u_max);
    assert!(one.env.messages()[lay.comm_dim..2 * lay.comm_dim].iter().all(|m| *m == 0.0));
    one.step(&a);
    assert_eq!(one.env.episode().invalid_actions, vec![2, 2, 0]);
}

/// The public single-agent pieces follow the same rule: a non-finite force is no force.
#[test]
fn the_dynamics_and_the_filter_take_a_non_finite_movement_as_zero() {
    let cfg = open_cfg(2, 0, 1);
    let params = sim::env::Params::new(&cfg);
    let (p, v) = params.filter.holo.step(sim::Vec2::zeros(), sim::Vec2::new(1.0, 0.0), sim::Vec2::new(f64::NAN, 0.0));
    assert!(p.iter().chain(v.iter()).all(|x| x.is_finite()));
    assert_eq!(v, params.filter.holo.step(sim::Vec2::zeros(), sim::Vec2::new(1.0, 0.0), sim::Vec2::zeros()).1);
    let agents = [holo(0.0, 0.0), holo(5.0, 0.0)];
    let mut scratch = vec![sim::Vec2::zeros(); 5];
    let o = sim::safety_filter::filter_action(
        &params.filter,
        &agents,
        0,
        0b10,
        sim::Vec2::new(f64::INFINITY, f64::NAN),
        &mut scratch,
    );
    assert_eq!(o.u, sim::Vec2::zeros(), "filter off passes no NaN through");
}

/// With `comm.messages_in_observation = false` the messages are still sent (and paid by
/// r_comm under R4), but no observation carries them: the channel is cut, nothing else.
#[test]
fn a_cut_message_channel_sends_and_pays_messages_but_observes_none() {
    let run = |observed: bool| {
        let mut cfg = open_cfg(2, 0, 1);
        cfg.reward.scheme = sim::RewardScheme::R4;
        cfg.comm.messages_in_observation = observed;
        let mut one = One::new(&cfg);
        one.scene(&[holo(0.0, 0.0), holo(2.0, 0.0)], &[target(30.0, 30.0)]);
        let lay = one.params.layout;
        let mut a = vec![0.0f32; lay.actions_len()];
        a[2] = 0.5; // agent 0's first message entry
        a[lay.act_dim + 3] = -0.25; // agent 1's second: orthogonal to agent 0's
        one.step(&a);
        let (nl, dc) = (lay.n_rays, lay.comm_dim);
        let seen: Vec<Vec<f32>> = (0..2).map(|i| one.obs(i)[nl..nl + dc].to_vec()).collect();
        (seen, one.env.messages().to_vec(), one.terms(0)[3], one.terms(1)[3], dc)
    };
    let (seen, sent, comm0, comm1, dc) = run(false);
    assert!(seen.iter().flatten().all(|m| *m == 0.0), "cut: no observation carries a message, {seen:?}");
    assert_eq!((sent[0], sent[dc + 1]), (0.5, -0.25), "the messages are still sent");
    assert!(comm0 > 0.0 && comm1 > 0.0, "r_comm still pays orthogonal messages: {comm0}, {comm1}");
    let (seen, _, open0, open1, _) = run(true);
    assert_eq!((seen[0][0], seen[1][1]), (0.5, -0.25), "by default each agent observes its last message");
    assert_eq!((open0, open1), (comm0, comm1), "the reward does not depend on the channel");
}
