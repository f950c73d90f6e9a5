//! The shared memory a run writes into `/dev/shm`, so that a run too large for the
//! machine is refused with numbers before any process starts: past what the tmpfs has,
//! the worker that writes the next page dies of SIGBUS mid-run (and a segment iceoryx2
//! cannot map at all fails inside the worker with `UnableToCreateDataSegment`). Also
//! the shapes of the publish-subscribe services, which `services` builds them from.

use crate::stats::StatsRecord;
use crate::wire::{RolloutHeader, WeightsHeader};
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
    /// Whether a full subscriber queue drops its oldest sample (`false`: the publisher
    /// applies backpressure instead).
    pub safe_overflow: bool,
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

/// Samples a worker's rollout publisher loans at once.
pub const ROLLOUT_LOANS: usize = 1;

/// The default place of POSIX shared memory on Linux, where iceoryx2 puts its segments.
pub const SHM_DIR: &str = "/dev/shm";

/// Rollout samples a sync-mode worker writes over a run: one in steady state (the
/// learner returns a chunk before the worker loans the next; measured on iceoryx2 0.10:
/// 2 workers x 49.4 MiB ran in a 120 MiB /dev/shm and died in 64 MiB), and a second
/// after a re-split, when it loans its next chunk while the learner still holds the
/// old plan's. A tmpfs keeps a page once written, so both count.
pub const SYNC_IN_FLIGHT: usize = 2;

/// The shared memory a run writes, in bytes, by who writes it. A segment's nominal size
/// (samples x the largest chunk) is not what must fit: /dev/shm is a tmpfs, which gives
/// a page when it is first written, and a writer that finds none dies of SIGBUS. What a
/// run writes is each worker's own chunk, in as many samples as can be in flight
/// ([`SYNC_IN_FLIGHT`], every sample of the segment in async mode). Not counted: the
/// larger shares of the workers that remain when others die.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ShmNeed {
    /// Worker processes on this host.
    pub workers: usize,
    /// Samples of a worker's rollouts in flight at once.
    pub in_flight: usize,
    /// One chunk of one worker's share of the envs, bytes.
    pub chunk_bytes: u64,
    /// What one worker writes (in sync mode with its envs for a checkpoint).
    pub per_worker: u64,
    /// What the learner writes: the weights (history, a loan, one in flight) and the
    /// config.
    pub learner: u64,
    /// Everything.
    pub total: u64,
}

/// What a run with `workers` worker processes on this host writes into shared memory,
/// each worker's chunk holding `chunk_floats` values and its envs `snapshot_bytes` when
/// a checkpoint asks for them (sync mode), its actor `n_params` parameters; `None` when
/// it overflows u64 (it then fits nowhere).
pub fn run_need(
    workers: usize,
    chunk_floats: usize,
    asynchronous: bool,
    n_params: usize,
    snapshot_bytes: u64,
) -> Option<ShmNeed> {
    use crate::services::{MAX_CONFIG_BYTES, ROLLOUTS};
    let f32_bytes = size_of::<f32>() as u64;
    let chunk_bytes = (chunk_floats as u64).checked_mul(f32_bytes)?;
    let in_flight = if asynchronous { ROLLOUTS.samples(ROLLOUT_LOANS)? } else { SYNC_IN_FLIGHT };
    let sample = chunk_bytes.checked_add(size_of::<RolloutHeader>() as u64)?;
    let per_worker = sample
        .checked_mul(in_flight as u64)?
        .checked_add(size_of::<StatsRecord>() as u64)?
        .checked_add(if asynchronous { 0 } else { snapshot_bytes })?;
    let weights = (n_params as u64).checked_mul(f32_bytes)?.checked_add(size_of::<WeightsHeader>() as u64)?;
    let learner = weights.checked_mul(3)?.checked_add(MAX_CONFIG_BYTES as u64)?;
    let total = (workers as u64).checked_mul(per_worker)?.checked_add(learner)?;
    Some(ShmNeed { workers, in_flight, chunk_bytes, per_worker, learner, total })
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
        let s = PubSubShape {
            max_publishers: 3,
            max_subscribers: 4,
            buffer: 2,
            borrowed: 1,
            history: 1,
            safe_overflow: true,
        };
        assert_eq!(s.samples(2), Some(4 * 3 + 1 + 2));
        let huge = PubSubShape { max_subscribers: usize::MAX, ..s };
        assert_eq!(huge.samples(1), None);
    }

    #[test]
    fn what_a_run_writes_grows_with_workers_chunks_and_async() {
        let a = run_need(1, 1000, false, 10, 0).unwrap();
        let b = run_need(2, 1000, false, 10, 0).unwrap();
        let c = run_need(1, 2000, false, 10, 0).unwrap();
        let d = run_need(1, 1000, true, 10, 0).unwrap();
        assert_eq!(b.total - a.total, a.per_worker);
        assert_eq!(c.per_worker - a.per_worker, 4000 * SYNC_IN_FLIGHT as u64);
        assert_eq!(a.chunk_bytes, 4000);
        assert_eq!((a.in_flight, d.in_flight), (SYNC_IN_FLIGHT, 5));
        assert!(d.per_worker > 2 * a.per_worker);
        let e = run_need(1, 1000, false, 10, 500).unwrap();
        assert_eq!(e.per_worker - a.per_worker, 500, "sync workers hand over their envs");
        assert_eq!(run_need(1, 1000, true, 10, 500).unwrap(), d, "async workers do not");
        assert!(run_need(usize::MAX, usize::MAX / 2, false, 10, 0).is_none());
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
