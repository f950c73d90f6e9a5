//! Checkpoints: `checkpoints/<iteration>/weights.safetensors` (actor and critic
//! parameters and both Adam moments) and `meta.json` (iteration, frames, the config, Adam
//! step counts, every random stream and the envs' state), written into a temporary
//! directory and renamed into place, so a crash never leaves half a checkpoint.

use crate::mappo::Mappo;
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
    /// Envs and sampling streams of an in-process run (`--workers 0`); worker processes
    /// keep their envs, and a resumed multi-process run starts them afresh.
    #[serde(default)]
    pub collector: Option<CollectorSnapshot>,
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
    collector: Option<&Collector>,
    iteration: u64,
    frames: u64,
    config_toml: &str,
) -> anyhow::Result<PathBuf> {
    let name = format!("{iteration:08}");
    let tmp = dir.join(format!(".tmp-{name}"));
    let dst = dir.join(&name);
    let _ = std::fs::remove_dir_all(&tmp);
    std::fs::create_dir_all(&tmp).with_context(|| format!("cannot create {}", tmp.display()))?;
    candle_core::safetensors::save(&tensors(mappo)?, tmp.join("weights.safetensors"))
        .context("cannot write weights")?;
    let meta = CheckpointMeta {
        format: FORMAT,
        iteration,
        frames,
        config_toml: config_toml.to_string(),
        adam_steps: [mappo.actor_opt.t, mappo.critic_opt.t],
        learner_rng: mappo.rng.clone(),
        collector: collector.map(Collector::snapshot),
    };
    std::fs::write(tmp.join("meta.json"), serde_json::to_vec(&meta)?).context("cannot write meta.json")?;
    if dst.exists() {
        std::fs::remove_dir_all(&dst).with_context(|| format!("cannot replace {}", dst.display()))?;
    }
    std::fs::rename(&tmp, &dst).with_context(|| format!("cannot move the checkpoint into {}", dst.display()))?;
    Ok(dst)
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
pub fn read_meta(ckpt: &Path) -> anyhow::Result<CheckpointMeta> {
    let path = ckpt.join("meta.json");
    let bytes = std::fs::read(&path).with_context(|| format!("cannot read {}", path.display()))?;
    let meta: CheckpointMeta = serde_json::from_slice(&bytes)
        .with_context(|| format!("{} is truncated or not a skein checkpoint sidecar", path.display()))?;
    if meta.format != FORMAT {
        bail!("{}: checkpoint format {} (this skein reads format {FORMAT})", path.display(), meta.format);
    }
    Ok(meta)
}

/// Loads a checkpoint into networks, optimisers and collector built from its config.
pub fn load(ckpt: &Path, mappo: &mut Mappo, collector: Option<&mut Collector>) -> anyhow::Result<CheckpointMeta> {
    let meta = read_meta(ckpt)?;
    let wpath = ckpt.join("weights.safetensors");
    let stored = candle_core::safetensors::load(&wpath, &Device::Cpu)
        .with_context(|| format!("{} is truncated or not a safetensors file", wpath.display()))?;
    let expected = tensors(mappo)?;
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
    let values = |name: &str| -> anyhow::Result<Vec<f32>> {
        stored[name].flatten_all()?.to_vec1::<f32>().with_context(|| format!("{}: {name} is not f32", wpath.display()))
    };
    for (prefix, p, opt) in
        [("actor", &mut mappo.actor, &mut mappo.actor_opt), ("critic", &mut mappo.critic, &mut mappo.critic_opt)]
    {
        for k in 0..p.names().len() {
            let name = p.names()[k].clone();
            let r = p.range_of(k);
            p.data[r.clone()].copy_from_slice(&values(&format!("{prefix}/{name}"))?);
            opt.m[r.clone()].copy_from_slice(&values(&format!("{prefix}_adam_m/{name}"))?);
            opt.v[r].copy_from_slice(&values(&format!("{prefix}_adam_v/{name}"))?);
        }
    }
    mappo.actor_opt.t = meta.adam_steps[0];
    mappo.critic_opt.t = meta.adam_steps[1];
    mappo.rng = meta.learner_rng.clone();
    if let (Some(c), Some(snap)) = (collector, meta.collector.clone()) {
        c.restore(snap).context("checkpoint does not fit the envs of its config")?;
    }
    Ok(meta)
}
