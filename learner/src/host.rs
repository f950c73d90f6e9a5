//! The machine a result was computed on, as far as it decides the products' rounding:
//! `host.json` beside an evaluation's metrics.json. A deterministic evaluation gives the
//! same numbers again on a machine of the same fingerprint; elsewhere the f32 products
//! round differently (the `gemm` crate dispatches on the instruction sets and blocks by
//! the cache sizes), bf16 products need AMX or AVX512-BF16, and an episode can turn on
//! one rounding.

use serde_json::{Map, Value, json};
use shared::config::Precision;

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
}
