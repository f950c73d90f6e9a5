//! Checkpoints: `checkpoints/<iteration>/weights.safetensors` (actor and critic
//! parameters and both Adam moments), `meta.json` (iteration, frames, the config, Adam
//! step counts, the learner's random stream), `envs.bin` (every env and sampling stream,
//! postcard-encoded: 3-4x smaller than the JSON that checkpoints before it carried in
//! `meta.json`'s `collector`, which still loads) and `checksums.json` (the CRC-32C of
//! each file), written into a temporary directory, each file
//! synced, renamed into place and the directory synced, so a crash never leaves half a
//! checkpoint. Every load verifies the checksums first: silent bit damage is refused with
//! the damaged file named and the newest intact checkpoint pointed out. (CRC-32C, from
//! the crc32c crate the TensorBoard writer uses, catches every burst of up to 32 flipped
//! bits and all but 2^-32 of other damage; the checksums guard against accidents, not
//! against someone forging a checkpoint.)

use crate::algo::mappo::Mappo;
use actor::Collector;
use actor::collector::CollectorSnapshot;
use anyhow::{Context, bail};
use candle_core::{Device, Tensor};
use rand_pcg::Pcg64;
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::path::{Path, PathBuf};

/// Version of the checkpoint layout.
const FORMAT: u32 = 1;

/// The JSON sidecar of a checkpoint.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct CheckpointMeta {
    /// Layout version.
    pub format: u32,
    /// Iterations completed.
    pub iteration: u64,
    /// Frames collected so far.
    pub frames: u64,
    /// The run's resolved config, as TOML.
    pub config_toml: String,
    /// Adam steps taken, actor and critic.
    pub adam_steps: [u64; 2],
    /// The learner's shuffling / entropy stream.
    pub learner_rng: Pcg64,
    /// Every env and sampling stream, as they stand before the next iteration's chunk:
    /// the learner's own (`--workers 0`) or gathered from the workers (sync mode, all
    /// on this host); absent where they could not be had, and a resume then starts the
    /// envs afresh. Written to `envs.bin` (and left out of `meta.json`); read from there,
    /// or from `meta.json` in checkpoints written before `envs.bin`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub collector: Option<CollectorSnapshot>,
    /// A policy-only checkpoint ([`slim`]): `weights.safetensors` holds the actor's
    /// parameters alone (no critic, no Adam moments) and there are no envs. Evaluation,
    /// rendering and reports read it ([`load_policy`]); training cannot resume from it.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub policy_only: bool,
}

/// The tensors a checkpoint holds, by name.
fn tensors(mappo: &Mappo) -> anyhow::Result<HashMap<String, Tensor>> {
    let mut out = HashMap::new();
    for (prefix, p, opt) in [("actor", &mappo.actor, &mappo.actor_opt), ("critic", &mappo.critic, &mappo.critic_opt)] {
        for (k, name) in p.names().iter().enumerate() {
            out.insert(format!("{prefix}/{name}"), p.tensor_of(&p.data, k)?);
            out.insert(format!("{prefix}_adam_m/{name}"), p.tensor_of(&opt.m, k)?);
            out.insert(format!("{prefix}_adam_v/{name}"), p.tensor_of(&opt.v, k)?);
        }
    }
    Ok(out)
}

/// Writes the checkpoint of `iteration` under `dir` (the run's `checkpoints/`).
pub fn save(
    dir: &Path,
    mappo: &Mappo,
    envs: Option<CollectorSnapshot>,
    iteration: u64,
    frames: u64,
    config_toml: &str,
) -> anyhow::Result<PathBuf> {
    let name = format!("{iteration:08}");
    let tmp = dir.join(format!(".tmp-{name}"));
    let dst = dir.join(&name);
    let _ = std::fs::remove_dir_all(&tmp);
    let written = write_files(&tmp, mappo, envs, iteration, frames, config_toml);
    if written.is_err() {
        // A full disk or an I/O error: no half-written checkpoint is left behind.
        let _ = std::fs::remove_dir_all(&tmp);
    }
    written?;
    if dst.exists() {
        std::fs::remove_dir_all(&dst).with_context(|| format!("cannot replace {}", dst.display()))?;
    }
    std::fs::rename(&tmp, &dst).with_context(|| format!("cannot move the checkpoint into {}", dst.display()))?;
    sync_dir(dir)?;
    Ok(dst)
}

/// Writes the checkpoint's files into `tmp`, each synced, then the folder.
fn write_files(
    tmp: &Path,
    mappo: &Mappo,
    envs: Option<CollectorSnapshot>,
    iteration: u64,
    frames: u64,
    config_toml: &str,
) -> anyhow::Result<()> {
    std::fs::create_dir_all(tmp).with_context(|| format!("cannot create {}", tmp.display()))?;
    let weights_path = tmp.join(WEIGHTS);
    // candle's error already holds its source's text: `{e}` alone, not the chain.
    candle_core::safetensors::save(&tensors(mappo)?, &weights_path)
        .map_err(|e| anyhow::anyhow!("cannot write {}: {e}", weights_path.display()))?;
    let meta = CheckpointMeta {
        format: FORMAT,
        iteration,
        frames,
        config_toml: config_toml.to_string(),
        adam_steps: [mappo.actor_opt.t, mappo.critic_opt.t],
        learner_rng: mappo.rng.clone(),
        collector: None,
        policy_only: false,
    };
    write_synced(&tmp.join(META), &serde_json::to_vec(&meta)?)?;
    let envs_sum = match envs {
        Some(envs) => {
            let bytes = postcard::to_stdvec(&envs).context("cannot encode the envs")?;
            write_synced(&tmp.join(ENVS), &bytes)?;
            Some(crc_text(&bytes))
        }
        None => None,
    };
    let read_back = |path: PathBuf| {
        std::fs::read(&path).with_context(|| format!("cannot read back {}, just written", path.display()))
    };
    let weights = read_back(weights_path.clone())?;
    sync_file(&weights_path)?;
    let sums = Checksums {
        weights_safetensors: crc_text(&weights),
        meta_json: crc_text(&read_back(tmp.join(META))?),
        envs_bin: envs_sum,
    };
    write_synced(&tmp.join(CHECKSUMS), &serde_json::to_vec_pretty(&sums)?)?;
    sync_dir(tmp)
}

/// The files of a checkpoint.
const WEIGHTS: &str = "weights.safetensors";
const META: &str = "meta.json";
const CHECKSUMS: &str = "checksums.json";
const ENVS: &str = "envs.bin";

/// `checksums.json`: the CRC-32C of each file, as `crc32c:xxxxxxxx`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct Checksums {
    #[serde(rename = "weights.safetensors")]
    weights_safetensors: String,
    #[serde(rename = "meta.json")]
    meta_json: String,
    /// Absent in checkpoints without envs, and in those before `envs.bin`.
    #[serde(rename = "envs.bin", default, skip_serializing_if = "Option::is_none")]
    envs_bin: Option<String>,
}

fn crc_text(bytes: &[u8]) -> String {
    format!("crc32c:{:08x}", crc32c::crc32c(bytes))
}

/// Writes `bytes` to `path` and syncs it to the disk.
fn write_synced(path: &Path, bytes: &[u8]) -> anyhow::Result<()> {
    std::fs::write(path, bytes).with_context(|| format!("cannot write {}", path.display()))?;
    sync_file(path)
}

fn sync_file(path: &Path) -> anyhow::Result<()> {
    std::fs::File::open(path).and_then(|f| f.sync_all()).with_context(|| format!("cannot sync {}", path.display()))
}

/// Syncs a directory's entries (a rename in it survives a crash).
fn sync_dir(dir: &Path) -> anyhow::Result<()> {
    std::fs::File::open(dir).and_then(|f| f.sync_all()).with_context(|| format!("cannot sync {}", dir.display()))
}

/// Checks a checkpoint's files against its `checksums.json`. A checkpoint of skein
/// before checksums (no such file) passes unchecked.
pub fn verify(ckpt: &Path) -> anyhow::Result<()> {
    let sums_path = ckpt.join(CHECKSUMS);
    if !sums_path.exists() {
        if ckpt.join(META).exists() && ckpt.join(WEIGHTS).exists() {
            // Checkpoints of skein before checksums: loaded, unverified, and said so
            // (once per checkpoint: a load reads it more than once).
            static WARNED: std::sync::Mutex<std::collections::BTreeSet<PathBuf>> =
                std::sync::Mutex::new(std::collections::BTreeSet::new());
            if WARNED.lock().is_ok_and(|mut w| w.insert(ckpt.to_path_buf())) {
                tracing::warn!("{}: no {CHECKSUMS}, so its files are not verified", ckpt.display());
            }
            return Ok(());
        }
        bail!("{}: incomplete checkpoint (no {META} or {WEIGHTS})", ckpt.display());
    }
    let text = std::fs::read(&sums_path).with_context(|| format!("cannot read {}", sums_path.display()))?;
    let sums: Checksums = serde_json::from_slice(&text)
        .with_context(|| format!("{} is damaged: not the checksums skein writes", sums_path.display()))?;
    if sums.envs_bin.is_none() && ckpt.join(ENVS).exists() {
        bail!(
            "{}: {ENVS} is there but {CHECKSUMS} records no checksum of it: the checkpoint is damaged",
            ckpt.display()
        );
    }
    let files =
        [(WEIGHTS, Some(&sums.weights_safetensors)), (META, Some(&sums.meta_json)), (ENVS, sums.envs_bin.as_ref())];
    for (file, want) in files.into_iter().filter_map(|(f, w)| Some((f, w?))) {
        let path = ckpt.join(file);
        let bytes = std::fs::read(&path).with_context(|| format!("cannot read {}", path.display()))?;
        let got = crc_text(&bytes);
        if &got != want {
            bail!("{} is damaged: its checksum is {got}, {CHECKSUMS} recorded {want}", path.display());
        }
    }
    Ok(())
}

/// The newest checkpoint beside `ckpt` (same `checkpoints/`) older than it that passes
/// [`verify`].
pub fn newest_intact_before(ckpt: &Path) -> Option<PathBuf> {
    let it: u64 = ckpt.file_name()?.to_str()?.parse().ok()?;
    let all = list(ckpt.parent()?).ok()?;
    all.into_iter().rev().filter(|(i, _)| *i < it).map(|(_, p)| p).find(|p| verify(p).is_ok())
}

/// [`verify`], with the newest intact older checkpoint named in the error.
fn verify_or_point_elsewhere(ckpt: &Path) -> anyhow::Result<()> {
    verify(ckpt).map_err(|e| {
        let hint = match newest_intact_before(ckpt) {
            Some(p) => format!(
                "the newest intact checkpoint is {}: use it (skein eval {}), or delete {} to resume from it",
                p.display(),
                p.display(),
                ckpt.display()
            ),
            None => "no older intact checkpoint is there".to_string(),
        };
        e.context(format!("checkpoint {} is refused; {hint}", ckpt.display()))
    })
}

/// The newest complete checkpoint under `dir`, if any.
pub fn latest(dir: &Path) -> anyhow::Result<Option<PathBuf>> {
    Ok(list(dir)?.pop().map(|(_, p)| p))
}

/// The checkpoints under `dir` (a run's `checkpoints/`), by iteration, oldest first.
pub fn list(dir: &Path) -> anyhow::Result<Vec<(u64, PathBuf)>> {
    let mut all = Vec::new();
    for entry in std::fs::read_dir(dir).with_context(|| format!("cannot list {}", dir.display()))? {
        let path = entry?.path();
        if let Some(it) = path.file_name().and_then(|n| n.to_str()).and_then(|n| n.parse::<u64>().ok()) {
            all.push((it, path));
        }
    }
    all.sort();
    Ok(all)
}

/// Deletes all but the newest `keep` checkpoints under `dir` (`keep` = 0 keeps all);
/// returns the iterations deleted.
pub fn rotate(dir: &Path, keep: usize) -> anyhow::Result<Vec<u64>> {
    if keep == 0 {
        return Ok(Vec::new());
    }
    let all = list(dir)?;
    let old = all.len().saturating_sub(keep);
    let mut removed = Vec::new();
    for (it, path) in &all[..old] {
        std::fs::remove_dir_all(path)
            .with_context(|| format!("cannot remove the old checkpoint {}", path.display()))?;
        removed.push(*it);
    }
    Ok(removed)
}

/// Reads only the sidecar of a checkpoint.
/// Verifies the checkpoint's checksums first.
pub fn read_meta(ckpt: &Path) -> anyhow::Result<CheckpointMeta> {
    verify_or_point_elsewhere(ckpt)?;
    let path = ckpt.join(META);
    let bytes = std::fs::read(&path).with_context(|| format!("cannot read {}", path.display()))?;
    let mut meta: CheckpointMeta = serde_json::from_slice(&bytes)
        .with_context(|| format!("{} is truncated or not a skein checkpoint sidecar", path.display()))?;
    if meta.format != FORMAT {
        bail!("{}: checkpoint format {} (this skein reads format {FORMAT})", path.display(), meta.format);
    }
    let envs = ckpt.join(ENVS);
    if envs.exists() {
        let bytes = std::fs::read(&envs).with_context(|| format!("cannot read {}", envs.display()))?;
        let snap: CollectorSnapshot = postcard::from_bytes(&bytes)
            .with_context(|| format!("{} is truncated or not the envs of a skein checkpoint", envs.display()))?;
        meta.collector = Some(snap);
    }
    Ok(meta)
}

/// Loads a checkpoint into networks, optimisers and collector built from its config:
/// what a resume needs. A policy-only checkpoint ([`slim`]) is refused.
pub fn load(ckpt: &Path, mappo: &mut Mappo, collector: Option<&mut Collector>) -> anyhow::Result<CheckpointMeta> {
    let meta = read_meta(ckpt)?;
    if meta.policy_only {
        bail!(
            "{} is a policy-only checkpoint (skein slim): it holds the trained policy for evaluation, not the critic, Adam moments and envs a resume needs",
            ckpt.display()
        );
    }
    let stored = stored_tensors(ckpt)?;
    let expected = tensors(mappo)?;
    load_tensors(ckpt, &stored, &expected, mappo, &["actor", "critic"])?;
    mappo.actor_opt.t = meta.adam_steps[0];
    mappo.critic_opt.t = meta.adam_steps[1];
    mappo.rng = meta.learner_rng.clone();
    if let (Some(c), Some(snap)) = (collector, meta.collector.clone()) {
        c.restore(snap).context("checkpoint does not fit the envs of its config")?;
    }
    Ok(meta)
}

/// Loads the trained policy of a checkpoint, full or policy-only, into `mappo`'s actor
/// (evaluation, rendering); the critic and optimisers keep what they were built with.
pub fn load_policy(ckpt: &Path, mappo: &mut Mappo) -> anyhow::Result<CheckpointMeta> {
    let meta = read_meta(ckpt)?;
    let stored = stored_tensors(ckpt)?;
    let mut expected = tensors(mappo)?;
    if meta.policy_only {
        expected.retain(|name, _| name.starts_with("actor/"));
        load_tensors(ckpt, &stored, &expected, mappo, &["actor"])?;
    } else {
        load_tensors(ckpt, &stored, &expected, mappo, &["actor", "critic"])?;
    }
    Ok(meta)
}

/// A checkpoint's tensors, by name.
fn stored_tensors(ckpt: &Path) -> anyhow::Result<HashMap<String, Tensor>> {
    let wpath = ckpt.join(WEIGHTS);
    candle_core::safetensors::load(&wpath, &Device::Cpu)
        .with_context(|| format!("{} is truncated or not a safetensors file", wpath.display()))
}

/// Checks `stored` against the `expected` names and shapes (every one there, no other),
/// then copies the networks named in `nets` ("actor", "critic": parameters and, where
/// `expected` holds them, Adam moments) into `mappo`; every value must be finite.
fn load_tensors(
    ckpt: &Path,
    stored: &HashMap<String, Tensor>,
    expected: &HashMap<String, Tensor>,
    mappo: &mut Mappo,
    nets: &[&str],
) -> anyhow::Result<()> {
    let wpath = ckpt.join(WEIGHTS);
    let mut names: Vec<&String> = expected.keys().collect();
    names.sort();
    for name in names {
        let t = &expected[name];
        let Some(s) = stored.get(name) else {
            bail!("{}: no tensor {name}: the checkpoint is of another architecture", wpath.display());
        };
        if s.dims() != t.dims() {
            bail!(
                "{}: {name} has shape {:?}, this config builds {:?}: the checkpoint is of another architecture",
                wpath.display(),
                s.dims(),
                t.dims()
            );
        }
    }
    if let Some(extra) = stored.keys().find(|k| !expected.contains_key(*k)) {
        bail!("{}: unexpected tensor {extra}: the checkpoint is of another architecture", wpath.display());
    }
    // A checkpoint skein wrote holds finite numbers only (training stops at a NaN
    // before it checkpoints); anything else is damage that a missing checksums.json or
    // an edited file let through.
    let values = |name: &str| -> anyhow::Result<Vec<f32>> {
        let v = stored[name]
            .flatten_all()?
            .to_vec1::<f32>()
            .with_context(|| format!("{}: {name} is not f32", wpath.display()))?;
        if let Some(i) = v.iter().position(|x| !x.is_finite()) {
            bail!("{}: {name} holds {} at index {i}: the checkpoint is damaged", wpath.display(), v[i]);
        }
        Ok(v)
    };
    for (prefix, p, opt) in
        [("actor", &mut mappo.actor, &mut mappo.actor_opt), ("critic", &mut mappo.critic, &mut mappo.critic_opt)]
    {
        if !nets.contains(&prefix) {
            continue;
        }
        for k in 0..p.names().len() {
            let name = p.names()[k].clone();
            let r = p.range_of(k);
            p.data[r.clone()].copy_from_slice(&values(&format!("{prefix}/{name}"))?);
            if expected.contains_key(&format!("{prefix}_adam_m/{name}")) {
                opt.m[r.clone()].copy_from_slice(&values(&format!("{prefix}_adam_m/{name}"))?);
                opt.v[r].copy_from_slice(&values(&format!("{prefix}_adam_v/{name}"))?);
            }
        }
    }
    Ok(())
}

/// Makes the newest checkpoint of the run at `run_dir` policy-only and deletes the
/// older ones: what evaluation needs of a finished run (the actor, 0.9 MB for the paper
/// networks), against 5.6 MB with critic, Adam moments and envs. The new files are
/// written and checksummed beside the old ones and swapped in by renames; the run
/// cannot be resumed afterwards. Returns (checkpoint, bytes before, bytes after).
pub fn slim(run_dir: &Path) -> anyhow::Result<(PathBuf, u64, u64)> {
    let dir = run_dir.join("checkpoints");
    let all = list(&dir)?;
    let Some((iteration, ckpt)) = all.last().cloned() else {
        bail!("{} holds no checkpoint", dir.display());
    };
    let size = |paths: &[PathBuf]| -> u64 {
        paths
            .iter()
            .flat_map(|p| std::fs::read_dir(p).into_iter().flatten().flatten())
            .filter_map(|e| e.metadata().ok())
            .map(|m| m.len())
            .sum()
    };
    let before = size(&all.iter().map(|(_, p)| p.clone()).collect::<Vec<_>>());
    let mut meta = read_meta(&ckpt)?;
    let stored = stored_tensors(&ckpt)?;
    let actor: HashMap<String, Tensor> = stored.into_iter().filter(|(k, _)| k.starts_with("actor/")).collect();
    if actor.is_empty() {
        bail!("{}: no actor tensors in {WEIGHTS}", ckpt.display());
    }
    meta.collector = None;
    meta.policy_only = true;
    let tmp = dir.join(format!(".slim-{iteration:08}"));
    let _ = std::fs::remove_dir_all(&tmp);
    let written = (|| -> anyhow::Result<()> {
        std::fs::create_dir_all(&tmp).with_context(|| format!("cannot create {}", tmp.display()))?;
        let wpath = tmp.join(WEIGHTS);
        candle_core::safetensors::save(&actor, &wpath)
            .map_err(|e| anyhow::anyhow!("cannot write {}: {e}", wpath.display()))?;
        sync_file(&wpath)?;
        write_synced(&tmp.join(META), &serde_json::to_vec(&meta)?)?;
        let read = |f: &str| std::fs::read(tmp.join(f)).with_context(|| format!("cannot read back {f}"));
        let sums = Checksums {
            weights_safetensors: crc_text(&read(WEIGHTS)?),
            meta_json: crc_text(&read(META)?),
            envs_bin: None,
        };
        write_synced(&tmp.join(CHECKSUMS), &serde_json::to_vec_pretty(&sums)?)?;
        sync_dir(&tmp)
    })();
    if written.is_err() {
        let _ = std::fs::remove_dir_all(&tmp);
    }
    written?;
    let old = dir.join(format!(".old-{iteration:08}"));
    std::fs::rename(&ckpt, &old).with_context(|| format!("cannot move {} aside", ckpt.display()))?;
    std::fs::rename(&tmp, &ckpt)
        .with_context(|| format!("cannot move the policy-only checkpoint into {}", ckpt.display()))?;
    sync_dir(&dir)?;
    std::fs::remove_dir_all(&old).with_context(|| format!("cannot remove {}", old.display()))?;
    for (_, p) in &all[..all.len() - 1] {
        std::fs::remove_dir_all(p).with_context(|| format!("cannot remove the older checkpoint {}", p.display()))?;
    }
    Ok((ckpt.clone(), before, size(std::slice::from_ref(&ckpt))))
}
