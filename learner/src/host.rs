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

/// The room under this process's cgroup memory limits, and how it was found: the least
/// room under the limits of its cgroup (the one /proc/self/cgroup names) and of every
/// cgroup above it, under cgroup v2 (`memory.max`) or else v1's memory controller
/// (`memory.limit_in_bytes`), see [`least_room`]. Only the levels visible in this
/// process's cgroup namespace are read: a limit above a container's namespace root is
/// not seen. `None` without a limit.
fn cgroup_room() -> Option<(u64, String)> {
    let own = std::fs::read_to_string("/proc/self/cgroup").unwrap_or_default();
    let path_of = |controller: &str| {
        own.lines().find_map(|l| {
            let mut f = l.splitn(3, ':');
            let (_, ctl, path) = (f.next()?, f.next()?, f.next()?);
            (ctl == controller).then(|| path.trim_start_matches('/').to_string())
        })
    };
    least_room(Path::new("/sys/fs/cgroup"), &path_of("").unwrap_or_default(), &CgroupFiles::V2).or_else(|| {
        least_room(Path::new("/sys/fs/cgroup/memory"), &path_of("memory").unwrap_or_default(), &CgroupFiles::V1)
    })
}

/// Where a cgroup hierarchy keeps a level's limit, its usage, and (a memory.stat key) the
/// page cache the kernel reclaims first.
struct CgroupFiles {
    limit: &'static str,
    usage: &'static str,
    cache: &'static str,
}

impl CgroupFiles {
    /// cgroup v2's unified hierarchy.
    const V2: CgroupFiles = CgroupFiles { limit: "memory.max", usage: "memory.current", cache: "inactive_file" };
    /// cgroup v1's memory controller (its memory.stat counts the subtree as `total_*`).
    const V1: CgroupFiles =
        CgroupFiles { limit: "memory.limit_in_bytes", usage: "memory.usage_in_bytes", cache: "total_inactive_file" };
}

/// The least room under the limits of `rel` (a cgroup's path below the hierarchy's
/// `root`) and of each cgroup above it up to `root`: limit - usage + cache. A parent's
/// limit binds its children, and its usage counts theirs, so a child with a looser limit
/// or none has only what its parents leave. `rel` is read from `root` where its folder
/// does not exist (a container with its own cgroup namespace sees its cgroup as the
/// root), and not at all where it climbs out of the namespace (`..`: the process is not
/// below the root it sees). `None` where no level has a limit.
fn least_room(root: &Path, rel: &str, files: &CgroupFiles) -> Option<(u64, String)> {
    if Path::new(rel).components().any(|c| c == std::path::Component::ParentDir) {
        return None;
    }
    let mut dir = Some(root.join(rel)).filter(|d| !rel.is_empty() && d.is_dir()).unwrap_or_else(|| root.to_path_buf());
    let mut least: Option<(u64, String)> = None;
    loop {
        if let (Some(limit), Some(usage)) = (cgroup_number(&dir, files.limit), cgroup_number(&dir, files.usage)) {
            let what = match dir.strip_prefix(root) {
                Ok(r) if !r.as_os_str().is_empty() => format!("{} of {}", files.limit, r.display()),
                _ => files.limit.to_string(),
            };
            let here = room_under(limit, usage, cgroup_stat(&dir, files.cache), &what);
            if let Some(h) = here.filter(|h| least.as_ref().is_none_or(|l| h.0 < l.0)) {
                least = Some(h);
            }
        }
        match dir.parent() {
            Some(up) if dir != root && up.starts_with(root) => dir = up.to_path_buf(),
            _ => return least,
        }
    }
}

/// A cgroup file holding one number (`None` for v2's "max", i.e. no limit).
fn cgroup_number(dir: &Path, file: &str) -> Option<u64> {
    std::fs::read_to_string(dir.join(file)).ok()?.trim().parse().ok()
}

/// The value of `key` in the cgroup's memory.stat.
fn cgroup_stat(dir: &Path, key: &str) -> Option<u64> {
    std::fs::read_to_string(dir.join("memory.stat"))
        .ok()?
        .lines()
        .find_map(|l| l.strip_prefix(key)?.strip_prefix(' ')?.trim().parse().ok())
}

/// The room under `limit` with `used` bytes in use, of which `cache` the kernel can
/// reclaim, named after the file `what` the limit came from. `None` for no limit (v1
/// writes "no limit" as a number near 2^63).
fn room_under(limit: u64, used: u64, cache: Option<u64>, what: &str) -> Option<(u64, String)> {
    (limit < 1 << 62).then(|| {
        let room = limit.saturating_sub(used).saturating_add(cache.unwrap_or(0)).min(limit);
        let h = shared::shm::human_bytes;
        (room, format!("the cgroup's {what}: {}, {} in use", h(limit), h(used)))
    })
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

    /// A parent's tighter limit binds a child with a looser one or none; the least room
    /// over the levels, the root's included, is the answer, named after its level.
    #[test]
    fn a_parents_cgroup_limit_binds_its_children() {
        let root = std::env::temp_dir().join(format!("skein-cgroup-test-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&root);
        let v2 = CgroupFiles::V2;
        let write = |rel: &str, max: &str, current: u64, inactive: u64| {
            let d = root.join(rel);
            std::fs::create_dir_all(&d).unwrap();
            std::fs::write(d.join("memory.max"), format!("{max}\n")).unwrap();
            std::fs::write(d.join("memory.current"), format!("{current}\n")).unwrap();
            let stat = format!("anon 1\ninactive_file {inactive}\nactive_file 3\ntotal_inactive_file 7\n");
            std::fs::write(d.join("memory.stat"), stat).unwrap();
        };
        let gib = 1u64 << 30;
        let job = "user.slice/session/job";
        write("user.slice", &(2 * gib).to_string(), gib, gib / 4);
        write("user.slice/session", "max", gib / 2, 0);
        write(job, &(8 * gib).to_string(), gib / 2, 0);
        let (room, source) = least_room(&root, job, &v2).expect("a limit above");
        assert_eq!(room, 2 * gib - gib + gib / 4, "{source}");
        assert!(source.contains("memory.max of user.slice:"), "{source}");
        // A child's own tighter limit wins.
        write(job, &(gib / 2 + gib / 8).to_string(), gib / 2, 0);
        assert_eq!(least_room(&root, job, &v2).unwrap().0, gib / 8);
        // The root's own limit counts, and an unknown path (a cgroup namespace) reads it.
        write("", &(4 * gib).to_string(), 3 * gib + gib / 2, 0);
        let (room, source) = least_room(&root, "no/such/cgroup", &v2).expect("the root's limit");
        assert_eq!(room, gib / 2);
        assert!(source.contains("memory.max: ") && !source.contains(" of "), "{source}");
        assert_eq!(least_room(&root, job, &v2).unwrap().0, gib / 8, "the tightest level");
        // No limit anywhere: none; a path out of the namespace reads nothing.
        for rel in ["", "user.slice", job] {
            write(rel, "max", gib / 2, 0);
        }
        assert_eq!(least_room(&root, job, &v2), None);
        write("", &(4 * gib).to_string(), gib, 0);
        assert_eq!(least_room(&root, "../..", &v2), None);
        std::fs::remove_dir_all(&root).unwrap();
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
