//! One iteration's chunks: gathered from the rollouts service, each header checked,
//! until they tile the envs, and held in shared memory while MAPPO reads them.

use super::*;

/// One iteration's chunks, sorted by first env.
pub struct Gathered {
    /// (header, its checked layout and precision, sample) per chunk.
    pub chunks: Vec<(RolloutHeader, CheckedRollout, ChunkSample)>,
    /// Frames per worker id, for the progress line.
    pub frames_by_worker: BTreeMap<u32, usize>,
    /// Largest policy lag among the chunks.
    pub max_lag: u64,
    /// The learner's weights version the chunks were gathered for.
    pub version: u64,
}

impl Gathered {
    /// Bytes the workers copied into these chunks, and the chunks' bytes.
    pub fn copy_counts(&self) -> (u64, u64) {
        self.chunks.iter().fold((0, 0), |(c, b), (h, l, _)| (c + h.bytes_copied as u64, b + 4 * l.layout.len() as u64))
    }
}

impl Gathered {
    /// The chunks as the learner reads them, in place.
    pub fn views(&self) -> Vec<Chunk<'_>> {
        self.chunks
            .iter()
            .map(|(h, c, s)| Chunk {
                layout: c.layout,
                data: s.payload(),
                sampled_in: c.sampled_in,
                lag: self.version.saturating_sub(h.policy_version),
            })
            .collect()
    }
}

impl Cluster {
    /// Waits for the chunks of policy `version` that cover every env once (sync), or
    /// for any chunks within the lag limit that cover every env (async). `None` when
    /// Ctrl-C or SIGTERM arrived meanwhile.
    pub fn gather(&mut self, version: u64) -> anyhow::Result<Option<Gathered>> {
        let mut chunks: BTreeMap<u32, (RolloutHeader, CheckedRollout, ChunkSample)> = BTreeMap::new();
        let mut waiting_since = Instant::now();
        // Since when the current plan's chunks of this version are awaited.
        let mut plan_since = Instant::now();
        loop {
            if self.last_scan.elapsed() >= MEMBERSHIP_PERIOD && self.refresh()? {
                // A new plan: chunks of the old split no longer tile the envs.
                self.drop_gathered(&mut chunks, "the plan changed");
                plan_since = Instant::now();
            }
            while let Some(sample) = self.ports.rollouts.receive().context("receive")? {
                let h = *sample.user_header();
                // Taken out of its queue, whatever the checks below say (a queue is FIFO:
                // the newest is the last one taken, also for a restarted worker whose
                // seqs start again at 0).
                if h.magic == MAGIC
                    && h.run == self.run_hash
                    && h.plan_epoch == self.plan.epoch
                    && self.plan.assignment(h.worker).is_some()
                {
                    self.received.insert(h.worker, (h.plan_epoch, h.seq.saturating_add(1)));
                }
                if self.live.contains(&h.worker) || self.health.hung.contains(&h.worker) {
                    self.health.heard.insert(h.worker, Instant::now());
                }
                if self.health.benched.remove(&h.worker).is_some() {
                    tracing::info!("skein train: worker {} sends rollouts again; it rejoins with a new plan", h.worker);
                }
                let checked = match wire::check_rollout(&h, sample.payload().len(), self.run_hash, &self.per_env) {
                    Ok(c) => c,
                    Err(e) => {
                        self.counters.rejected += 1;
                        tracing::warn!("skein train: refused a chunk from worker {}: {e}", h.worker);
                        continue;
                    }
                };
                if let Some(why) = self.stale_cause(&h, checked.layout.n_steps, version) {
                    self.counters.stale += 1;
                    tracing::info!("skein train: dropped a stale chunk of worker {} {why}", h.worker);
                    continue;
                }
                if checked.sampled_in != self.precision && self.other_precision.insert(h.worker) {
                    tracing::warn!(
                        "skein train: worker {} computes its products in {} (this learner: {}; a host without oneDNN runs bf16 as f32): the learner recomputes the log-probabilities of its chunks{}",
                        h.worker,
                        checked.sampled_in.name(),
                        self.precision.name(),
                        if self.opts.mode == TrainMode::Async {
                            " made with the current weights; those made with older weights keep theirs"
                        } else {
                            ""
                        }
                    );
                }
                // It works again: stalls counted afresh, a bench starts at `BENCH_FIRST`.
                self.health.stalls.remove(&h.worker);
                self.health.benches.remove(&h.worker);
                chunks.insert(h.env_start, (h, checked, sample));
            }
            if !self.live.is_empty() && tiles(&chunks, self.n_envs) {
                break;
            }
            let stalled = self.stalled(&chunks, plan_since, version);
            if !stalled.is_empty() {
                if self.on_stalled(&stalled, plan_since.elapsed())? {
                    self.drop_gathered(&mut chunks, "a stalled worker's envs were re-split");
                }
                plan_since = Instant::now();
            }
            if shared::services::stop_requested() {
                return Ok(None);
            }
            if let Some(b) = &mut self.bridge
                && let Ok(Some(status)) = b.try_wait()
            {
                self.bridge = None;
                if self.live.is_empty() && self.workers.is_empty() {
                    bail!("`skein bridge` exited ({status}) and no worker is alive here");
                }
                tracing::info!("skein train: `skein bridge` exited ({status}); workers of other hosts cannot join");
            }
            let remote = self.bridge.is_some();
            if self.live.is_empty() && self.workers.is_empty() && !self.opts.respawn && !remote {
                bail!("no worker is alive to collect rollouts (start one with `skein worker --run {}`)", self.run);
            }
            if waiting_since.elapsed() > Duration::from_secs(30) {
                tracing::info!("skein train: still waiting for rollouts ({} workers alive)", self.live.len());
                waiting_since = Instant::now();
            }
            // Asleep until a worker announces a chunk (or the next membership look).
            self.ports.control.wait(MEMBERSHIP_PERIOD.saturating_sub(self.last_scan.elapsed()));
        }
        let mut frames_by_worker = BTreeMap::new();
        let mut max_lag = 0;
        for (h, c, _) in chunks.values() {
            *frames_by_worker.entry(h.worker).or_insert(0) += c.layout.n_steps * c.layout.n_envs;
            max_lag = max_lag.max(version.saturating_sub(h.policy_version));
        }
        Ok(Some(Gathered { chunks: chunks.into_values().collect(), frames_by_worker, max_lag, version }))
    }

    /// Why chunk `h` (of `n_steps` steps) cannot go into the batch of weights `version`:
    /// `None` when it can. The cause is worded to follow "dropped a stale chunk of
    /// worker W".
    fn stale_cause(&self, h: &RolloutHeader, n_steps: usize, version: u64) -> Option<String> {
        if h.plan_epoch != self.plan.epoch {
            // A worker that missed a re-split (it was hung, or the plan changed
            // mid-chunk): its chunk tiles the old split, not this one.
            return Some(format!("made under plan {} (the plan is now {})", h.plan_epoch, self.plan.epoch));
        }
        let Some(a) = self.plan.assignment(h.worker) else {
            return Some(format!("made under plan {}, which gives it no envs", h.plan_epoch));
        };
        if (a.env_start, a.n_envs) != (h.env_start, h.n_envs) || n_steps != self.plan.n_steps as usize {
            return Some(format!(
                "for envs {}..{} x {n_steps} steps (its plan assigns envs {}..{} x {} steps)",
                h.env_start,
                h.env_start + h.n_envs,
                a.env_start,
                a.env_start + a.n_envs,
                self.plan.n_steps
            ));
        }
        if h.policy_version > version {
            // A previous session's weights, newer than the learner's.
            return Some(format!("made with weights {} (the learner is at {version})", h.policy_version));
        }
        let lag = version - h.policy_version;
        match self.opts.mode {
            TrainMode::Sync if lag > 0 => {
                Some(format!("made with weights {} (this iteration takes weights {version})", h.policy_version))
            }
            // A worker that was hung while the learner trained on: its chunk is older
            // than the lag limit allows.
            TrainMode::Async if lag > self.opts.max_policy_lag => Some(format!(
                "made with weights {} (the learner is at {version}, max lag {})",
                h.policy_version, self.opts.max_policy_lag
            )),
            _ => None,
        }
    }

    /// Drops the chunks gathered so far for this iteration, each counted as stale and
    /// logged with `why` (the plan they tile changed).
    fn drop_gathered(&mut self, chunks: &mut BTreeMap<u32, (RolloutHeader, CheckedRollout, ChunkSample)>, why: &str) {
        for (h, _, _) in chunks.values() {
            self.counters.stale += 1;
            tracing::info!(
                "skein train: dropped a stale chunk of worker {} made under plan {} ({why} before the iteration's chunks were in)",
                h.worker,
                h.plan_epoch
            );
        }
        chunks.clear();
    }
}

/// Do the chunks (by first env) cover envs 0..n exactly once?
fn tiles(chunks: &BTreeMap<u32, (RolloutHeader, CheckedRollout, ChunkSample)>, n: usize) -> bool {
    let mut next = 0usize;
    for (start, (_, c, _)) in chunks {
        if *start as usize != next {
            return false;
        }
        next += c.layout.n_envs;
    }
    next == n
}
