//! The batch's contract with its caller: buffer checks, errors, counters that agree
//! with the per-step outputs.

use sim::scripted::adversarial_actions;
use sim::{EnvConfig, FilterKind, SimError, StepOutput, VecEnv};

#[test]
fn wrong_sized_buffers_and_actions_are_refused_by_name() {
    let mut envs = VecEnv::new(&EnvConfig::default(), 4, 0).unwrap();
    let lay = envs.layout();
    let mut out = StepOutput::new(lay);
    out.reward.pop();
    let actions = vec![0.0; lay.actions_len()];
    let e = envs.step(&actions, out.buffers()).unwrap_err();
    assert!(matches!(e, SimError::Layout(_)));
    assert!(e.to_string().contains("buffer `reward` holds 11 values, the layout needs 12 ([env][agent])"), "{e}");
    let mut out = StepOutput::new(lay);
    let e = envs.step(&actions[1..], out.buffers()).unwrap_err();
    assert!(e.to_string().contains("actions hold 215 values, the layout needs 216"), "{e}");
}

#[test]
fn invalid_configs_and_empty_batches_are_refused() {
    let mut cfg = EnvConfig::default();
    cfg.sensing.n_rays = 0;
    let e = VecEnv::new(&cfg, 4, 0).unwrap_err();
    assert!(e.to_string().contains("env.sensing.n_rays = 0: must be >= 1"), "{e}");
    assert_eq!(VecEnv::new(&EnvConfig::default(), 0, 0).unwrap_err(), SimError::NoEnvs);
}

#[test]
fn nan_actions_count_as_zero_and_never_reach_the_state() {
    let mut envs = VecEnv::new(&EnvConfig::default(), 8, 1).unwrap();
    let mut out = StepOutput::new(envs.layout());
    let actions = vec![f32::NAN; envs.layout().actions_len()];
    for _ in 0..5 {
        envs.step(&actions, out.buffers()).unwrap();
    }
    assert!(out.obs.iter().chain(&out.pos).chain(&out.vel).chain(&out.reward).all(|x| x.is_finite()));
}

#[test]
fn episode_counters_agree_with_the_per_step_outputs() {
    let mut cfg = EnvConfig::default();
    cfg.safety.filter = FilterKind::Braking;
    let n = 64;
    let mut envs = VecEnv::new(&cfg, n, 8).unwrap();
    let lay = envs.layout();
    let mut out = StepOutput::new(lay);
    let mut actions = vec![0.0; lay.actions_len()];
    let a = lay.n_agents;
    let (mut inf, mut int, mut ret) = (vec![0u32; n * a], vec![0u32; n * a], vec![0f64; n * a]);
    let (mut checked, mut seen_infeasible) = (0, 0u32);
    for _ in 0..150 {
        adversarial_actions(&envs, &mut actions);
        envs.step(&actions, out.buffers()).unwrap();
        for k in 0..n * a {
            inf[k] += out.infeasible[k] as u32;
            int[k] += (out.alpha[k] < 1.0) as u32;
            ret[k] += out.reward[k] as f64;
            assert!(out.infeasible[k] == 0 || out.alpha[k] == 0.0, "a fallback reports alpha 0");
        }
        for e in 0..n {
            if out.done[e] == 1 {
                let ep = envs.last_episode(e);
                for i in 0..a {
                    let k = e * a + i;
                    assert_eq!(ep.infeasible[i], inf[k], "env {e} agent {i}: infeasible events");
                    seen_infeasible += inf[k];
                    assert_eq!(ep.interventions[i], int[k], "env {e} agent {i}: interventions");
                    assert!((ep.returns[i] - ret[k]).abs() < 1e-3, "env {e} agent {i}: return");
                    let by_term: f64 = ep.returns_per_term[i].iter().sum();
                    assert!((by_term - ep.returns[i]).abs() < 1e-9);
                    (inf[k], int[k], ret[k]) = (0, 0, 0.0);
                }
                checked += 1;
            }
        }
    }
    assert!(checked >= n, "every env finished an episode ({checked})");
    assert!(seen_infeasible > 0, "the adversarial script drives the filter to its fallback");
}
