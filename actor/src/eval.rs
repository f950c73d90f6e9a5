//! Policy evaluation, the paper's protocol (Section "Simulation results"): fresh envs of
//! the training scenario, each run for one episode of at most `steps` steps, with the
//! trained policy acting deterministically (a = tanh(μ)), uniform random actions, or the
//! greedy script; every policy goes through the env's safety filter. Everything reported
//! is read off the simulator's own per-episode counters (`sim::EpisodeMetrics`), step by
//! step.

use crate::episode_stats::EpisodeStats;
use crate::policy_entropy::{EntropyMeter, KindEntropy};
use serde::Serialize;
use shared::config::Config;
use shared::model::Features;
use shared::model::dense::kernels::tanh;
use shared::model::dense::{BlockedPolicyWork, PolicyInput, PolicyRef};
use shared::model::features::GraphArrays;
use sim::scripted::{GreedyPolicy, RandomPolicy};
use sim::{AgentKind, EpisodeMetrics, SimError, StepOutput, VecEnv};
use std::time::Instant;

/// Who acts.
#[derive(Clone, Copy)]
pub enum EvalPolicy<'a> {
    /// The trained policy, deterministic: a = tanh(μ).
    Trained(PolicyRef<'a>),
    /// Every action entry uniform in [-1, 1].
    Random,
    /// `sim::scripted::GreedyPolicy`.
    Greedy,
}

impl EvalPolicy<'_> {
    /// Its name on the command line and in reports.
    pub fn name(&self) -> &'static str {
        match self {
            EvalPolicy::Trained(_) => "trained",
            EvalPolicy::Random => "random",
            EvalPolicy::Greedy => "greedy",
        }
    }
}

/// How many envs, for how long, from which seed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct EvalSpec {
    /// Envs (one episode each).
    pub episodes: usize,
    /// Steps per episode at most (an episode that acquires every target ends sooner).
    pub steps: usize,
    /// Seed of the envs' spawns and of the random policy: env k draws from stream k of
    /// this seed, so the same seed gives the same scenes to every policy.
    pub seed: u64,
}

/// What went wrong.
#[derive(Debug, thiserror::Error)]
pub enum EvalError {
    /// Nothing to do.
    #[error("--episodes {episodes} --steps {steps}: both must be >= 1")]
    Empty { episodes: usize, steps: usize },
    /// Longer than the env's episodes.
    #[error(
        "--steps {steps} exceeds env.max_steps = {max_steps} (episodes end there; raise it with --set env.max_steps={steps})"
    )]
    TooLong { steps: usize, max_steps: u32 },
    /// The policy does not fit the envs.
    #[error("the policy acts for {got} action entries per agent, the envs take {expected}")]
    ActDim { got: usize, expected: usize },
    /// The simulator refused.
    #[error(transparent)]
    Sim(#[from] SimError),
    /// Ctrl-C or SIGTERM came (`shared::services::install_stop_handler`).
    #[error("interrupted (Ctrl-C or SIGTERM) at step {step} of {steps}: no results written")]
    Interrupted { step: usize, steps: usize },
}

/// One evaluation's raw record: per env and step, read off the sim.
#[derive(Debug, Clone)]
pub struct Evaluation {
    /// The policy's name.
    pub policy: &'static str,
    /// What was run.
    pub spec: EvalSpec,
    /// Agent kinds, by id.
    pub kinds: Vec<AgentKind>,
    /// Targets per episode, n_t.
    pub n_targets: usize,
    /// Targets acquired by the end of step t + 1, `[env][t]` (held after the episode ends).
    pub targets_by_step: Vec<u32>,
    /// Targets each agent acquired by the end of step t + 1, `[env][t][agent]`.
    pub discovery: Vec<u32>,
    /// Each env's episode, cut at `spec.steps`.
    pub episodes: Vec<EpisodeMetrics>,
    /// The trained policy's entropy at the states visited, in parts (None for the
    /// baselines).
    pub entropy: Option<Vec<KindEntropy>>,
    /// Wall-clock seconds of the rollout.
    pub seconds: f64,
}

/// Runs `policy` on `spec.episodes` fresh envs of `cfg.env`, calling `on_step(t, envs,
/// out)` after every step (for rendering).
pub fn evaluate_with(
    cfg: &Config,
    policy: EvalPolicy<'_>,
    spec: EvalSpec,
    mut on_step: impl FnMut(usize, &VecEnv, &StepOutput),
) -> Result<Evaluation, EvalError> {
    let (e, steps) = (spec.episodes, spec.steps);
    if e == 0 || steps == 0 {
        return Err(EvalError::Empty { episodes: e, steps });
    }
    if steps > cfg.env.max_steps as usize {
        return Err(EvalError::TooLong { steps, max_steps: cfg.env.max_steps });
    }
    let t0 = Instant::now();
    let mut envs = VecEnv::new(&cfg.env, e, spec.seed)?;
    let lay = envs.layout();
    if let EvalPolicy::Trained(p) = policy
        && p.net.act_dim() != lay.act_dim
    {
        return Err(EvalError::ActDim { got: p.net.act_dim(), expected: lay.act_dim });
    }
    let n = lay.n_agents;
    let kinds: Vec<AgentKind> = envs.env(0).agents().iter().map(|a| a.kind).collect();
    let n_targets = cfg.env.targets.n_targets as usize;
    let mut out = StepOutput::new(lay);
    envs.observe(out.buffers())?;
    let mut actions = vec![0f32; lay.actions_len()];
    let features = Features::new(&cfg.env);
    let (mut graph, mut work) = (GraphArrays::default(), BlockedPolicyWork::default());
    let mut random = RandomPolicy::for_vec_env(spec.seed, &envs);
    let mut greedy = GreedyPolicy::new(spec.seed, 0..e as u64, &cfg.env);
    let mut targets_by_step = vec![0u32; e * steps];
    let mut discovery = vec![0u32; e * steps * n];
    let mut finished: Vec<Option<EpisodeMetrics>> = vec![None; e];
    let mut entropy =
        matches!(policy, EvalPolicy::Trained(_)).then(|| EntropyMeter::new(spec.seed, e, kinds.clone(), lay.act_dim));
    for t in 0..steps {
        if shared::services::stop_requested() {
            return Err(EvalError::Interrupted { step: t, steps });
        }
        match policy {
            EvalPolicy::Trained(p) => {
                features.build_into(e, &out.obs, &out.pos, &out.vel, &out.adjacency, &out.agent_type, &mut graph);
                let input = PolicyInput { frames: e, nodes: &graph.nodes, edges: &graph.edges, mask: &graph.mask };
                p.net.forward_blocked(p.params, &input, cfg.train.inference_block, &mut work);
                for (a, &m) in actions.iter_mut().zip(&work.loc) {
                    *a = tanh(m);
                }
                if let Some(meter) = entropy.as_mut() {
                    meter.add_step(&work.loc, &work.scale, |env| finished[env].is_none());
                }
            }
            EvalPolicy::Random => random.act(&mut actions),
            EvalPolicy::Greedy => greedy.act(&envs, &out.obs, &mut actions),
        }
        envs.step(&actions, out.buffers())?;
        on_step(t, &envs, &out);
        for env in 0..e {
            if finished[env].is_none() && out.done[env] == 1 {
                finished[env] = Some(envs.last_episode(env).clone());
            }
            let m = finished[env].as_ref().unwrap_or_else(|| envs.episode(env));
            targets_by_step[env * steps + t] = m.targets_acquired;
            discovery[(env * steps + t) * n..(env * steps + t + 1) * n].copy_from_slice(&m.targets_per_agent);
        }
    }
    let episodes =
        finished.into_iter().enumerate().map(|(k, m)| m.unwrap_or_else(|| envs.episode(k).clone())).collect();
    Ok(Evaluation {
        policy: policy.name(),
        spec,
        kinds,
        n_targets,
        targets_by_step,
        discovery,
        episodes,
        entropy: entropy.map(|m| m.parts()),
        seconds: t0.elapsed().as_secs_f64(),
    })
}

/// [`evaluate_with`] without a per-step callback.
pub fn evaluate(cfg: &Config, policy: EvalPolicy<'_>, spec: EvalSpec) -> Result<Evaluation, EvalError> {
    evaluate_with(cfg, policy, spec, |_, _, _| {})
}

/// Mean and standard deviation (population) of `xs`.
pub fn mean_std(xs: impl Iterator<Item = f64> + Clone) -> (f64, f64) {
    let n = xs.clone().count().max(1) as f64;
    let m = xs.clone().sum::<f64>() / n;
    let v = xs.map(|x| (x - m) * (x - m)).sum::<f64>() / n;
    (m, v.sqrt())
}

/// Half-width of the normal 95% confidence interval of a mean: 1.96 σ / √n.
pub fn ci95(std: f64, n: usize) -> f64 {
    1.96 * std / (n.max(1) as f64).sqrt()
}

/// Per-agent results, means over episodes.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct AgentSummary {
    /// Agent id.
    pub agent: usize,
    /// "holonomic" or "diff_drive".
    pub kind: &'static str,
    /// Mean return.
    pub return_mean: f64,
    /// Mean return per term [dist, goal, coll, comm].
    pub return_terms: [f64; 4],
    /// Mean targets acquired (as the first covering agent).
    pub targets: f64,
    /// Mean steps spent overlapping another agent.
    pub collisions: f64,
    /// Mean steps its filter scaled the action down.
    pub interventions: f64,
    /// Mean steps no scale was feasible (fallback).
    pub infeasible: f64,
    /// Mean steps its action was not finite (replaced by zero).
    pub invalid_actions: f64,
}

/// The aggregate of an [`Evaluation`]: what `metrics.json` holds.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct EvalSummary {
    /// The policy's name.
    pub policy: &'static str,
    /// What was run.
    pub spec: EvalSpec,
    /// n_t.
    pub n_targets: usize,
    /// Mean over envs of the targets acquired by each step (index t: after step t + 1).
    pub targets_mean: Vec<f64>,
    /// Their standard deviation.
    pub targets_std: Vec<f64>,
    /// Targets acquired at the final step: mean and standard deviation.
    pub final_targets_mean: f64,
    /// Standard deviation of the final count.
    pub final_targets_std: f64,
    /// P(final count = k), k = 0..=n_t.
    pub final_targets_pmf: Vec<f64>,
    /// Mean over envs of each agent's targets by each step, `[t][agent]`.
    pub discovery_mean: Vec<Vec<f64>>,
    /// Mean return per agent averaged over agents (the team's mean return).
    pub return_mean: f64,
    /// Standard deviation over episodes of the team's mean return.
    pub return_std: f64,
    /// Per agent.
    pub agents: Vec<AgentSummary>,
    /// Mean collisions (overlapping pairs, summed over steps) per episode.
    pub collisions_mean: f64,
    /// Standard deviation over episodes of the collisions.
    pub collisions_std: f64,
    /// Mean filter interventions per episode (all agents).
    pub interventions_mean: f64,
    /// Their standard deviation over episodes.
    pub interventions_std: f64,
    /// Fraction of episodes with at least one collision.
    pub collision_episode_fraction: f64,
    /// Smallest centre distance between two agents over every episode, m (null with one agent).
    pub min_pair_distance: Option<f64>,
    /// Mean over episodes of each episode's smallest pair distance, m.
    pub min_pair_distance_mean: Option<f64>,
    /// Episodes that acquired every target.
    pub terminated_fraction: f64,
    /// Mean episode length, steps.
    pub episode_length_mean: f64,
    /// Seconds the rollout took.
    pub seconds: f64,
}

impl Evaluation {
    /// The aggregates.
    pub fn summary(&self) -> EvalSummary {
        let (e, steps, n) = (self.spec.episodes, self.spec.steps, self.kinds.len());
        let col = |t: usize| (0..e).map(move |env| self.targets_by_step[env * steps + t] as f64);
        let (targets_mean, targets_std): (Vec<f64>, Vec<f64>) = (0..steps).map(|t| mean_std(col(t))).unzip();
        let (final_targets_mean, final_targets_std) = mean_std(col(steps - 1));
        let mut pmf = vec![0.0; self.n_targets + 1];
        for env in 0..e {
            let k = (self.targets_by_step[env * steps + steps - 1] as usize).min(self.n_targets);
            pmf[k] += 1.0 / e as f64;
        }
        let discovery_mean = (0..steps)
            .map(|t| {
                (0..n)
                    .map(|i| (0..e).map(|env| self.discovery[(env * steps + t) * n + i] as f64).sum::<f64>() / e as f64)
                    .collect()
            })
            .collect();
        let per = |f: &dyn Fn(&EpisodeMetrics) -> f64| self.episodes.iter().map(f).sum::<f64>() / e as f64;
        let agents = (0..n)
            .map(|i| AgentSummary {
                agent: i,
                kind: kind_name(self.kinds[i]),
                return_mean: per(&|m| m.returns[i]),
                return_terms: std::array::from_fn(|k| per(&|m| m.returns_per_term[i][k])),
                targets: per(&|m| m.targets_per_agent[i] as f64),
                collisions: per(&|m| m.collisions_per_agent[i] as f64),
                interventions: per(&|m| m.interventions[i] as f64),
                infeasible: per(&|m| m.infeasible[i] as f64),
                invalid_actions: per(&|m| m.invalid_actions[i] as f64),
            })
            .collect::<Vec<_>>();
        let finite = |x: f64| x.is_finite().then_some(x);
        let mins: Vec<f64> = self.episodes.iter().filter_map(|m| finite(m.min_pair_distance)).collect();
        EvalSummary {
            policy: self.policy,
            spec: self.spec,
            n_targets: self.n_targets,
            targets_mean,
            targets_std,
            final_targets_mean,
            final_targets_std,
            final_targets_pmf: pmf,
            discovery_mean,
            return_mean: agents.iter().map(|a| a.return_mean).sum::<f64>() / n.max(1) as f64,
            return_std: mean_std(self.episodes.iter().map(|m| m.returns.iter().sum::<f64>() / n.max(1) as f64)).1,
            agents,
            collisions_std: mean_std(self.episodes.iter().map(|m| m.collisions as f64)).1,
            interventions_mean: per(&|m| m.interventions.iter().sum::<u32>() as f64),
            interventions_std: mean_std(self.episodes.iter().map(|m| m.interventions.iter().sum::<u32>() as f64)).1,
            collisions_mean: per(&|m| m.collisions as f64),
            collision_episode_fraction: per(&|m| f64::from(u8::from(m.collisions > 0))),
            min_pair_distance: mins.iter().copied().reduce(f64::min),
            min_pair_distance_mean: (!mins.is_empty()).then(|| mins.iter().sum::<f64>() / mins.len() as f64),
            terminated_fraction: per(&|m| f64::from(u8::from(m.terminated))),
            episode_length_mean: per(&|m| m.length as f64),
            seconds: self.seconds,
        }
    }

    /// The episodes as the training metrics count them.
    pub fn episode_stats(&self) -> EpisodeStats {
        let mut s = EpisodeStats::default();
        for m in &self.episodes {
            s.add(m, &self.kinds);
        }
        s
    }
}

/// "holonomic" or "diff_drive".
pub fn kind_name(k: AgentKind) -> &'static str {
    match k {
        AgentKind::Holonomic => "holonomic",
        AgentKind::DiffDrive => "diff_drive",
    }
}
