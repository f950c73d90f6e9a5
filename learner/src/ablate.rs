//! `skein ablate`: the paper's reward ablation. Trains each scheme into `DIR/<scheme>`
//! (a finished run is reused, a shorter one resumed, never silently retrained),
//! evaluates each and the random and greedy baselines with the same seeds, and draws
//! Figs. 2-4 with the paper's colours plus `summary.md`.

use crate::eval::{self, EvalArgs, EvalReport, PolicyChoice};
use crate::plots::figures::{self, BarPanel, LinePanel, Panel, Series, scheme_color};
use crate::plots::report::{column, read_rows};
use crate::run::checkpoint;
use crate::run::options::{RunStart, TrainOptions};
use crate::run::train;
use crate::usage::ConfigArgs;
use actor::eval::ci95;
use anyhow::{Context, bail};
use shared::config::Config;
use shared::metrics::MetricsRow;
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
    let figs = draw_figures(&args.out.join("figures"), &entries)?;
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

/// Figs. 2, 3 and 4 of the paper for the trained schemes.
/// The letter of panel `k` of a figure: a, b, ..., z, then aa, ab, ...
fn panel_letter(k: usize) -> String {
    let letter = |i: usize| char::from(b'a' + (i % 26) as u8);
    if k < 26 { letter(k).to_string() } else { format!("{}{}", letter(k / 26 - 1), letter(k)) }
}

fn draw_figures(dir: &Path, entries: &[Entry]) -> anyhow::Result<Vec<PathBuf>> {
    let schemes: Vec<(usize, &Entry)> = entries.iter().filter(|e| e.run_dir.is_some()).enumerate().collect();
    let rows: Vec<Vec<MetricsRow>> = schemes
        .iter()
        .map(|(_, e)| read_rows(e.run_dir.as_deref().expect("a trained scheme")))
        .collect::<Result<_, _>>()?;
    let curves = |field: fn(&MetricsRow) -> f64| -> Vec<Series> {
        schemes
            .iter()
            .zip(&rows)
            .map(|((k, e), r)| Series {
                name: e.label.clone(),
                color: scheme_color(&e.label, *k),
                points: column(r, field),
                band: None,
            })
            .collect()
    };
    let line = |title: &str, y: &str, series: Vec<Series>| {
        Panel::Line(LinePanel { title: title.into(), x_label: "iteration".into(), y_label: y.into(), series })
    };
    let mut out = Vec::new();
    let fig2 = [
        line("(a) Mean episode reward: team", "return per agent", curves(|r| r.return_mean)),
        line("(b) Holonomic agents", "return per agent", curves(|r| r.return_holonomic)),
        line("(c) Diff-drive agent", "return", curves(|r| r.return_diff_drive)),
    ];
    out.extend(figures::draw(&dir.join("fig2-episode-reward"), &fig2, 3)?);
    let targets: Vec<Series> = schemes
        .iter()
        .map(|(k, e)| figures::targets_series(&e.label, scheme_color(&e.label, *k), &e.report.summary))
        .collect();
    let n_t = schemes.first().map_or(0, |(_, e)| e.report.summary.n_targets);
    let pmf = Panel::Bar(BarPanel {
        title: "(d) Targets acquired at the final step".into(),
        x_label: "targets".into(),
        y_label: "probability".into(),
        categories: (0..=n_t).map(|k| k.to_string()).collect(),
        groups: schemes
            .iter()
            .map(|(k, e)| (e.label.clone(), scheme_color(&e.label, *k), e.report.summary.final_targets_pmf.clone()))
            .collect(),
    });
    let over_time = |title: &str| {
        Panel::Line(LinePanel {
            title: title.into(),
            x_label: "step".into(),
            y_label: "targets acquired".into(),
            series: targets.clone(),
        })
    };
    // Every panel its own letter (the paper's Fig. 3 has (a) entropy, (b) over time,
    // (c) PMF; its entropy panel is two here, one per agent type).
    let fig3 = [
        line("(a) Entropy: holonomic agents", "entropy (nats)", curves(|r| r.entropy_holonomic)),
        line("(b) Entropy: diff-drive agent", "entropy (nats)", curves(|r| r.entropy_diff_drive)),
        over_time("(c) Targets acquired over time (mean ± std)"),
        pmf,
    ];
    out.extend(figures::draw(&dir.join("fig3-entropy-targets-pmf"), &fig3, 2)?);
    // Fig. 3b alone, the headline figure (the top-level README shows it).
    out.extend(figures::draw(
        &dir.join("fig3b-targets-over-time"),
        &[over_time("Targets acquired over time (mean ± std)")],
        1,
    )?);
    let fig4: Vec<Panel> = schemes
        .iter()
        .enumerate()
        .map(|(k, (_, e))| {
            Panel::Line(LinePanel {
                title: format!("({}) {}: per-agent target discovery", panel_letter(k), e.label),
                x_label: "step".into(),
                y_label: "targets acquired (mean)".into(),
                series: figures::discovery_series(&e.report.summary),
            })
        })
        .collect();
    out.extend(figures::draw(&dir.join("fig4-agent-discovery"), &fig4, fig4.len().min(4))?);
    Ok(out)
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
