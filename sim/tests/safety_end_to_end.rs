//! Safety end to end: 1000 episodes on the same seeds per filter mode, under a scripted
//! adversarial policy and a uniform random one (paper config otherwise).

use sim::config::Dynamics;
use sim::scripted::{RandomPolicy, adversarial_actions};
use sim::{EnvConfig, FilterKind, StepOutput, VecEnv};

const EPISODES: usize = 1000;

#[derive(Clone, Copy, Debug)]
enum Policy {
    Adversarial,
    Random,
}

/// Fraction of first episodes (one per env) with at least one collision, and the total
/// infeasible events.
fn collision_rate(dynamics: Dynamics, filter: FilterKind, policy: Policy) -> (f64, u64) {
    let mut cfg = EnvConfig::default();
    cfg.dynamics = dynamics;
    cfg.safety.filter = filter;
    let mut envs = VecEnv::new(&cfg, EPISODES, 2024).unwrap();
    let mut out = StepOutput::new(envs.layout());
    envs.observe(out.buffers()).unwrap();
    let mut random = RandomPolicy::for_vec_env(99, &envs);
    let mut actions = vec![0.0; envs.layout().actions_len()];
    let mut first: Vec<Option<bool>> = vec![None; EPISODES];
    let mut infeasible = 0u64;
    for _ in 0..cfg.max_steps {
        match policy {
            Policy::Adversarial => adversarial_actions(&envs, &mut actions),
            Policy::Random => random.act(&mut actions),
        }
        envs.step(&actions, out.buffers()).unwrap();
        for e in 0..EPISODES {
            if out.done[e] == 1 && first[e].is_none() {
                let ep = envs.last_episode(e);
                first[e] = Some(ep.collided());
                infeasible += ep.infeasible.iter().map(|&x| x as u64).sum::<u64>();
            }
        }
    }
    assert!(first.iter().all(Option::is_some), "every env ends its first episode by max_steps");
    let collided = first.iter().filter(|c| **c == Some(true)).count();
    (collided as f64 / EPISODES as f64, infeasible)
}

#[test]
fn braking_filter_never_collides_and_paper_filter_beats_no_filter() {
    let mut report = String::new();
    for dynamics in [Dynamics::Paper, Dynamics::Vmas] {
        for policy in [Policy::Adversarial, Policy::Random] {
            let (off, _) = collision_rate(dynamics, FilterKind::Off, policy);
            let (paper, paper_inf) = collision_rate(dynamics, FilterKind::Paper, policy);
            let (braking, braking_inf) = collision_rate(dynamics, FilterKind::Braking, policy);
            report += &format!(
                "{dynamics:?} {policy:?}: episodes with a collision: off {:.1}%, paper {:.1}% ({paper_inf} infeasible), braking {:.1}% ({braking_inf} infeasible)\n",
                100.0 * off,
                100.0 * paper,
                100.0 * braking
            );
            let case = format!("{dynamics:?}, {policy:?}");
            assert_eq!(braking, 0.0, "{case}: the braking filter let episodes collide\n{report}");
            // On VMAS's slower dynamics the paper's one-step check is enough for these
            // policies: it may tie a filter-off run that never collides, never exceed it.
            match dynamics {
                Dynamics::Paper => assert!(paper < off, "{case}: paper {paper} not below off {off}\n{report}"),
                Dynamics::Vmas => assert!(paper <= off, "{case}: paper {paper} above off {off}\n{report}"),
            }
        }
        // Adversarial agents do collide with no filter, whichever the dynamics.
        let (off, _) = collision_rate(dynamics, FilterKind::Off, Policy::Adversarial);
        assert!(off > 0.0, "{dynamics:?}: adversarial agents with no filter never collided\n{report}");
    }
    eprintln!("{report}");
}
