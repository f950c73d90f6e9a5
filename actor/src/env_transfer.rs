//! Envs and sampling streams between processes: a worker's range answering the learner's
//! snapshot request (so that a checkpoint of a multi-process run holds every env, as an
//! in-process one does), and a resumed run's envs going back to the workers. A message
//! is a JSON [`CollectorSnapshot`] (floats round-trip exactly) behind an [`EnvsHeader`].

use crate::collector::CollectorSnapshot;
use shared::wire::{self, EnvsHeader, MAGIC};

/// The header `worker` sends with `bytes`, the JSON of envs `env_start..env_start + n_envs`
/// as they stand before the chunk of weights version `version`.
pub fn header(run_hash: u64, worker: u32, version: u64, env_start: u32, n_envs: u32, bytes: &[u8]) -> EnvsHeader {
    EnvsHeader {
        magic: MAGIC,
        run: run_hash,
        version,
        worker,
        env_start,
        n_envs,
        reserved: 0,
        len: bytes.len() as u64,
        checksum: wire::checksum_bytes(bytes),
    }
}

/// The JSON of a snapshot.
pub fn encode(snap: &CollectorSnapshot) -> Vec<u8> {
    serde_json::to_vec(snap).expect("a snapshot of numbers always serialises")
}

/// The snapshot of a message of run `run_hash`, or why it is refused.
pub fn decode(h: &EnvsHeader, payload: &[u8], run_hash: u64) -> Result<CollectorSnapshot, String> {
    if h.magic != MAGIC || h.run != run_hash {
        return Err(format!("envs of another run or version of skein (magic {:#x}, run {:#x})", h.magic, h.run));
    }
    if h.len != payload.len() as u64 || wire::checksum_bytes(payload) != h.checksum {
        return Err(format!(
            "envs message damaged: {} bytes, header says {} (or the checksum differs)",
            payload.len(),
            h.len
        ));
    }
    let snap: CollectorSnapshot =
        serde_json::from_slice(payload).map_err(|e| format!("envs message is not a snapshot: {e}"))?;
    if snap.envs.len() != h.n_envs as usize || snap.sampler.len() != h.n_envs as usize {
        return Err(format!(
            "envs message holds {} envs and {} sampling streams, its header says {}",
            snap.envs.len(),
            snap.sampler.len(),
            h.n_envs
        ));
    }
    Ok(snap)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::Collector;

    fn snap(envs: std::ops::Range<u64>) -> CollectorSnapshot {
        let cfg = shared::config::Config::paper();
        Collector::new(&cfg, envs, 2).unwrap().snapshot()
    }

    #[test]
    fn a_message_round_trips_and_damage_is_refused() {
        let s = snap(3..5);
        let bytes = encode(&s);
        let h = header(7, 1, 12, 3, 2, &bytes);
        assert_eq!(decode(&h, &bytes, 7).unwrap(), s);
        assert!(decode(&h, &bytes, 8).unwrap_err().contains("another run"));
        let mut bad = bytes.clone();
        bad[bytes.len() / 2] ^= 1;
        assert!(decode(&h, &bad, 7).unwrap_err().contains("damaged"));
        let h3 = header(7, 1, 12, 3, 3, &bytes);
        assert!(decode(&h3, &bytes, 7).unwrap_err().contains("header says 3"));
    }

    #[test]
    fn a_workers_range_is_a_slice_of_the_whole_and_parts_join_into_it() {
        let whole = snap(0..6);
        assert_eq!(whole.slice(3, 2).unwrap(), snap(3..5));
        let parts = vec![(3, whole.slice(3, 3).unwrap()), (0, whole.slice(0, 3).unwrap())];
        assert_eq!(CollectorSnapshot::join(parts, 6).unwrap(), whole);
        let gap = vec![(0, whole.slice(0, 2).unwrap()), (3, whole.slice(3, 3).unwrap())];
        assert!(CollectorSnapshot::join(gap, 6).unwrap_err().contains("gap"));
        assert!(CollectorSnapshot::join(vec![(0, whole.slice(0, 3).unwrap())], 6).unwrap_err().contains("0..3 of 6"));
        assert!(whole.slice(4, 3).is_none());
    }
}
