//! `skein bench sim`: env-steps per second of the batched simulator under a uniform
//! random policy (as VMAS's baseline script measures its own), with the configured
//! safety filter, on all threads and on one.

use crate::usage::ConfigArgs;
use anyhow::Context;
use serde::Serialize;
use shared::config::Config;
use sim::scripted::RandomPolicy;
use sim::{StepOutput, VecEnv};
use std::time::Instant;

/// Options of `skein bench sim`.
#[derive(Debug, clap::Args)]
pub struct BenchSimArgs {
    /// Envs in the batch.
    #[arg(long, default_value_t = 600)]
    pub envs: usize,
    /// Timed steps per repeat.
    #[arg(long, default_value_t = 2000)]
    pub steps: usize,
    /// Repeats; the median is reported.
    #[arg(long, default_value_t = 3)]
    pub repeats: usize,
    /// Threads of the parallel run (default: all cores).
    #[arg(long)]
    pub threads: Option<usize>,
    #[command(flatten)]
    pub config: ConfigArgs,
    /// Print one JSON object instead of a summary.
    #[arg(long)]
    pub json: bool,
}

#[derive(Debug, Serialize)]
struct BenchSimResult {
    bench: &'static str,
    n_envs: usize,
    n_agents: usize,
    steps: usize,
    repeats: usize,
    threads: usize,
    filter: String,
    /// Env-steps/s of policy + step on `threads` threads (median of repeats).
    env_steps_per_s: f64,
    /// Env-steps/s of the step alone on `threads` threads.
    sim_only_env_steps_per_s: f64,
    /// ns per env-step of policy + step on one thread (median).
    ns_per_env_step_1thread: f64,
    /// ns per env-step of the step alone on one thread.
    sim_only_ns_per_env_step_1thread: f64,
    /// Fraction of agent-steps the filter scaled down, over the parallel runs.
    intervention_rate: f64,
}

struct Timing {
    total_s: f64,
    sim_s: f64,
    interventions: u64,
    agent_steps: u64,
}

fn time_once(cfg: &Config, n_envs: usize, steps: usize, seed: u64) -> anyhow::Result<Timing> {
    let mut envs = VecEnv::new(&cfg.env, n_envs, seed)?;
    let mut out = StepOutput::new(envs.layout());
    envs.observe(out.buffers())?;
    let mut policy = RandomPolicy::for_vec_env(seed, &envs);
    let mut actions = vec![0.0; envs.layout().actions_len()];
    for _ in 0..20 {
        policy.act(&mut actions);
        envs.step(&actions, out.buffers())?;
    }
    let (mut sim_s, mut interventions) = (0.0, 0u64);
    let t0 = Instant::now();
    for _ in 0..steps {
        policy.act(&mut actions);
        let t = Instant::now();
        envs.step(&actions, out.buffers())?;
        sim_s += t.elapsed().as_secs_f64();
        interventions += out.alpha.iter().filter(|a| **a < 1.0).count() as u64;
    }
    Ok(Timing {
        total_s: t0.elapsed().as_secs_f64(),
        sim_s,
        interventions,
        agent_steps: (steps * out.alpha.len()) as u64,
    })
}

/// Median of a non-empty sample.
pub(crate) fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    let n = v.len();
    if n % 2 == 1 { v[n / 2] } else { 0.5 * (v[n / 2 - 1] + v[n / 2]) }
}

/// Runs the benchmark and prints its result.
pub fn run(args: &BenchSimArgs) -> anyhow::Result<()> {
    crate::usage_ensure!(args.envs >= 1, "--envs must be >= 1");
    crate::usage_ensure!(args.steps >= 1, "--steps must be >= 1");
    crate::usage_ensure!(args.repeats >= 1, "--repeats must be >= 1");
    let cfg = args.config.resolve()?;
    let threads = args.threads.unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()));
    crate::usage_ensure!(threads >= 1, "--threads must be >= 1");
    let pool = |n| rayon::ThreadPoolBuilder::new().num_threads(n).build().context("cannot start threads");
    let (many, one) = (pool(threads)?, pool(1)?);
    let frames = (args.envs * args.steps) as f64;
    let steps_1t = args.steps.div_ceil(4).max(1);
    let frames_1t = (args.envs * steps_1t) as f64;
    let (mut par, mut par_sim, mut seq, mut seq_sim) = (vec![], vec![], vec![], vec![]);
    let (mut interventions, mut agent_steps) = (0, 0);
    for r in 0..args.repeats {
        let t = many.install(|| time_once(&cfg, args.envs, args.steps, r as u64))?;
        par.push(frames / t.total_s);
        par_sim.push(frames / t.sim_s);
        interventions += t.interventions;
        agent_steps += t.agent_steps;
        let t = one.install(|| time_once(&cfg, args.envs, steps_1t, r as u64))?;
        seq.push(t.total_s * 1e9 / frames_1t);
        seq_sim.push(t.sim_s * 1e9 / frames_1t);
    }
    let res = BenchSimResult {
        bench: "sim",
        n_envs: args.envs,
        n_agents: cfg.env.n_agents(),
        steps: args.steps,
        repeats: args.repeats,
        threads,
        filter: format!("{:?}", cfg.env.safety.filter).to_lowercase(),
        env_steps_per_s: median(par),
        sim_only_env_steps_per_s: median(par_sim),
        ns_per_env_step_1thread: median(seq),
        sim_only_ns_per_env_step_1thread: median(seq_sim),
        intervention_rate: interventions as f64 / agent_steps.max(1) as f64,
    };
    if args.json {
        println!("{}", serde_json::to_string(&res)?);
    } else {
        println!(
            "sim: {} envs x {} agents, filter {}: {:.0} env-steps/s on {} threads ({:.0} sim only); {:.0} ns/env-step on 1 thread ({:.0} sim only); filter scaled {:.1}% of actions",
            res.n_envs,
            res.n_agents,
            res.filter,
            res.env_steps_per_s,
            res.threads,
            res.sim_only_env_steps_per_s,
            res.ns_per_env_step_1thread,
            res.sim_only_ns_per_env_step_1thread,
            100.0 * res.intervention_rate
        );
    }
    Ok(())
}
