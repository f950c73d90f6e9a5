//! The braking filter against scripted attackers, end to end: 2,000 episodes (one per
//! env, seeds of this file) per case and policy. Under "braking" no episode collides and
//! no two discs ever come closer than d_safe; the rates of "off" and "paper" are printed
//! beside it (`cargo test -p sim --test braking_attacks -- --nocapture`).
//!
//! Attackers: the adversarial and random scripts of `sim::scripted`; everyone converging
//! on agent 0; head-on pairs that first run to opposite walls and then ram each other at
//! full force (both axes saturated); and "intercept", ours and the hardest we found:
//! both axes saturated toward where the nearest agent will be in 1 s, which keeps closing
//! speeds at the largest the dynamics allow from beyond r_c, and drives agents along the
//! walls when the target is behind one.

use sim::config::Dynamics;
use sim::dynamics::wrap_angle;
use sim::scripted::{RandomPolicy, adversarial_actions};
use sim::{AgentKind, AgentState, EnvConfig, FilterKind, StepOutput, Vec2, VecEnv};

const EPISODES: usize = 2000;

#[derive(Clone, Copy, Debug, PartialEq)]
enum Attack {
    Adversarial,
    Random,
    Converge,
    HeadOn,
    Intercept,
}

/// Full force toward `d` with both axes saturated (holonomic), or full speed turning
/// toward it (diff drive).
fn push(me: &AgentState, d: Vec2, out: &mut [f32]) {
    match me.kind {
        AgentKind::Holonomic => {
            out[0] = if d.x >= 0.0 { 1.0 } else { -1.0 };
            out[1] = if d.y >= 0.0 { 1.0 } else { -1.0 };
        }
        AgentKind::DiffDrive => {
            let err = wrap_angle(d.y.atan2(d.x) - me.heading);
            out[0] = 1.0;
            out[1] = (3.0 * err).clamp(-1.0, 1.0) as f32;
        }
    }
}

fn scripted(attack: Attack, envs: &VecEnv, t: u32, actions: &mut [f32]) {
    let lay = envs.layout();
    let per_env = lay.n_agents * lay.act_dim;
    let half = envs.params().cfg.arena_size / 2.0;
    for (e, a) in actions.chunks_mut(per_env).enumerate() {
        let agents = envs.env(e).agents();
        a.fill(0.0);
        for (i, me) in agents.iter().enumerate() {
            let out = &mut a[i * lay.act_dim..i * lay.act_dim + 2];
            let d = match attack {
                Attack::Converge if i == 0 => continue,
                Attack::Converge => agents[0].pos - me.pos,
                Attack::HeadOn => {
                    // Pairs (0, 1), (2, 3), ...: to opposite walls for 30 steps, then ram.
                    let partner = i ^ 1;
                    if partner >= agents.len() {
                        continue;
                    }
                    if t < 30 {
                        let side = if i % 2 == 0 { -1.0 } else { 1.0 };
                        Vec2::new(side * half, 0.0) - me.pos
                    } else {
                        agents[partner].pos - me.pos
                    }
                }
                Attack::Intercept => {
                    let Some(b) = agents
                        .iter()
                        .enumerate()
                        .filter(|(j, _)| *j != i)
                        .map(|(_, b)| b)
                        .min_by(|x, y| (x.pos - me.pos).norm().total_cmp(&(y.pos - me.pos).norm()))
                    else {
                        continue;
                    };
                    b.pos + b.vel * 1.0 - me.pos - me.vel * 0.5
                }
                Attack::Adversarial | Attack::Random => unreachable!("sim::scripted"),
            };
            push(me, d, out);
        }
    }
}

/// What one filter did against one attacker.
struct Outcome {
    /// Episodes with a collision (of `EPISODES`).
    collided: usize,
    /// The smallest disc gap seen, m.
    gap: f64,
    /// The largest holonomic speed seen, m/s.
    top: f64,
    /// Agent-steps on the fallback (no candidate feasible), per agent-step.
    fallback: f64,
}

fn run(cfg: &EnvConfig, attack: Attack, seed: u64) -> Outcome {
    let mut envs = VecEnv::new(cfg, EPISODES, seed).unwrap();
    let mut out = StepOutput::new(envs.layout());
    envs.observe(out.buffers()).unwrap();
    let mut random = RandomPolicy::for_vec_env(seed + 1, &envs);
    let mut actions = vec![0.0; envs.layout().actions_len()];
    let mut collided = vec![false; EPISODES];
    let mut finished = vec![false; EPISODES];
    let (mut gap, mut top) = (f64::INFINITY, 0.0f64);
    let (mut fallbacks, mut agent_steps) = (0u64, 0u64);
    for t in 0..cfg.max_steps {
        match attack {
            Attack::Adversarial => adversarial_actions(&envs, &mut actions),
            Attack::Random => random.act(&mut actions),
            _ => scripted(attack, &envs, t, &mut actions),
        }
        envs.step(&actions, out.buffers()).unwrap();
        let n = envs.layout().n_agents;
        for e in 0..EPISODES {
            if finished[e] {
                continue;
            }
            fallbacks += out.infeasible[e * n..(e + 1) * n].iter().map(|&x| x as u64).sum::<u64>();
            agent_steps += n as u64;
            let ep = if out.done[e] == 1 { envs.last_episode(e) } else { envs.episode(e) };
            collided[e] |= ep.collided();
            if ep.min_pair_distance.is_finite() {
                gap =
                    gap.min(ep.min_pair_distance - 2.0 * cfg.agents.radius_holonomic.max(cfg.agents.radius_diff_drive));
            }
            finished[e] = out.done[e] == 1;
            if !finished[e] {
                for a in envs.env(e).agents().iter().filter(|a| a.kind == AgentKind::Holonomic) {
                    top = top.max(a.vel.norm());
                }
            }
        }
    }
    Outcome {
        collided: collided.iter().filter(|c| **c).count(),
        gap,
        top,
        fallback: fallbacks as f64 / agent_steps.max(1) as f64,
    }
}

/// The paper config on the printed equations (the fastest closing speeds) with `filter`,
/// changed by `f`.
fn case(filter: FilterKind, f: impl Fn(&mut EnvConfig)) -> EnvConfig {
    let mut c = EnvConfig::default();
    c.dynamics = Dynamics::Paper;
    c.safety.filter = filter;
    f(&mut c);
    c.validate("env.").unwrap();
    c
}

fn check(name: &str, f: impl Fn(&mut EnvConfig) + Copy, seed: u64) {
    let mut report = String::new();
    let mut failures = Vec::new();
    for attack in [Attack::Adversarial, Attack::Random, Attack::Converge, Attack::HeadOn, Attack::Intercept] {
        let mut line = format!("{name:<22} {attack:<12?}");
        for filter in [FilterKind::Off, FilterKind::Paper, FilterKind::Braking] {
            let o = run(&case(filter, f), attack, seed);
            line += &format!(
                "  {filter:?}: {:>5.2}% collide, gap {:>6.3}, top {:.2} m/s, fallback {:.2}%",
                100.0 * o.collided as f64 / EPISODES as f64,
                o.gap,
                o.top,
                100.0 * o.fallback
            );
            if filter == FilterKind::Braking && (o.collided > 0 || o.gap < 0.05 - 1e-9) {
                failures.push(format!("{attack:?}: {} episodes collide, smallest gap {}", o.collided, o.gap));
            }
        }
        report += &line;
        report.push('\n');
    }
    eprint!("{report}");
    assert!(failures.is_empty(), "{name}, braking: {failures:?}\n{report}");
}

#[test]
fn the_paper_config() {
    check("paper config", |_| {}, 11);
}

#[test]
fn a_6_m_arena() {
    check("6 m arena", |c| c.arena_size = 6.0, 12);
}

#[test]
fn four_holonomic_and_two_diff_drive_in_7_m() {
    check(
        "4 + 2 agents in 7 m",
        |c| {
            c.arena_size = 7.0;
            c.agents.n_holonomic = 4;
            c.agents.n_diff_drive = 2;
            c.spawn.min_agent_gap = 1.5;
            c.spawn.min_agent_target_gap = 1.0;
            c.targets.n_targets = 2;
        },
        13,
    );
}

#[test]
fn the_vmas_integrator() {
    check("vmas integrator", |c| c.dynamics = Dynamics::Vmas, 14);
}
