//! The workers' envs for a checkpoint (asked for through the plan, joined into one
//! snapshot) and a resumed run's envs handed back to them.

use super::*;

impl Cluster {
    /// The envs of every worker as they stand before the chunk of weights `version`
    /// (for the checkpoint of iteration `version`): asks through the plan (same epoch)
    /// and waits up to the hang timeout for answers that cover every env. `None`, and
    /// why, where that cannot be had: async mode (workers never stand still), workers
    /// of other hosts (their answers do not cross the bridge), or a worker that did not
    /// answer in time; the checkpoint then holds no envs and a resume starts them
    /// afresh.
    pub fn env_snapshot(&mut self, version: u64) -> Option<CollectorSnapshot> {
        let why = match self.collect_snapshot(version) {
            Ok(snap) => return Some(snap),
            Err(why) => why,
        };
        tracing::info!(
            "skein train: the checkpoint of iteration {version} holds no envs ({why}); a resume from it starts them afresh"
        );
        None
    }

    pub(super) fn collect_snapshot(&mut self, version: u64) -> Result<CollectorSnapshot, String> {
        if self.opts.mode == TrainMode::Async {
            return Err("async mode".into());
        }
        if self.bridge.is_some() {
            return Err("workers of other hosts take part".into());
        }
        while self.ports.snapshots_sub.receive().ok().flatten().is_some() {}
        self.plan.snapshot = version;
        let published = self.publish_plan();
        self.plan.snapshot = 0;
        published.map_err(|e| format!("{e:#}"))?;
        let want: BTreeMap<u32, wire::Assignment> =
            self.plan.workers[..self.plan.n_workers as usize].iter().map(|a| (a.worker, *a)).collect();
        if want.is_empty() {
            return Err("no worker holds envs".into());
        }
        let mut parts: BTreeMap<u32, (usize, CollectorSnapshot)> = BTreeMap::new();
        let deadline = Instant::now() + self.hang_timeout();
        let mut last_look = Instant::now();
        while parts.len() < want.len() {
            if last_look.elapsed() >= MEMBERSHIP_PERIOD {
                last_look = Instant::now();
                let alive = wire::scan(&self.run).workers;
                if let Some(gone) = want.keys().find(|w| !alive.contains(w)) {
                    return Err(format!("worker {gone} is gone"));
                }
            }
            match self.ports.snapshots_sub.receive() {
                Ok(Some(sample)) => {
                    let h = *sample.user_header();
                    if h.version != version || !want.contains_key(&h.worker) {
                        continue;
                    }
                    if h.n_envs == 0 {
                        return Err(format!("worker {} does not hold them", h.worker));
                    }
                    if want.get(&h.worker).is_none_or(|a| a.env_start != h.env_start || a.n_envs != h.n_envs) {
                        continue;
                    }
                    match env_transfer::decode(&h, sample.payload(), self.run_hash) {
                        Ok(snap) => {
                            parts.insert(h.worker, (h.env_start as usize, snap));
                        }
                        Err(e) => return Err(format!("worker {}: {e}", h.worker)),
                    }
                }
                Ok(None) if Instant::now() < deadline => std::thread::sleep(Duration::from_millis(2)),
                Ok(None) => {
                    let silent: Vec<u32> = want.keys().filter(|w| !parts.contains_key(w)).copied().collect();
                    return Err(format!(
                        "no answer from worker(s) {silent:?} within {:.1} s",
                        self.hang_timeout().as_secs_f64()
                    ));
                }
                Err(e) => return Err(format!("snapshots: {e}")),
            }
        }
        CollectorSnapshot::join(parts.into_values().collect(), self.n_envs)
    }

    /// Hands a resumed run's envs (all of them, as they stood before the chunk of weights
    /// `version`) to the workers: each takes its range when it builds its first envs
    /// for a chunk of that version, whatever the split (history 1 reaches the late).
    pub fn publish_restore(&mut self, version: u64, snap: &CollectorSnapshot) -> anyhow::Result<()> {
        let bytes = env_transfer::encode(snap);
        let publisher = self
            .ports
            .services
            .restore
            .publisher_builder()
            .initial_max_slice_len(bytes.len())
            .create()
            .with_context(|| format!("cannot create the restore publisher for {} bytes of envs", bytes.len()))?;
        let n_envs = u32::try_from(snap.envs.len()).context("too many envs to restore")?;
        let mut s = publisher.loan_slice_uninit(bytes.len()).context("cannot loan a sample for the resumed envs")?;
        *s.user_header_mut() = env_transfer::header(self.run_hash, Sender::Learner.id(), version, 0, n_envs, &bytes);
        s.write_from_slice(&bytes).send().context("cannot publish the resumed envs")?;
        self.ports.restore_pub = Some(publisher);
        self.plan.restore = version;
        if self.plan.epoch > 0 {
            self.publish_plan()?;
        }
        Ok(())
    }
}
