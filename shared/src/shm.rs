//! The shared memory a run's services take from `/dev/shm`, computed from the same
//! service shapes that `services` builds them with, so that a run too large for the
//! machine is refused with numbers before any process starts (iceoryx2 itself only says
//! `UnableToCreateDataSegment`, from inside the worker that failed).

use crate::stats::StatsRecord;
use crate::wire::{Plan, RolloutHeader, WeightsHeader};
use std::path::Path;

/// What iceoryx2 0.10 sizes each publisher's data segment of a publish-subscribe
/// service by.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PubSubShape {
    /// Publishers at once.
    pub max_publishers: usize,
    /// Subscribers at once.
    pub max_subscribers: usize,
    /// Samples each subscriber queues.
    pub buffer: usize,
    /// Samples each subscriber may hold at once.
    pub borrowed: usize,
    /// Samples a late subscriber receives.
    pub history: usize,
}

impl PubSubShape {
    /// Samples in one publisher's data segment that loans at most `loans` at once:
    /// subscribers x (buffer + borrowed) + history + loans (iceoryx2 0.10,
    /// `required_amount_of_samples_per_data_segment`).
    pub fn samples(&self, loans: usize) -> Option<usize> {
        self.max_subscribers
            .checked_mul(self.buffer.checked_add(self.borrowed)?)?
            .checked_add(self.history)?
            .checked_add(loans)
    }
}

/// Samples a publisher loans at once unless its builder says otherwise (iceoryx2 0.10's
/// `publisher_max_loaned_samples`).
pub const DEFAULT_LOANS: usize = 2;
/// Samples a worker's rollout publisher loans at once.
pub const ROLLOUT_LOANS: usize = 1;

/// The default place of POSIX shared memory on Linux, where iceoryx2 puts its segments.
pub const SHM_DIR: &str = "/dev/shm";

/// The shared memory of one run, in bytes, by what takes it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ShmNeed {
    /// Worker processes on this host.
    pub workers: usize,
    /// One worker's rollout publisher: its samples x one chunk of every env of the run
    /// (the plan may give one worker all envs).
    pub rollouts_per_worker: u64,
    /// Samples of one rollout publisher.
    pub rollout_samples: usize,
    /// One chunk of every env, bytes.
    pub chunk_bytes: u64,
    /// One worker's stats publisher.
    pub stats_per_worker: u64,
    /// The learner's weights, config, plan and stats publishers.
    pub learner: u64,
    /// Everything.
    pub total: u64,
}

/// Bytes of one sample holding `header` and `floats` values of `elem` bytes (a lower
/// bound: iceoryx2 adds a few bytes of its own per sample).
fn sample_bytes(header: usize, elem: usize, floats: usize) -> Option<u64> {
    (floats as u64).checked_mul(elem as u64)?.checked_add(header as u64)
}

fn segment(shape: PubSubShape, loans: usize, sample: Option<u64>) -> Option<u64> {
    (shape.samples(loans)? as u64).checked_mul(sample?)
}

/// The shared memory of a run with `workers` worker processes on this host, whose
/// chunk of all envs holds `chunk_floats` values and whose actor has `n_params`
/// parameters; `None` when it overflows u64 (it then fits nowhere).
pub fn run_need(workers: usize, chunk_floats: usize, n_params: usize) -> Option<ShmNeed> {
    use crate::services::{CONFIG, MAX_CONFIG_BYTES, PLAN, ROLLOUTS, STATS, WEIGHTS};
    let f32_bytes = std::mem::size_of::<f32>();
    let chunk_bytes = (chunk_floats as u64).checked_mul(f32_bytes as u64)?;
    let rollouts_per_worker =
        segment(ROLLOUTS, ROLLOUT_LOANS, sample_bytes(size_of::<RolloutHeader>(), f32_bytes, chunk_floats))?;
    let stats_per_worker = segment(STATS, DEFAULT_LOANS, sample_bytes(size_of::<StatsRecord>(), 1, 0))?;
    let learner = [
        segment(WEIGHTS, DEFAULT_LOANS, sample_bytes(size_of::<WeightsHeader>(), f32_bytes, n_params))?,
        segment(CONFIG, DEFAULT_LOANS, sample_bytes(0, 1, MAX_CONFIG_BYTES))?,
        segment(PLAN, DEFAULT_LOANS, sample_bytes(size_of::<Plan>(), 1, 0))?,
        stats_per_worker,
    ]
    .iter()
    .try_fold(0u64, |a, b| a.checked_add(*b))?;
    let per_worker = rollouts_per_worker.checked_add(stats_per_worker)?;
    let total = (workers as u64).checked_mul(per_worker)?.checked_add(learner)?;
    Some(ShmNeed {
        workers,
        rollouts_per_worker,
        rollout_samples: ROLLOUTS.samples(ROLLOUT_LOANS)?,
        chunk_bytes,
        stats_per_worker,
        learner,
        total,
    })
}

/// Bytes an unprivileged process may still allocate in the file system at `dir`.
pub fn available(dir: &Path) -> std::io::Result<u64> {
    let s = rustix::fs::statvfs(dir)?;
    Ok(s.f_bavail.saturating_mul(s.f_frsize))
}

/// `12.3 GiB`, `4.0 MiB`, `512 B`.
pub fn human_bytes(b: u64) -> String {
    const UNITS: [(&str, u64); 3] = [("GiB", 1 << 30), ("MiB", 1 << 20), ("KiB", 1 << 10)];
    for (unit, size) in UNITS {
        if b >= size {
            return format!("{:.1} {unit}", b as f64 / size as f64);
        }
    }
    format!("{b} B")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn samples_follow_iceoryx2s_rule() {
        let s = PubSubShape { max_publishers: 3, max_subscribers: 4, buffer: 2, borrowed: 1, history: 1 };
        assert_eq!(s.samples(2), Some(4 * 3 + 1 + 2));
        let huge = PubSubShape { max_subscribers: usize::MAX, ..s };
        assert_eq!(huge.samples(1), None);
    }

    #[test]
    fn the_rollout_segments_grow_with_workers_and_chunk() {
        let a = run_need(1, 1000, 10).unwrap();
        let b = run_need(2, 1000, 10).unwrap();
        let c = run_need(1, 2000, 10).unwrap();
        assert_eq!(b.total - a.total, a.rollouts_per_worker + a.stats_per_worker);
        assert_eq!(c.rollouts_per_worker - a.rollouts_per_worker, a.rollout_samples as u64 * 4000);
        assert_eq!(a.chunk_bytes, 4000);
        assert!(run_need(usize::MAX, usize::MAX / 2, 10).is_none());
    }

    #[test]
    fn bytes_read_as_people_write_them() {
        assert_eq!(human_bytes(512), "512 B");
        assert_eq!(human_bytes(3 << 20), "3.0 MiB");
        assert_eq!(human_bytes(5 << 29), "2.5 GiB");
    }

    #[test]
    fn dev_shm_reports_free_space() {
        // Every Linux host this runs on mounts it; the number is whatever is free.
        if Path::new(SHM_DIR).is_dir() {
            available(Path::new(SHM_DIR)).unwrap();
        }
        assert!(available(Path::new("/no/such/dir")).is_err());
    }
}
