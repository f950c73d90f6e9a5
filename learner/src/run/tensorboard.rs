//! TensorBoard event files: the per-iteration scalars of metrics.csv, so that
//! `tensorboard --logdir runs` shows skein's runs as it shows BenchMARL's or CleanRL's.
//!
//! The format is TensorFlow's record file: per record a little-endian u64 length, the
//! masked CRC-32C of those 8 bytes, the data, and the masked CRC-32C of the data. Each
//! record is one `tensorflow.Event` protobuf, hand-encoded here (five fields; no crate
//! that writes them is kept up): `wall_time` (1, double), `step` (2, int64),
//! `file_version` (3, string, the first record), `summary` (5: repeated `value` (1) of
//! `tag` (1, string) and `simple_value` (2, float)) and `session_log` (6: `status` (1),
//! START = 1). A resumed run writes a new file that starts with a SessionLog START at its
//! first iteration, so TensorBoard drops the older file's events from that step on (the
//! rows a resume redoes).
//!
//! Tags follow CleanRL's grouping: `charts/` (returns, targets, episodes), `losses/`
//! (losses, entropy, KL, clip fraction, explained variance, gradient norms), `safety/`
//! (collisions, filter interventions, infeasible steps) and `perf/` (throughput, times,
//! policy lag, bytes). The step is the iteration.

use anyhow::{Context, bail};
use shared::metrics::MetricsRow;
use std::io::Write;
use std::path::{Path, PathBuf};

/// The first record's `file_version`.
const FILE_VERSION: &str = "brain.Event:2";
/// `SessionLog.START`.
const SESSION_START: u64 = 1;

/// TensorFlow's CRC mask: rotate right by 15, add a constant.
fn masked_crc(bytes: &[u8]) -> u32 {
    let c = crc32c::crc32c(bytes);
    c.rotate_right(15).wrapping_add(0xa282_ead8)
}

fn varint(mut v: u64, out: &mut Vec<u8>) {
    while v >= 0x80 {
        out.push((v as u8) | 0x80);
        v >>= 7;
    }
    out.push(v as u8);
}

/// A length-delimited field (wire type 2).
fn bytes_field(field: u32, bytes: &[u8], out: &mut Vec<u8>) {
    varint(u64::from(field << 3 | 2), out);
    varint(bytes.len() as u64, out);
    out.extend_from_slice(bytes);
}

/// The TensorBoard tag of a metrics column (`None` for the iteration, the step itself).
pub fn tag_of(column: &str) -> Option<String> {
    let group = match column {
        "iteration" => return None,
        c if c.starts_with("return_") || c == "targets_acquired" || c == "episodes" || c == "episode_length" => {
            "charts"
        }
        c if c.ends_with("_loss")
            || c.starts_with("entropy_")
            || c.starts_with("grad_norm_")
            || matches!(
                c,
                "approx_kl" | "clip_fraction" | "explained_variance" | "logp_recomputed" | "logp_foreign"
            ) =>
        {
            "losses"
        }
        "collisions" | "filter_interventions" | "infeasible" | "invalid_actions" => "safety",
        _ => "perf",
    };
    Some(format!("{group}/{column}"))
}

/// One decoded event.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Event {
    pub wall_time: f64,
    pub step: i64,
    pub file_version: Option<String>,
    /// `(tag, simple_value)` pairs of its summary.
    pub scalars: Vec<(String, f32)>,
    /// A SessionLog START.
    pub session_start: bool,
}

impl Event {
    /// The protobuf bytes.
    fn encode(&self) -> Vec<u8> {
        let mut out = Vec::new();
        out.push(1 << 3 | 1);
        out.extend_from_slice(&self.wall_time.to_le_bytes());
        if self.step != 0 {
            varint(2 << 3, &mut out);
            varint(self.step as u64, &mut out);
        }
        if let Some(v) = &self.file_version {
            bytes_field(3, v.as_bytes(), &mut out);
        }
        if !self.scalars.is_empty() {
            let mut summary = Vec::new();
            for (tag, x) in &self.scalars {
                let mut value = Vec::new();
                bytes_field(1, tag.as_bytes(), &mut value);
                value.push(2 << 3 | 5);
                value.extend_from_slice(&x.to_le_bytes());
                bytes_field(1, &value, &mut summary);
            }
            bytes_field(5, &summary, &mut out);
        }
        if self.session_start {
            let mut log = Vec::new();
            varint(1 << 3, &mut log);
            varint(SESSION_START, &mut log);
            bytes_field(6, &log, &mut out);
        }
        out
    }
}

/// Writes one run session's event file.
pub struct EventWriter {
    path: PathBuf,
    file: std::io::BufWriter<std::fs::File>,
}

fn now_s() -> f64 {
    std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0.0, |d| d.as_secs_f64())
}

impl EventWriter {
    /// A new `events.out.tfevents.<secs>.<host>.<pid>` in `dir`. `first_step` > 1 (a
    /// resume) starts it with a SessionLog START there.
    pub fn create(dir: &Path, first_step: u64) -> anyhow::Result<Self> {
        let now = now_s();
        let name = format!("events.out.tfevents.{}.{}.{}", now as u64, shared::stats::host_name(), std::process::id());
        let path = dir.join(name);
        let file = std::fs::OpenOptions::new()
            .write(true)
            .create_new(true)
            .open(&path)
            .with_context(|| format!("cannot create {}", path.display()))?;
        let mut w = EventWriter { path, file: std::io::BufWriter::new(file) };
        w.write(&Event { wall_time: now, file_version: Some(FILE_VERSION.into()), ..Event::default() })?;
        if first_step > 1 {
            w.write(&Event { wall_time: now, step: first_step as i64, session_start: true, ..Event::default() })?;
        }
        Ok(w)
    }

    /// The file written.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Appends one event as a record and flushes it (so a live TensorBoard sees it).
    pub fn write(&mut self, event: &Event) -> anyhow::Result<()> {
        let data = event.encode();
        let len = (data.len() as u64).to_le_bytes();
        let mut record = Vec::with_capacity(data.len() + 16);
        record.extend_from_slice(&len);
        record.extend_from_slice(&masked_crc(&len).to_le_bytes());
        record.extend_from_slice(&data);
        record.extend_from_slice(&masked_crc(&data).to_le_bytes());
        self.file
            .write_all(&record)
            .and_then(|()| self.file.flush())
            .with_context(|| format!("cannot write {}", self.path.display()))
    }

    /// One iteration's scalars: every number column of `row` at step `row.iteration`;
    /// columns without a value (NaN) are left out.
    pub fn write_row(&mut self, row: &MetricsRow) -> anyhow::Result<()> {
        let scalars = row
            .numbers()
            .into_iter()
            .filter_map(|(k, v)| Some((tag_of(k)?, v as f32)))
            .filter(|(_, x)| x.is_finite())
            .collect();
        self.write(&Event { wall_time: now_s(), step: row.iteration as i64, scalars, ..Event::default() })
    }
}

/// Reads a varint at `*at`.
fn read_varint(b: &[u8], at: &mut usize) -> anyhow::Result<u64> {
    let mut v = 0u64;
    for shift in (0..64).step_by(7) {
        let Some(&byte) = b.get(*at) else { bail!("truncated varint") };
        *at += 1;
        v |= u64::from(byte & 0x7f) << shift;
        if byte < 0x80 {
            return Ok(v);
        }
    }
    bail!("varint longer than 10 bytes")
}

/// The fields of one protobuf message: (field number, wire type, payload).
fn fields(b: &[u8]) -> anyhow::Result<Vec<(u32, u8, &[u8])>> {
    let mut out = Vec::new();
    let mut at = 0;
    while at < b.len() {
        let key = read_varint(b, &mut at)?;
        let (field, wire) = ((key >> 3) as u32, (key & 7) as u8);
        let start = at;
        let end = match wire {
            0 => {
                read_varint(b, &mut at)?;
                at
            }
            1 => at + 8,
            2 => {
                let n = read_varint(b, &mut at)? as usize;
                at.checked_add(n).context("length overflows")?
            }
            5 => at + 4,
            w => bail!("wire type {w} of field {field} is not used by Event"),
        };
        let (start, end) = if wire == 2 { (at, end) } else { (start, end) };
        let Some(payload) = b.get(start..end) else { bail!("field {field} runs past the end") };
        out.push((field, wire, payload));
        at = end;
    }
    Ok(out)
}

fn decode(b: &[u8]) -> anyhow::Result<Event> {
    let mut e = Event::default();
    for (field, wire, p) in fields(b)? {
        match (field, wire) {
            (1, 1) => e.wall_time = f64::from_le_bytes(p.try_into()?),
            (2, 0) => e.step = read_varint(p, &mut 0)? as i64,
            (3, 2) => e.file_version = Some(String::from_utf8(p.to_vec())?),
            (5, 2) => {
                for (_, _, value) in fields(p)?.into_iter().filter(|f| f.0 == 1) {
                    let (mut tag, mut x) = (String::new(), f32::NAN);
                    for (vf, vw, vp) in fields(value)? {
                        match (vf, vw) {
                            (1, 2) => tag = String::from_utf8(vp.to_vec())?,
                            (2, 5) => x = f32::from_le_bytes(vp.try_into()?),
                            _ => {}
                        }
                    }
                    e.scalars.push((tag, x));
                }
            }
            (6, 2) => {
                e.session_start = fields(p)?
                    .iter()
                    .any(|&(f, _, v)| f == 1 && read_varint(v, &mut 0).is_ok_and(|s| s == SESSION_START));
            }
            _ => {}
        }
    }
    Ok(e)
}

/// Reads an event file back, checking both CRCs of every record.
pub fn read_events(path: &Path) -> anyhow::Result<Vec<Event>> {
    let b = std::fs::read(path).with_context(|| format!("cannot read {}", path.display()))?;
    let mut events = Vec::new();
    let mut at = 0;
    while at < b.len() {
        let head = b.get(at..at + 12).with_context(|| format!("{}: truncated record at byte {at}", path.display()))?;
        let len = u64::from_le_bytes(head[..8].try_into()?) as usize;
        if masked_crc(&head[..8]) != u32::from_le_bytes(head[8..12].try_into()?) {
            bail!("{}: bad length CRC at byte {at}", path.display());
        }
        let data = at
            .checked_add(12)
            .and_then(|s| b.get(s..s.checked_add(len)?))
            .with_context(|| format!("{}: record at byte {at} runs past the end", path.display()))?;
        let crc = b.get(at + 12 + len..at + 16 + len).with_context(|| format!("{}: truncated CRC", path.display()))?;
        if masked_crc(data) != u32::from_le_bytes(crc.try_into()?) {
            bail!("{}: bad data CRC in the record at byte {at}", path.display());
        }
        events.push(decode(data).with_context(|| format!("{}: record at byte {at}", path.display()))?);
        at += 16 + len;
    }
    Ok(events)
}

/// The event files in `dir`, oldest first.
pub fn event_files(dir: &Path) -> anyhow::Result<Vec<PathBuf>> {
    let mut files: Vec<PathBuf> = std::fs::read_dir(dir)
        .with_context(|| format!("cannot read {}", dir.display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.file_name().is_some_and(|n| n.to_string_lossy().starts_with("events.out.tfevents.")))
        .collect();
    files.sort();
    Ok(files)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_masked_crc_matches_tensorflow() {
        // CRC-32C("123456789") = 0xE3069283 (the standard check value); TensorFlow's
        // crc32c::Mask, ((c >> 15) | (c << 17)) + 0xa282ead8, computed by hand.
        assert_eq!(crc32c::crc32c(b"123456789"), 0xE306_9283);
        assert_eq!(masked_crc(b"123456789"), 0xC78A_B0E5);
    }

    #[test]
    fn events_round_trip_and_a_flipped_byte_is_caught() {
        let dir = std::env::temp_dir().join(format!("skein-tb-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        let mut w = EventWriter::create(&dir, 4).unwrap();
        let row = MetricsRow {
            iteration: 4,
            return_mean: 2.5,
            value_loss: 0.25,
            collisions: 0.0,
            frames_per_s: 1234.0,
            targets_acquired: f64::NAN,
            frames_by_worker: "1:20".into(),
            ..Default::default()
        };
        w.write_row(&row).unwrap();
        let path = w.path().to_path_buf();
        drop(w);
        let events = read_events(&path).unwrap();
        assert_eq!(events.len(), 3);
        assert_eq!(events[0].file_version.as_deref(), Some(FILE_VERSION));
        assert!(events[1].session_start && events[1].step == 4);
        assert_eq!(events[2].step, 4);
        let tags = &events[2].scalars;
        for (tag, value) in [
            ("charts/return_mean", 2.5),
            ("losses/value_loss", 0.25),
            ("perf/frames_per_s", 1234.0),
            ("safety/collisions", 0.0),
        ] {
            assert!(tags.iter().any(|(t, v)| t == tag && *v == value), "{tag} = {value} in {tags:?}");
        }
        // Every number column but the step itself and the NaN one; no string column.
        assert_eq!(tags.len(), row.numbers().len() - 2, "{tags:?}");
        assert!(!tags.iter().any(|(t, _)| t.ends_with("targets_acquired") || t.ends_with("frames_by_worker")));
        let mut bytes = std::fs::read(&path).unwrap();
        let last = bytes.len() - 6;
        bytes[last] ^= 0x40;
        std::fs::write(&path, bytes).unwrap();
        assert!(format!("{:#}", read_events(&path).unwrap_err()).contains("CRC"));
        let _ = std::fs::remove_dir_all(&dir);
    }
}
