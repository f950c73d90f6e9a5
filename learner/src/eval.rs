//! `skein eval`: the paper's evaluation protocol on a trained run, or on the random and
//! greedy baselines; writes `eval/<name>/` (metrics.json, host.json, CSVs and a trained
//! policy's entropy.json), draws the evaluation figures into the run's `figures/`, and
//! prints a summary table.

use crate::algo::mappo::Mappo;
use crate::plots::figures;
use crate::run::checkpoint;
use crate::run::run_dir::write_atomic;
use actor::eval::{EvalPolicy, EvalSpec, EvalSummary, Evaluation, evaluate};
use anyhow::{Context, bail};
use serde::Serialize;
use shared::config::Config;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

/// Which policy acts.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum PolicyChoice {
    /// The run's trained policy, deterministic (a = tanh(μ)).
    Trained,
    /// Uniform random actions.
    Random,
    /// Head for the nearest target the lidar sees, otherwise explore.
    Greedy,
}

/// Options of `skein eval`.
#[derive(Debug, Clone, clap::Args)]
pub struct EvalArgs {
    /// A run directory (its newest checkpoint) or one checkpoint directory. Optional for
    /// `--policy random|greedy` (then the envs of --config, or of the paper).
    pub target: Option<PathBuf>,
    /// Fresh envs, one episode each.
    #[arg(long, default_value_t = DEFAULT_EPISODES)]
    pub episodes: usize,
    /// Steps per episode at most (default: the paper's 100, or the run's env.max_steps
    /// where that is shorter; an explicit value above env.max_steps is refused).
    #[arg(long)]
    pub steps: Option<usize>,
    /// Seed of the evaluation envs (default: 1000003 + train.seed, scenes training never saw).
    #[arg(long)]
    pub seed: Option<u64>,
    /// Who acts.
    #[arg(long, value_enum, default_value = "trained")]
    pub policy: PolicyChoice,
    /// Override a config field for the evaluation, e.g. --set env.safety.filter=off.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub sets: Vec<String>,
    /// Name of the results directory `eval/<name>` (default: policy, seed and overrides).
    #[arg(long)]
    pub name: Option<String>,
    /// Config of the envs when no run is given (random and greedy only).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Where `eval/` goes when no run is given (default: the current directory).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Print metrics.json to stdout instead of the table.
    #[arg(long)]
    pub json: bool,
}

/// What a target path is.
pub struct Located {
    /// The run directory.
    pub run_dir: PathBuf,
    /// The checkpoint.
    pub checkpoint: PathBuf,
}

/// A run directory (newest checkpoint) or a checkpoint directory.
pub fn locate(target: &Path) -> anyhow::Result<Located> {
    if target.join("meta.json").is_file() {
        let run_dir = match target.parent() {
            Some(p) if p.file_name().is_some_and(|n| n == "checkpoints") => p.parent().unwrap_or(p).to_path_buf(),
            _ => target.to_path_buf(),
        };
        return Ok(Located { run_dir, checkpoint: target.to_path_buf() });
    }
    let ckpts = target.join("checkpoints");
    if ckpts.is_dir() {
        let Some(checkpoint) = checkpoint::latest(&ckpts)? else {
            bail!("{} holds no checkpoint yet (train first, or wait for the first one)", ckpts.display());
        };
        return Ok(Located { run_dir: target.to_path_buf(), checkpoint });
    }
    bail!("{} is neither a run directory (with checkpoints/) nor a checkpoint (with meta.json)", target.display())
}

/// metrics.json: the summary and where it came from.
#[derive(Debug, Serialize)]
pub struct EvalReport {
    /// The checkpoint evaluated (trained policy).
    pub checkpoint: Option<String>,
    /// Its iteration.
    pub iteration: Option<u64>,
    /// `env.safety.filter` during the evaluation.
    pub filter: String,
    /// `env.reward.scheme`.
    pub scheme: String,
    /// The overrides given.
    pub sets: Vec<String>,
    /// Everything measured.
    #[serde(flatten)]
    pub summary: EvalSummary,
}

/// Runs `skein eval`; returns the results directory and the report.
/// What `skein eval` and `skein render` act with: the run's checkpoint (if one was
/// named), its config with `--set` applied (else `--config` or the paper's), its meta,
/// and the trained networks when the policy is `trained`.
pub struct Loaded {
    /// The run and checkpoint named.
    pub located: Option<Located>,
    /// The resolved config.
    pub cfg: Config,
    /// The checkpoint's meta.json.
    pub meta: Option<checkpoint::CheckpointMeta>,
    /// The trained networks (policy `trained`).
    pub mappo: Option<Mappo>,
}

impl Loaded {
    /// Who acts.
    pub fn policy(&self, choice: PolicyChoice) -> EvalPolicy<'_> {
        match (&self.mappo, choice) {
            (Some(m), _) => EvalPolicy::Trained(m.policy()),
            (None, PolicyChoice::Random) => EvalPolicy::Random,
            (None, _) => EvalPolicy::Greedy,
        }
    }
}

/// Finds the checkpoint of `target`, resolves the config and loads the networks for
/// `choice`; `command` names the subcommand in the errors.
pub fn load_policy(
    target: Option<&Path>,
    config: Option<&Path>,
    sets: &[String],
    choice: PolicyChoice,
    command: &str,
) -> anyhow::Result<Loaded> {
    let located = target.map(locate).transpose()?;
    if choice == PolicyChoice::Trained && located.is_none() {
        crate::usage_bail!("--policy trained needs a run directory or a checkpoint: `skein {command} RUN_DIR`");
    }
    if located.is_some() && config.is_some() {
        crate::usage_bail!("give either a run (its own config is used) or --config, not both");
    }
    let (cfg, meta) = match &located {
        Some(l) => {
            let meta = checkpoint::read_meta(&l.checkpoint)?;
            let origin = format!("{} (meta.json)", l.checkpoint.display());
            (Config::from_run_toml_with(&meta.config_toml, &origin, sets)?, Some(meta))
        }
        None => (Config::resolve(config, sets)?, None),
    };
    let mappo = match (&located, choice) {
        (Some(l), PolicyChoice::Trained) => {
            let mut m = Mappo::new(&cfg)?;
            checkpoint::load_policy(&l.checkpoint, &mut m)?;
            Some(m)
        }
        _ => None,
    };
    Ok(Loaded { located, cfg, meta, mappo })
}

pub fn run(args: &EvalArgs) -> anyhow::Result<(PathBuf, EvalReport)> {
    if let Some(name) = &args.name {
        check_name(name)?;
    }
    let loaded = load_policy(args.target.as_deref(), args.config.as_deref(), &args.sets, args.policy, "eval")?;
    let Loaded { located, cfg, meta, mappo } = &loaded;
    let spec = EvalSpec {
        episodes: args.episodes,
        steps: default_steps(args.steps, cfg),
        seed: args.seed.unwrap_or(1_000_003 + cfg.train.seed),
    };
    let policy = loaded.policy(args.policy);
    let evaluation = evaluate(cfg, policy, spec)?;
    let iteration = meta.as_ref().filter(|_| mappo.is_some()).map(|m| m.iteration);
    let protocol = EvalSpec { episodes: DEFAULT_EPISODES, steps: default_steps(None, cfg), seed: spec.seed };
    let name = args.name.clone().unwrap_or_else(|| default_name(policy.name(), iteration, spec, protocol, &args.sets));
    let root = match (&located, &args.out) {
        (_, Some(o)) => o.clone(),
        (Some(l), None) => l.run_dir.clone(),
        (None, None) => PathBuf::from("."),
    };
    let dir = root.join("eval").join(&name);
    let report = EvalReport {
        checkpoint: located.as_ref().filter(|_| mappo.is_some()).map(|l| l.checkpoint.display().to_string()),
        iteration,
        filter: format!("{:?}", cfg.env.safety.filter).to_lowercase(),
        scheme: format!("{:?}", cfg.env.reward.scheme),
        sets: args.sets.clone(),
        summary: evaluation.summary(),
    };
    // The arithmetic of the policy's products on this machine (a baseline has none).
    let products = mappo.as_ref().map(|_| shared::model::dense::kernels::effective_precision(cfg.train.precision));
    write_results(&dir, &evaluation, &report, &crate::host::host_json(products))?;
    figures::eval_figures(&root.join("figures"), &name, &report.summary)?;
    if args.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        print!("{}", table(&report));
        tracing::info!("skein eval: results in {}, figures in {}", dir.display(), root.join("figures").display());
    }
    Ok((dir, report))
}

/// The paper's evaluation horizon, steps.
pub const PAPER_EVAL_STEPS: usize = 100;

/// Steps per evaluation episode: `flag` when given (checked against env.max_steps by the
/// evaluation), else the paper's 100 capped at the config's env.max_steps.
pub fn default_steps(flag: Option<usize>, cfg: &Config) -> usize {
    flag.unwrap_or_else(|| PAPER_EVAL_STEPS.min(cfg.env.max_steps as usize))
}

/// Episodes of an evaluation unless told (the paper's protocol).
pub const DEFAULT_EPISODES: usize = 200;

/// Refuses (a usage error) an evaluation name that is not one plain folder name: it
/// names `eval/<name>/` and the figures `figures/eval-<name>-*`, inside the run.
fn check_name(name: &str) -> anyhow::Result<()> {
    let plain = name.chars().all(|c| c.is_ascii_alphanumeric() || "._=-".contains(c));
    crate::usage_ensure!(
        plain && !name.is_empty() && !name.starts_with('.') && name.len() <= 200,
        "--name {name:?}: one folder name of letters, digits and . _ = - (not starting with '.', at most 200 \
         characters): the results go to <run>/eval/<name>/"
    );
    Ok(())
}

/// The evaluation's folder unless `--name` gives one, so that evaluations of other
/// checkpoints, protocols or overrides do not overwrite each other:
/// `trained-it00000050-seed1000003` (the checkpoint's iteration; `random-seed...` for a
/// baseline), `-20x40` where episodes x steps are not `protocol`'s, then the overrides
/// (`-env.safety.filter=off`).
fn default_name(policy: &str, iteration: Option<u64>, spec: EvalSpec, protocol: EvalSpec, sets: &[String]) -> String {
    let mut name = policy.to_string();
    if let Some(i) = iteration {
        name.push_str(&format!("-it{i:08}"));
    }
    name.push_str(&format!("-seed{}", spec.seed));
    if (spec.episodes, spec.steps) != (protocol.episodes, protocol.steps) {
        name.push_str(&format!("-{}x{}", spec.episodes, spec.steps));
    }
    for s in sets {
        name.push('-');
        name.extend(s.chars().map(|c| if c.is_ascii_alphanumeric() || "._=-".contains(c) { c } else { '_' }));
    }
    name
}

/// Writes metrics.json, the CSVs, `host` (host.json) and a trained policy's entropy.json
/// into `dir` as one set: into a sibling folder first, which then takes `dir`'s place, so
/// a failure part-way (a full disk) leaves the previous evaluation there whole, never a
/// mix of two.
pub fn write_results(dir: &Path, ev: &Evaluation, report: &EvalReport, host: &serde_json::Value) -> anyhow::Result<()> {
    let (Some(parent), Some(name)) = (dir.parent(), dir.file_name()) else {
        anyhow::bail!("{}: not a folder to write an evaluation into", dir.display());
    };
    let name = name.to_string_lossy();
    let pid = std::process::id();
    let (fresh, old) = (parent.join(format!(".{name}.new-{pid}")), parent.join(format!(".{name}.old-{pid}")));
    let _ = std::fs::remove_dir_all(&fresh);
    std::fs::create_dir_all(&fresh).with_context(|| format!("cannot create {}", fresh.display()))?;
    if let Err(e) = write_files(&fresh, ev, report, host) {
        let _ = std::fs::remove_dir_all(&fresh);
        return Err(e);
    }
    let replacing = dir.exists();
    if replacing {
        std::fs::rename(dir, &old).with_context(|| format!("cannot move the previous {} aside", dir.display()))?;
    }
    std::fs::rename(&fresh, dir).with_context(|| format!("cannot write {}", dir.display()))?;
    if replacing {
        std::fs::remove_dir_all(&old).with_context(|| format!("cannot remove {}", old.display()))?;
    }
    Ok(())
}

/// metrics.json, host.json, the CSVs and, for a trained policy, entropy.json (its entropy at
/// the visited states in parts, `actor::policy_entropy`) of an evaluation.
fn write_files(dir: &Path, ev: &Evaluation, report: &EvalReport, host: &serde_json::Value) -> anyhow::Result<()> {
    let s = &report.summary;
    write_atomic(&dir.join("metrics.json"), &serde_json::to_string_pretty(report)?)?;
    write_atomic(&dir.join("host.json"), &serde_json::to_string_pretty(host)?)?;
    if let Some(parts) = &ev.entropy {
        write_atomic(&dir.join("entropy.json"), &serde_json::to_string_pretty(parts)?)?;
    }
    let mut t = String::from("step,mean,std\n");
    for (k, (m, d)) in s.targets_mean.iter().zip(&s.targets_std).enumerate() {
        let _ = writeln!(t, "{},{m},{d}", k + 1);
    }
    write_atomic(&dir.join("targets_over_time.csv"), &t)?;
    let mut p = String::from("targets,probability\n");
    for (k, v) in s.final_targets_pmf.iter().enumerate() {
        let _ = writeln!(p, "{k},{v}");
    }
    write_atomic(&dir.join("final_targets_pmf.csv"), &p)?;
    let n = ev.kinds.len();
    let mut d = String::from("step");
    for i in 0..n {
        let _ = write!(d, ",agent_{i}_{}", actor::eval::kind_name(ev.kinds[i]));
    }
    d.push('\n');
    for (k, row) in s.discovery_mean.iter().enumerate() {
        let _ = write!(d, "{}", k + 1);
        for v in row {
            let _ = write!(d, ",{v}");
        }
        d.push('\n');
    }
    write_atomic(&dir.join("discovery.csv"), &d)?;
    let mut a = String::from(
        "agent,kind,return,return_dist,return_goal,return_coll,return_comm,targets,collisions,filter_interventions,infeasible,invalid_actions\n",
    );
    for g in &s.agents {
        let r = g.return_terms;
        let _ = writeln!(
            a,
            "{},{},{},{},{},{},{},{},{},{},{},{}",
            g.agent,
            g.kind,
            g.return_mean,
            r[0],
            r[1],
            r[2],
            r[3],
            g.targets,
            g.collisions,
            g.interventions,
            g.infeasible,
            g.invalid_actions
        );
    }
    write_atomic(&dir.join("agents.csv"), &a)?;
    let mut e = String::from("env,length,terminated,targets,return_mean,collisions,interventions,min_pair_distance\n");
    for (k, m) in ev.episodes.iter().enumerate() {
        let ret = m.returns.iter().sum::<f64>() / m.returns.len().max(1) as f64;
        let mind = if m.min_pair_distance.is_finite() { m.min_pair_distance.to_string() } else { String::new() };
        let _ = writeln!(
            e,
            "{k},{},{},{},{ret},{},{},{mind}",
            m.length,
            m.terminated,
            m.targets_acquired,
            m.collisions,
            m.interventions.iter().sum::<u32>()
        );
    }
    write_atomic(&dir.join("episodes.csv"), &e)?;
    Ok(())
}

/// The short table `skein eval` prints.
pub fn table(r: &EvalReport) -> String {
    let s = &r.summary;
    let mut t = String::new();
    let _ = writeln!(
        t,
        "policy {} ({}), {} episodes x {} steps, seed {}, filter {}, scheme {}: {:.2} s",
        s.policy,
        r.iteration.map_or("untrained".to_string(), |i| format!("iteration {i}")),
        s.spec.episodes,
        s.spec.steps,
        s.spec.seed,
        r.filter,
        r.scheme,
        s.seconds
    );
    let _ = writeln!(
        t,
        "targets acquired at the end  {:.2} ± {:.2} of {}   all acquired in {:.0}% of episodes",
        s.final_targets_mean,
        s.final_targets_std,
        s.n_targets,
        100.0 * s.terminated_fraction
    );
    let _ = writeln!(
        t,
        "collisions per episode       {:.2}   episodes with a collision {:.0}%   min pair distance {}",
        s.collisions_mean,
        100.0 * s.collision_episode_fraction,
        s.min_pair_distance.map_or("-".into(), |d| format!("{d:.2} m"))
    );
    let invalid: f64 = s.agents.iter().map(|g| g.invalid_actions).sum();
    if invalid > 0.0 {
        let _ = writeln!(
            t,
            "invalid actions per episode  {invalid:.2}   (non-finite policy outputs, replaced by zero; per agent in agents.csv)"
        );
    }
    let _ = writeln!(
        t,
        "{:<6} {:<11} {:>8} {:>8} {:>8} {:>8} {:>8} {:>8} {:>11} {:>10}",
        "agent", "kind", "return", "dist", "goal", "coll", "comm", "targets", "collisions", "filter"
    );
    for g in &s.agents {
        let _ = writeln!(
            t,
            "{:<6} {:<11} {:>8.2} {:>8.2} {:>8.2} {:>8.2} {:>8.2} {:>8.2} {:>11.2} {:>10.2}",
            g.agent,
            g.kind,
            g.return_mean,
            g.return_terms[0],
            g.return_terms[1],
            g.return_terms[2],
            g.return_terms[3],
            g.targets,
            g.collisions,
            g.interventions
        );
    }
    t
}
