//! The learner's end of a bridge (`--listen`): a stand-in node and a rollouts publisher
//! per remote worker while its host's liveliness token lives, and the remote chunks
//! published on this host once whole.

use super::*;

pub(super) struct LearnerSide {
    pub(super) weights_sub: Subscriber<ipc::Service, [f32], WeightsHeader>,
    pub(super) plan_sub: Subscriber<ipc::Service, Plan, ()>,
    pub(super) config_sub: Subscriber<ipc::Service, [u8], ()>,
    /// One rollouts publisher and one stand-in node per remote worker.
    pub(super) remote: BTreeMap<u32, (Node<ipc::Service>, RolloutPublisher)>,
    pub(super) max_chunk: usize,
    pub(super) latest: Arc<Mutex<Latest>>,
    pub(super) token: Option<zenoh::liveliness::LivelinessToken>,
    pub(super) learner_seen: Option<Instant>,
}

impl LearnerSide {
    /// The learner host's ports; waits up to `timeout` for the run's config (the chunk
    /// sizes come from it).
    pub(super) fn open(services: &RunServices, run: &str, timeout: Duration) -> anyhow::Result<Self> {
        let config_sub = services.config.subscriber_builder().create().context("config subscriber")?;
        let (text, cfg) = shared::services::receive_config(&config_sub, run, timeout)?;
        let steps = cfg.train.frames_per_batch / cfg.train.n_envs;
        let latest = Latest {
            frames: BTreeMap::from([("config", Arc::new(frames::encode_config(wire::run_hash(run), text.as_bytes())))]),
        };
        Ok(LearnerSide {
            weights_sub: services.weights.subscriber_builder().create().context("weights subscriber")?,
            plan_sub: services.plan.subscriber_builder().create().context("plan subscriber")?,
            config_sub,
            remote: BTreeMap::new(),
            max_chunk: ChunkLayout::for_config(&cfg, cfg.train.n_envs, steps).len(),
            latest: Arc::new(Mutex::new(latest)),
            token: None,
            learner_seen: None,
        })
    }
    /// A remote worker's liveliness token came (`put`) or went: its stand-in node and
    /// rollouts publisher on this host are made or dropped. A token with the id of a
    /// worker of this host is refused.
    pub(super) fn on_worker_token(
        &mut self,
        run: &str,
        services: &RunServices,
        counters: &mut BridgeCounters,
        what: &str,
        put: bool,
    ) -> anyhow::Result<()> {
        let Ok(id) = what.parse::<u32>() else {
            tracing::warn!("skein bridge: ignored a liveliness token {what:?} (not a worker id)");
            return Ok(());
        };
        if put && !self.remote.contains_key(&id) {
            if wire::scan(run).workers.contains(&id) {
                tracing::warn!("skein bridge: remote worker {id} has the id of a worker on this host; refused");
                return Ok(());
            }
            let n = node(&wire::worker_node(run, id))?;
            let p = services
                .rollouts
                .publisher_builder()
                .initial_max_slice_len(self.max_chunk)
                .max_loaned_samples(1)
                .backpressure_strategy(BackpressureStrategy::RetryUntilDelivered)
                .set_backpressure_handler(rollout_backpressure)
                .create()
                .with_context(|| format!("rollout publisher for remote worker {id}"))?;
            self.remote.insert(id, (n, p));
            counters.joins += 1;
            tracing::info!("skein bridge: remote worker {id} joined");
        } else if !put && self.remote.remove(&id).is_some() {
            counters.leaves += 1;
            tracing::info!("skein bridge: remote worker {id} left");
        }
        Ok(())
    }
}

impl Bridge {
    /// Learner side: a remote worker's chunk, published on its stand-in's publisher once
    /// the whole payload has been read.
    pub(super) fn on_rollout(&mut self, head: &frames::FrameHead, r: &mut impl Read) -> Result<(), Refused> {
        let Role::Learner(l) = &mut self.role else { return Err(wrong_end(FrameKind::Rollout)) };
        let h: RolloutHeader = head.header_as();
        let n = head.frame.payload_len as usize;
        if h.worker != head.frame.source || h.payload_len * 4 != n as u64 || h.magic != MAGIC {
            return Err(Refused::Content(format!(
                "a chunk whose header (worker {}, {} values) does not match its frame (worker {}, {n} bytes)",
                h.worker, h.payload_len, head.frame.source
            )));
        }
        let Some((_, publisher)) = l.remote.get(&h.worker) else {
            return Err(Refused::Content(format!("a chunk of worker {}, which is not a live remote worker", h.worker)));
        };
        let mut s =
            publisher.loan_slice(n / 4).map_err(|e| Refused::Content(format!("cannot loan a {n}-byte sample: {e}")))?;
        // The whole payload first; a short read drops the sample unsent.
        r.read_exact(bytemuck::cast_slice_mut(s.payload_mut()))
            .map_err(|e| Refused::Content(format!("a chunk whose payload ended early: {e}")))?;
        *s.user_header_mut() = h;
        if let Err(e) = s.send() {
            tracing::warn!("skein bridge: chunk {} of worker {} not delivered to the learner ({e})", h.seq, h.worker);
        }
        self.control.notify(Control::Rollout);
        self.counters.chunks += 1;
        Ok(())
    }
}
