//! The committed reproduction of the paper (`tests/reproduction/paper/`, issue 18): every
//! scheme's committed checkpoint, evaluated again with the protocol and seed its committed
//! evaluation names, gives the committed numbers back exactly on a machine like the one
//! that computed them, and within sampling error on another (the products' rounding
//! depends on the instruction set, bf16 products need AMX or AVX512-BF16, and the `gemm`
//! crate blocks by the cache sizes; a deterministic episode can turn on one rounding).
//! That machine is the `host.json` skein eval writes beside each evaluation's
//! metrics.json, and this one is the `host.json` of the evaluation run here. An evaluation computed with f32 products
//! (on a CPU without a bf16 path, or forced with `SKEIN_NO_ONEDNN` where `host.json`
//! says `"products": "f32"`) is evaluated again with f32 products wherever the test
//! runs. Evaluation only: seconds.

mod common;

use common::{Scratch, scratch, skein};
use serde_json::Value;
use std::path::{Path, PathBuf};

/// `tests/reproduction/paper` of this checkout.
fn paper_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("reproduction/paper")
}

/// A scheme's committed evaluation: the checkpoint it evaluated and the metrics.json
/// `skein ablate` wrote for it.
struct Committed {
    scheme: String,
    /// The evaluation's folder (`<scheme>/eval/ablation`).
    eval_dir: PathBuf,
    checkpoint: PathBuf,
    metrics: Value,
}

/// The schemes with a committed checkpoint and evaluation (`eval/ablation`).
fn committed() -> Vec<Committed> {
    let mut out = Vec::new();
    for entry in std::fs::read_dir(paper_dir()).expect("tests/reproduction/paper") {
        let dir = entry.expect("dir entry").path();
        let path = dir.join("eval/ablation/metrics.json");
        let Ok(text) = std::fs::read_to_string(&path) else { continue };
        let metrics: Value = serde_json::from_str(&text).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
        // The checkpoint the evaluation names (a run's folder keeps one when committed).
        let named = metrics["checkpoint"].as_str().unwrap_or_else(|| panic!("{}: no checkpoint", path.display()));
        let checkpoint = dir.join("checkpoints").join(Path::new(named).file_name().expect("a checkpoint path"));
        assert!(checkpoint.join("meta.json").is_file(), "{}: {named} is not committed", dir.display());
        let scheme = dir.file_name().unwrap().to_string_lossy().into_owned();
        out.push(Committed { scheme, eval_dir: dir.join("eval/ablation"), checkpoint, metrics });
    }
    out.sort_by(|a, b| a.scheme.cmp(&b.scheme));
    out
}

/// A copy of the checkpoint in a scratch run directory (evaluating writes `eval/` into
/// the run, and the committed tree must stay as it is): the run directory, and the
/// copied checkpoint's path in it.
fn scratch_copy(c: &Committed) -> (Scratch, PathBuf) {
    let run = scratch(&format!("repro-{}", c.scheme));
    let dst = run.join("checkpoints").join(c.checkpoint.file_name().unwrap());
    std::fs::create_dir_all(&dst).unwrap();
    for f in std::fs::read_dir(&c.checkpoint).unwrap() {
        let f = f.unwrap().path();
        std::fs::copy(&f, dst.join(f.file_name().unwrap())).unwrap();
    }
    (run, dst)
}

/// The `host.json` of the one evaluation `skein eval` wrote into the scratch run `run`:
/// this machine's fingerprint, as skein records it.
fn scratch_host_json(run: &Path) -> Value {
    let evals: Vec<PathBuf> = std::fs::read_dir(run.join("eval"))
        .expect("skein eval wrote eval/")
        .map(|e| e.expect("dir entry").path())
        .filter(|p| p.is_dir())
        .collect();
    assert_eq!(evals.len(), 1, "one evaluation in {}: {evals:?}", run.display());
    let path = evals[0].join("host.json");
    let text = std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    serde_json::from_str(&text).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

/// A `host.json` without its `about` text and the `products` the evaluation ran: the
/// machine alone, and the products.
fn split_host(mut host: Value, path: &Path) -> (Value, Option<Value>) {
    let fields = host.as_object_mut().unwrap_or_else(|| panic!("{}: not an object", path.display()));
    fields.remove("about");
    let products = fields.remove("products");
    (host, products)
}

/// The machine that computed an evaluation, as its `host.json` records it.
struct CommittingHost {
    /// The `host.json` read, beside the evaluation's metrics.json.
    path: PathBuf,
    /// Its fields without the `about` text and the `products` the evaluation ran: what
    /// skein eval writes for this machine.
    fingerprint: Value,
    /// Whether the evaluation ran f32 products: the host had no bf16 path, or its
    /// `host.json` says `"products": "f32"` (an evaluation forced to f32 with
    /// `SKEIN_NO_ONEDNN` on a CPU with bf16, to keep the arithmetic of the others).
    f32_products: bool,
}

/// `c`'s committing host, from one read of the `host.json` beside its metrics.json.
fn committing_host(c: &Committed) -> CommittingHost {
    let path = c.eval_dir.join("host.json");
    let text = std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let host: Value = serde_json::from_str(&text).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let (fingerprint, products) = split_host(host, &path);
    let f32_products = match products {
        None => !has_bf16(&fingerprint),
        Some(p) if p == "f32" => true,
        Some(p) if p == "bf16" => false,
        Some(p) => panic!("{}: products {p}: expected \"f32\" or \"bf16\"", path.display()),
    };
    CommittingHost { path, fingerprint, f32_products }
}

/// Whether a machine of `fingerprint` runs bf16 products (AMX or AVX512-BF16 for oneDNN).
fn has_bf16(fingerprint: &Value) -> bool {
    fingerprint["cpu_flags"].as_array().is_some_and(|f| f.iter().any(|x| x == "amx_bf16" || x == "avx512_bf16"))
}

/// Does this machine (`here`, the fingerprint of the evaluation just run) round like
/// `host`, the one that computed `scheme`'s evaluation?
fn like_the_committing_host(scheme: &str, here: &Value, host: &CommittingHost) -> bool {
    if *here != host.fingerprint {
        eprintln!(
            "{scheme}: this machine is not the one of {} ({here} against {}): sampling error allowed",
            host.path.display(),
            host.fingerprint
        );
    }
    *here == host.fingerprint
}

/// On another machine: the same protocol, and the headline numbers within ~3 standard
/// errors of 200 episodes (targets: sd ~0.9, so 0.2; fractions: 0.1).
fn assert_close(scheme: &str, again: &Value, committed: &Value) {
    for key in ["iteration", "filter", "scheme", "sets", "policy", "spec", "n_targets"] {
        assert_eq!(again[key], committed[key], "{scheme}: {key}");
    }
    for (key, tol) in [("final_targets_mean", 0.2), ("collision_episode_fraction", 0.1), ("terminated_fraction", 0.1)] {
        let (a, c) = (again[key].as_f64().unwrap_or(f64::NAN), committed[key].as_f64().unwrap_or(f64::NAN));
        assert!((a - c).abs() <= tol, "{scheme}: {key} {a} here, {c} committed (allowed: ±{tol})");
    }
}

/// The metrics without what names the place or the time of a run.
fn comparable(mut v: Value) -> Value {
    let m = v.as_object_mut().expect("metrics.json is an object");
    m.remove("checkpoint");
    m.remove("seconds");
    v
}

#[test]
fn committed_checkpoints_evaluate_to_their_committed_numbers() {
    let all = committed();
    let schemes: Vec<&str> = all.iter().map(|c| c.scheme.as_str()).collect();
    assert!(schemes.contains(&"R1"), "committed evaluations: {schemes:?}");
    for c in &all {
        let host = committing_host(c);
        let spec = &c.metrics["spec"];
        let mut cmd = skein();
        // A bf16 config evaluated where the CPU had no bf16 path (or forced to f32) ran its
        // products in f32: so does the evaluation here, whatever this CPU has.
        if host.f32_products {
            cmd.env("SKEIN_NO_ONEDNN", "1");
        } else {
            cmd.env_remove("SKEIN_NO_ONEDNN");
        }
        let (run, checkpoint) = scratch_copy(c);
        cmd.arg("eval").arg(&checkpoint).arg("--json").arg("-q");
        for key in ["episodes", "steps", "seed"] {
            cmd.arg(format!("--{key}")).arg(spec[key].to_string());
        }
        for set in c.metrics["sets"].as_array().expect("sets") {
            cmd.arg("--set").arg(set.as_str().expect("a --set string"));
        }
        let out = cmd.output().expect("skein eval");
        assert!(out.status.success(), "{}: skein eval failed: {}", c.scheme, String::from_utf8_lossy(&out.stderr));
        let again: Value = serde_json::from_slice(&out.stdout).expect("--json prints metrics.json");
        let (here, products) = split_host(scratch_host_json(&run), &run);
        let expected = if host.f32_products { "f32" } else { "bf16" };
        let exact = like_the_committing_host(&c.scheme, &here, &host);
        // Where this machine has the committing host's bf16 path, it ran the same products.
        if exact || host.f32_products {
            assert_eq!(products, Some(Value::from(expected)), "{}: the products of the evaluation here", c.scheme);
        }
        let (again, committed) = (comparable(again), comparable(c.metrics.clone()));
        if !exact {
            assert_close(&c.scheme, &again, &committed);
        } else if again != committed {
            let diff: Vec<String> = committed
                .as_object()
                .unwrap()
                .iter()
                .filter(|(k, v)| again.get(k.as_str()) != Some(v))
                .map(|(k, v)| format!("{k}: committed {v}, now {}", again.get(k.as_str()).unwrap_or(&Value::Null)))
                .collect();
            panic!("{}: the committed checkpoint evaluates differently now:\n{}", c.scheme, diff.join("\n"));
        }
    }
}

// The paper's claims that held in the committed runs (README.md of the folder, "holds"),
// asserted on the committed training metrics and evaluations, so that a change that
// breaks learning, the metrics or the evaluation, and is committed with new results,
// fails here. A scheme still training is checked on the iterations it has.

/// The iterations of a scheme's committed training (`<scheme>/metrics.jsonl`).
fn training_rows(scheme: &str) -> Vec<Value> {
    let path = paper_dir().join(scheme).join("metrics.jsonl");
    let text = std::fs::read_to_string(&path).unwrap_or_default();
    text.lines().map(|l| serde_json::from_str(l).unwrap_or_else(|e| panic!("{}: {e}", path.display()))).collect()
}

/// The episode-weighted mean of `key` (a per-episode column: `return_mean`,
/// `return_comm`, ...) over iterations `from..=to` (1-based), as the folder's README
/// quotes it; `None` where no episode ended.
fn per_episode(rows: &[Value], key: &str, from: u64, to: u64) -> Option<f64> {
    let (mut sum, mut n) = (0.0, 0.0);
    for r in rows.iter().filter(|r| (from..=to).contains(&r["iteration"].as_u64().unwrap_or(0))) {
        let (v, eps) = (r[key].as_f64(), r["episodes"].as_f64().unwrap_or(0.0));
        if let Some(v) = v {
            sum += v * eps;
            n += eps;
        }
    }
    (n > 0.0).then(|| sum / n)
}

/// The episode-weighted mean return of iterations `from..=to`.
fn mean_return(rows: &[Value], from: u64, to: u64) -> Option<f64> {
    per_episode(rows, "return_mean", from, to)
}

/// The mean policy entropy of agent type `kind` over iterations `from..=to`.
fn mean_entropy(rows: &[Value], kind: &str, from: u64, to: u64) -> f64 {
    let v: Vec<f64> = rows
        .iter()
        .filter(|r| (from..=to).contains(&r["iteration"].as_u64().unwrap_or(0)))
        .filter_map(|r| r[format!("entropy_{kind}")].as_f64())
        .collect();
    assert!(!v.is_empty(), "no entropy of {kind} in iterations {from}..={to}");
    v.iter().sum::<f64>() / v.len() as f64
}

/// The schemes of the paper's ablation (not the extra runs) with committed training.
fn trained_schemes() -> Vec<(&'static str, Vec<Value>)> {
    ["R1", "R2", "R3", "R4"].into_iter().map(|s| (s, training_rows(s))).filter(|(_, r)| !r.is_empty()).collect()
}

/// Paper: R1 stays near zero reward. Ours: over its last 10 iterations R1's return per
/// episode is within a quarter of one target's r_goal (10) of zero (1.26), and under a
/// third of R2's, the goal-paying scheme without a collision penalty (6.97). R3 and R4
/// pay r_coll too, so their returns say how often they collide as much as how well they
/// acquire (R3 ends at -5.6, below R1: README.md, "R2 and R3 converge ...").
#[test]
fn r1_ends_near_zero_and_far_below_r2() {
    let all = trained_schemes();
    let rows = |scheme: &str| all.iter().find(|(s, _)| *s == scheme).map(|(_, r)| r);
    let r1 = rows("R1").expect("R1's committed training");
    assert_eq!(r1.len(), 834, "R1 trained 834 iterations");
    let r1_end = mean_return(r1, 825, 834).expect("R1's last episodes");
    assert!(r1_end.abs() < 2.5, "R1 ends at {r1_end:.2}, not near zero");
    let r2 = rows("R2").expect("R2's committed training");
    assert_eq!(r2.len(), 834, "R2 trained 834 iterations");
    let r2_end = mean_return(r2, 825, 834).expect("R2's last episodes");
    assert!(r1_end < r2_end / 3.0, "R2 ends at {r2_end:.2}, R1 at {r1_end:.2}");
}

/// Paper: under R2-R4 the entropy decays quickly. Ours: by iterations 191-200 each agent
/// type's entropy is at least 4 nats below where it started (12.0 per type; R2 6.4 /
/// 2.8, R3 6.8 / 1.6), and it falls on to the end.
#[test]
fn entropy_falls_fast_under_the_goal_paying_schemes() {
    for (scheme, rows) in trained_schemes().iter().filter(|(s, r)| *s != "R1" && r.len() >= 200) {
        for kind in ["holonomic", "diff_drive"] {
            let start = mean_entropy(rows, kind, 1, 10);
            let at_200 = mean_entropy(rows, kind, 191, 200);
            assert!(at_200 < start - 4.0, "{scheme} {kind}: entropy {start:.2} at the start, {at_200:.2} at 200");
            let n = rows.len() as u64;
            let end = mean_entropy(rows, kind, n - 9, n);
            assert!(end < at_200, "{scheme} {kind}: entropy {at_200:.2} at 200, {end:.2} at {n}");
        }
    }
}

/// Paper (Fig. 3c): "typically one or two" of the 3 targets acquired at t = 100. Ours:
/// in every scheme's committed evaluation, more than half of the episodes end with 1 or
/// 2 (R1 .690, R2 .620), and the mean is between 1 and 2.5.
#[test]
fn evaluations_typically_acquire_one_or_two_targets() {
    let evaluated: Vec<Committed> =
        committed().into_iter().filter(|c| ["R1", "R2", "R3", "R4"].contains(&c.scheme.as_str())).collect();
    assert!(evaluated.iter().any(|c| c.scheme == "R2"), "R2's committed evaluation");
    for c in &evaluated {
        let pmf: Vec<f64> =
            c.metrics["final_targets_pmf"].as_array().expect("a PMF").iter().map(|p| p.as_f64().unwrap()).collect();
        assert_eq!(pmf.len(), 4, "{}: PMF over 0..=3 targets", c.scheme);
        assert!((pmf.iter().sum::<f64>() - 1.0).abs() < 1e-9, "{}: {pmf:?}", c.scheme);
        assert!(pmf[1] + pmf[2] > 0.5, "{}: one or two targets in {:.3} of episodes", c.scheme, pmf[1] + pmf[2]);
        let mean = c.metrics["final_targets_mean"].as_f64().unwrap();
        assert!((1.0..=2.5).contains(&mean), "{}: {mean} targets", c.scheme);
    }
}

/// Paper: R4 reaches the highest episode reward. Ours: over its last 10 iterations R4's
/// return per episode (16.8) is above every other scheme's (R2 6.97), but by r_comm, the
/// term only R4 pays (17.0 of it, at most 20 per episode: w_comm x 2 neighbours x 100
/// steps): without it R4 earns less than R2 (-0.1), and in evaluation a random policy
/// earns more under R4's reward than R4's trained one (19.73 against 9.34), since random
/// 16-dimensional messages are close to orthogonal (README.md, "R4 reaches the highest").
#[test]
fn r4_earns_the_highest_training_return_through_its_communication_term() {
    let all = trained_schemes();
    let end = |scheme: &str, key: &str| {
        let rows = &all.iter().find(|(s, _)| *s == scheme).unwrap_or_else(|| panic!("{scheme}'s training")).1;
        assert_eq!(rows.len(), 834, "{scheme} trained 834 iterations");
        per_episode(rows, key, 825, 834).unwrap_or_else(|| panic!("{scheme}'s last episodes"))
    };
    let r4 = end("R4", "return_mean");
    for other in ["R1", "R2", "R3"] {
        let theirs = end(other, "return_mean");
        assert!(r4 > theirs, "R4 ends at {r4:.2}, {other} at {theirs:.2}");
    }
    let comm = end("R4", "return_comm");
    assert!((0.0..=20.0).contains(&comm), "R4's r_comm per episode {comm:.2}: outside 0..=20");
    assert!(r4 - comm < end("R2", "return_mean"), "R4 without r_comm {:.2}", r4 - comm);
    let eval_return = |folder: &str| {
        let path = paper_dir().join("R4/eval").join(folder).join("metrics.json");
        let text = std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
        let m: Value = serde_json::from_str(&text).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
        m["return_mean"].as_f64().unwrap_or_else(|| panic!("{}: return_mean", path.display()))
    };
    let (trained, random) = (eval_return("ablation"), eval_return("ablation-random"));
    assert!(random > trained, "under R4's reward: random {random:.2}, trained {trained:.2}");
}

/// Paper: the holonomic and diff-drive rewards are closely aligned. Ours: under R4, over
/// its last 10 iterations, the two types' returns per episode are within 10% of each other
/// (16.7 and 17.2), r_comm paying every agent alike; under R1-R3 they are more than 30%
/// apart (R2 8.6 against 3.7: the UAVs acquire about twice the UGV's targets).
#[test]
fn holonomic_and_diff_drive_returns_align_under_r4_only() {
    let all = trained_schemes();
    let schemes: Vec<&str> = all.iter().map(|(s, _)| *s).collect();
    assert_eq!(schemes, ["R1", "R2", "R3", "R4"], "committed trainings");
    for (scheme, rows) in &all {
        assert_eq!(rows.len(), 834, "{scheme} trained 834 iterations");
        let hol = per_episode(rows, "return_holonomic", 825, 834).expect("holonomic returns");
        let dd = per_episode(rows, "return_diff_drive", 825, 834).expect("diff-drive returns");
        let gap = (hol - dd).abs() / hol.abs().max(dd.abs());
        if *scheme == "R4" {
            assert!(gap < 0.1, "R4: holonomic {hol:.2}, diff-drive {dd:.2}");
        } else {
            // R1 68%, R2 57%, R3 43% apart.
            assert!(gap > 0.3, "{scheme}: holonomic {hol:.2}, diff-drive {dd:.2}: aligned");
        }
    }
}

/// skein's claim beyond the paper: the `braking` filter removes collisions. R4's policy
/// evaluated under it collides in none of the 200 episodes (minimum pair distance 1.07
/// m; under the paper's filter 16% of episodes collide), and R4-braking, trained under
/// it for the paper's 834 iterations, collides in no training episode and in no
/// evaluation episode.
#[test]
fn the_braking_filter_never_collides_in_training_or_evaluation() {
    let metrics = |folder: &str| -> Option<Value> {
        let path = paper_dir().join(folder).join("metrics.json");
        let text = std::fs::read_to_string(&path).ok()?;
        Some(serde_json::from_str(&text).unwrap_or_else(|e| panic!("{}: {e}", path.display())))
    };
    let mut evaluated =
        vec![("R4 under braking", metrics("R4/eval/ablation-filter-braking").expect("R4 under braking"))];
    evaluated.push(("R4-braking", metrics("R4-braking/eval/ablation").expect("R4-braking's evaluation")));
    assert_eq!(evaluated[1].1["iteration"], 834, "R4-braking evaluated at its last iteration");
    for (name, m) in &evaluated {
        assert_eq!(m["filter"], "braking", "{name}");
        assert_eq!(m["collision_episode_fraction"], 0.0, "{name}");
        assert_eq!(m["collisions_mean"], 0.0, "{name}");
    }
    let rows = training_rows("R4-braking");
    assert_eq!(rows.len(), 834, "R4-braking's committed training: one row per iteration");
    // `collisions` is null in an iteration where no episode ended.
    let with_episodes: Vec<&Value> = rows.iter().filter(|r| !r["collisions"].is_null()).collect();
    assert!(!with_episodes.is_empty(), "R4-braking: no iteration with a finished episode");
    for r in with_episodes {
        let c = r["collisions"].as_f64().unwrap_or_else(|| panic!("collisions {}", r["collisions"]));
        assert_eq!(c, 0.0, "R4-braking collides at iteration {}", r["iteration"]);
    }
}
