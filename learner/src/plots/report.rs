//! `skein report RUN_DIR`: redraws a run's training figures from its metrics (at any time,
//! also while it trains: rows are read as they are, a half-written last line is skipped).

use crate::plots::figures::{self, LinePanel, PALETTE, Panel, Series};
use anyhow::Context;
use std::path::{Path, PathBuf};

/// One column of metrics.jsonl over iterations: (iteration, value).
pub type Column = Vec<(f64, f64)>;

/// The rows of `RUN_DIR/metrics.jsonl` (complete lines only).
pub fn read_rows(run_dir: &Path) -> anyhow::Result<Vec<serde_json::Value>> {
    let path = run_dir.join("metrics.jsonl");
    let text = std::fs::read_to_string(&path)
        .with_context(|| format!("cannot read {} (is {} a run directory?)", path.display(), run_dir.display()))?;
    Ok(text.lines().filter_map(|l| serde_json::from_str(l).ok()).collect())
}

/// `field` of every row against its iteration (missing or null values are NaN).
pub fn column(rows: &[serde_json::Value], field: &str) -> Column {
    rows.iter().map(|r| (r["iteration"].as_f64().unwrap_or(f64::NAN), r[field].as_f64().unwrap_or(f64::NAN))).collect()
}

fn line(title: &str, y: &str, series: Vec<(&str, usize, Column)>) -> Panel {
    Panel::Line(LinePanel {
        title: title.into(),
        x_label: "iteration".into(),
        y_label: y.into(),
        series: series
            .into_iter()
            .map(|(name, c, points)| Series { name: name.into(), color: PALETTE[c], points, band: None })
            .collect(),
    })
}

/// Draws the training figures of `run_dir` into `run_dir/figures/`; returns the files.
pub fn training_figures(run_dir: &Path) -> anyhow::Result<Vec<PathBuf>> {
    let rows = read_rows(run_dir)?;
    anyhow::ensure!(!rows.is_empty(), "{} has no complete metrics row yet", run_dir.join("metrics.jsonl").display());
    let dir = run_dir.join("figures");
    let c = |f: &str| column(&rows, f);
    let mut out = Vec::new();
    let reward = line(
        "Mean episode reward",
        "return per agent",
        vec![
            ("total", 0, c("return_mean")),
            ("holonomic agents", 1, c("return_holonomic")),
            ("diff-drive agent", 2, c("return_diff_drive")),
        ],
    );
    out.extend(figures::draw(&dir.join("training-reward"), &[reward], 1)?);
    let entropy = line(
        "Policy entropy per agent type",
        "entropy (nats)",
        vec![("holonomic", 1, c("entropy_holonomic")), ("diff-drive", 2, c("entropy_diff_drive"))],
    );
    out.extend(figures::draw(&dir.join("training-entropy"), &[entropy], 1)?);
    let losses = [
        line("Policy loss", "loss", vec![("policy", 0, c("policy_loss"))]),
        line("Value loss", "loss", vec![("value", 3, c("value_loss"))]),
    ];
    out.extend(figures::draw(&dir.join("training-losses"), &losses, 2)?);
    let kl = [
        line("Approximate KL", "KL", vec![("approx KL", 4, c("approx_kl"))]),
        line("Clip fraction", "fraction", vec![("clip fraction", 5, c("clip_fraction"))]),
    ];
    out.extend(figures::draw(&dir.join("training-kl-clip"), &kl, 2)?);
    let fps = line("Throughput", "frames per second", vec![("frames/s", 0, c("frames_per_s"))]);
    out.extend(figures::draw(&dir.join("training-frames-per-s"), &[fps], 1)?);
    Ok(out)
}
