//! Who the workers are: the ones this learner starts, the node list's joins, leaves
//! and deaths, hung and stalled workers, and the plan that splits the envs over the
//! responsive ones.

use super::*;

/// What the learner knows of its workers' health.
#[derive(Default)]
pub(super) struct Health {
    /// When each worker was last heard of (a chunk or a stats record).
    pub(super) heard: BTreeMap<u32, Instant>,
    /// Workers in the node list declared hung, out of the plan until heard of again.
    pub(super) hung: BTreeSet<u32>,
    /// Workers that report (heartbeats) but delivered no chunk for a plan that assigned
    /// them envs, and how often in a row; a chunk of theirs clears it.
    pub(super) stalls: BTreeMap<u32, u32>,
    /// Workers stalled twice in a row: out of the plan (each also in `hung`) until this
    /// instant or until a chunk of theirs arrives.
    pub(super) benched: BTreeMap<u32, Instant>,
    /// How often each worker was benched (each time doubles its time out).
    pub(super) benches: BTreeMap<u32, u32>,
}

impl Cluster {
    /// The first plan waits for the workers started here (so that their first chunks
    /// split the envs as every later iteration does), or for `START_TIMEOUT`; fails when
    /// every one of them exited.
    pub(super) fn wait_for_workers(&mut self) -> anyhow::Result<()> {
        let t = Instant::now();
        while t.elapsed() < START_TIMEOUT {
            let peers = wire::scan(&self.run);
            if peers.workers.len() >= self.opts.workers {
                break;
            }
            if self.opts.workers > 0 && self.workers.all_exited() {
                bail!("every worker process exited before joining the run");
            }
            std::thread::sleep(Duration::from_millis(5));
        }
        Ok(())
    }

    /// Workers alive now.
    pub fn live_workers(&self) -> &BTreeSet<u32> {
        &self.live
    }

    /// Starts the next worker. In a process group of its own: the terminal's Ctrl-C
    /// reaches the learner only, which stops the workers through the plan once they have
    /// answered its last snapshot request (so that the final checkpoint holds their
    /// envs); its lines go to the terminal and the run's train.log, as the learner's do.
    pub(super) fn spawn(&mut self) -> anyhow::Result<u32> {
        let id = self.next_id;
        self.next_id += 1;
        self.workers.spawn(id)?;
        Ok(id)
    }

    /// Reads the node list: logs joins and leaves, cleans up after dead workers, starts
    /// replacements (with `respawn`), and re-splits the envs when the set changed.
    /// Returns whether the plan changed.
    pub fn refresh(&mut self) -> anyhow::Result<bool> {
        self.last_scan = Instant::now();
        // History (config, plan, weights) reaches a new subscriber only when the
        // publisher updates its connections.
        let _ = self.ports.config_pub.update_connections();
        let _ = self.ports.plan_pub.update_connections();
        if let Some(p) = &self.ports.restore_pub {
            let _ = p.update_connections();
        }
        let _ = self.ports.weights.update_connections();
        let peers = wire::scan(&self.run);
        // Reap children that exited.
        for (id, status) in &self.workers.reap() {
            if !peers.workers.contains(id) {
                tracing::info!("skein train: worker {id} exited ({status}){}", sigbus_hint(status));
            }
        }
        let now = self.responsive(&peers.workers);
        for w in now.difference(&self.live) {
            // Back in the plan (new, heard of again, or off the bench): stalls counted afresh.
            self.health.stalls.remove(w);
            tracing::info!("skein train: worker {w} joined");
            self.counters.joins += 1;
        }
        let gone: Vec<u32> = self.live.difference(&now).copied().collect();
        for w in &gone {
            if !self.health.hung.contains(w) {
                tracing::info!("skein train: worker {w} left");
                self.counters.leaves += 1;
            } else if self.opts.respawn {
                // A hung worker of ours is replaced like a dead one.
                self.workers.kill(*w);
            }
        }
        if self.opts.respawn {
            // Workers of other hosts come back by themselves when their link returns.
            let died = gone.iter().filter(|&&w| w < wire::REMOTE_WORKER_IDS && !self.workers.contains(w)).count();
            for _ in 0..died {
                let id = self.spawn()?;
                tracing::info!("skein train: started worker {id} in place of one that left");
            }
        }
        let changed = now != self.live;
        self.live = now;
        if changed || self.plan.epoch == 0 {
            self.resplit()?;
            return Ok(true);
        }
        Ok(false)
    }

    /// Splits the envs over the live workers and publishes it as a new plan (a new
    /// epoch, even where the split is the one before: a worker that missed the last
    /// plan, or whose bridge forwards only newer ones, gets this one).
    pub(super) fn resplit(&mut self) -> anyhow::Result<()> {
        let mut ids: Vec<u32> = self.live.iter().copied().collect();
        if ids.len() > self.n_envs {
            // More workers (remote ones joining) than envs: the surplus waits, with no
            // envs, until a worker of the plan leaves.
            let idle = &ids[self.n_envs..];
            tracing::info!(
                "skein train: {} workers for {} envs: worker{} {idle:?} wait{} without envs",
                ids.len(),
                self.n_envs,
                if idle.len() == 1 { "" } else { "s" },
                if idle.len() == 1 { "s" } else { "" }
            );
            ids.truncate(self.n_envs);
        }
        let split = wire::split_envs(self.n_envs, &ids);
        self.plan.epoch += 1;
        self.received.clear();
        self.plan.n_workers = split.len() as u32;
        self.plan.workers = [wire::Assignment::default(); wire::MAX_WORKERS];
        self.plan.workers[..split.len()].copy_from_slice(&split);
        self.publish_plan()
    }

    /// The workers of the plan that have no chunk in `chunks` after the hang timeout
    /// since `since` (the plan or the wait began) and whose newest `stats` record, sent
    /// after `since` and within `IDLE_EVIDENCE`, says why: it holds another plan or
    /// weights the learner cannot use (an async worker collects with them), or
    /// its last chunk is the awaited one, or (a waiting worker's heartbeat, 12 s more)
    /// it holds both and does not collect. A collecting worker sends nothing until its
    /// chunk is done, so a slow one is never taken for a stalled one (a silent one is
    /// hung, see [`Self::responsive`]).
    pub(super) fn stalled(
        &self,
        chunks: &BTreeMap<u32, (RolloutHeader, CheckedRollout, ChunkSample)>,
        since: Instant,
        version: u64,
    ) -> Vec<(u32, Stall)> {
        let waited = since.elapsed();
        let timeout = self.hang_timeout();
        if waited <= timeout {
            return Vec::new();
        }
        let delivered: BTreeSet<u32> = chunks.values().map(|(h, _, _)| h.worker).collect();
        let (epoch, version) = (self.plan.epoch as f64, version as f64);
        let mut out = Vec::new();
        for a in &self.plan.workers[..self.plan.n_workers as usize] {
            let Some((hb, at)) = self.worker_stats.get(&a.worker) else { continue };
            if delivered.contains(&a.worker) || at.elapsed() >= IDLE_EVIDENCE || *at <= since {
                continue;
            }
            let wv = hb.weights_version;
            let unusable = match self.opts.mode {
                TrainMode::Sync => wv != version,
                TrainMode::Async => wv < 0.0 || wv > version || version - wv > self.opts.max_policy_lag as f64,
            };
            let why = if hb.plan_epoch != epoch {
                Stall::OtherPlan(hb.plan_epoch)
            } else if unusable {
                Stall::OtherWeights(wv)
            } else if hb.done_epoch == epoch && hb.done_version == version {
                Stall::ChunkLost
            } else {
                Stall::Idle
            };
            let idle = hb.busy == 0.0;
            if why != Stall::Idle || (idle && waited > timeout + RESTORE_ALLOWANCE) {
                out.push((a.worker, why));
            }
        }
        out
    }

    /// Deals with workers that stalled (see [`Self::stalled`]). The first time, what it
    /// lacks goes out again: the weights, or the plan as a new epoch (which also makes it
    /// collect again where its chunk was lost). The second time in a row it is out of the
    /// plan (replaced, if it is ours and `respawn`) for `BENCH_FIRST`, doubling each
    /// time, or until a chunk of it arrives. Returns whether the plan changed (the
    /// iteration's chunks then start over).
    pub(super) fn on_stalled(&mut self, stalled: &[(u32, Stall)], waited: Duration) -> anyhow::Result<bool> {
        let mut replan = false;
        for &(w, why) in stalled {
            let n = self.health.stalls.entry(w).or_insert(0);
            *n += 1;
            let cause = why.cause();
            if *n == 1 {
                let remedy = if matches!(why, Stall::OtherWeights(_)) {
                    self.resend_weights()?;
                    "sending the weights again"
                } else {
                    replan = true;
                    "sending the plan again"
                };
                tracing::info!(
                    "skein train: worker {w} reports but sent no rollouts in {:.1} s (timeout {:.1} s): {cause}; {remedy}",
                    waited.as_secs_f64(),
                    self.hang_timeout().as_secs_f64()
                );
                continue;
            }
            let times = self.health.benches.entry(w).or_insert(0);
            *times += 1;
            let out_for = BENCH_FIRST.saturating_mul(1 << (*times - 1).min(10)).min(BENCH_MAX);
            self.health.benched.insert(w, Instant::now() + out_for);
            self.health.hung.insert(w);
            self.counters.hangs += 1;
            replan = true;
            let replaced = self.opts.respawn && self.workers.contains(w);
            tracing::info!(
                "skein train: worker {w} reports but sent no rollouts again in {:.1} s ({cause}); it is out of the plan{}",
                waited.as_secs_f64(),
                if replaced {
                    ", and is replaced".to_string()
                } else {
                    format!(" for {:.0} s, or until a chunk of it arrives", out_for.as_secs_f64())
                }
            );
        }
        if replan && !self.refresh()? {
            self.resplit()?;
        }
        Ok(replan)
    }

    /// How long a live worker may stay silent before it counts as hung.
    pub(super) fn hang_timeout(&self) -> Duration {
        self.opts.worker_timeout.unwrap_or_else(|| {
            if self.slowest_chunk_s > 0.0 {
                Duration::from_secs_f64(5.0 + 3.0 * self.slowest_chunk_s)
            } else {
                FIRST_CHUNK_TIMEOUT
            }
        })
    }

    /// The workers of the node list `alive` that are not hung: heard of within the
    /// timeout (a worker is heard of when it joins, sends a chunk or a stats record).
    /// Logs each worker that hangs and each that is heard of again.
    pub(super) fn responsive(&mut self, alive: &BTreeSet<u32>) -> BTreeSet<u32> {
        self.read_stats();
        let timeout = self.hang_timeout();
        self.health.heard.retain(|w, _| alive.contains(w));
        self.health.hung.retain(|w| alive.contains(w));
        self.health.stalls.retain(|w, _| alive.contains(w));
        self.health.benched.retain(|w, _| alive.contains(w));
        self.health.benches.retain(|w, _| alive.contains(w));
        let mut out = BTreeSet::new();
        for &w in alive {
            if let Some(&until) = self.health.benched.get(&w) {
                if Instant::now() < until {
                    continue;
                }
                // Its stall count starts afresh in `refresh`, as it joins the plan again.
                self.health.benched.remove(&w);
                self.health.hung.remove(&w);
                tracing::info!("skein train: worker {w} is taken back into the plan, for another try");
            }
            let heard = *self.health.heard.entry(w).or_insert_with(Instant::now);
            let silent = heard.elapsed();
            if silent > timeout {
                if self.health.hung.insert(w) {
                    tracing::info!(
                        "skein train: worker {w} is hung: nothing from it for {:.1} s (timeout {:.1} s); its envs go to the others",
                        silent.as_secs_f64(),
                        timeout.as_secs_f64()
                    );
                    self.counters.hangs += 1;
                }
                continue;
            }
            if self.health.hung.remove(&w) {
                tracing::info!("skein train: worker {w} is heard of again; it rejoins with a new plan");
            }
            out.insert(w);
        }
        out
    }
}
