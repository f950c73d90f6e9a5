//! Evaluation as the paper runs it: what it reports is what the simulator counted, and the
//! baselines rank as they should.

use actor::eval::{EvalPolicy, EvalSpec, evaluate};
use shared::config::Config;
use sim::scripted::GreedyPolicy;
use sim::{StepOutput, VecEnv};

fn spec(episodes: usize, steps: usize, seed: u64) -> EvalSpec {
    EvalSpec { episodes, steps, seed }
}

#[test]
fn eval_metrics_equal_the_simulators_own_counters() {
    let cfg = Config::paper();
    let s = spec(40, 100, 5);
    let ev = evaluate(&cfg, EvalPolicy::Greedy, s).unwrap();
    let sum = ev.summary();
    // The same scenes and actions, stepped here: each env's first episode, as the sim
    // counts it in its EpisodeMetrics.
    let mut envs = VecEnv::new(&cfg.env, s.episodes, s.seed).unwrap();
    let mut out = StepOutput::new(envs.layout());
    envs.observe(out.buffers()).unwrap();
    let mut greedy = GreedyPolicy::new(s.seed, 0..s.episodes as u64, &cfg.env);
    let mut actions = vec![0f32; envs.layout().actions_len()];
    let mut first: Vec<Option<sim::EpisodeMetrics>> = vec![None; s.episodes];
    for _ in 0..s.steps {
        greedy.act(&envs, &out.obs, &mut actions);
        envs.step(&actions, out.buffers()).unwrap();
        for (e, f) in first.iter_mut().enumerate() {
            if f.is_none() && out.done[e] == 1 {
                *f = Some(envs.last_episode(e).clone());
            }
        }
    }
    let eps: Vec<_> =
        first.into_iter().enumerate().map(|(e, f)| f.unwrap_or_else(|| envs.episode(e).clone())).collect();
    let n = s.episodes as f64;
    let mean = |f: &dyn Fn(&sim::EpisodeMetrics) -> f64| eps.iter().map(f).sum::<f64>() / n;
    let close = |a: f64, b: f64| (a - b).abs() < 1e-9 * (1.0 + b.abs());
    assert!(close(sum.final_targets_mean, mean(&|m| m.targets_acquired as f64)));
    assert!(close(*sum.targets_mean.last().unwrap(), sum.final_targets_mean));
    assert!(close(sum.collisions_mean, mean(&|m| m.collisions as f64)));
    assert!(close(sum.episode_length_mean, mean(&|m| m.length as f64)));
    for (i, a) in sum.agents.iter().enumerate() {
        assert!(close(a.return_mean, mean(&|m| m.returns[i])), "agent {i} return");
        assert!(close(a.interventions, mean(&|m| m.interventions[i] as f64)), "agent {i} interventions");
        assert!(close(a.infeasible, mean(&|m| m.infeasible[i] as f64)), "agent {i} infeasible");
        assert!(close(a.collisions, mean(&|m| m.collisions_per_agent[i] as f64)), "agent {i} collisions");
        // Per-agent discovery ends at each agent's acquisitions.
        assert!(close(*sum.discovery_mean.last().unwrap().get(i).unwrap(), mean(&|m| m.targets_per_agent[i] as f64)));
    }
    // The PMF is a distribution whose mean is the final count.
    let pmf = &sum.final_targets_pmf;
    assert!(close(pmf.iter().sum::<f64>(), 1.0));
    assert!(close(pmf.iter().enumerate().map(|(k, p)| k as f64 * p).sum::<f64>(), sum.final_targets_mean));
    // Counts never decrease over time.
    assert!(sum.targets_mean.windows(2).all(|w| w[1] >= w[0]));
    let min = eps.iter().map(|m| m.min_pair_distance).fold(f64::INFINITY, f64::min);
    assert_eq!(sum.min_pair_distance, Some(min));
}

#[test]
fn greedy_acquires_more_targets_than_random_on_the_same_scenes() {
    let cfg = Config::paper();
    let s = spec(100, 100, 11);
    let greedy = evaluate(&cfg, EvalPolicy::Greedy, s).unwrap().summary();
    let random = evaluate(&cfg, EvalPolicy::Random, s).unwrap().summary();
    assert!(
        greedy.final_targets_mean > random.final_targets_mean + 0.5,
        "greedy {} vs random {}",
        greedy.final_targets_mean,
        random.final_targets_mean
    );
}

#[test]
fn evaluation_refuses_nothing_to_do_and_episodes_longer_than_the_env() {
    let cfg = Config::paper();
    let e = evaluate(&cfg, EvalPolicy::Random, spec(0, 10, 0)).unwrap_err().to_string();
    assert!(e.contains("--episodes 0"), "{e}");
    let e = evaluate(&cfg, EvalPolicy::Random, spec(2, 500, 0)).unwrap_err().to_string();
    assert!(e.contains("exceeds env.max_steps = 100") && e.contains("--set env.max_steps=500"), "{e}");
}
