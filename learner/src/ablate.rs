//! `skein ablate`: the paper's reward ablation. Trains each scheme into `DIR/<scheme>`
//! (a finished run is reused, a shorter one resumed, never silently retrained),
//! evaluates each and the random and greedy baselines with the same seeds, and draws
//! Figs. 2-4 with the paper's colours plus `summary.md`.

use crate::eval::{self, EvalArgs, EvalReport, PolicyChoice};
use crate::plots::ablation::{self, SchemeCurves};
use crate::run::checkpoint;
use crate::run::options::{RunStart, TrainOptions};
use crate::run::train;
use crate::usage::ConfigArgs;
use actor::eval::ci95;
use anyhow::{Context, bail};
use shared::config::Config;
use sim::RewardScheme;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

/// Options of `skein ablate`.
#[derive(Debug, Clone, clap::Args)]
pub struct AblateArgs {
    /// Reward schemes, comma-separated.
    #[arg(long, value_delimiter = ',', default_value = "R1,R2,R3,R4", value_parser = parse_scheme)]
    pub schemes: Vec<RewardScheme>,
    /// Training iterations per scheme (default: train.iterations of the config).
    #[arg(long)]
    pub iterations: Option<u64>,
    /// Worker processes per training (default as `skein train`).
    #[arg(long)]
    pub workers: Option<usize>,
    /// Output directory: one run per scheme, figures/, summary.md.
    #[arg(long, default_value = "ablation")]
    pub out: PathBuf,
    /// The base config of every run (its reward scheme is each run's own).
    #[command(flatten)]
    pub config: ConfigArgs,
    /// Evaluation envs per scheme.
    #[arg(long, default_value_t = 200)]
    pub episodes: usize,
    /// Evaluation steps per episode (default: 100, or env.max_steps where shorter).
    #[arg(long)]
    pub steps: Option<usize>,
    /// Another ablation's folder (a `skein ablate --out` with evaluated runs): Figs. 2-4
    /// of its runs are drawn beside this one's, each pair on the same axes, into
    /// `figures/beside-<its name>/` (its files are read, not evaluated again).
    #[arg(long, value_name = "DIR")]
    pub beside: Option<PathBuf>,
}

/// One scheme's (or baseline's) results.
struct Entry {
    label: String,
    run_dir: Option<PathBuf>,
    iterations: Option<u64>,
    report: EvalReport,
}

/// How a scheme's run directory is brought to `iterations`.
#[derive(Debug, PartialEq, Eq)]
pub enum Plan {
    /// Train from scratch.
    Train,
    /// Continue from the checkpoint of this iteration.
    Resume(u64),
    /// Done already (its checkpoint's iteration).
    Reuse(u64),
}

/// A `--schemes` entry: R1, R2, R3 or R4.
fn parse_scheme(s: &str) -> Result<RewardScheme, String> {
    match s {
        "R1" => Ok(RewardScheme::R1),
        "R2" => Ok(RewardScheme::R2),
        "R3" => Ok(RewardScheme::R3),
        "R4" => Ok(RewardScheme::R4),
        _ => Err(format!("unknown scheme {s:?} (expected R1, R2, R3 or R4)")),
    }
}

/// Config keys that set how a run computes or keeps its results, not what it learns: a
/// run trained with other values is still the scheme's run under `base` (R1 of the
/// committed reproduction ran f32 products, the others bf16).
const BOOKKEEPING_KEYS: [&str; 8] = [
    "train.iterations",
    "train.checkpoint_every",
    "train.keep_checkpoints",
    "train.learner_threads",
    "train.learner_shards",
    "train.inference_block",
    "train.worker_timeout_s",
    "train.precision",
];

/// What to do with `run_dir` for `scheme` and `iterations` under the ablation's `base`
/// config; refuses a directory that holds another scheme's run, a run of another config
/// (any key but the scheme and [`BOOKKEEPING_KEYS`], named with both values), or a run
/// without any checkpoint.
pub fn plan_run(run_dir: &Path, base: &Config, scheme: RewardScheme, iterations: u64) -> anyhow::Result<Plan> {
    if !run_dir.exists() {
        return Ok(Plan::Train);
    }
    let cfg_path = run_dir.join("config.toml");
    // As a resume reads it: a run written before `train.precision` existed ran f32.
    let cfg = Config::load_run(&cfg_path).with_context(|| {
        format!("{} exists but is not a skein run: remove it or choose another --out", run_dir.display())
    })?;
    let have = cfg.env.reward.scheme;
    if have != scheme {
        bail!(
            "{} holds a run of scheme {have:?}, not {scheme:?}: remove it or choose another --out",
            run_dir.display()
        );
    }
    let mut wanted = base.clone();
    wanted.env.reward.scheme = scheme;
    let show = |v: &Option<toml::Value>| v.as_ref().map_or("(none)".to_string(), toml::Value::to_string);
    let (mut differ, mut noted) = (Vec::new(), Vec::new());
    for (key, run, ours) in crate::run::run_dir::differing_keys(&cfg, &wanted)? {
        let line = format!("{key}: {} in the run, {} here", show(&run), show(&ours));
        if BOOKKEEPING_KEYS.contains(&key.as_str()) { noted.push(line) } else { differ.push(line) }
    }
    if !differ.is_empty() {
        bail!(
            "{} holds a {scheme:?} run of another config than this ablation's (--config, --set):\n  {}\n\
             use the run's config, or remove the run or choose another --out to train {scheme:?} again",
            run_dir.display(),
            differ.join("\n  ")
        );
    }
    if !noted.is_empty() {
        tracing::info!("skein ablate: {} differs only in how it computes: {}", run_dir.display(), noted.join("; "));
    }
    let ckpts = run_dir.join("checkpoints");
    let latest = if ckpts.is_dir() { checkpoint::latest(&ckpts)? } else { None };
    let Some(latest) = latest else {
        bail!("{} holds a run without a checkpoint: remove it to train {scheme:?} again", run_dir.display());
    };
    let done = checkpoint::read_meta(&latest)?.iteration;
    Ok(if done >= iterations { Plan::Reuse(done) } else { Plan::Resume(done) })
}

/// Runs the ablation.
pub fn run(args: &AblateArgs) -> anyhow::Result<()> {
    if args.schemes.is_empty() {
        crate::usage_bail!("--schemes: name at least one of R1, R2, R3, R4");
    }
    if let Some(other) = &args.beside
        && !other.is_dir()
    {
        crate::usage_bail!("--beside {}: not a folder (expected another `skein ablate --out` folder)", other.display());
    }
    let base = args.config.resolve()?;
    let iterations = args.iterations.unwrap_or(base.train.iterations);
    std::fs::create_dir_all(&args.out).with_context(|| format!("cannot create {}", args.out.display()))?;
    let mut entries = Vec::new();
    for &scheme in &args.schemes {
        let label = format!("{scheme:?}");
        let run_dir = args.out.join(&label);
        match plan_run(&run_dir, &base, scheme, iterations)? {
            Plan::Reuse(done) => {
                tracing::info!("skein ablate: {label}: reusing {} (iteration {done})", run_dir.display())
            }
            Plan::Resume(done) => {
                tracing::info!(
                    "skein ablate: {label}: resuming {} from iteration {done} to {iterations}",
                    run_dir.display()
                );
                let finish = train::run(&TrainOptions {
                    iterations: Some(iterations),
                    workers: args.workers,
                    ..TrainOptions::new(RunStart::Resume(run_dir.clone()))
                })?;
                if stopped(finish, &label) {
                    return Ok(());
                }
            }
            Plan::Train => {
                tracing::info!("skein ablate: {label}: training {} for {iterations} iterations", run_dir.display());
                let mut config = base.clone();
                config.env.reward.scheme = scheme;
                let finish = train::run(&TrainOptions {
                    iterations: Some(iterations),
                    workers: args.workers,
                    ..TrainOptions::new(RunStart::New {
                        config: Box::new(config),
                        run_dir: Some(run_dir.clone()),
                        force: false,
                    })
                })?;
                if stopped(finish, &label) {
                    return Ok(());
                }
            }
        }
        let (_, report) =
            eval::run(&EvalArgs { target: Some(run_dir.clone()), name: Some("ablation".into()), ..eval_base(args) })?;
        entries.push(Entry { label, iterations: report.iteration, run_dir: Some(run_dir), report });
    }
    entries.extend(other_evaluations(args)?);
    let figs = draw_figures(&args.out.join("figures"), &entries, &args.out, args.beside.as_deref())?;
    let summary = summary_md(&entries, iterations);
    crate::run::run_dir::write_atomic(&args.out.join("summary.md"), &summary)?;
    print!("{summary}");
    tracing::info!(
        "skein ablate: {} figure files in {}, summary in {}",
        figs.len(),
        args.out.join("figures").display(),
        args.out.join("summary.md").display()
    );
    Ok(())
}

/// Evaluations beside the schemes', on the same scenes: R4's policy under the braking
/// filter and with none (where R4 is among the schemes), an `R4-braking` run trained next
/// to them (`DIR/R4-braking`, by `skein train`), and the random and greedy baselines
/// (with the first scheme's envs and reward).
fn other_evaluations(args: &AblateArgs) -> anyhow::Result<Vec<Entry>> {
    let mut entries = Vec::new();
    // What the paper's filter contributes, and skein's braking filter in its place.
    if args.schemes.contains(&RewardScheme::R4) {
        let r4 = args.out.join("R4");
        for (label, filter) in [("R4, braking filter", "braking"), ("R4, no filter", "off")] {
            let (_, report) = eval::run(&EvalArgs {
                target: Some(r4.clone()),
                sets: vec![format!("env.safety.filter=\"{filter}\"")],
                name: Some(format!("ablation-filter-{filter}")),
                ..eval_base(args)
            })?;
            entries.push(Entry { label: label.into(), iterations: report.iteration, run_dir: None, report });
        }
    }
    // R4 trained under the braking filter (`DIR/R4-braking`, trained by `skein train`),
    // where there is one: evaluated under its own filter, and its curves drawn.
    let braking = args.out.join("R4-braking");
    if braking.join("checkpoints").is_dir() {
        let (_, report) =
            eval::run(&EvalArgs { target: Some(braking.clone()), name: Some("ablation".into()), ..eval_base(args) })?;
        entries.push(Entry {
            label: "R4-braking".into(),
            iterations: report.iteration,
            run_dir: Some(braking),
            report,
        });
    }
    // Baselines on the same scenes, with the first scheme's envs and reward.
    let first = args.out.join(format!("{:?}", args.schemes[0]));
    for (label, policy) in [("random", PolicyChoice::Random), ("greedy", PolicyChoice::Greedy)] {
        let (_, report) = eval::run(&EvalArgs {
            target: Some(first.clone()),
            policy,
            name: Some(format!("ablation-{label}")),
            ..eval_base(args)
        })?;
        entries.push(Entry { label: label.into(), run_dir: None, iterations: None, report });
    }
    Ok(entries)
}

/// True (and says so) when a scheme's training was interrupted: the ablation stops
/// there, with no evaluation of a half-trained scheme and no start of the next one; the
/// same command continues it.
fn stopped(finish: train::Finish, scheme: &str) -> bool {
    if finish == train::Finish::Interrupted {
        tracing::info!("skein ablate: stopped during {scheme}; run the same command again to continue");
    }
    finish == train::Finish::Interrupted
}

fn eval_base(args: &AblateArgs) -> EvalArgs {
    EvalArgs {
        target: None,
        episodes: args.episodes,
        steps: args.steps,
        seed: None,
        policy: PolicyChoice::Trained,
        sets: Vec::new(),
        name: None,
        config: None,
        out: None,
        json: false,
    }
}

/// Figs. 2, 3 (3b) and 4 of the paper for the trained schemes into `dir`; with
/// `beside`, the same figures of that other ablation's committed runs beside them, each
/// pair on the same axes (`dir/beside-<name>/`).
fn draw_figures(dir: &Path, entries: &[Entry], out: &Path, beside: Option<&Path>) -> anyhow::Result<Vec<PathBuf>> {
    let schemes: Vec<SchemeCurves> = entries
        .iter()
        .filter_map(|e| e.run_dir.as_deref().map(|d| (e, d)))
        .enumerate()
        .map(|(k, (e, d))| SchemeCurves::from_summary(&e.label, k, d, &e.report.summary))
        .collect::<anyhow::Result<_>>()?;
    let mut files = ablation::draw_ablation(dir, &schemes)?;
    if let Some(other) = beside {
        let labels: Vec<String> = schemes.iter().map(|s| s.label.clone()).collect();
        let theirs = ablation::read_ablation(other, &labels, "ablation")?;
        if theirs.is_empty() {
            bail!(
                "--beside {}: no run of {} there with an evaluation (<scheme>/eval/ablation/): expected another `skein ablate --out` folder",
                other.display(),
                labels.join(", ")
            );
        }
        let name = other.file_name().map_or_else(|| "other".into(), |n| n.to_string_lossy().into_owned());
        let first = &schemes.first().map_or(String::new(), |s| s.label.clone());
        files.extend(ablation::draw_beside(
            &dir.join(format!("beside-{name}")),
            (&ablation::setup_label(other, &theirs[0].label), &theirs),
            (&ablation::setup_label(out, first), &schemes),
        )?);
    }
    Ok(files)
}

/// The table of final metrics, with 95% confidence intervals of the means.
fn summary_md(entries: &[Entry], iterations: u64) -> String {
    let mut t = String::new();
    let first = &entries[0].report.summary;
    let _ = writeln!(t, "# Reward ablation\n");
    // A reused run may have trained further than asked: then the iteration column says.
    let trained = if entries.iter().filter(|e| e.run_dir.is_some()).all(|e| e.iterations == Some(iterations)) {
        format!("{iterations} training iterations per scheme")
    } else {
        "training iterations per scheme: the iteration column".to_string()
    };
    let _ = writeln!(
        t,
        "{trained}; evaluation: {} fresh envs x {} steps, seed {}, deterministic \
         policy (a = tanh(mu)), filter {}. Intervals: 95% normal confidence intervals of the mean over episodes.\n",
        first.spec.episodes, first.spec.steps, first.spec.seed, entries[0].report.filter
    );
    let _ = writeln!(
        t,
        "| policy | iteration | targets at the end | all acquired | team return | collisions / episode | filter interventions / episode | min pair distance (m) |"
    );
    let _ = writeln!(t, "|---|---|---|---|---|---|---|---|");
    for e in entries {
        let s = &e.report.summary;
        let n = s.spec.episodes;
        let _ = writeln!(
            t,
            "| {} | {} | {:.2} ± {:.2} (of {}) | {:.0}% | {:.2} ± {:.2} | {:.2} ± {:.2} | {:.1} ± {:.1} | {} |",
            e.label,
            e.iterations.map_or("-".into(), |i| i.to_string()),
            s.final_targets_mean,
            ci95(s.final_targets_std, n),
            s.n_targets,
            100.0 * s.terminated_fraction,
            s.return_mean,
            ci95(s.return_std, n),
            s.collisions_mean,
            ci95(s.collisions_std, n),
            s.interventions_mean,
            ci95(s.interventions_std, n),
            s.min_pair_distance.map_or("-".into(), |d| format!("{d:.2}")),
        );
    }
    let _ = writeln!(
        t,
        "\nFigures: figures/fig2-episode-reward, figures/fig3-entropy-targets-pmf (Fig. 3b alone: figures/fig3b-targets-over-time), figures/fig4-agent-discovery (.png, .svg)."
    );
    t
}
