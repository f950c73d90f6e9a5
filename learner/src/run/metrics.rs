//! A run's `metrics.csv` and `metrics.jsonl`: one [`MetricsRow`] per iteration, built
//! from the collection's episodes and the update's statistics, appended to both files,
//! and cut back to a checkpoint when a run resumes. Reading is
//! [`shared::metrics::read_jsonl`].

use crate::algo::mappo::StepStats;
use actor::EpisodeStats;
use anyhow::{Context, bail};
use shared::metrics::MetricsRow;
use shared::stats::IterationStats;
use std::io::Write;
use std::path::Path;
use std::time::Duration;

/// Where one iteration's time went.
#[derive(Debug, Clone, Copy)]
pub struct IterationTime {
    /// Frames collected.
    pub frames: usize,
    /// Seconds of collection.
    pub collect_s: f64,
    /// Seconds of the update.
    pub learn_s: f64,
}

/// The row of iteration `it` (`frames` trained on so far) from its episodes, the update's
/// statistics and explained variance `ev`; the worker columns are left for the caller.
pub fn row_of(it: u64, frames: u64, ep: &EpisodeStats, s: &StepStats, ev: f64, time: IterationTime) -> MetricsRow {
    use sim::{AgentKind, RewardTerm};
    MetricsRow {
        iteration: it,
        frames,
        episodes: ep.episodes,
        return_mean: ep.mean(ep.return_sum),
        return_holonomic: ratio(ep.return_holonomic),
        return_diff_drive: ratio(ep.return_diff_drive),
        return_dist: ep.mean(ep.return_terms[RewardTerm::Dist.index()]),
        return_goal: ep.mean(ep.return_terms[RewardTerm::Goal.index()]),
        return_coll: ep.mean(ep.return_terms[RewardTerm::Coll.index()]),
        return_comm: ep.mean(ep.return_terms[RewardTerm::Comm.index()]),
        targets_acquired: ep.mean(ep.targets),
        collisions: ep.mean(ep.collisions),
        filter_interventions: ep.mean(ep.interventions),
        infeasible: ep.mean(ep.infeasible),
        invalid_actions: ep.mean(ep.invalid_actions),
        episode_length: ep.mean(ep.length),
        entropy_holonomic: s.entropy[AgentKind::Holonomic.index()],
        entropy_diff_drive: s.entropy[AgentKind::DiffDrive.index()],
        policy_loss: s.policy_loss,
        value_loss: s.value_loss,
        approx_kl: s.approx_kl,
        clip_fraction: s.clip_fraction,
        explained_variance: ev,
        grad_norm_actor: s.grad_norm[0],
        grad_norm_critic: s.grad_norm[1],
        frames_per_s: time.frames as f64 / (time.collect_s + time.learn_s),
        collect_s: time.collect_s,
        learn_s: time.learn_s,
        policy_lag: 0,
        frames_by_worker: String::new(),
        worker_frames_per_s: String::new(),
        chunk_bytes: 0,
        collector_bytes_copied: 0,
        logp_recomputed: 0,
        logp_foreign: 0,
    }
}

/// The record the learner publishes on `stats` for monitors: `row` and where the run
/// stands (`iterations` asked for, policy `version`, `live` workers, time).
pub fn iteration_stats(
    row: &MetricsRow,
    iterations: u64,
    version: u64,
    live: usize,
    elapsed: Duration,
    eta_s: f64,
) -> IterationStats {
    IterationStats {
        iterations: iterations as f64,
        policy_version: version as f64,
        live_workers: live as f64,
        elapsed_s: elapsed.as_secs_f64(),
        eta_s,
        row: row.clone(),
    }
}

fn ratio((s, c): (f64, u64)) -> f64 {
    if c == 0 { f64::NAN } else { s / c as f64 }
}

/// Appends rows to the CSV and JSONL files of a run.
pub struct MetricsWriter {
    csv: std::fs::File,
    jsonl: std::fs::File,
    header_written: bool,
    /// The iteration of the last row written (by this writer).
    last_written: Option<u64>,
}

/// How many iterations a run's metrics record (rows of metrics.jsonl; 0 without one).
pub fn recorded_iterations(dir: &Path) -> anyhow::Result<usize> {
    let path = dir.join("metrics.jsonl");
    match std::fs::read_to_string(&path) {
        Ok(text) => Ok(text.lines().filter(|l| serde_json::from_str::<MetricsRow>(l).is_ok()).count()),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(0),
        Err(e) => Err(e).with_context(|| format!("cannot read {}", path.display())),
    }
}

impl MetricsWriter {
    /// New, empty files in `dir`.
    pub fn create(dir: &Path) -> anyhow::Result<Self> {
        let open = |name: &str| {
            std::fs::File::create(dir.join(name)).with_context(|| format!("cannot create {}", dir.join(name).display()))
        };
        Ok(MetricsWriter {
            csv: open("metrics.csv")?,
            jsonl: open("metrics.jsonl")?,
            header_written: false,
            last_written: None,
        })
    }

    /// Reopens a run's files keeping only the rows up to `iteration` (the checkpoint a
    /// resumed run continues from); rows written after it (before a crash) are cut back,
    /// atomically, then redone. Both files must then hold iterations 1..=iteration, each
    /// once and in order: metrics that do not belong to the checkpoint are refused.
    pub fn resume(dir: &Path, iteration: u64) -> anyhow::Result<Self> {
        let (csv, jsonl) = (dir.join("metrics.csv"), dir.join("metrics.jsonl"));
        // Both files are checked before either is changed.
        let (header_written, csv_kept, csv_cut) =
            cut_back(&csv, iteration, Some("iteration,"), &|l| l.split(',').next()?.parse().ok())?;
        let csv_body = match widen_csv(&csv, &csv_kept)? {
            Some(widened) => Some(widened),
            None => csv_cut.then_some(csv_kept),
        };
        let (_, jsonl_kept, jsonl_cut) =
            cut_back(&jsonl, iteration, None, &|l| serde_json::from_str::<MetricsRow>(l).ok().map(|r| r.iteration))?;
        let jsonl_body = jsonl_cut.then_some(jsonl_kept);
        for (path, body) in [(&csv, csv_body), (&jsonl, jsonl_body)] {
            if let Some(body) = body {
                crate::run::run_dir::write_atomic(path, &body)?;
            }
        }
        // (A run stopped before its first row may lack the files: at iteration 0 only.)
        let open = |name: &str| {
            std::fs::OpenOptions::new()
                .append(true)
                .create(iteration == 0)
                .open(dir.join(name))
                .with_context(|| format!("cannot open {}", dir.join(name).display()))
        };
        Ok(MetricsWriter {
            csv: open("metrics.csv")?,
            jsonl: open("metrics.jsonl")?,
            header_written,
            last_written: None,
        })
    }

    /// Appends `row` to both files.
    pub fn write(&mut self, row: &MetricsRow) -> anyhow::Result<()> {
        let v = serde_json::to_value(row)?;
        let obj = v.as_object().expect("a struct serialises to an object");
        if !self.header_written {
            writeln!(self.csv, "{}", MetricsRow::COLUMNS.join(","))?;
            self.header_written = true;
        }
        let cells: Vec<String> = obj.values().map(|x| if x.is_null() { "nan".into() } else { x.to_string() }).collect();
        writeln!(self.csv, "{}", cells.join(","))
            .and_then(|_| self.csv.flush())
            .context("cannot append to metrics.csv")?;
        writeln!(self.jsonl, "{}", serde_json::to_string(row)?)
            .and_then(|_| self.jsonl.flush())
            .context("cannot append to metrics.jsonl")?;
        self.last_written = Some(row.iteration);
        Ok(())
    }

    /// The iteration of the last row this writer wrote.
    pub fn last_written(&self) -> Option<u64> {
        self.last_written
    }
}

/// A metrics file cut back to the rows of iterations 1..=`iteration`: whether it has its
/// header line (`header`: the prefix of one, for the CSV), its kept text, and whether
/// that differs from the file's. Refuses a file whose rows up to the checkpoint are not exactly
/// 1..=iteration, or that holds a line that is no row. Changes nothing.
fn cut_back(
    path: &Path,
    iteration: u64,
    header: Option<&str>,
    iter_of: &dyn Fn(&str) -> Option<u64>,
) -> anyhow::Result<(bool, String, bool)> {
    let text = match std::fs::read_to_string(path) {
        Ok(t) => t,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound && iteration == 0 => String::new(),
        Err(e) => return Err(e).with_context(|| format!("cannot read {} to resume", path.display())),
    };
    let mut kept: Vec<&str> = Vec::new();
    let mut iterations = Vec::new();
    let mut has_header = false;
    let lines = text.lines().count();
    for (n, line) in text.lines().enumerate() {
        if n == 0 && header.is_some_and(|h| line.starts_with(h)) {
            has_header = true;
            kept.push(line);
            continue;
        }
        let Some(i) = iter_of(line) else {
            if n + 1 == lines && !text.ends_with('\n') {
                // Half a row, as a crash mid-write leaves it: no iteration is in it.
                tracing::info!("skein train: {}: dropped a half-written last line", path.display());
                continue;
            }
            bail!("{} line {}: not a metrics row: the file is damaged; resume refused", path.display(), n + 1);
        };
        if i <= iteration {
            kept.push(line);
            iterations.push(i);
        }
    }
    if iterations.iter().copied().ne(1..=iteration) {
        bail!(
            "{}: holds iterations {} up to the checkpoint's iteration {iteration}, not 1..={iteration} once each: \
             these metrics do not belong to that checkpoint; resume refused (nothing was changed)",
            path.display(),
            ranges(&iterations)
        );
    }
    let mut body = kept.join("\n");
    if !body.is_empty() {
        body.push('\n');
    }
    let changed = body != text;
    Ok((has_header, body, changed))
}

/// The CSV `text` of `path` with this version's header, where its header is a prefix of
/// [`MetricsRow::COLUMNS`] (a run begun by a skein that wrote fewer columns): the new
/// columns are added, "nan" in the rows written before them. `None` where the header is
/// already this version's or there is none; refuses any other header.
fn widen_csv(path: &Path, text: &str) -> anyhow::Result<Option<String>> {
    let Some(header) = text.lines().next().filter(|l| l.starts_with("iteration,")) else { return Ok(None) };
    let (have, want): (Vec<&str>, &[&str]) = (header.split(',').collect(), MetricsRow::COLUMNS);
    if have == want {
        return Ok(None);
    }
    if let Some(k) = (0..have.len()).find(|&k| want.get(k) != Some(&have[k])) {
        bail!(
            "{}: column {} is {:?} where this skein writes {:?} ({} columns against {}): \
             the file is not a skein metrics file of this or an earlier version; resume refused (nothing was changed)",
            path.display(),
            k + 1,
            have[k],
            want.get(k).copied().unwrap_or("no column"),
            have.len(),
            want.len()
        );
    }
    let pad = ",nan".repeat(want.len() - have.len());
    let mut out = want.join(",");
    out.push('\n');
    for line in text.lines().skip(1) {
        out.push_str(line);
        out.push_str(&pad);
        out.push('\n');
    }
    Ok(Some(out))
}

/// `1-3, 6-8` for [1, 2, 3, 6, 7, 8]; `none` for [].
fn ranges(its: &[u64]) -> String {
    let mut out: Vec<String> = Vec::new();
    let mut k = 0;
    while k < its.len() {
        let start = its[k];
        while k + 1 < its.len() && its[k + 1] == its[k] + 1 {
            k += 1;
        }
        out.push(if its[k] == start { start.to_string() } else { format!("{start}-{}", its[k]) });
        k += 1;
    }
    if out.is_empty() { "none".into() } else { out.join(", ") }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A header of `n` columns of this version's and two rows.
    fn csv_of(n: usize) -> String {
        let row = |i: usize| (0..n).map(|k| if k == 0 { i.to_string() } else { "1".into() }).collect::<Vec<_>>();
        format!("{}\n{}\n{}\n", MetricsRow::COLUMNS[..n].join(","), row(1).join(","), row(2).join(","))
    }

    #[test]
    fn an_earlier_versions_csv_gets_the_new_columns_and_nan_in_its_rows() {
        let all = MetricsRow::COLUMNS.len();
        let widened = widen_csv(Path::new("m.csv"), &csv_of(all - 2)).unwrap().expect("widened");
        let lines: Vec<&str> = widened.lines().collect();
        assert_eq!(lines[0], MetricsRow::COLUMNS.join(","));
        for line in &lines[1..] {
            let cells: Vec<&str> = line.split(',').collect();
            assert_eq!(cells.len(), all, "{line}");
            assert_eq!(&cells[all - 2..], ["nan", "nan"], "{line}");
        }
        assert_eq!(lines[2].split(',').next(), Some("2"));
        assert!(widen_csv(Path::new("m.csv"), &csv_of(all)).unwrap().is_none(), "this version's header is kept");
    }

    #[test]
    fn a_csv_with_other_columns_is_refused_naming_the_column() {
        let text = csv_of(MetricsRow::COLUMNS.len()).replacen("return_mean", "reward_mean", 1);
        let e = widen_csv(Path::new("m.csv"), &text).unwrap_err().to_string();
        assert!(e.contains("column 4 is \"reward_mean\" where this skein writes \"return_mean\""), "{e}");
        assert!(e.contains("resume refused"), "{e}");
        let longer = format!("{},extra\n", MetricsRow::COLUMNS.join(","));
        let e = widen_csv(Path::new("m.csv"), &longer).unwrap_err().to_string();
        assert!(e.contains("\"extra\" where this skein writes \"no column\""), "{e}");
    }

    /// Half a row at the end (a crash mid-write: no newline after it) is dropped; a bad
    /// row anywhere else, or a whole bad last line, is damage and refused.
    #[test]
    fn a_half_written_last_line_is_dropped_and_other_bad_lines_refused() {
        let dir = std::env::temp_dir().join(format!("skein-metrics-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("metrics.jsonl");
        let iter_of = |l: &str| l.strip_prefix("{\"iteration\":")?.split(['}', ',']).next()?.parse().ok();
        let rows = "{\"iteration\":1}\n{\"iteration\":2}\n";
        std::fs::write(&path, format!("{rows}{{\"itera")).unwrap();
        let (_, kept, changed) = cut_back(&path, 2, None, &iter_of).unwrap();
        assert_eq!((kept.as_str(), changed), (rows, true));
        for damaged in [format!("{rows}{{\"itera\n"), format!("{{\"itera\n{rows}")] {
            std::fs::write(&path, &damaged).unwrap();
            let e = cut_back(&path, 2, None, &iter_of).unwrap_err().to_string();
            assert!(e.contains("not a metrics row: the file is damaged"), "{damaged:?}: {e}");
        }
        let _ = std::fs::remove_dir_all(&dir);
    }
}
