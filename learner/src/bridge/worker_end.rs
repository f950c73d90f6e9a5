//! A worker host's end of a bridge (`--connect`, and `skein worker --remote`, which
//! starts one with this host's workers): the learner's weights, plans and config
//! published here in version order, a stand-in learner node while the link is up.

use super::*;

pub(super) struct WorkerSide {
    pub(super) rollouts_sub: Subscriber<ipc::Service, [f32], RolloutHeader>,
    /// The weights publisher and the values it was sized for.
    pub(super) weights_pub: Option<(usize, WeightsPublisher)>,
    pub(super) plan_pub: Publisher<ipc::Service, Plan, ()>,
    pub(super) config_pub: Publisher<ipc::Service, [u8], ()>,
    /// The stand-in for the learner's node, while the learner is reachable.
    pub(super) learner_node: Option<Node<ipc::Service>>,
    pub(super) learner_up: bool,
    pub(super) lost_since: Option<Instant>,
    pub(super) patience: Duration,
    pub(super) tokens: BTreeMap<u32, zenoh::liveliness::LivelinessToken>,
    pub(super) version: Option<u64>,
    /// The plan epoch and receipts of the weights last published here: weights of the
    /// same version go out again only with other receipts (a learner that resends its
    /// weights to a stalled async worker sends newer receipts with them).
    pub(super) receipts: Option<Box<(u64, [u64; wire::MAX_WORKERS])>>,
    pub(super) epoch: Option<u64>,
    pub(super) config: Option<String>,
    /// Values of the run's actor (from its config).
    pub(super) n_params: usize,
    pub(super) last_sync: Instant,
    /// Until when the newest frames are asked for again after a reconnect.
    pub(super) resync_until: Option<Instant>,
}

impl WorkerSide {
    /// A worker host's ports; the one rollouts subscriber of the run on this host.
    pub(super) fn open(services: &RunServices, run: &str, patience: Duration) -> anyhow::Result<Self> {
        Ok(WorkerSide {
            rollouts_sub: services.rollouts.subscriber_builder().buffer_size(2).create().map_err(|e| {
                anyhow::anyhow!("rollout subscriber (another bridge of run {run} runs on this host): {e}")
            })?,
            weights_pub: None,
            plan_pub: services.plan.publisher_builder().create().context("plan publisher")?,
            config_pub: services
                .config
                .publisher_builder()
                .initial_max_slice_len(shared::services::MAX_CONFIG_BYTES)
                .create()
                .context("config publisher")?,
            learner_node: None,
            learner_up: false,
            lost_since: None,
            patience,
            tokens: BTreeMap::new(),
            version: None,
            receipts: None,
            epoch: None,
            config: None,
            n_params: 0,
            last_sync: Instant::now() - SYNC_PERIOD,
            resync_until: None,
        })
    }
}

/// A frame of `kind` that this end of the link does not take.
/// Whether weights with header `h` go out to a worker host's workers after weights of
/// `version` with `receipts` (plan epoch, [`WeightsHeader::received`]) went out: newer
/// ones, or the same version with other receipts (sent again by the learner for a
/// stalled async worker); never older ones.
pub(super) fn forwards(
    version: Option<u64>,
    receipts: Option<&(u64, [u64; wire::MAX_WORKERS])>,
    h: &WeightsHeader,
) -> bool {
    match version {
        None => true,
        Some(v) => h.version > v || (h.version == v && receipts != Some(&(h.plan_epoch, h.received))),
    }
}

impl Bridge {
    /// Worker side: a plan newer than the last one published here.
    pub(super) fn on_plan(&mut self, head: &frames::FrameHead) -> Result<(), Refused> {
        let Role::Workers(w) = &mut self.role else { return Err(wrong_end(FrameKind::Plan)) };
        let p: Plan = head.header_as();
        if p.magic != MAGIC || p.run != self.run_hash || p.n_workers as usize > wire::MAX_WORKERS {
            return Err(Refused::Content("a plan of another run or with too many workers".into()));
        }
        if w.epoch.is_some_and(|e| p.epoch <= e) {
            return Ok(());
        }
        w.epoch = Some(p.epoch);
        let s = w.plan_pub.loan_uninit().map_err(|e| Refused::Content(format!("{e}")))?;
        let _ = s.write_payload(p).send();
        self.control.notify(Control::Plan);
        if p.stop != 0 && self.stopping.is_none() {
            self.stopping = Some(Instant::now());
        }
        Ok(())
    }

    /// Worker side: the run's config (the first one only), which sizes the weights.
    pub(super) fn on_config(&mut self, head: &frames::FrameHead, r: &mut impl Read) -> Result<(), Refused> {
        let Role::Workers(w) = &mut self.role else { return Err(wrong_end(FrameKind::Config)) };
        let mut text = vec![0u8; head.frame.payload_len as usize];
        r.read_exact(&mut text).map_err(|e| Refused::Content(format!("truncated config: {e}")))?;
        let text = String::from_utf8(text).map_err(|_| Refused::Content("a config that is not UTF-8".into()))?;
        let cfg = Config::from_toml_str(&text, "the learner's config")
            .map_err(|e| Refused::Content(format!("a config that does not parse: {e:#}")))?;
        if w.config.is_none() {
            // The actor's size, which every weights frame must have.
            let (params, _) = shared::model::dense::build_policy(&cfg)
                .map_err(|e| Refused::Content(format!("a config whose policy cannot be built: {e:#}")))?;
            w.n_params = params.len();
            let s = w.config_pub.loan_slice_uninit(text.len()).map_err(|e| Refused::Content(format!("{e}")))?;
            let _ = s.write_from_fn(|i| text.as_bytes()[i]).send();
            let _ = w.config_pub.update_connections();
            w.config = Some(text);
        }
        Ok(())
    }

    /// Worker side: weights newer than the last published here, of the run's size, whose
    /// checksum holds.
    pub(super) fn on_weights(&mut self, head: &frames::FrameHead, r: &mut impl Read) -> Result<(), Refused> {
        let Role::Workers(w) = &mut self.role else { return Err(wrong_end(FrameKind::Weights)) };
        let h: WeightsHeader = head.header_as();
        let n = head.frame.payload_len as usize;
        if h.magic != MAGIC || h.run != self.run_hash || h.n_params * 4 != n as u64 {
            return Err(Refused::Content("weights whose header does not match the frame".into()));
        }
        if w.config.is_none() || !forwards(w.version, w.receipts.as_deref(), &h) {
            // Before the config (the catch-up query brings both in order), or
            // older than what the workers have, or the same weights and receipts.
            return Ok(());
        }
        if h.n_params as usize != w.n_params {
            return Err(Refused::Content(format!(
                "weights of {} values, the run's policy has {}",
                h.n_params, w.n_params
            )));
        }
        let len = n / 4;
        let publisher = match w.weights_pub.take() {
            Some((cap, p)) if cap >= len => (cap, p),
            _ => {
                let p = self
                    .services
                    .weights
                    .publisher_builder()
                    .initial_max_slice_len(len)
                    .create()
                    .map_err(|e| Refused::Content(format!("weights publisher: {e}")))?;
                (len, p)
            }
        };
        let (_, p) = w.weights_pub.insert(publisher);
        let mut s = p.loan_slice(len).map_err(|e| Refused::Content(format!("{e}")))?;
        r.read_exact(bytemuck::cast_slice_mut(s.payload_mut()))
            .map_err(|e| Refused::Content(format!("truncated weights: {e}")))?;
        if wire::checksum(s.payload()) != h.checksum {
            return Err(Refused::Content("weights whose checksum does not match".into()));
        }
        *s.user_header_mut() = h;
        let _ = s.send();
        let _ = p.update_connections();
        w.version = Some(h.version);
        w.receipts = Some(Box::new((h.plan_epoch, h.received)));
        self.control.notify(Control::Weights);
        Ok(())
    }
}

/// The first worker id of this host's remote workers: far above the learner host's own
/// (0, 1, ...), and different per host and bridge process (a hash of both).
fn remote_id_base() -> u32 {
    let h = wire::fnv1a(format!("{}|{}", shared::stats::host_name(), std::process::id()).as_bytes());
    wire::REMOTE_WORKER_IDS + ((h % (1 << 22)) as u32) * wire::MAX_WORKERS as u32
}

/// `skein worker --remote`: a bridge to the learner host's bridge at `endpoint`, and `n`
/// worker processes on this host; a worker that exits while the run goes on is started
/// again. Returns when the run stops, the learner host stays unreachable past the
/// patience, or on Ctrl-C.
pub fn remote_workers(run: &str, endpoint: &str, security: &LinkSecurity, n: usize) -> anyhow::Result<BridgeCounters> {
    if n == 0 || n > wire::MAX_WORKERS {
        crate::usage_bail!("--workers {n}: a host runs 1 to {} workers", wire::MAX_WORKERS);
    }
    let mut b = Bridge::start(
        run,
        Side::Workers { connect: endpoint.to_string() },
        security,
        Duration::from_secs(30),
        Duration::from_secs(60),
    )?;
    let base = remote_id_base();
    let mut workers = Supervisor::new(run, Attach::Inherit);
    for k in 0..n as u32 {
        workers.spawn(base + k)?;
    }
    tracing::info!("skein worker: {n} workers (ids {base}..{}) for run {run} via {endpoint}", base + n as u32 - 1);
    let reason = loop {
        if shared::services::stop_requested() {
            break "interrupted".to_string();
        }
        if let Some(r) = b.finished() {
            break r;
        }
        b.step(TICK)?;
        for (id, status) in workers.reap() {
            if b.stopping.is_none() {
                tracing::info!("skein worker: worker {id} exited ({status}); starting it again");
                workers.spawn(id)?;
            }
        }
    };
    // Let the workers read the stop (or see their learner go), then make sure they did.
    workers.stop(Duration::from_secs(5), "skein worker", || {
        let _ = b.step(Duration::from_millis(20));
    });
    let c = b.counters.clone();
    tracing::info!("skein worker: {reason}; relayed {} chunks, refused {} frames", c.chunks, c.refused);
    Ok(c)
}

#[cfg(test)]
#[cfg(test)]
mod tests {
    use super::*;

    /// Weights reach a worker host in version order; the same version again only with
    /// other receipts (what an async worker waits for), never an older one.
    #[test]
    fn weights_forward_when_newer_or_with_new_receipts() {
        let h = |version: u64, epoch: u64, first: u64| {
            let mut h = WeightsHeader { version, plan_epoch: epoch, ..Default::default() };
            h.received[0] = first;
            h
        };
        let sent = h(5, 2, 3);
        let held = Some((sent.plan_epoch, sent.received));
        assert!(forwards(None, None, &sent));
        assert!(!forwards(Some(5), held.as_ref(), &sent), "the same weights twice");
        assert!(forwards(Some(5), held.as_ref(), &h(5, 2, 4)), "the same version with newer receipts");
        assert!(forwards(Some(5), held.as_ref(), &h(5, 3, 0)), "the same version under a new plan");
        assert!(forwards(Some(5), held.as_ref(), &h(6, 2, 3)));
        assert!(!forwards(Some(5), held.as_ref(), &h(4, 2, 9)), "older weights");
    }
}
