//! A job's words: what the leader writes into the `group-job` sample and a rank reads in
//! place. Where the job syncs, the words start with the leader's state: the actor's and
//! the critic's parameters, then Adam's m and v of the actor, then of the critic. Then
//! the batch's rows in [`TrainRows`]' field order, each `frames x width` of
//! [`Mappo::row_widths`]; the communication mask's bytes are packed four to a word.

use crate::algo::mappo::{Mappo, TrainRows};
use anyhow::{Context, ensure};
use rand_pcg::Pcg64;

/// The parts of a learner's state a syncing job carries, in its order ([`load_state`]
/// takes them back in the same order).
fn state_parts(mappo: &Mappo) -> [&[f32]; 6] {
    [
        &mappo.actor.data,
        &mappo.critic.data,
        &mappo.actor_opt.m,
        &mappo.actor_opt.v,
        &mappo.critic_opt.m,
        &mappo.critic_opt.v,
    ]
}

/// Words of the leader's state in a syncing job.
pub fn state_words(mappo: &Mappo) -> usize {
    let (na, nc) = mappo.parameter_counts();
    3 * (na + nc)
}

/// Words of `frames` frames of rows: each array's, the mask's bytes rounded up to words.
pub fn rows_words(mappo: &Mappo, frames: usize) -> usize {
    row_spans(mappo, frames).iter().map(|s| s.1).sum()
}

/// (numbers, words) of each array of [`TrainRows`] for `frames` frames.
fn row_spans(mappo: &Mappo, frames: usize) -> [(usize, usize); 9] {
    let w = mappo.row_widths();
    std::array::from_fn(|k| {
        let n = frames * w[k];
        (n, if k == 2 { n.div_ceil(4) } else { n })
    })
}

/// Writes the job's words into `out` (of `state_words` where `sync`, plus `rows_words`).
pub fn write(out: &mut [f32], mappo: &Mappo, rows: &TrainRows<'_>, sync: bool) {
    let mut at = 0;
    let mut put = |src: &[f32]| {
        out[at..at + src.len()].copy_from_slice(src);
        at += src.len();
    };
    if sync {
        for v in state_parts(mappo) {
            put(v);
        }
    }
    put(rows.nodes);
    put(rows.edges);
    let mask_words = rows.mask.len().div_ceil(4);
    let packed: &mut [u8] = bytemuck::cast_slice_mut(&mut out[at..at + mask_words]);
    packed[..rows.mask.len()].copy_from_slice(rows.mask);
    packed[rows.mask.len()..].fill(0);
    at += mask_words;
    for v in [rows.critic_in, rows.z, rows.log_jac, rows.logp_old, rows.advantages, rows.returns] {
        out[at..at + v.len()].copy_from_slice(v);
        at += v.len();
    }
    debug_assert_eq!(at, out.len());
}

/// Takes the leader's state from a syncing job's words: parameters, moments, Adam's step
/// counts `adam_t` and the shuffling stream `rng` (postcard). Returns the words used.
pub fn load_state(mappo: &mut Mappo, words: &[f32], adam_t: [u64; 2], rng: &[u8]) -> anyhow::Result<usize> {
    let n = state_words(mappo);
    ensure!(words.len() >= n, "a syncing job of {} words, under the {n} of the learner's state", words.len());
    let mut at = 0;
    for v in [
        &mut mappo.actor.data,
        &mut mappo.critic.data,
        &mut mappo.actor_opt.m,
        &mut mappo.actor_opt.v,
        &mut mappo.critic_opt.m,
        &mut mappo.critic_opt.v,
    ] {
        let n = v.len();
        v.copy_from_slice(&words[at..at + n]);
        at += n;
    }
    mappo.actor_opt.t = adam_t[0];
    mappo.critic_opt.t = adam_t[1];
    mappo.rng = postcard::from_bytes::<Pcg64>(rng).context("the job's shuffling stream does not decode")?;
    Ok(n)
}

/// The rows of `frames` frames in `words` (what follows the state), borrowed in place;
/// refuses words of another length than this learner's rows of that many frames.
pub fn read_rows<'a>(mappo: &Mappo, words: &'a [f32], frames: usize) -> anyhow::Result<TrainRows<'a>> {
    let spans = row_spans(mappo, frames);
    let want: usize = spans.iter().map(|s| s.1).sum();
    ensure!(
        words.len() == want,
        "a job of {frames} frames holds {} words of rows; this learner's rows of {frames} frames are {want} words \
         (another config than the leader's?)",
        words.len()
    );
    let mut at = 0;
    let mut take = |k: usize| {
        let s = &words[at..at + spans[k].1];
        at += spans[k].1;
        s
    };
    let nodes = take(0);
    let edges = take(1);
    let mask_words = take(2);
    let mask = &bytemuck::cast_slice::<f32, u8>(mask_words)[..spans[2].0];
    Ok(TrainRows {
        frames,
        nodes,
        edges,
        mask,
        critic_in: take(3),
        z: take(4),
        log_jac: take(5),
        logp_old: take(6),
        advantages: take(7),
        returns: take(8),
    })
}

/// The postcard bytes of `rng`, into `out`; returns their length.
pub fn encode_rng(rng: &Pcg64, out: &mut [u8]) -> anyhow::Result<usize> {
    Ok(postcard::to_slice(rng, out).context("the shuffling stream does not fit a job header")?.len())
}

/// A hash of everything a replica must agree on: both networks' parameters and Adam
/// moments and step counts, and the shuffling stream (CRC-32C of each part, folded).
pub fn state_hash(mappo: &Mappo) -> u64 {
    let mut h = 0u64;
    for v in state_parts(mappo) {
        h = h.rotate_left(5) ^ crc32c::crc32c(bytemuck::cast_slice(v)) as u64;
    }
    let mut rng = [0u8; super::services::RNG_BYTES];
    let n = encode_rng(&mappo.rng, &mut rng).unwrap_or(0);
    h = h.rotate_left(5) ^ crc32c::crc32c(&rng[..n]) as u64;
    h.rotate_left(5) ^ (mappo.actor_opt.t << 32 | mappo.critic_opt.t)
}
