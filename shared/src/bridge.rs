//! What `skein bridge` sends over Zenoh between hosts: the key space and the frames.
//!
//! A frame is one iceoryx2 sample of a run's service, as bytes: a [`FrameHeader`], then
//! the sample's own header or fixed-size payload (a [`RolloutHeader`], [`WeightsHeader`],
//! [`Plan`] or [`StatsRecord`], byte for byte), then the slice payload (rollout values,
//! weights, config text). Headers travel intact, so the learner checks a remote chunk
//! exactly as a local one. A receiver reads a frame with [`read_frame`], which refuses
//! anything of another protocol, run or size before it touches the payload.
//!
//! Keys, all under `skein/<run-id>/`:
//! - `up/rollouts`, `up/stats`: worker host -> learner host;
//! - `down/weights`, `down/plan`, `down/config`, `down/stats`: learner host -> worker hosts;
//! - `latest/{config,plan,weights}`: the learner host's bridge answers queries with the
//!   newest of each, so a worker host that (re)connects catches up at once;
//! - liveliness tokens `alive/learner` (the learner host's bridge, while its learner
//!   lives) and `alive/worker/<id>` (a worker host's bridge, one per live worker).

use crate::stats::StatsRecord;
use crate::wire::{Plan, RolloutHeader, WeightsHeader};
use std::io::Read;

/// First 8 bytes of every frame: "SKEINbr1".
pub const FRAME_MAGIC: u64 = u64::from_le_bytes(*b"SKEINbr1");

/// The largest slice payload a frame may declare (bytes): far above any paper-sized
/// chunk (7.8 MB per worker), far below what would exhaust memory.
pub const MAX_FRAME_PAYLOAD: u64 = 1 << 30;

/// What a frame carries.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u32)]
pub enum FrameKind {
    /// A rollout chunk: [`RolloutHeader`] + f32 values.
    Rollout = 1,
    /// Actor weights: [`WeightsHeader`] + f32 values.
    Weights = 2,
    /// A [`Plan`], no slice payload.
    Plan = 3,
    /// The run's config: no header, TOML bytes.
    Config = 4,
    /// A [`StatsRecord`], no slice payload.
    Stats = 5,
}

impl FrameKind {
    /// All kinds.
    pub const ALL: [FrameKind; 5] =
        [FrameKind::Rollout, FrameKind::Weights, FrameKind::Plan, FrameKind::Config, FrameKind::Stats];

    /// Its key under `skein/<run>/` (the direction prefix aside).
    pub fn name(self) -> &'static str {
        match self {
            FrameKind::Rollout => "rollouts",
            FrameKind::Weights => "weights",
            FrameKind::Plan => "plan",
            FrameKind::Config => "config",
            FrameKind::Stats => "stats",
        }
    }

    /// Bytes of the typed header that follows the frame header.
    pub fn header_len(self) -> usize {
        match self {
            FrameKind::Rollout => size_of::<RolloutHeader>(),
            FrameKind::Weights => size_of::<WeightsHeader>(),
            FrameKind::Plan => size_of::<Plan>(),
            FrameKind::Config => 0,
            FrameKind::Stats => size_of::<StatsRecord>(),
        }
    }

    /// Bytes one element of the slice payload has (0: no slice payload allowed).
    fn element(self) -> u64 {
        match self {
            FrameKind::Rollout | FrameKind::Weights => 4,
            FrameKind::Config => 1,
            FrameKind::Plan | FrameKind::Stats => 0,
        }
    }

    fn from_u32(k: u32) -> Option<Self> {
        Self::ALL.into_iter().find(|f| *f as u32 == k)
    }
}

/// The first bytes of a frame.
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq, bytemuck::Pod, bytemuck::Zeroable)]
#[repr(C)]
pub struct FrameHeader {
    /// [`FRAME_MAGIC`].
    pub magic: u64,
    /// [`crate::wire::run_hash`] of the run.
    pub run: u64,
    /// [`FrameKind`] as u32.
    pub kind: u32,
    /// The sender ([`crate::wire::Sender::id`]: a worker, or the learner's side).
    pub source: u32,
    /// Bytes of the typed header after this one ([`FrameKind::header_len`]).
    pub header_len: u32,
    /// Always 0.
    pub reserved: u32,
    /// Bytes of the slice payload after the typed header.
    pub payload_len: u64,
}

/// Why a frame was refused. [`Refused::reason`] names the counter it goes to.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum Refused {
    /// Shorter than a frame header, or not a skein frame.
    #[error("not a skein bridge frame ({0})")]
    Foreign(String),
    /// A frame of another run.
    #[error("a frame of another run (run hash {got:#x}, this run is {expected:#x})")]
    Run { got: u64, expected: u64 },
    /// An unknown kind, or a kind on the wrong key.
    #[error("a frame of kind {got} on the key for {expected}")]
    Kind { got: u32, expected: &'static str },
    /// Sizes that do not add up.
    #[error(
        "a {kind} frame of {total} bytes declares a {header_len}-byte header ({want_header} expected) and {payload_len} payload bytes"
    )]
    Size { kind: &'static str, total: u64, header_len: u32, want_header: usize, payload_len: u64 },
    /// A frame whose contents the receiver refused (bad header, unknown worker, ...).
    #[error("{0}")]
    Content(String),
}

impl Refused {
    /// A short name for counting refusals by cause.
    pub fn reason(&self) -> &'static str {
        match self {
            Refused::Foreign(_) => "foreign",
            Refused::Run { .. } => "other_run",
            Refused::Kind { .. } => "kind",
            Refused::Size { .. } => "size",
            Refused::Content(_) => "content",
        }
    }
}

/// Key of `kind` in direction `dir` ("up" or "down") of run `run`.
pub fn key(run: &str, dir: &str, kind: FrameKind) -> String {
    format!("skein/{run}/{dir}/{}", kind.name())
}

/// Checks that `run` can be part of Zenoh keys (no wildcards, no empty chunks).
pub fn check_run_id(run: &str) -> anyhow::Result<()> {
    if run.is_empty() || run.contains(['*', '$', '?', '#', '/']) {
        anyhow::bail!("run id {run:?} cannot be part of a Zenoh key (no '/', '*', '$', '?', '#')");
    }
    Ok(())
}

/// A frame as bytes: the frame header, `header`'s bytes, `payload`.
pub fn encode<H: bytemuck::Pod>(kind: FrameKind, run: u64, source: u32, header: &H, payload: &[u8]) -> Vec<u8> {
    let h = bytemuck::bytes_of(header);
    debug_assert_eq!(h.len(), kind.header_len());
    let fh = FrameHeader {
        magic: FRAME_MAGIC,
        run,
        kind: kind as u32,
        source,
        header_len: h.len() as u32,
        reserved: 0,
        payload_len: payload.len() as u64,
    };
    let mut out = Vec::with_capacity(size_of::<FrameHeader>() + h.len() + payload.len());
    out.extend_from_slice(bytemuck::bytes_of(&fh));
    out.extend_from_slice(h);
    out.extend_from_slice(payload);
    out
}

/// A config frame (no typed header).
pub fn encode_config(run: u64, toml: &[u8]) -> Vec<u8> {
    encode(FrameKind::Config, run, crate::wire::Sender::Learner.id(), &NoHeader, toml)
}

/// The empty typed header of config frames.
#[derive(Debug, Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
#[repr(C)]
pub struct NoHeader;

/// A frame's headers, read and checked; its payload is still in the reader.
#[derive(Debug, Clone, PartialEq)]
pub struct FrameHead {
    /// The frame header.
    pub frame: FrameHeader,
    /// The kind.
    pub kind: FrameKind,
    /// The typed header's bytes ([`FrameKind::header_len`] of them).
    pub header: Vec<u8>,
}

impl FrameHead {
    /// The typed header as `T` (whose size [`read_frame`] checked against the kind).
    pub fn header_as<T: bytemuck::Pod>(&self) -> T {
        bytemuck::pod_read_unaligned(&self.header)
    }
}

/// Reads the headers of a frame of `total` bytes from `r` and checks them: the magic,
/// the run, that the kind is `expected` (the key it came on), that the typed header has
/// the kind's size and that the sizes add up to `total`, with a payload of whole
/// elements no larger than `max_payload`. Nothing beyond the headers is read.
pub fn read_frame(
    r: &mut impl Read,
    total: usize,
    run: u64,
    expected: FrameKind,
    max_payload: u64,
) -> Result<FrameHead, Refused> {
    let mut fh = FrameHeader::default();
    if total < size_of::<FrameHeader>() {
        return Err(Refused::Foreign(format!("{total} bytes")));
    }
    r.read_exact(bytemuck::bytes_of_mut(&mut fh)).map_err(|e| Refused::Foreign(e.to_string()))?;
    if fh.magic != FRAME_MAGIC {
        return Err(Refused::Foreign(format!("magic {:#x}", fh.magic)));
    }
    if fh.run != run {
        return Err(Refused::Run { got: fh.run, expected: run });
    }
    let kind = FrameKind::from_u32(fh.kind).filter(|k| *k == expected);
    let Some(kind) = kind else {
        return Err(Refused::Kind { got: fh.kind, expected: expected.name() });
    };
    // Saturating: the lengths come from the other host (a corrupt frame is refused).
    let want = (size_of::<FrameHeader>() as u64 + fh.header_len as u64).saturating_add(fh.payload_len);
    let elem = kind.element();
    let payload_ok = if elem == 0 { fh.payload_len == 0 } else { fh.payload_len % elem == 0 };
    if fh.header_len as usize != kind.header_len()
        || want != total as u64
        || !payload_ok
        || fh.payload_len > max_payload.min(MAX_FRAME_PAYLOAD)
        || fh.reserved != 0
    {
        return Err(Refused::Size {
            kind: kind.name(),
            total: total as u64,
            header_len: fh.header_len,
            want_header: kind.header_len(),
            payload_len: fh.payload_len,
        });
    }
    let mut header = vec![0u8; fh.header_len as usize];
    r.read_exact(&mut header).map_err(|e| Refused::Foreign(format!("truncated header: {e}")))?;
    Ok(FrameHead { frame: fh, kind, header })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::wire::{MAGIC, run_hash};
    use bytemuck::Zeroable;
    use proptest::prelude::*;

    fn rollout_frame(values: &[f32]) -> Vec<u8> {
        let h =
            RolloutHeader { magic: MAGIC, worker: 7, seq: 3, payload_len: values.len() as u64, ..Default::default() };
        encode(FrameKind::Rollout, run_hash("r"), 7, &h, bytemuck::cast_slice(values))
    }

    #[test]
    fn a_frame_reads_back_intact() {
        let values: Vec<f32> = (0..100).map(|i| i as f32 * 0.5).collect();
        let bytes = rollout_frame(&values);
        let mut r = &bytes[..];
        let head = read_frame(&mut r, bytes.len(), run_hash("r"), FrameKind::Rollout, u64::MAX).unwrap();
        let h: RolloutHeader = head.header_as();
        assert_eq!((h.worker, h.seq, h.payload_len), (7, 3, 100));
        assert_eq!(head.frame.source, 7);
        let mut back = vec![0f32; 100];
        r.read_exact(bytemuck::cast_slice_mut(&mut back)).unwrap();
        assert_eq!(back, values);
        assert!(r.is_empty());
    }

    #[test]
    fn foreign_run_kind_and_size_are_refused() {
        let bytes = rollout_frame(&[1.0; 10]);
        let run = run_hash("r");
        let check = |b: &[u8], kind: FrameKind| read_frame(&mut &b[..], b.len(), run, kind, u64::MAX);
        assert_eq!(check(&bytes, FrameKind::Rollout).unwrap().kind, FrameKind::Rollout);
        assert_eq!(check(&bytes[..10], FrameKind::Rollout).unwrap_err().reason(), "foreign");
        assert_eq!(
            check(b"hello world, this is not a frame at all....", FrameKind::Rollout).unwrap_err().reason(),
            "foreign"
        );
        assert_eq!(check(&bytes, FrameKind::Weights).unwrap_err().reason(), "kind");
        let other = read_frame(&mut &bytes[..], bytes.len(), run_hash("other"), FrameKind::Rollout, u64::MAX);
        assert_eq!(other.unwrap_err().reason(), "other_run");
        // Truncated or padded payloads, and a payload over the receiver's limit.
        assert_eq!(check(&bytes[..bytes.len() - 4], FrameKind::Rollout).unwrap_err().reason(), "size");
        let mut longer = bytes.clone();
        longer.extend_from_slice(&[0; 4]);
        assert_eq!(check(&longer, FrameKind::Rollout).unwrap_err().reason(), "size");
        let small = read_frame(&mut &bytes[..], bytes.len(), run, FrameKind::Rollout, 39);
        assert_eq!(small.unwrap_err().reason(), "size");
        // A stats frame may carry no slice payload.
        let s = encode(FrameKind::Stats, run, 1, &StatsRecord::zeroed(), &[1, 2, 3, 4]);
        assert_eq!(check(&s, FrameKind::Stats).unwrap_err().reason(), "size");
    }

    proptest! {
        /// Whatever bytes arrive, reading never panics and never claims more than it got.
        #[test]
        fn any_bytes_are_refused_or_consistent(bytes in proptest::collection::vec(any::<u8>(), 0..600), k in 0usize..5) {
            let kind = FrameKind::ALL[k];
            if let Ok(head) = read_frame(&mut &bytes[..], bytes.len(), run_hash("r"), kind, u64::MAX) {
                prop_assert_eq!(size_of::<FrameHeader>() + head.header.len() + head.frame.payload_len as usize, bytes.len());
            }
        }
    }
}
