//! The wire protocol between a learner and its workers (DESIGN.md, "Processes and
//! services"): service and node names, the headers of rollout chunks and weights, the
//! work plan, the schema hash, and the checks a receiver makes before reading a payload.
//!
//! Services, all `skein/<run-id>/<name>` (built in `crate::services`):
//! - `rollouts`: `[f32]` chunks in the layout of [`ChunkLayout`] with a [`RolloutHeader`];
//!   many workers -> the learner.
//! - `weights`: `[f32]` actor parameters (name order) with a [`WeightsHeader`]; history 1
//!   so a worker that joins late gets the latest at once.
//! - `plan`: one [`Plan`] (which worker simulates which envs, steps per chunk, mode,
//!   stop, a snapshot request, a resumed run's restore version); history 1.
//! - `config`: the run's TOML; history 1.
//! - `stats`: [`crate::stats::StatsRecord`]s (throughput, iterations, live envs).
//! - `snapshots`: a worker's envs ([`EnvsHeader`] + JSON) for a checkpoint.
//! - `restore`: a resumed run's envs, all of them; history 1.
//! - `control`: events that wake a sleeping side.
//!
//! Liveness is iceoryx2's node list: the learner's node is `skein-<run>-learner`, a
//! worker's `skein-<run>-worker-<id>`.

use crate::config::{Precision, TrainMode};
use crate::rollout::ChunkLayout;
use iceoryx2::prelude::ZeroCopySend;

/// First 8 bytes of every header: "SKEINv04" (v02: plans carry snapshot requests; v03:
/// rollout headers carry the precision of their log π; v04: weights headers carry the
/// learner's receipts of chunks).
pub const MAGIC: u64 = u64::from_le_bytes(*b"SKEINv04");
/// Most workers one plan can name.
pub const MAX_WORKERS: usize = 64;
/// Worker ids from here up belong to workers on other hosts (`skein worker --remote`);
/// a learner starts its own from 0.
pub const REMOTE_WORKER_IDS: u32 = 1 << 24;
/// Values of an `EpisodeStats` carried in a rollout header.
pub const EPISODE_FIELDS: usize = 16;

/// FNV-1a, 64 bit: stable across builds and machines (std's hasher is not).
pub fn fnv1a(bytes: &[u8]) -> u64 {
    bytes.iter().fold(0xcbf2_9ce4_8422_2325u64, |h, &b| (h ^ b as u64).wrapping_mul(0x0100_0000_01b3))
}

/// The hash of a run id, carried in every header.
pub fn run_hash(run_id: &str) -> u64 {
    fnv1a(run_id.as_bytes())
}

/// The schema hash of rollout chunks: the section order and the per-env shapes (agents,
/// observation and action widths), which the config fields of the team, the sensing and
/// the messages determine.
pub fn rollout_schema(layout: &ChunkLayout) -> u64 {
    let s = format!(
        "skein-rollout-1|obs,pos,vel,adjacency,z,logp,reward,terminated,truncated,final_obs,final_pos,final_vel|agents={}|obs={}|act={}",
        layout.n_agents, layout.obs_dim, layout.act_dim
    );
    fnv1a(s.as_bytes())
}

/// The schema hash of weights: every parameter's name and shape, in order.
pub fn weights_schema<'a>(params: impl Iterator<Item = (&'a str, &'a [usize])>) -> u64 {
    let mut s = String::from("skein-weights-1");
    for (name, shape) in params {
        s.push_str(&format!("|{name}:{shape:?}"));
    }
    fnv1a(s.as_bytes())
}

/// A checksum of a weights payload (FNV-1a over the values' bits).
pub fn checksum(values: &[f32]) -> u64 {
    values.iter().fold(0xcbf2_9ce4_8422_2325u64, |h, v| (h ^ v.to_bits() as u64).wrapping_mul(0x0100_0000_01b3))
}

/// Service name `skein/<run>/<name>`.
pub fn service(run_id: &str, name: &str) -> String {
    format!("skein/{run_id}/{name}")
}

/// The learner's node name.
pub fn learner_node(run_id: &str) -> String {
    format!("skein-{run_id}-learner")
}

/// A worker's node name.
pub fn worker_node(run_id: &str, worker: u32) -> String {
    format!("skein-{run_id}-worker-{worker}")
}

/// The node of `skein bridge` on the learner's host (`learner_side`) or a worker host.
pub fn bridge_node(run_id: &str, learner_side: bool) -> String {
    format!("skein-{run_id}-bridge-{}", if learner_side { "l" } else { "w" })
}

/// The worker id in a node name of this run, if it is one.
pub fn worker_of_node(run_id: &str, node: &str) -> Option<u32> {
    node.strip_prefix(&format!("skein-{run_id}-worker-"))?.parse().ok()
}

/// The header of a rollout chunk.
#[derive(Debug, Default, Clone, Copy, PartialEq, ZeroCopySend, bytemuck::Pod, bytemuck::Zeroable)]
#[repr(C)]
pub struct RolloutHeader {
    /// [`MAGIC`].
    pub magic: u64,
    /// [`rollout_schema`] of the chunk's layout.
    pub schema: u64,
    /// [`run_hash`] of the run.
    pub run: u64,
    /// The sending worker.
    pub worker: u32,
    /// Steps T of the chunk.
    pub n_steps: u32,
    /// Chunk number of this worker, from 0.
    pub seq: u64,
    /// The weights version the actions were sampled with.
    pub policy_version: u64,
    /// The plan the envs were assigned by.
    pub plan_epoch: u64,
    /// First global env index of the chunk.
    pub env_start: u32,
    /// Envs in the chunk.
    pub n_envs: u32,
    /// Agents per env.
    pub n_agents: u32,
    /// Observation width.
    pub obs_dim: u32,
    /// Action width.
    pub act_dim: u32,
    /// Bytes the worker copied into this chunk from other buffers (the sim and the
    /// policy write the rest in place).
    pub bytes_copied: u32,
    /// The arithmetic of the products the chunk's log-probabilities came from
    /// ([`precision_code`]): a worker whose host lacks oneDNN samples in f32 under a
    /// bf16 config, and the learner then recomputes the chunk's log π.
    pub precision: u32,
    /// Zero (keeps the header free of padding); `check_rollout` refuses anything else.
    pub reserved: u32,
    /// f32 values in the payload.
    pub payload_len: u64,
    /// The episodes that finished during the chunk (`EpisodeStats` as numbers).
    pub episodes: [f64; EPISODE_FIELDS],
}

/// The header of a weights message.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ZeroCopySend, bytemuck::Pod, bytemuck::Zeroable)]
#[repr(C)]
pub struct WeightsHeader {
    /// [`MAGIC`].
    pub magic: u64,
    /// [`weights_schema`] of the actor.
    pub schema: u64,
    /// [`run_hash`] of the run.
    pub run: u64,
    /// Policy version (the learner's completed iterations).
    pub version: u64,
    /// f32 values in the payload.
    pub n_params: u64,
    /// [`checksum`] of the payload.
    pub checksum: u64,
    /// The plan epoch `received` counts under.
    pub plan_epoch: u64,
    /// Per assignment of that plan, in its order ([`Plan::workers`]): 1 + the `seq` of the
    /// newest chunk of that plan the learner had taken out of that worker's queue before
    /// it sent these weights, 0 for none. An async worker counts its chunks still queued
    /// from it ([`ChunksInFlight`]).
    pub received: [u64; MAX_WORKERS],
}

impl Default for WeightsHeader {
    fn default() -> Self {
        bytemuck::Zeroable::zeroed()
    }
}

/// An async worker's chunks of the current plan that the learner has not yet taken out of
/// its queue, as the newest weights' [`WeightsHeader::received`] tells. The learner takes
/// one chunk per worker per iteration, so a chunk more than one ahead of it would be
/// replaced unused (or, with the queue full, blocked and given up): the worker collects
/// only while fewer than [`ChunksInFlight::limit`] are queued.
#[derive(Debug, Default, Clone, PartialEq, Eq)]
pub struct ChunksInFlight {
    /// The plan epoch of `seqs`.
    epoch: u64,
    /// The seqs sent under it and not yet known to be taken, oldest first.
    seqs: Vec<u64>,
}

impl ChunksInFlight {
    /// Queued chunks an async worker may have with a lag limit of `max_policy_lag`: one
    /// for the learner's next batch and one made while it trains (that one is a version
    /// old when taken); with no lag allowed, only the one.
    pub fn limit(max_policy_lag: u64) -> usize {
        1 + max_policy_lag.min(1) as usize
    }

    /// Forgets every chunk: a plan arrived (a new epoch's, or a new learner's whose epochs
    /// start again at 1), under which the learner drops the older ones as stale.
    pub fn forget(&mut self) {
        self.seqs.clear();
    }

    /// Chunk `seq` was sent under plan `epoch` (a new epoch forgets the old one's: the
    /// learner drops those as stale).
    pub fn sent(&mut self, epoch: u64, seq: u64) {
        self.follow(epoch);
        self.seqs.push(seq);
    }

    /// Weights arrived with header `h`; this worker is `worker` of `plan`.
    pub fn taken(&mut self, h: &WeightsHeader, plan: &Plan, worker: u32) {
        self.follow(plan.epoch);
        if h.plan_epoch != plan.epoch {
            return;
        }
        let n = (plan.n_workers as usize).min(MAX_WORKERS);
        if let Some(i) = plan.workers[..n].iter().position(|a| a.worker == worker) {
            let received = h.received[i];
            self.seqs.retain(|&s| s >= received);
        }
    }

    /// The chunks of plan `epoch` still queued.
    pub fn queued(&mut self, epoch: u64) -> usize {
        self.follow(epoch);
        self.seqs.len()
    }

    fn follow(&mut self, epoch: u64) {
        if epoch != self.epoch {
            self.epoch = epoch;
            self.seqs.clear();
        }
    }
}

/// The header of a message of envs (a JSON `CollectorSnapshot`): a worker's answer to a
/// plan's snapshot request on `snapshots`, or the learner's envs of a resumed run on
/// `restore`.
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq, ZeroCopySend, bytemuck::Pod, bytemuck::Zeroable)]
#[repr(C)]
pub struct EnvsHeader {
    /// [`MAGIC`].
    pub magic: u64,
    /// [`run_hash`] of the run.
    pub run: u64,
    /// The envs stand before the chunk collected with this weights version.
    pub version: u64,
    /// The sender ([`Sender::id`]).
    pub worker: u32,
    /// First global env index.
    pub env_start: u32,
    /// Envs.
    pub n_envs: u32,
    /// Always 0.
    pub reserved: u32,
    /// Bytes of the payload.
    pub len: u64,
    /// [`checksum_bytes`] of the payload.
    pub checksum: u64,
}

/// Who sent a header, frame or stats record: the learner or a worker. The wire carries
/// it as a `u32`, the worker's id or [`Sender::LEARNER_ID`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Sender {
    /// The learner (or a bridge speaking for it).
    Learner,
    /// Worker `id`.
    Worker(u32),
}

impl Sender {
    /// The learner's id on the wire; no worker may take it.
    pub const LEARNER_ID: u32 = u32::MAX;

    /// Its id on the wire.
    pub const fn id(self) -> u32 {
        match self {
            Sender::Learner => Self::LEARNER_ID,
            Sender::Worker(w) => w,
        }
    }

    /// The sender of an id read off the wire.
    pub const fn of(id: u32) -> Sender {
        if id == Self::LEARNER_ID { Sender::Learner } else { Sender::Worker(id) }
    }
}

/// FNV-1a of bytes (a transfer check, not a defence).
pub fn checksum_bytes(bytes: &[u8]) -> u64 {
    bytes.iter().fold(0xcbf2_9ce4_8422_2325u64, |h, b| (h ^ *b as u64).wrapping_mul(0x0100_0000_01b3))
}

/// One worker's share of the envs.
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq, ZeroCopySend, bytemuck::Pod, bytemuck::Zeroable)]
#[repr(C)]
pub struct Assignment {
    /// Worker id.
    pub worker: u32,
    /// First global env index.
    pub env_start: u32,
    /// Envs.
    pub n_envs: u32,
    /// Always 0.
    pub reserved: u32,
}

/// Who simulates what: published by the learner whenever the live workers change.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ZeroCopySend, bytemuck::Pod, bytemuck::Zeroable)]
#[repr(C)]
pub struct Plan {
    /// [`MAGIC`].
    pub magic: u64,
    /// [`run_hash`] of the run.
    pub run: u64,
    /// Increases with every new plan.
    pub epoch: u64,
    /// Steps per chunk.
    pub n_steps: u32,
    /// 1: every worker exits.
    pub stop: u32,
    /// [`Plan::MODE_SYNC`] (one chunk per weights version) or [`Plan::MODE_ASYNC`]
    /// (workers collect with whatever weights they hold, one chunk ahead of the learner,
    /// see [`ChunksInFlight`]); read it with [`Plan::mode`].
    pub mode: u32,
    /// Valid entries of `workers`.
    pub n_workers: u32,
    /// A request for the workers' envs as they stand before the chunk they collect with
    /// weights version `snapshot` (a checkpoint of iteration `snapshot`), answered on
    /// `snapshots`; 0: none. A new request keeps the epoch.
    pub snapshot: u64,
    /// The weights version of a resumed run's first chunks, whose envs the learner
    /// published on `restore`: a worker building its first envs for that version waits
    /// for them; 0: none.
    pub restore: u64,
    /// The assignments; the first `n_workers` are valid.
    pub workers: [Assignment; MAX_WORKERS],
}

impl Default for Plan {
    fn default() -> Self {
        Plan {
            magic: MAGIC,
            run: 0,
            epoch: 0,
            n_steps: 0,
            stop: 0,
            mode: Plan::MODE_SYNC,
            n_workers: 0,
            snapshot: 0,
            restore: 0,
            workers: [Assignment::default(); MAX_WORKERS],
        }
    }
}

impl Plan {
    /// `mode` on the wire: sync.
    pub const MODE_SYNC: u32 = 0;
    /// `mode` on the wire: async.
    pub const MODE_ASYNC: u32 = 1;

    /// The collection mode (a value other than [`Plan::MODE_ASYNC`] is sync).
    pub fn mode(&self) -> TrainMode {
        if self.mode == Self::MODE_ASYNC { TrainMode::Async } else { TrainMode::Sync }
    }

    /// Sets the collection mode.
    pub fn set_mode(&mut self, mode: TrainMode) {
        self.mode = match mode {
            TrainMode::Sync => Self::MODE_SYNC,
            TrainMode::Async => Self::MODE_ASYNC,
        };
    }

    /// The assignment of `worker`, if it has one.
    pub fn assignment(&self, worker: u32) -> Option<Assignment> {
        self.workers[..(self.n_workers as usize).min(MAX_WORKERS)].iter().copied().find(|a| a.worker == worker)
    }
}

/// Splits `n_envs` envs into contiguous ranges, one per worker in `workers` order; the
/// first `n_envs % k` workers get one env more.
pub fn split_envs(n_envs: usize, workers: &[u32]) -> Vec<Assignment> {
    let k = workers.len().max(1);
    let (base, extra) = (n_envs / k, n_envs % k);
    let mut start = 0;
    workers
        .iter()
        .enumerate()
        .map(|(i, &w)| {
            let n = base + usize::from(i < extra);
            let a = Assignment { worker: w, env_start: start as u32, n_envs: n as u32, reserved: 0 };
            start += n;
            a
        })
        .collect()
}

/// Why a chunk was refused.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum Rejected {
    /// Not a skein chunk.
    #[error("bad magic {0:#x} (not a skein rollout chunk)")]
    Magic(u64),
    /// Another run's chunk.
    #[error("run hash {got:#x}, this run is {expected:#x}")]
    Run { got: u64, expected: u64 },
    /// Another layout or team.
    #[error("schema hash {got:#x}, this run expects {expected:#x} (another team, sensing or version of skein)")]
    Schema { got: u64, expected: u64 },
    /// Shapes that do not match the schema.
    #[error("shapes agents={agents} obs={obs} act={act}, this run has agents={e_agents} obs={e_obs} act={e_act}")]
    Shapes { agents: u32, obs: u32, act: u32, e_agents: u32, e_obs: u32, e_act: u32 },
    /// A size field that does not match the payload or the shapes.
    #[error(
        "header says {declared} values for {n_envs} envs x {n_steps} steps ({expected} expected), payload holds {actual}"
    )]
    Size { declared: u64, expected: u64, actual: u64, n_envs: u32, n_steps: u32 },
    /// A precision code that is neither f32 nor bf16.
    #[error("precision code {0}, expected 0 (f32) or 1 (bf16)")]
    Precision(u32),
    /// A header whose reserved field is not zero (another layout of the header).
    #[error("reserved header field {0:#x}, expected 0 (another version of skein's rollout header?)")]
    Reserved(u32),
}

/// The wire code of a precision in [`RolloutHeader::precision`].
pub const fn precision_code(p: Precision) -> u32 {
    match p {
        Precision::F32 => 0,
        Precision::Bf16 => 1,
    }
}

/// The precision of a wire code, if it is one.
pub const fn precision_of_code(code: u32) -> Option<Precision> {
    match code {
        0 => Some(Precision::F32),
        1 => Some(Precision::Bf16),
        _ => None,
    }
}

/// A rollout chunk's header, checked: the layout that indexes its payload within its
/// bounds, and the precision its log-probabilities were computed in.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct CheckedRollout {
    pub layout: ChunkLayout,
    pub sampled_in: Precision,
}

/// Checks a rollout header against the run and the payload it came with.
pub fn check_rollout(
    h: &RolloutHeader,
    payload_len: usize,
    run: u64,
    expected: &ChunkLayout,
) -> Result<CheckedRollout, Rejected> {
    if h.magic != MAGIC {
        return Err(Rejected::Magic(h.magic));
    }
    if h.run != run {
        return Err(Rejected::Run { got: h.run, expected: run });
    }
    let schema = rollout_schema(expected);
    if h.schema != schema {
        return Err(Rejected::Schema { got: h.schema, expected: schema });
    }
    if (h.n_agents as usize, h.obs_dim as usize, h.act_dim as usize)
        != (expected.n_agents, expected.obs_dim, expected.act_dim)
    {
        return Err(Rejected::Shapes {
            agents: h.n_agents,
            obs: h.obs_dim,
            act: h.act_dim,
            e_agents: expected.n_agents as u32,
            e_obs: expected.obs_dim as u32,
            e_act: expected.act_dim as u32,
        });
    }
    let layout = ChunkLayout { n_steps: h.n_steps as usize, n_envs: h.n_envs as usize, ..*expected };
    // Counts from another process: a size past usize (a corrupt header) is refused too.
    let want = layout.checked_len().map_or(u64::MAX, |n| n as u64);
    if h.payload_len != want || payload_len as u64 != want || h.n_envs == 0 || h.n_steps == 0 {
        return Err(Rejected::Size {
            declared: h.payload_len,
            expected: want,
            actual: payload_len as u64,
            n_envs: h.n_envs,
            n_steps: h.n_steps,
        });
    }
    let sampled_in = precision_of_code(h.precision).ok_or(Rejected::Precision(h.precision))?;
    if h.reserved != 0 {
        return Err(Rejected::Reserved(h.reserved));
    }
    Ok(CheckedRollout { layout, sampled_in })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn layout() -> ChunkLayout {
        ChunkLayout { n_steps: 4, n_envs: 3, n_agents: 3, obs_dim: 37, act_dim: 18 }
    }

    fn header(l: &ChunkLayout) -> RolloutHeader {
        RolloutHeader {
            magic: MAGIC,
            schema: rollout_schema(l),
            run: run_hash("r"),
            n_steps: l.n_steps as u32,
            n_envs: l.n_envs as u32,
            n_agents: l.n_agents as u32,
            obs_dim: l.obs_dim as u32,
            act_dim: l.act_dim as u32,
            payload_len: l.len() as u64,
            ..Default::default()
        }
    }

    /// The queue count an async worker collects by: chunks leave it when the weights say
    /// the learner took them (by this worker's place in the plan, not another's), and a
    /// new plan starts it afresh.
    #[test]
    fn chunks_in_flight_follow_the_learners_receipts_of_this_worker() {
        let mut plan = Plan { epoch: 3, n_workers: 2, ..Default::default() };
        plan.workers[..2].copy_from_slice(&split_envs(10, &[7, 4]));
        let receipt = |epoch: u64, of_7: u64, of_4: u64| {
            let mut h = WeightsHeader { plan_epoch: epoch, ..Default::default() };
            (h.received[0], h.received[1]) = (of_7, of_4);
            h
        };
        let mut f = ChunksInFlight::default();
        assert_eq!(f.queued(3), 0);
        for seq in 10..13 {
            f.sent(3, seq);
        }
        assert_eq!(f.queued(3), 3);
        // Worker 4's receipts say nothing of worker 7's chunks.
        f.taken(&receipt(3, 0, 50), &plan, 7);
        assert_eq!(f.queued(3), 3);
        // Taken up to seq 11: 12 is still queued.
        f.taken(&receipt(3, 12, 0), &plan, 7);
        assert_eq!(f.queued(3), 1);
        // Receipts of an older plan count nothing; a newer plan forgets the old chunks.
        f.sent(3, 13);
        f.taken(&receipt(2, 99, 99), &plan, 7);
        assert_eq!(f.queued(3), 2);
        assert_eq!(f.queued(4), 0);
        assert_eq!((ChunksInFlight::limit(0), ChunksInFlight::limit(1), ChunksInFlight::limit(5)), (1, 2, 2));
    }

    #[test]
    fn a_matching_header_gives_its_layout() {
        let l = layout();
        let checked = CheckedRollout { layout: l, sampled_in: Precision::F32 };
        assert_eq!(check_rollout(&header(&l), l.len(), run_hash("r"), &l), Ok(checked));
        let h = RolloutHeader { precision: precision_code(Precision::Bf16), ..header(&l) };
        let checked = CheckedRollout { sampled_in: Precision::Bf16, ..checked };
        assert_eq!(check_rollout(&h, l.len(), run_hash("r"), &l), Ok(checked));
    }

    #[test]
    fn wrong_magic_run_schema_or_sizes_are_refused() {
        let l = layout();
        let run = run_hash("r");
        let mut h = header(&l);
        h.magic = 7;
        assert!(matches!(check_rollout(&h, l.len(), run, &l), Err(Rejected::Magic(7))));
        let h = header(&l);
        assert!(matches!(check_rollout(&h, l.len(), run_hash("other"), &l), Err(Rejected::Run { .. })));
        let mut h = header(&l);
        h.schema ^= 1;
        let e = check_rollout(&h, l.len(), run, &l).unwrap_err();
        assert!(e.to_string().contains("schema hash"), "{e}");
        // A lying size field: more envs than the payload holds.
        let mut h = header(&l);
        h.n_envs = 1000;
        let e = check_rollout(&h, l.len(), run, &l).unwrap_err();
        assert!(matches!(e, Rejected::Size { .. }), "{e}");
        let mut h = header(&l);
        h.payload_len += 1;
        assert!(matches!(check_rollout(&h, l.len(), run, &l), Err(Rejected::Size { .. })));
        // Same schema, other obs width in the header.
        let mut h = header(&l);
        h.obs_dim = 5;
        assert!(matches!(check_rollout(&h, l.len(), run, &l), Err(Rejected::Shapes { .. })));
        let mut h = header(&l);
        h.precision = 2;
        let e = check_rollout(&h, l.len(), run, &l).unwrap_err();
        assert_eq!(e, Rejected::Precision(2));
        assert!(e.to_string().contains("expected 0 (f32) or 1 (bf16)"), "{e}");
        let mut h = header(&l);
        h.reserved = 7;
        let e = check_rollout(&h, l.len(), run, &l).unwrap_err();
        assert_eq!(e, Rejected::Reserved(7));
        assert!(e.to_string().contains("reserved header field 0x7, expected 0"), "{e}");
    }

    #[test]
    fn envs_split_into_contiguous_ranges_covering_all() {
        let a = split_envs(10, &[4, 9, 2]);
        assert_eq!(
            a.iter().map(|a| (a.worker, a.env_start, a.n_envs)).collect::<Vec<_>>(),
            [(4, 0, 4), (9, 4, 3), (2, 7, 3)]
        );
        assert_eq!(rollout_schema(&layout()), rollout_schema(&ChunkLayout { n_envs: 99, ..layout() }));
        assert_ne!(rollout_schema(&layout()), rollout_schema(&ChunkLayout { obs_dim: 36, ..layout() }));
    }
}

/// The processes of a run that iceoryx2's node list shows.
#[derive(Debug, Default, Clone, PartialEq, Eq)]
pub struct Peers {
    /// The learner's node is alive.
    pub learner: bool,
    /// Workers whose nodes are alive.
    pub workers: std::collections::BTreeSet<u32>,
    /// Workers whose nodes died (their stale resources are removed on the way).
    pub dead_workers: Vec<u32>,
    /// A `skein bridge` of the learner's side runs here (it reads `stats`, as the
    /// learner does, to relay them to worker hosts).
    pub learner_bridge: bool,
}

/// The runs whose learner is alive on this machine (from iceoryx2's node list).
pub fn live_runs() -> Vec<String> {
    use iceoryx2::node::NodeView;
    use iceoryx2::prelude::*;
    let mut runs = Vec::new();
    let _ = Node::<ipc::Service>::list(Config::global_config(), |state| {
        if let NodeState::Alive(view) = state
            && let Some(d) = view.details()
            && let Some(run) = d.name().as_str().strip_prefix("skein-").and_then(|n| n.strip_suffix("-learner"))
        {
            runs.push(run.to_string());
        }
        CallbackProgression::Continue
    });
    runs.sort();
    runs.dedup();
    runs
}

/// Lists the run's nodes, cleaning the resources of any that died.
pub fn scan(run_id: &str) -> Peers {
    use iceoryx2::node::NodeView;
    use iceoryx2::prelude::*;
    let learner = learner_node(run_id);
    let bridge = bridge_node(run_id, true);
    let mut peers = Peers::default();
    let _ = Node::<ipc::Service>::list(Config::global_config(), |state| {
        match state {
            NodeState::Alive(view) => {
                if let Some(d) = view.details() {
                    let name = d.name().as_str();
                    if name == learner {
                        peers.learner = true;
                    } else if name == bridge {
                        peers.learner_bridge = true;
                    } else if let Some(w) = worker_of_node(run_id, name) {
                        peers.workers.insert(w);
                    }
                }
            }
            NodeState::Dead(view) => {
                let name = view.details().as_ref().map(|d| d.name().as_str().to_string());
                if let Some(w) = name.as_deref().and_then(|n| worker_of_node(run_id, n)) {
                    peers.dead_workers.push(w);
                }
                if name.as_deref().is_some_and(|n| n.starts_with(&format!("skein-{run_id}-"))) {
                    let _ = view.try_remove_stale_resources();
                }
            }
            _ => {}
        }
        CallbackProgression::Continue
    });
    peers
}
