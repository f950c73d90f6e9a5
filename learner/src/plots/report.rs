//! `skein report RUN_DIR`: redraws a run's training figures from its metrics (at any time,
//! also while it trains: a half-written last line is left out).

use crate::plots::figures::{self, LinePanel, PALETTE, Panel, Series};
use shared::metrics::{MetricsError, MetricsRow};
use std::path::{Path, PathBuf};

/// One column of metrics.jsonl over iterations: (iteration, value).
pub type Column = Vec<(f64, f64)>;

/// The rows of `RUN_DIR/metrics.jsonl` ([`shared::metrics::read_jsonl`]: a half-written
/// last line is left out, a damaged line is an error).
pub fn read_rows(run_dir: &Path) -> anyhow::Result<Vec<MetricsRow>> {
    let path = run_dir.join("metrics.jsonl");
    shared::metrics::read_jsonl(&path).map_err(|e| match e {
        MetricsError::Io { source, .. } => {
            anyhow::anyhow!("cannot read {} (is {} a run directory?): {source}", path.display(), run_dir.display())
        }
        row => row.into(),
    })
}

/// One value of every row against its iteration.
pub fn column(rows: &[MetricsRow], value: fn(&MetricsRow) -> f64) -> Column {
    rows.iter().map(|r| (r.iteration as f64, value(r))).collect()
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
        ranges: None,
    })
}

/// Draws the training figures of `run_dir` into `run_dir/figures/`; returns the files.
pub fn training_figures(run_dir: &Path) -> anyhow::Result<Vec<PathBuf>> {
    let rows = read_rows(run_dir)?;
    anyhow::ensure!(!rows.is_empty(), "{} has no complete metrics row yet", run_dir.join("metrics.jsonl").display());
    let dir = run_dir.join("figures");
    let c = |f: fn(&MetricsRow) -> f64| column(&rows, f);
    let mut out = Vec::new();
    let reward = line(
        "Mean episode reward",
        "return per agent",
        vec![
            ("total", 0, c(|r| r.return_mean)),
            ("holonomic agents", 1, c(|r| r.return_holonomic)),
            ("diff-drive agent", 2, c(|r| r.return_diff_drive)),
        ],
    );
    out.extend(figures::draw(&dir.join("training-reward"), &[reward], 1)?);
    let entropy = line(
        "Policy entropy per agent type",
        "entropy (nats)",
        vec![("holonomic", 1, c(|r| r.entropy_holonomic)), ("diff-drive", 2, c(|r| r.entropy_diff_drive))],
    );
    out.extend(figures::draw(&dir.join("training-entropy"), &[entropy], 1)?);
    let losses = [
        line("Policy loss", "loss", vec![("policy", 0, c(|r| r.policy_loss))]),
        line("Value loss", "loss", vec![("value", 3, c(|r| r.value_loss))]),
    ];
    out.extend(figures::draw(&dir.join("training-losses"), &losses, 2)?);
    let kl = [
        line("Approximate KL", "KL", vec![("approx KL", 4, c(|r| r.approx_kl))]),
        line("Clip fraction", "fraction", vec![("clip fraction", 5, c(|r| r.clip_fraction))]),
    ];
    out.extend(figures::draw(&dir.join("training-kl-clip"), &kl, 2)?);
    let fps = line("Throughput", "frames per second", vec![("frames/s", 0, c(|r| r.frames_per_s))]);
    out.extend(figures::draw(&dir.join("training-frames-per-s"), &[fps], 1)?);
    Ok(out)
}
