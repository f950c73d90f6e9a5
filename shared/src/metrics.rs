//! One training iteration's metrics: [`MetricsRow`], the one type behind a run's
//! `metrics.csv` and `metrics.jsonl`, the learner's iteration record on `stats`
//! ([`crate::stats::IterationStats`]), the training figures, `skein ablate`'s curves and
//! `skein bench train`; and [`read_jsonl`], the one reader of `metrics.jsonl`.
//!
//! The columns are declared once, in [`metrics_row!`]: their order is the CSV's column
//! order and the stats record's value order.

use serde::{Deserialize, Deserializer, Serialize};
use std::path::Path;

/// How one column's type is written and read. f64 NaN is written `null` in JSON (JSON has
/// no NaN) and read back as NaN; strings are not numbers on `stats`.
pub trait Column: Sized {
    /// The value as a number, for the stats record (`None`: not a number column).
    fn as_number(&self) -> Option<f64>;
    /// The column from a stats record's number (`None`: the record does not carry it).
    fn from_number(x: Option<f64>) -> Self;
    /// Reads the column from JSON.
    fn read<'de, D: Deserializer<'de>>(d: D) -> Result<Self, D::Error>;
}

impl Column for f64 {
    fn as_number(&self) -> Option<f64> {
        Some(*self)
    }
    fn from_number(x: Option<f64>) -> Self {
        x.unwrap_or(f64::NAN)
    }
    fn read<'de, D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        Ok(Option::<f64>::deserialize(d)?.unwrap_or(f64::NAN))
    }
}

impl Column for u64 {
    fn as_number(&self) -> Option<f64> {
        Some(*self as f64)
    }
    fn from_number(x: Option<f64>) -> Self {
        // Counts travel as f64, exact below 2^53.
        x.map_or(0, |v| v as u64)
    }
    fn read<'de, D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        u64::deserialize(d)
    }
}

impl Column for String {
    fn as_number(&self) -> Option<f64> {
        None
    }
    fn from_number(_: Option<f64>) -> Self {
        String::new()
    }
    fn read<'de, D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        String::deserialize(d)
    }
}

fn read_column<'de, D: Deserializer<'de>, T: Column>(d: D) -> Result<T, D::Error> {
    T::read(d)
}

/// Declares [`MetricsRow`] from one list of `name: type` columns (f64, u64 or String).
macro_rules! metrics_row {
    ($(#[$m:meta])* { $($(#[$fm:meta])* $field:ident: $ty:ty),+ $(,)? }) => {
        $(#[$m])*
        #[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
        #[serde(deny_unknown_fields)]
        pub struct MetricsRow {
            $($(#[$fm])* #[serde(deserialize_with = "read_column")] pub $field: $ty,)+
        }

        impl MetricsRow {
            /// Every column's name, in file order.
            pub const COLUMNS: &'static [&'static str] = &[$(stringify!($field)),+];

            /// The number columns as (name, value), in file order.
            pub fn numbers(&self) -> Vec<(&'static str, f64)> {
                let mut out = Vec::with_capacity(Self::COLUMNS.len());
                $(if let Some(x) = Column::as_number(&self.$field) {
                    out.push((stringify!($field), x));
                })+
                out
            }

            /// A row from its number columns (`value(name)`); string columns are empty.
            pub fn from_numbers(value: impl Fn(&str) -> Option<f64>) -> Self {
                MetricsRow { $($field: Column::from_number(value(stringify!($field))),)+ }
            }
        }
    };
}

metrics_row!(
    /// One row of `metrics.csv` / `metrics.jsonl`: one training iteration. Episode means
    /// are over the episodes that finished during the iteration's collection (NaN when
    /// none did); returns are per agent, summed over an episode's steps.
    {
        /// The iteration, from 1.
        iteration: u64,
        /// Frames (env steps) trained on so far, this iteration's included.
        frames: u64,
        /// Episodes that finished during the collection.
        episodes: u64,
        /// Mean episode return per agent (the paper's "mean episode reward").
        return_mean: f64,
        /// Mean episode return of the holonomic agents.
        return_holonomic: f64,
        /// Mean episode return of the differential-drive agents.
        return_diff_drive: f64,
        /// The distance term's share of the return (R_dist).
        return_dist: f64,
        /// The goal term's share (R_goal).
        return_goal: f64,
        /// The collision term's share (R_coll).
        return_coll: f64,
        /// The communication term's share (R_comm).
        return_comm: f64,
        /// Targets acquired per episode.
        targets_acquired: f64,
        /// Collisions per episode (pair-steps in contact).
        collisions: f64,
        /// Safety-filter interventions per episode (agent-steps whose action it scaled).
        filter_interventions: f64,
        /// Agent-steps per episode where no candidate was feasible (the fallback acted).
        infeasible: f64,
        /// Non-finite actions per episode (agent-steps, replaced by zero).
        invalid_actions: f64,
        /// Steps per episode.
        episode_length: f64,
        /// Policy entropy of the holonomic type, nats (Monte-Carlo: mean -log π(a) over the
        /// update's samples).
        entropy_holonomic: f64,
        /// Policy entropy of the differential-drive type, nats.
        entropy_diff_drive: f64,
        /// Clipped surrogate loss (mean over the update's minibatches).
        policy_loss: f64,
        /// Value loss (MSE, mean over the minibatches).
        value_loss: f64,
        /// Approximate KL, mean(log π_old - log π) over the update.
        approx_kl: f64,
        /// Fraction of agent-samples with |ratio - 1| > ε.
        clip_fraction: f64,
        /// Explained variance of the critic's values against the returns.
        explained_variance: f64,
        /// Gradient norm of the policy (before clipping).
        grad_norm_actor: f64,
        /// Gradient norm of the critic (before clipping).
        grad_norm_critic: f64,
        /// Frames per second of the whole iteration (collection and update).
        frames_per_s: f64,
        /// Seconds of collection (gathering, with worker processes).
        collect_s: f64,
        /// Seconds of the update (and the weights' publication).
        learn_s: f64,
        /// The oldest chunk's policy version behind the newest (0 in sync mode).
        policy_lag: u64,
        /// Workers that contributed, and their frames: "id:frames;id:frames".
        frames_by_worker: String,
        /// Each worker's own frames/s over its last chunk (sim + filter + inference):
        /// "id:frames_per_s;...".
        worker_frames_per_s: String,
        /// Bytes of this iteration's rollout chunks.
        chunk_bytes: u64,
        /// Bytes the collectors copied into them from other buffers (the sim and the
        /// policy write everything else in place; the learner reads the chunks in place).
        collector_bytes_copied: u64,
        /// Frames sampled in another arithmetic than the learner's (a worker host whose
        /// `bf16` fell back to f32) with the current weights, whose log π_old the learner
        /// recomputed so the update starts exactly on-policy. 0 in rows written before
        /// the column existed.
        #[serde(default)]
        logp_recomputed: u64,
        /// Frames sampled in another arithmetic with older weights (async training):
        /// their stored log π_old is kept (the weights they came from are gone).
        #[serde(default)]
        logp_foreign: u64,
    }
);

impl MetricsRow {
    /// Σ of the workers' own frames/s (`worker_frames_per_s`); 0 without workers.
    pub fn workers_frames_per_s(&self) -> f64 {
        self.worker_frames_per_s.split(';').filter_map(|p| p.split_once(':')?.1.parse::<f64>().ok()).sum()
    }
}

/// Why `metrics.jsonl` could not be read.
#[derive(Debug, thiserror::Error)]
pub enum MetricsError {
    /// The file could not be read.
    #[error("cannot read {path}: {source}")]
    Io { path: String, source: std::io::Error },
    /// A complete line that is no metrics row (a damaged file, or another program's).
    #[error("{path} line {line}: not a metrics row of this skein: {source}")]
    Row { path: String, line: usize, source: serde_json::Error },
}

/// The rows of a `metrics.jsonl`. The one rule for every reader: a last line without its
/// newline is a row being written and is left out (a run that trains now); any other line
/// that is not a row is an error naming the file and line.
pub fn read_jsonl(path: &Path) -> Result<Vec<MetricsRow>, MetricsError> {
    let name = || path.display().to_string();
    let text = std::fs::read_to_string(path).map_err(|source| MetricsError::Io { path: name(), source })?;
    parse_jsonl(&text).map_err(|(line, source)| MetricsError::Row { path: name(), line, source })
}

/// The rows of a metrics.jsonl's text (see [`read_jsonl`]); a bad line as (line, error).
pub fn parse_jsonl(text: &str) -> Result<Vec<MetricsRow>, (usize, serde_json::Error)> {
    let complete = match text.rfind('\n') {
        Some(end) => &text[..end],
        None => "",
    };
    complete
        .lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty())
        .map(|(n, l)| serde_json::from_str(l).map_err(|e| (n + 1, e)))
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn row(it: u64) -> MetricsRow {
        MetricsRow { iteration: it, return_mean: 0.5, explained_variance: f64::NAN, ..Default::default() }
    }

    #[test]
    fn a_row_round_trips_through_jsonl_with_nan_as_null() {
        let text: String = (1..=2).map(|i| serde_json::to_string(&row(i)).unwrap() + "\n").collect();
        assert!(text.contains("\"explained_variance\":null"), "{text}");
        let back = parse_jsonl(&text).unwrap();
        assert_eq!(back.len(), 2);
        assert_eq!(back[1].iteration, 2);
        assert!(back[0].explained_variance.is_nan());
    }

    #[test]
    fn a_half_written_last_line_is_left_out_and_a_bad_line_before_it_is_an_error() {
        let good = serde_json::to_string(&row(1)).unwrap();
        let partial = format!("{good}\n{}", &good[..good.len() / 2]);
        assert_eq!(parse_jsonl(&partial).unwrap().len(), 1);
        let damaged = format!("{good}\n{{\"iteration\": 2}}\n{good}\n");
        let (line, e) = parse_jsonl(&damaged).unwrap_err();
        assert_eq!(line, 2);
        assert!(e.to_string().contains("missing field"), "{e}");
    }

    #[test]
    fn numbers_leave_the_strings_out_and_come_back_from_their_names() {
        let mut r = row(7);
        r.frames_by_worker = "0:6000;1:6000".into();
        let numbers = r.numbers();
        assert_eq!(numbers.len(), MetricsRow::COLUMNS.len() - 2);
        assert_eq!(numbers[0], ("iteration", 7.0));
        let back = MetricsRow::from_numbers(|name| numbers.iter().find(|(n, _)| *n == name).map(|p| p.1));
        assert_eq!(back.iteration, 7);
        assert_eq!(back.return_mean, 0.5);
        assert!(back.frames_by_worker.is_empty());
    }
}
