//! The ablation's figures, the paper's Figs. 2, 3 (and 3b alone) and 4: for one ablation
//! (`skein ablate`'s `figures/`), or for two side by side, each pair of panels on the same
//! axes (`--beside`: the same schemes under two setups, such as the printed dynamics and
//! VMAS's). A scheme's curves come from its evaluation in memory or from the files an
//! evaluation wrote (`<run>/eval/ablation/`), so a committed ablation is drawn again
//! without evaluating it.

use crate::plots::figures::{self, BarPanel, LinePanel, Panel, Series, scheme_color};
use crate::plots::report::{column, read_rows};
use actor::eval::EvalSummary;
use anyhow::Context;
use plotters::style::RGBColor;
use shared::config::Config;
use shared::metrics::MetricsRow;
use std::path::{Path, PathBuf};

/// What the figures show of one trained scheme.
#[derive(Debug, Clone)]
pub struct SchemeCurves {
    /// "R1".."R4", "R4-braking".
    pub label: String,
    /// Its colour in every panel.
    pub color: RGBColor,
    /// Its training iterations (metrics.jsonl).
    pub rows: Vec<MetricsRow>,
    /// Targets acquired at each evaluation step 1..=T: mean over episodes.
    pub targets_mean: Vec<f64>,
    /// The same: standard deviation.
    pub targets_std: Vec<f64>,
    /// P(k targets acquired at the final step), k = 0..=N_T.
    pub final_targets_pmf: Vec<f64>,
    /// Per-agent discovery: each agent's mean targets acquired by step.
    pub discovery: Vec<Series>,
}

impl SchemeCurves {
    /// From an evaluation just run (`summary`) and the run's training rows.
    pub fn from_summary(label: &str, k: usize, run_dir: &Path, s: &EvalSummary) -> anyhow::Result<Self> {
        Ok(SchemeCurves {
            label: label.to_string(),
            color: scheme_color(label, k),
            rows: read_rows(run_dir)?,
            targets_mean: s.targets_mean.clone(),
            targets_std: s.targets_std.clone(),
            final_targets_pmf: s.final_targets_pmf.clone(),
            discovery: figures::discovery_series(s),
        })
    }

    /// From the files of a committed run: `run_dir/metrics.jsonl` and its evaluation
    /// `run_dir/eval/<eval_name>/` (targets_over_time.csv, final_targets_pmf.csv,
    /// discovery.csv, as `skein eval` writes them).
    pub fn read(label: &str, k: usize, run_dir: &Path, eval_name: &str) -> anyhow::Result<Self> {
        let dir = run_dir.join("eval").join(eval_name);
        let targets = read_csv(&dir.join("targets_over_time.csv"), &["step", "mean", "std"])?;
        let pmf = read_csv(&dir.join("final_targets_pmf.csv"), &["targets", "probability"])?;
        let disc_path = dir.join("discovery.csv");
        let text =
            std::fs::read_to_string(&disc_path).with_context(|| format!("cannot read {}", disc_path.display()))?;
        let header: Vec<&str> = text.lines().next().unwrap_or_default().split(',').collect();
        // Columns `agent_<i>_<kind>` after `step`.
        let kinds: Vec<&str> = header
            .iter()
            .skip(1)
            .map(|h| h.splitn(3, '_').nth(2).filter(|_| h.starts_with("agent_")))
            .collect::<Option<_>>()
            .with_context(|| {
                format!("{}: header {header:?}, expected step,agent_<i>_<kind>,...", disc_path.display())
            })?;
        let disc = read_csv(&disc_path, &header)?;
        let discovery = figures::agent_names(&kinds)
            .into_iter()
            .enumerate()
            .map(|(i, (name, color))| Series {
                name,
                color,
                points: disc.iter().map(|r| (r[0], r[i + 1])).collect(),
                band: None,
            })
            .collect();
        Ok(SchemeCurves {
            label: label.to_string(),
            color: scheme_color(label, k),
            rows: read_rows(run_dir)?,
            targets_mean: targets.iter().map(|r| r[1]).collect(),
            targets_std: targets.iter().map(|r| r[2]).collect(),
            final_targets_pmf: pmf.iter().map(|r| r[1]).collect(),
            discovery,
        })
    }

    /// Targets over time with its ±1 std band.
    fn targets(&self) -> Series {
        figures::mean_std_series(&self.label, self.color, &self.targets_mean, &self.targets_std)
    }
}

/// The rows of a CSV of numbers whose header is `header`.
fn read_csv(path: &Path, header: &[&str]) -> anyhow::Result<Vec<Vec<f64>>> {
    let text = std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
    let mut lines = text.lines();
    let first: Vec<&str> = lines.next().unwrap_or_default().split(',').collect();
    anyhow::ensure!(first == header, "{}: header {first:?}, expected {header:?}", path.display());
    lines
        .enumerate()
        .map(|(k, line)| {
            let row: Vec<f64> = line
                .split(',')
                .map(str::parse)
                .collect::<Result<_, _>>()
                .with_context(|| format!("{} line {}: {line:?} is not numbers", path.display(), k + 2))?;
            anyhow::ensure!(
                row.len() == header.len(),
                "{} line {}: {} values, expected {}",
                path.display(),
                k + 2,
                row.len(),
                header.len()
            );
            Ok(row)
        })
        .collect()
}

/// The trained schemes of the ablation in `dir` that have an evaluation named
/// `eval_name`, in `labels`' order (the others left out), read from its files.
pub fn read_ablation(dir: &Path, labels: &[String], eval_name: &str) -> anyhow::Result<Vec<SchemeCurves>> {
    labels
        .iter()
        .enumerate()
        .filter(|(_, l)| dir.join(l).join("eval").join(eval_name).is_dir())
        .map(|(k, l)| SchemeCurves::read(l, k, &dir.join(l), eval_name))
        .collect()
}

/// How an ablation's folder is named in a caption: its folder name and the dynamics its
/// first run trained under (`env.dynamics` of its config.toml).
pub fn setup_label(dir: &Path, first_run: &str) -> String {
    let name = dir.file_name().map_or_else(|| dir.display().to_string(), |n| n.to_string_lossy().into_owned());
    let dynamics = Config::load_run(&dir.join(first_run).join("config.toml")).map(|c| c.env.dynamics);
    match dynamics {
        Ok(sim::config::Dynamics::Paper) => format!("{name}, printed dynamics"),
        Ok(sim::config::Dynamics::Vmas) => format!("{name}, VMAS dynamics"),
        Err(_) => name,
    }
}

/// One figure: its file stem, its panels' captions (without letters) and panels, and how
/// many columns it takes drawn alone.
struct Figure {
    stem: &'static str,
    panels: Vec<(String, Panel)>,
    cols: usize,
}

fn line(y: &str, x: &str, series: Vec<Series>) -> Panel {
    Panel::Line(LinePanel { title: String::new(), x_label: x.into(), y_label: y.into(), series, ranges: None })
}

/// Figs. 2, 3, 3b and 4 of `schemes`.
fn figures_of(schemes: &[SchemeCurves]) -> Vec<Figure> {
    let curves = |field: fn(&MetricsRow) -> f64| -> Vec<Series> {
        schemes
            .iter()
            .map(|s| Series { name: s.label.clone(), color: s.color, points: column(&s.rows, field), band: None })
            .collect()
    };
    let targets = || line("targets acquired", "step", schemes.iter().map(SchemeCurves::targets).collect());
    let n_t = schemes.iter().map(|s| s.final_targets_pmf.len()).max().unwrap_or(0);
    let pmf = Panel::Bar(BarPanel {
        title: String::new(),
        x_label: "targets".into(),
        y_label: "probability".into(),
        categories: (0..n_t).map(|k| k.to_string()).collect(),
        groups: schemes.iter().map(|s| (s.label.clone(), s.color, s.final_targets_pmf.clone())).collect(),
        y_top: None,
    });
    vec![
        Figure {
            stem: "fig2-episode-reward",
            panels: vec![
                ("Mean episode reward: team".into(), line("return per agent", "iteration", curves(|r| r.return_mean))),
                ("Holonomic agents".into(), line("return per agent", "iteration", curves(|r| r.return_holonomic))),
                ("Diff-drive agent".into(), line("return", "iteration", curves(|r| r.return_diff_drive))),
            ],
            cols: 3,
        },
        // The paper's Fig. 3 has (a) entropy, (b) over time, (c) PMF; its entropy panel
        // is two here, one per agent type.
        Figure {
            stem: "fig3-entropy-targets-pmf",
            panels: vec![
                (
                    "Entropy: holonomic agents".into(),
                    line("entropy (nats)", "iteration", curves(|r| r.entropy_holonomic)),
                ),
                (
                    "Entropy: diff-drive agent".into(),
                    line("entropy (nats)", "iteration", curves(|r| r.entropy_diff_drive)),
                ),
                ("Targets acquired over time (mean ± std)".into(), targets()),
                ("Targets acquired at the final step".into(), pmf),
            ],
            cols: 2,
        },
        // Fig. 3b alone, the headline figure (the top-level README shows it).
        Figure {
            stem: "fig3b-targets-over-time",
            panels: vec![("Targets acquired over time (mean ± std)".into(), targets())],
            cols: 1,
        },
        fig4(schemes),
    ]
}

/// Fig. 4: one panel per scheme.
fn fig4(schemes: &[SchemeCurves]) -> Figure {
    Figure {
        stem: "fig4-agent-discovery",
        panels: schemes
            .iter()
            .map(|s| {
                (
                    format!("{}: per-agent target discovery", s.label),
                    line("targets acquired (mean)", "step", s.discovery.clone()),
                )
            })
            .collect(),
        cols: schemes.len().clamp(1, 4),
    }
}

/// The letter of panel `k` of a figure: a, b, ..., z, then aa, ab, ...
pub fn panel_letter(k: usize) -> String {
    let letter = |i: usize| char::from(b'a' + (i % 26) as u8);
    if k < 26 { letter(k).to_string() } else { format!("{}{}", letter(k / 26 - 1), letter(k)) }
}

/// `panel` titled `title`.
fn titled(mut panel: Panel, title: String) -> Panel {
    match &mut panel {
        Panel::Line(p) => p.title = title,
        Panel::Bar(p) => p.title = title,
    }
    panel
}

/// `panel` captioned "(letter) caption".
fn captioned(panel: Panel, k: usize, caption: &str) -> Panel {
    titled(panel, format!("({}) {caption}", panel_letter(k)))
}

/// Figs. 2, 3, 3b and 4 of one ablation into `dir` (PNG and SVG); returns the files. A
/// figure of one panel has no letter.
pub fn draw_ablation(dir: &Path, schemes: &[SchemeCurves]) -> anyhow::Result<Vec<PathBuf>> {
    let mut out = Vec::new();
    for fig in figures_of(schemes) {
        let single = fig.panels.len() == 1;
        let panels: Vec<Panel> = fig
            .panels
            .into_iter()
            .enumerate()
            .map(|(k, (caption, p))| if single { titled(p, caption) } else { captioned(p, k, &caption) })
            .collect();
        out.extend(figures::draw(&dir.join(fig.stem), &panels, fig.cols)?);
    }
    Ok(out)
}

/// Figs. 2, 3, 3b and 4 of two ablations side by side into `dir`: each panel of `left`
/// beside the same panel of `right`, the two on the same axes, one row per panel (Fig.
/// 4: one row per scheme that both have). Each caption names its ablation (`(label,
/// schemes)`). Returns the files.
pub fn draw_beside(
    dir: &Path,
    left: (&str, &[SchemeCurves]),
    right: (&str, &[SchemeCurves]),
) -> anyhow::Result<Vec<PathBuf>> {
    let both: Vec<&str> =
        left.1.iter().filter(|l| right.1.iter().any(|r| r.label == l.label)).map(|s| s.label.as_str()).collect();
    let only = |s: &[SchemeCurves]| -> Vec<SchemeCurves> {
        s.iter().filter(|c| both.contains(&c.label.as_str())).cloned().collect()
    };
    // Fig. 4 pairs scheme with scheme; the others show every scheme each side has.
    let (mut l_figs, mut r_figs) = (figures_of(left.1), figures_of(right.1));
    l_figs.pop();
    r_figs.pop();
    l_figs.push(fig4(&only(left.1)));
    r_figs.push(fig4(&only(right.1)));
    let mut out = Vec::new();
    for (l, r) in l_figs.into_iter().zip(r_figs) {
        let mut panels = Vec::new();
        for ((lc, lp), (rc, rp)) in l.panels.into_iter().zip(r.panels) {
            let mut pair = [lp, rp];
            figures::share_axes(&mut pair);
            let [lp, rp] = pair;
            let k = panels.len();
            panels.push(captioned(lp, k, &format!("{lc} ({})", left.0)));
            panels.push(captioned(rp, k + 1, &format!("{rc} ({})", right.0)));
        }
        out.extend(figures::draw(&dir.join(format!("{}-beside", l.stem)), &panels, 2)?);
    }
    Ok(out)
}
