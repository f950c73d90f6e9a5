//! The machine a result was computed on, as far as it decides the products' rounding:
//! `host.json` beside an evaluation's metrics.json. A deterministic evaluation gives the
//! same numbers again on a machine of the same fingerprint; elsewhere the f32 products
//! round differently (the `gemm` crate dispatches on the instruction sets and blocks by
//! the cache sizes), bf16 products need AMX or AVX512-BF16, and an episode can turn on
//! one rounding. Also the memory this process may still take (the training's memory
//! preflight).

use serde_json::{Map, Value, json};
use shared::config::Precision;
use std::path::Path;

/// The CPU flags the products dispatch on: the `gemm` crate's f32 kernels (AVX2 + FMA,
/// AVX-512) and oneDNN's bf16 ones (AVX512-BF16, AMX).
const DISPATCH_FLAGS: [&str; 6] = ["avx2", "fma", "avx512f", "avx512_bf16", "amx_bf16", "amx_tile"];

/// What `host.json` says about itself.
const ABOUT: &str = "The machine this evaluation was computed on: the CPU's model, the instruction sets \
    the products dispatch on, the cache sizes the gemm crate blocks by, and the arithmetic of the \
    policy's products (\"products\"; absent for a baseline, which has none). The same checkpoint and \
    protocol give the same numbers again on a machine of the same fingerprint.";

/// This machine's `host.json`: `about`, `products` (the policy's effective arithmetic,
/// where a policy has products), `cpu_model` and `cpu_flags` (of [`DISPATCH_FLAGS`]) from
/// /proc/cpuinfo, and `caches` ("L1 Data": "48K", ...) from cpu0's sysfs cache folders.
/// Fields that cannot be read are empty.
pub fn host_json(products: Option<Precision>) -> Value {
    let cpuinfo = std::fs::read_to_string("/proc/cpuinfo").unwrap_or_default();
    let field = |name: &str| {
        cpuinfo
            .lines()
            .filter_map(|l| l.split_once(':'))
            .find(|(k, _)| k.trim() == name)
            .map(|(_, v)| v.trim().to_string())
            .unwrap_or_default()
    };
    let flags = field("flags");
    let have: Vec<&str> = flags.split_whitespace().collect();
    let mut caches = Map::new();
    for i in 0..8 {
        let dir = format!("/sys/devices/system/cpu/cpu0/cache/index{i}");
        let read = |f: &str| std::fs::read_to_string(format!("{dir}/{f}")).map(|s| s.trim().to_string());
        if let (Ok(level), Ok(kind), Ok(size)) = (read("level"), read("type"), read("size")) {
            caches.insert(format!("L{level} {kind}"), Value::String(size));
        }
    }
    let mut out = json!({
        "about": ABOUT,
        "cpu_model": field("model name"),
        "cpu_flags": DISPATCH_FLAGS.iter().filter(|f| have.contains(f)).collect::<Vec<_>>(),
        "caches": caches,
    });
    if let Some(p) = products {
        out["products"] = Value::String(p.name().into());
    }
    out
}

/// Bytes of memory this process may still take, and where the figure comes from: the
/// host's `MemAvailable` (/proc/meminfo; `MemFree + Buffers + Cached` on a kernel
/// without it), or the room under this process's cgroup limit where that is less
/// ([`cgroup_room`]). `None` where neither can be read.
pub fn available_ram() -> Option<(u64, String)> {
    let meminfo = std::fs::read_to_string("/proc/meminfo").unwrap_or_default();
    let field = |name: &str| -> Option<u64> {
        let kib = meminfo.lines().find_map(|l| l.strip_prefix(name)?.strip_prefix(':'))?;
        Some(kib.trim().strip_suffix("kB")?.trim().parse::<u64>().ok()?.saturating_mul(1024))
    };
    let host = field("MemAvailable").map(|b| (b, "MemAvailable in /proc/meminfo".to_string())).or_else(|| {
        let b = field("MemFree")?
            .saturating_add(field("Buffers").unwrap_or(0))
            .saturating_add(field("Cached").unwrap_or(0));
        Some((b, "MemFree + Buffers + Cached in /proc/meminfo".to_string()))
    });
    match (host, cgroup_room()) {
        (Some(h), Some(c)) => Some(if c.0 < h.0 { c } else { h }),
        (h, c) => h.or(c),
    }
}

/// The room under this process's cgroup memory limit, and how it was found: cgroup v2
/// (`memory.max - memory.current + inactive_file` of `memory.stat`, the page cache the
/// kernel reclaims first, in the cgroup /proc/self/cgroup's `0::` line names) or v1's
/// memory controller (`memory.limit_in_bytes - memory.usage_in_bytes +
/// total_inactive_file`). A cgroup's own folder, else the hierarchy's root (what a
/// container with its own cgroup namespace sees). `None` without a limit; limits of
/// parent cgroups are not read.
fn cgroup_room() -> Option<(u64, String)> {
    let own = std::fs::read_to_string("/proc/self/cgroup").unwrap_or_default();
    let path_of = |controller: &str| {
        own.lines().find_map(|l| {
            let mut f = l.splitn(3, ':');
            let (_, ctl, path) = (f.next()?, f.next()?, f.next()?);
            (ctl == controller).then(|| path.trim_start_matches('/').to_string())
        })
    };
    let read = |dir: &Path, file: &str| std::fs::read_to_string(dir.join(file)).ok();
    let number = |dir: &Path, file: &str| read(dir, file)?.trim().parse::<u64>().ok();
    let stat = |dir: &Path, key: &str| {
        read(dir, "memory.stat")?
            .lines()
            .find_map(|l| l.strip_prefix(key)?.strip_prefix(' ')?.trim().parse::<u64>().ok())
    };
    let folder = |root: &str, rel: Option<String>| {
        let root = Path::new(root);
        rel.map(|r| root.join(r)).filter(|d| d.is_dir()).unwrap_or_else(|| root.to_path_buf())
    };
    let room = |limit: u64, used: u64, cache: Option<u64>, what: &str| {
        // v1 writes "no limit" as a number near 2^63.
        (limit < 1 << 62).then(|| {
            let room = limit.saturating_sub(used).saturating_add(cache.unwrap_or(0)).min(limit);
            let h = shared::shm::human_bytes;
            (room, format!("the cgroup's {what}: {}, {} in use", h(limit), h(used)))
        })
    };
    let v2 = folder("/sys/fs/cgroup", path_of(""));
    if let (Some(max), Some(current)) = (number(&v2, "memory.max"), number(&v2, "memory.current")) {
        return room(max, current, stat(&v2, "inactive_file"), "memory.max");
    }
    let v1 = folder("/sys/fs/cgroup/memory", path_of("memory"));
    let (limit, usage) = (number(&v1, "memory.limit_in_bytes")?, number(&v1, "memory.usage_in_bytes")?);
    room(limit, usage, stat(&v1, "total_inactive_file"), "memory.limit_in_bytes")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_the_products_of_a_policy_and_none_for_a_baseline() {
        let h = host_json(Some(Precision::F32));
        assert_eq!(h["products"], "f32");
        assert!(h["cpu_flags"].as_array().unwrap().iter().all(|f| DISPATCH_FLAGS.contains(&f.as_str().unwrap())));
        assert!(host_json(None).get("products").is_none());
        // On x86-64 Linux /proc/cpuinfo names the CPU's model.
        if cfg!(target_arch = "x86_64") && std::path::Path::new("/proc/cpuinfo").exists() {
            assert!(!h["cpu_model"].as_str().unwrap().is_empty(), "{h}");
        }
    }

    /// On Linux the available memory is read, is positive and no more than the host has.
    #[test]
    fn available_memory_is_read_and_at_most_the_hosts() {
        let Ok(meminfo) = std::fs::read_to_string("/proc/meminfo") else { return };
        let total: u64 = meminfo
            .lines()
            .find_map(|l| l.strip_prefix("MemTotal:"))
            .and_then(|v| v.trim().strip_suffix("kB")?.trim().parse().ok())
            .expect("MemTotal");
        let (free, source) = available_ram().expect("available memory on Linux");
        assert!(free > 0 && free <= total * 1024, "{free} bytes of {total} kB ({source})");
        assert!(source.contains("/proc/meminfo") || source.contains("cgroup"), "{source}");
    }
}
