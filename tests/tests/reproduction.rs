//! The committed reproductions of the paper (`tests/reproduction/paper/`, issue 18, and
//! `tests/reproduction/paper-vmas/`, issue 35), checked by running skein's code again.
//!
//! **Every committed evaluation is evaluated again**, whole: each `<scheme>/eval/<name>/`
//! (a trained policy under its own filter or another, and the random and greedy
//! baselines under a scheme's reward) is run again by `skein eval` from the scheme's
//! committed checkpoint, with the protocol, seed, policy and `--set` overrides its
//! metrics.json names. Everything it writes must come back bit for bit: metrics.json
//! (but for the checkpoint's path and the seconds), every per-episode row of episodes.csv,
//! the CSVs, and a trained policy's entropy.json. So a change to the sim, the filters,
//! the rewards, the networks' forward, the deterministic action, a baseline's script or
//! the evaluation's seeding fails here, whatever the machine.
//!
//! **Exact on every machine.** Every committed evaluation ran f32 products (its
//! host.json says `"products": "f32"`, or names none for a baseline), and so does the
//! evaluation here (`SKEIN_NO_ONEDNN=1`). The f32 path is the same arithmetic on every
//! CPU measured: the committed evaluations were re-run bit-identical on an Intel Xeon with
//! AMX and AVX-512, an AMD Zen 4 with AVX-512, an AMD Zen 5 with AVX-512 (2026-12-24) and two
//! AMD Zen 3 machines with AVX2
//! (`paper/LOG.md`, sessions 12-14 and "The entropy in parts"; and this test, run on each
//! session's machine since): at these layer sizes the `gemm` crate's f32 kernels and our
//! element-wise loops give the same bits at the AVX2 and AVX-512 widths. bf16 products are the one arithmetic that differs between CPUs (AMX and
//! AVX512-BF16 round differently; R4's policy on the Zen 4 acquires 1.76 targets in bf16
//! against 1.74 in f32), so no committed evaluation may use them: a bf16 host.json fails
//! here, naming the command that re-evaluates it in f32. No tolerance is needed, and none
//! is allowed: the safety claims (0 collisions under `braking`) are exact too.
//!
//! **The headlines, asserted on the evaluations run here**, including those where ours
//! differs from the paper, so that a change that turns a "differs" into a "holds" (or
//! back) fails until README.md says so. Then the training claims, on the committed
//! training metrics.
//!
//! Cost: 25 evaluations of 200 envs x 100 steps, two at a time, ~20 s in CI.

mod common;

use common::{scratch, skein};
use serde_json::Value;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;
use std::sync::atomic::{AtomicUsize, Ordering};

/// `tests/reproduction/<name>` of this checkout.
fn reproduction_dir(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("reproduction").join(name)
}

/// The reproductions whose committed evaluations are run again.
const REPRODUCTIONS: [&str; 2] = ["paper", "paper-vmas"];

/// One committed evaluation: `<reproduction>/<scheme>/eval/<name>/`.
struct CommittedEval {
    /// `paper` or `paper-vmas`.
    reproduction: &'static str,
    /// The scheme's folder name (`R4`, `R4-braking`, ...).
    scheme: String,
    /// The evaluation's name (`ablation`, `ablation-random`, ...).
    name: String,
    /// The evaluation's folder.
    dir: PathBuf,
    /// The scheme's committed checkpoint: the one the evaluation names, or, for a
    /// baseline (which names none), the one whose config it ran.
    checkpoint: PathBuf,
    /// Its metrics.json.
    metrics: Value,
}

impl CommittedEval {
    /// `paper/R4/ablation-random`, as messages name it.
    fn label(&self) -> String {
        format!("{}/{}/{}", self.reproduction, self.scheme, self.name)
    }
}

/// Reads and parses a JSON file, panicking with its path.
fn read_json(path: &Path) -> Value {
    let text = std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    serde_json::from_str(&text).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

/// The folders directly under `dir`, sorted (none if `dir` does not exist).
fn subdirs(dir: &Path) -> Vec<PathBuf> {
    let mut out: Vec<PathBuf> = std::fs::read_dir(dir)
        .into_iter()
        .flatten()
        .map(|e| e.expect("dir entry").path())
        .filter(|p| p.is_dir())
        .collect();
    out.sort();
    out
}

/// Every committed evaluation of every reproduction, in a fixed order.
fn committed_evals() -> Vec<CommittedEval> {
    let mut out = Vec::new();
    for reproduction in REPRODUCTIONS {
        for scheme_dir in subdirs(&reproduction_dir(reproduction)) {
            let scheme = scheme_dir.file_name().unwrap().to_string_lossy().into_owned();
            let checkpoints = subdirs(&scheme_dir.join("checkpoints"));
            for dir in subdirs(&scheme_dir.join("eval")) {
                let metrics = read_json(&dir.join("metrics.json"));
                let name = dir.file_name().unwrap().to_string_lossy().into_owned();
                let checkpoint = match metrics["checkpoint"].as_str() {
                    Some(named) => scheme_dir.join("checkpoints").join(Path::new(named).file_name().expect("a path")),
                    None => match checkpoints.as_slice() {
                        [one] => one.clone(),
                        other => {
                            panic!("{}: a baseline's config is its run's one checkpoint: {other:?}", dir.display())
                        }
                    },
                };
                assert!(
                    checkpoint.join("meta.json").is_file(),
                    "{}: {} is not committed",
                    dir.display(),
                    checkpoint.display()
                );
                out.push(CommittedEval { reproduction, scheme: scheme.clone(), name, dir, checkpoint, metrics });
            }
        }
    }
    out
}

/// A committed evaluation run again: what `skein eval` wrote, read back.
struct Rerun {
    committed: CommittedEval,
    /// metrics.json as `--json` printed it.
    metrics: Value,
    /// The products the evaluation here ran (host.json's `products`).
    products: Option<Value>,
    /// This machine, as host.json names it.
    host: Value,
    /// Every other file of the evaluation's folder (CSVs, entropy.json), by name.
    files: BTreeMap<String, Vec<u8>>,
}

/// The files of an evaluation folder but metrics.json and host.json, by name.
fn result_files(dir: &Path) -> BTreeMap<String, Vec<u8>> {
    std::fs::read_dir(dir)
        .unwrap_or_else(|e| panic!("{}: {e}", dir.display()))
        .map(|e| e.expect("dir entry").path())
        .filter(|p| p.is_file())
        .map(|p| (p.file_name().unwrap().to_string_lossy().into_owned(), p))
        .filter(|(n, _)| n != "metrics.json" && n != "host.json")
        .map(|(n, p)| (n, std::fs::read(&p).unwrap_or_else(|e| panic!("{}: {e}", p.display()))))
        .collect()
}

/// Runs `c` again with skein eval in a scratch copy of its checkpoint (evaluating writes
/// `eval/` into the run, and the committed tree stays as it is).
fn rerun(c: CommittedEval) -> Result<Rerun, String> {
    let host = read_json(&c.dir.join("host.json"));
    match host.get("products") {
        None if c.metrics["policy"] != "trained" => {}
        Some(p) if p == "f32" => {}
        other => {
            return Err(format!(
                "{}: committed with products {other:?}; committed evaluations run f32 products, exact on every \
                 machine: evaluate again with `SKEIN_NO_ONEDNN=1 skein eval ...` (or `skein ablate` under it)",
                c.label()
            ));
        }
    }
    let run = scratch(&format!("repro-{}-{}-{}", c.reproduction, c.scheme, c.name));
    let dst = run.join("checkpoints").join(c.checkpoint.file_name().unwrap());
    std::fs::create_dir_all(&dst).unwrap();
    for f in std::fs::read_dir(&c.checkpoint).unwrap() {
        let f = f.unwrap().path();
        std::fs::copy(&f, dst.join(f.file_name().unwrap())).unwrap();
    }
    let spec = &c.metrics["spec"];
    let mut cmd = skein();
    cmd.env("SKEIN_NO_ONEDNN", "1").arg("eval").arg(&dst).args(["--json", "-q", "--name", &c.name]);
    cmd.arg("--policy").arg(c.metrics["policy"].as_str().expect("policy"));
    for key in ["episodes", "steps", "seed"] {
        cmd.arg(format!("--{key}")).arg(spec[key].to_string());
    }
    for set in c.metrics["sets"].as_array().expect("sets") {
        cmd.arg("--set").arg(set.as_str().expect("a --set string"));
    }
    let out = cmd.output().expect("skein eval starts");
    if !out.status.success() {
        return Err(format!("{}: skein eval failed: {}", c.label(), String::from_utf8_lossy(&out.stderr)));
    }
    let metrics: Value = serde_json::from_slice(&out.stdout).map_err(|e| format!("{}: --json: {e}", c.label()))?;
    let dir = run.join("eval").join(&c.name);
    let mut host = read_json(&dir.join("host.json"));
    let fields = host.as_object_mut().expect("host.json is an object");
    fields.remove("about");
    let products = fields.remove("products");
    Ok(Rerun { files: result_files(&dir), committed: c, metrics, products, host })
}

/// Every committed evaluation, run again once for all the tests of this file, as many at
/// a time as this machine has cores.
fn reruns() -> &'static [Result<Rerun, String>] {
    static RERUNS: OnceLock<Vec<Result<Rerun, String>>> = OnceLock::new();
    RERUNS.get_or_init(|| {
        let todo: Vec<std::sync::Mutex<Option<CommittedEval>>> =
            committed_evals().into_iter().map(|c| std::sync::Mutex::new(Some(c))).collect();
        let next = AtomicUsize::new(0);
        let threads = std::thread::available_parallelism().map_or(2, |n| n.get()).min(todo.len().max(1));
        let mut done: Vec<(usize, Result<Rerun, String>)> = std::thread::scope(|s| {
            let workers: Vec<_> = (0..threads)
                .map(|_| {
                    s.spawn(|| {
                        let mut mine = Vec::new();
                        loop {
                            let i = next.fetch_add(1, Ordering::Relaxed);
                            let Some(slot) = todo.get(i) else { break };
                            let c = slot.lock().unwrap().take().expect("each evaluation taken once");
                            let label = c.label();
                            let r = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| rerun(c)))
                                .unwrap_or_else(|_| Err(format!("{label}: evaluating it again panicked")));
                            mine.push((i, r));
                        }
                        mine
                    })
                })
                .collect();
            workers.into_iter().flat_map(|w| w.join().expect("a rerun thread")).collect()
        });
        done.sort_by_key(|(i, _)| *i);
        done.into_iter().map(|(_, r)| r).collect()
    })
}

/// The evaluations run again, each checked to have run: a failed one fails the test.
fn evaluated() -> Vec<&'static Rerun> {
    reruns().iter().map(|r| r.as_ref().unwrap_or_else(|e| panic!("{e}"))).collect()
}

/// The evaluation `reproduction/scheme/name`, run again.
fn find(reproduction: &str, scheme: &str, name: &str) -> &'static Rerun {
    evaluated()
        .into_iter()
        .find(|r| r.committed.reproduction == reproduction && r.committed.scheme == scheme && r.committed.name == name)
        .unwrap_or_else(|| panic!("no committed evaluation {reproduction}/{scheme}/eval/{name}"))
}

/// The metrics without what names the place or the time of an evaluation.
fn comparable(mut v: Value) -> Value {
    let m = v.as_object_mut().expect("metrics.json is an object");
    m.remove("checkpoint");
    m.remove("seconds");
    v
}

/// What differs between a committed evaluation and its rerun, one line per difference
/// (empty where they are the same).
fn differences(r: &Rerun) -> Vec<String> {
    let c = &r.committed;
    let mut out = Vec::new();
    let (again, committed) = (comparable(r.metrics.clone()), comparable(c.metrics.clone()));
    let keys: std::collections::BTreeSet<&String> =
        committed.as_object().unwrap().keys().chain(again.as_object().unwrap().keys()).collect();
    for k in keys {
        let (was, now) = (committed.get(k.as_str()), again.get(k.as_str()));
        if was != now {
            out.push(format!("metrics.json {k}: committed {}, now {}", short(was), short(now)));
        }
    }
    if c.metrics["policy"] == "trained" && r.products != Some(Value::from("f32")) {
        out.push(format!("host.json products: {:?} here, f32 committed", r.products));
    }
    let committed_files = result_files(&c.dir);
    let names: std::collections::BTreeSet<&String> = committed_files.keys().chain(r.files.keys()).collect();
    for name in names {
        match (committed_files.get(name), r.files.get(name)) {
            (Some(a), Some(b)) if a == b => {}
            (Some(a), Some(b)) => out.push(format!("{name}: {}", first_differing_line(a, b))),
            (Some(_), None) => out.push(format!("{name}: committed, not written now")),
            (None, _) => out.push(format!("{name}: written now, not committed")),
        }
    }
    out
}

/// A JSON value in at most 120 characters.
fn short(v: Option<&Value>) -> String {
    let s = v.map_or("(absent)".to_string(), Value::to_string);
    if s.len() > 120 { format!("{}...", &s[..s.floor_char_boundary(117)]) } else { s }
}

/// The first line where two texts differ, both sides.
fn first_differing_line(committed: &[u8], now: &[u8]) -> String {
    let (a, b) = (String::from_utf8_lossy(committed), String::from_utf8_lossy(now));
    let (mut la, mut lb) = (a.lines(), b.lines());
    for n in 1.. {
        match (la.next(), lb.next()) {
            (Some(x), Some(y)) if x == y => continue,
            (x, y) => return format!("line {n}: committed {:?}, now {:?}", x.unwrap_or(""), y.unwrap_or("")),
        }
    }
    unreachable!()
}

#[test]
fn every_committed_evaluation_runs_again_bit_for_bit() {
    let all = reruns();
    let labels: Vec<String> =
        all.iter().map(|r| r.as_ref().map_or_else(|e| e.clone(), |r| r.committed.label())).collect();
    // The paper reproduction's 13: 7 trained policies, R4's under two more filters, and
    // the random and greedy baselines under R1's and R4's rewards.
    let paper = labels.iter().filter(|l| l.starts_with("paper/")).count();
    assert!(paper >= 13, "committed evaluations of paper/: {labels:?}");
    let mut failures = Vec::new();
    for r in all {
        match r {
            Err(e) => failures.push(e.clone()),
            Ok(r) => {
                let d = differences(r);
                if !d.is_empty() {
                    failures.push(format!(
                        "{} evaluates differently now (this machine: {}):\n  {}",
                        r.committed.label(),
                        r.host,
                        d.join("\n  ")
                    ));
                }
            }
        }
    }
    assert!(failures.is_empty(), "{} of {} committed evaluations:\n{}", failures.len(), all.len(), failures.join("\n"));
}

/// A number of metrics.json.
fn num(r: &Rerun, key: &str) -> f64 {
    r.metrics[key].as_f64().unwrap_or_else(|| panic!("{}: {key} {}", r.committed.label(), r.metrics[key]))
}

/// The standard error of a difference of two means over independent episodes.
fn se_diff(sd_a: f64, n_a: f64, sd_b: f64, n_b: f64) -> f64 {
    (sd_a * sd_a / n_a + sd_b * sd_b / n_b).sqrt()
}

/// Episodes of an evaluation.
fn episodes(r: &Rerun) -> f64 {
    r.metrics["spec"]["episodes"].as_f64().expect("spec.episodes")
}

/// Paper: "R1 fails to learn (minimal target progress)". Ours differs: R1's policy
/// acquires 1.80 ± 0.88 targets where the random policy acquires 0.28 ± 0.52 on the same
/// scenes, 21 standard errors apart; so do R1 under the printed r_dist sign (1.10 ± 0.80)
/// and R1 without its message channel (1.60 ± 1.00). Asserted: more than 5 standard
/// errors of the difference above random.
#[test]
fn r1_learns_far_above_random_on_the_same_scenes() {
    let random = find("paper", "R1", "ablation-random");
    for scheme in ["R1", "R1-printed-sign", "R1-no-channel"] {
        let r1 = find("paper", scheme, "ablation");
        assert_eq!(r1.metrics["spec"], random.metrics["spec"], "{scheme}: the same scenes as random's");
        let (a, b) = (num(r1, "final_targets_mean"), num(random, "final_targets_mean"));
        let se =
            se_diff(num(r1, "final_targets_std"), episodes(r1), num(random, "final_targets_std"), episodes(random));
        assert!(a - b > 5.0 * se, "{scheme}: {a:.3} targets, random {b:.3} (standard error of the difference {se:.3})");
    }
}

/// Paper: "R1's entropy stays high". Ours differs: at the states R1's evaluation visits,
/// its policy's entropy is far below the untrained policy's 12.06 nats (μ = 0, σ = 1),
/// for both types (-16.35 and -16.60 at 834).
#[test]
fn r1_entropy_at_evaluated_states_is_far_below_the_untrained_policy() {
    let r1 = find("paper", "R1", "ablation");
    let parts: Value = serde_json::from_slice(&r1.files["entropy.json"]).expect("entropy.json");
    let kinds = parts.as_array().expect("one entry per agent type");
    assert_eq!(kinds.len(), 2, "{parts}");
    for k in kinds {
        let total = k["all"]["total"].as_f64().expect("all.total");
        assert!(total < 0.0, "R1 {}: {total:.2} nats, untrained 12.06", k["kind"]);
    }
}

/// Paper: "safe execution with the filter on". Ours differs: the paper's filter lowers
/// collisions (R4's policy: 53.5% of episodes with no filter, 16% under it) but does not
/// remove them, under any scheme (R1 26%, R2 24%, R3 19%). Asserted: the drop is more
/// than 5 standard errors, and every scheme's rate is more than 3 standard errors above 0.
#[test]
fn the_paper_filter_lowers_collisions_but_does_not_remove_them() {
    let p = |r: &Rerun| num(r, "collision_episode_fraction");
    let se = |p: f64, n: f64| (p * (1.0 - p) / n).sqrt();
    let (on, off) = (find("paper", "R4", "ablation"), find("paper", "R4", "ablation-filter-off"));
    assert_eq!((on.metrics["filter"].as_str(), off.metrics["filter"].as_str()), (Some("paper"), Some("off")));
    let drop_se = se(p(on), episodes(on)).hypot(se(p(off), episodes(off)));
    assert!(p(off) - p(on) > 5.0 * drop_se, "R4: {} colliding with no filter, {} under the paper's", p(off), p(on));
    for scheme in ["R1", "R2", "R3", "R4"] {
        let r = find("paper", scheme, "ablation");
        assert_eq!(r.metrics["filter"], "paper", "{scheme}");
        let (rate, n) = (p(r), episodes(r));
        assert!(rate > 3.0 * se(rate, n), "{scheme}: {rate} of episodes collide under the paper's filter");
    }
}

/// Paper: "holonomic and diff-drive rewards closely aligned". Ours differs: in every
/// scheme's evaluation the UGV acquires fewer targets than each UAV (R1 0.28 against
/// 0.63 and 0.685, R2 0.41 against 0.81 and 0.735, R3 0.29 against 0.65 and 0.855, R4
/// 0.31 against 0.72 and 0.705). Asserted: by more than 2 standard errors, each bounded
/// from the counts' range alone (an agent acquires 0..=3 targets per episode, so its
/// variance is at most μ (3 - μ), Bhatia-Davis): agents.csv keeps no per-episode sd.
#[test]
fn the_ugv_acquires_fewer_targets_than_each_uav() {
    // On VMAS's dynamics too, where the UGV is the faster agent (0.8 m/s against 0.4):
    // R1 0.22 against 0.49 and 0.56, R2 and R3 0.16 against 0.435 and 0.565, R4 0.165
    // against 0.44 and 0.51.
    for (reproduction, scheme) in REPRODUCTIONS.iter().flat_map(|&r| ["R1", "R2", "R3", "R4"].map(|s| (r, s))) {
        let r = find(reproduction, scheme, "ablation");
        let n = episodes(r);
        let targets = |kind: &str| -> Vec<f64> {
            let agents = r.metrics["agents"].as_array().expect("agents");
            agents.iter().filter(|a| a["kind"] == kind).map(|a| a["targets"].as_f64().expect("targets")).collect()
        };
        let (uavs, ugvs) = (targets("holonomic"), targets("diff_drive"));
        assert_eq!((uavs.len(), ugvs.len()), (2, 1), "{reproduction}/{scheme}: the team");
        let bound_sd = |m: f64| (m * (3.0 - m)).max(0.0).sqrt();
        let ugv = ugvs[0];
        for uav in uavs {
            let se = se_diff(bound_sd(uav), n, bound_sd(ugv), n);
            assert!(
                uav - ugv > 2.0 * se,
                "{reproduction}/{scheme}: a UAV acquires {uav}, the UGV {ugv} (bound on the se {se:.3})"
            );
        }
    }
}

/// Paper (Fig. 3c): "typically one or two" of the 3 targets acquired at t = 100. Holds:
/// in every scheme's evaluation more than half of the episodes end with 1 or 2 (R1 .690,
/// R2 .620; on VMAS's dynamics R1 .715, R2 and R3 .650, R4 .685), and the mean is between
/// 1 and 2.5.
#[test]
fn evaluations_typically_acquire_one_or_two_targets() {
    for (reproduction, scheme) in REPRODUCTIONS.iter().flat_map(|&r| ["R1", "R2", "R3", "R4"].map(|s| (r, s))) {
        let r = find(reproduction, scheme, "ablation");
        let scheme = format!("{reproduction}/{scheme}");
        let pmf: Vec<f64> =
            r.metrics["final_targets_pmf"].as_array().expect("a PMF").iter().map(|p| p.as_f64().unwrap()).collect();
        assert_eq!(pmf.len(), 4, "{scheme}: PMF over 0..=3 targets");
        assert!((pmf.iter().sum::<f64>() - 1.0).abs() < 1e-9, "{scheme}: {pmf:?}");
        assert!(pmf[1] + pmf[2] > 0.5, "{scheme}: one or two targets in {:.3} of episodes", pmf[1] + pmf[2]);
        let mean = num(r, "final_targets_mean");
        assert!((1.0..=2.5).contains(&mean), "{scheme}: {mean} targets");
    }
}

/// skein's claim beyond the paper, exact on any machine: every committed evaluation under
/// the `braking` filter (R4's policy, R4-braking's) collides in none of its episodes.
#[test]
fn braking_evaluations_never_collide() {
    let braking: Vec<&Rerun> = evaluated().into_iter().filter(|r| r.metrics["filter"] == "braking").collect();
    let names: Vec<String> = braking.iter().map(|r| r.committed.label()).collect();
    assert!(names.contains(&"paper/R4/ablation-filter-braking".into()), "{names:?}");
    assert!(names.contains(&"paper/R4-braking/ablation".into()), "{names:?}");
    for r in braking {
        assert_eq!(num(r, "collision_episode_fraction"), 0.0, "{}", r.committed.label());
        assert_eq!(num(r, "collisions_mean"), 0.0, "{}", r.committed.label());
        let per_episode = String::from_utf8_lossy(&r.files["episodes.csv"]).into_owned();
        for row in per_episode.lines().skip(1) {
            assert_eq!(row.split(',').nth(5), Some("0"), "{}: episode {row}", r.committed.label());
        }
    }
}

// The training claims, on the committed training metrics. A training takes hours, so
// these guard README.md's claims against new committed results (a change that breaks
// learning and is committed with its runs fails here), not against a code change alone,
// which the evaluations above catch.

/// The iterations of a scheme's committed training (`<scheme>/metrics.jsonl`).
fn training_rows(scheme: &str) -> Vec<Value> {
    training_rows_of("paper", scheme)
}

/// The iterations of a scheme's committed training in `tests/reproduction/<reproduction>/`.
fn training_rows_of(reproduction: &str, scheme: &str) -> Vec<Value> {
    let path = reproduction_dir(reproduction).join(scheme).join("metrics.jsonl");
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

/// The schemes of an ablation (not the extra runs) with committed training, in
/// `tests/reproduction/<reproduction>/`.
fn trained_schemes_of(reproduction: &str) -> Vec<(&'static str, Vec<Value>)> {
    ["R1", "R2", "R3", "R4"]
        .into_iter()
        .map(|s| (s, training_rows_of(reproduction, s)))
        .filter(|(_, r)| !r.is_empty())
        .collect()
}

/// Paper: R1 stays near zero reward. Ours: over its last 10 iterations R1's return per
/// episode is within a quarter of one target's r_goal (10) of zero (1.26), and under a
/// third of R2's, the goal-paying scheme without a collision penalty (6.97). R3 and R4
/// pay r_coll too, so their returns say how often they collide as much as how well they
/// acquire (R3 ends at -5.6, below R1: README.md, "R2 and R3 converge ...").
#[test]
fn r1_ends_near_zero_and_far_below_r2() {
    // On VMAS's dynamics: R1 0.54, R2 3.48.
    for reproduction in REPRODUCTIONS {
        r1_ends_near_zero_and_far_below_r2_in(reproduction);
    }
}

fn r1_ends_near_zero_and_far_below_r2_in(reproduction: &str) {
    let all = trained_schemes_of(reproduction);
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
    // On VMAS's dynamics: R2 and R3 4.2 / -4.5 at 200, R4 5.5 / 5.9.
    let all: Vec<(String, Vec<Value>)> = REPRODUCTIONS
        .iter()
        .flat_map(|&r| trained_schemes_of(r).into_iter().map(move |(s, rows)| (format!("{r}/{s}"), rows)))
        .collect();
    assert_eq!(all.len(), 8, "R1-R4 of both reproductions");
    for (scheme, rows) in all.iter().filter(|(s, r)| !s.ends_with("/R1") && r.len() >= 200) {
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

/// Paper: "R1's entropy stays high". Ours differs: R1's entropy falls too, by more than 4
/// nats per type by iterations 391-400 (12.0 at the start; 1.3 / -3.5 at 400) and on to
/// the end (-16.1 / -19.9).
#[test]
fn r1_entropy_falls_in_training_too() {
    // On VMAS's dynamics: 0.2 / -19.7 at 400, -3.4 / -37.9 at the end.
    for (reproduction, kind) in REPRODUCTIONS.iter().flat_map(|&r| ["holonomic", "diff_drive"].map(|k| (r, k))) {
        let rows = training_rows_of(reproduction, "R1");
        assert_eq!(rows.len(), 834, "{reproduction}/R1 trained 834 iterations");
        let start = mean_entropy(&rows, kind, 1, 10);
        let at_400 = mean_entropy(&rows, kind, 391, 400);
        let end = mean_entropy(&rows, kind, 825, 834);
        assert!(at_400 < start - 4.0, "{reproduction}/R1 {kind}: entropy {start:.2} at the start, {at_400:.2} at 400");
        assert!(end < at_400, "{reproduction}/R1 {kind}: entropy {at_400:.2} at 400, {end:.2} at 834");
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
    // On VMAS's dynamics: R4 21.49 (r_comm 18.54 of it) against R2's 3.48; in evaluation
    // random 18.80 against the trained 19.35.
    for reproduction in REPRODUCTIONS {
        let all = trained_schemes_of(reproduction);
        let end = |scheme: &str, key: &str| {
            let rows = &all.iter().find(|(s, _)| *s == scheme).unwrap_or_else(|| panic!("{scheme}'s training")).1;
            assert_eq!(rows.len(), 834, "{reproduction}/{scheme} trained 834 iterations");
            per_episode(rows, key, 825, 834).unwrap_or_else(|| panic!("{reproduction}/{scheme}'s last episodes"))
        };
        let r4 = end("R4", "return_mean");
        for other in ["R1", "R2", "R3"] {
            let theirs = end(other, "return_mean");
            assert!(r4 > theirs, "{reproduction}: R4 ends at {r4:.2}, {other} at {theirs:.2}");
        }
        let comm = end("R4", "return_comm");
        assert!((0.0..=20.0).contains(&comm), "{reproduction}: R4's r_comm per episode {comm:.2}: outside 0..=20");
        assert!(r4 - comm < end("R2", "return_mean"), "{reproduction}: R4 without r_comm {:.2}", r4 - comm);
        let eval_return = |name: &str| num(find(reproduction, "R4", name), "return_mean");
        let (trained, random) = (eval_return("ablation"), eval_return("ablation-random"));
        // A random policy earns nearly all of it (printed dynamics: more than the trained).
        assert!(random > 0.9 * trained, "{reproduction}, under R4's reward: random {random:.2}, trained {trained:.2}");
        if reproduction == "paper" {
            assert!(random > trained, "under R4's reward: random {random:.2}, trained {trained:.2}");
        }
    }
}

/// Paper: the holonomic and diff-drive rewards are closely aligned. Ours: under R4, over
/// its last 10 iterations, the two types' returns per episode are within 10% of each other
/// (16.7 and 17.2), r_comm paying every agent alike; under R1-R3 they are more than 30%
/// apart (R2 8.6 against 3.7: the UAVs acquire about twice the UGV's targets).
#[test]
fn holonomic_and_diff_drive_returns_align_under_r4_only() {
    // Within 10% under R4 on the printed dynamics (16.7 / 17.2), 15.5% on VMAS's (22.7 /
    // 19.2); R1-R3 more than 30% apart on both (on VMAS's R1 40%, R2 and R3 89%: 4.93
    // against 0.56).
    for (reproduction, r4_within) in [("paper", 0.1), ("paper-vmas", 0.2)] {
        let all = trained_schemes_of(reproduction);
        let schemes: Vec<&str> = all.iter().map(|(s, _)| *s).collect();
        assert_eq!(schemes, ["R1", "R2", "R3", "R4"], "{reproduction}: committed trainings");
        for (scheme, rows) in &all {
            assert_eq!(rows.len(), 834, "{reproduction}/{scheme} trained 834 iterations");
            let hol = per_episode(rows, "return_holonomic", 825, 834).expect("holonomic returns");
            let dd = per_episode(rows, "return_diff_drive", 825, 834).expect("diff-drive returns");
            let gap = (hol - dd).abs() / hol.abs().max(dd.abs());
            if *scheme == "R4" {
                assert!(gap < r4_within, "{reproduction}/R4: holonomic {hol:.2}, diff-drive {dd:.2}");
            } else {
                assert!(gap > 0.3, "{reproduction}/{scheme}: holonomic {hol:.2}, diff-drive {dd:.2}: aligned");
            }
        }
    }
}

/// skein's claim beyond the paper: R4-braking, trained under the `braking` filter for the
/// paper's 834 iterations, collides in no training episode (its evaluations: above,
/// `braking_evaluations_never_collide`).
#[test]
fn r4_braking_never_collides_in_training() {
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

// The ablation on VMAS's dynamics (`paper-vmas/`, README.md there): the verdicts that
// change with the dynamics and those that do not, asserted on the evaluations re-run
// above and on the committed training.

/// Paper: "safe execution with the filter on". On VMAS's dynamics it holds: under the
/// paper's filter no evaluation episode of any scheme collides (exact on any machine),
/// and no training episode of R1-R4 (403,199 of them) had a collision event.
#[test]
fn on_vmas_dynamics_the_paper_filter_lets_no_episode_collide() {
    for scheme in ["R1", "R2", "R3", "R4"] {
        let r = find("paper-vmas", scheme, "ablation");
        assert_eq!(r.metrics["filter"], "paper", "{scheme}");
        assert_eq!(num(r, "collision_episode_fraction"), 0.0, "paper-vmas/{scheme}");
        assert_eq!(num(r, "collisions_mean"), 0.0, "paper-vmas/{scheme}");
    }
    for scheme in ["R1", "R2", "R3", "R4"] {
        let rows = training_rows_of("paper-vmas", scheme);
        assert_eq!(rows.len(), 834, "paper-vmas/{scheme} trained 834 iterations");
        let events: f64 = rows.iter().filter_map(|r| Some(r["collisions"].as_f64()? * r["episodes"].as_f64()?)).sum();
        assert_eq!(events, 0.0, "paper-vmas/{scheme}: collision events in training");
    }
    // Not because the policy stays clear by itself: without a filter R4's policy collides
    // in 12.5% of the episodes, more than 3 standard errors above none.
    let off = find("paper-vmas", "R4", "ablation-filter-off");
    assert_eq!(off.metrics["filter"], "off");
    let p = num(off, "collision_episode_fraction");
    assert!(p > 3.0 * (p * (1.0 - p) / episodes(off)).sqrt(), "paper-vmas R4 with no filter: {p} of episodes collide");
}

/// R3 is R2 plus r_coll; on VMAS's dynamics, with the paper's filter, r_coll never
/// fired, every seed stream is shared, so the two trainings are one computation: R3's
/// final policy is R2's, byte for byte, and so is every training row but the timings.
#[test]
fn on_vmas_dynamics_r3_trains_to_r2s_policy_byte_for_byte() {
    let weights = |scheme: &str| {
        let dir = reproduction_dir("paper-vmas").join(scheme).join("checkpoints");
        let ckpts = subdirs(&dir);
        assert_eq!(ckpts.len(), 1, "{}: one committed checkpoint", dir.display());
        std::fs::read(ckpts[0].join("weights.safetensors")).expect("weights.safetensors")
    };
    assert!(weights("R2") == weights("R3"), "paper-vmas: R3's policy differs from R2's");
    let learned = |scheme: &str| -> Vec<Value> {
        training_rows_of("paper-vmas", scheme)
            .into_iter()
            .map(|mut r| {
                let o = r.as_object_mut().expect("a row");
                o.retain(|k, _| !k.ends_with("_s") && !k.ends_with("per_s"));
                r
            })
            .collect()
    };
    let (r2, r3) = (learned("R2"), learned("R3"));
    assert_eq!(r2.len(), 834);
    if let Some(k) = (0..r2.len()).find(|&k| r2[k] != r3[k]) {
        panic!("paper-vmas: R3's training row {} differs from R2's:\n  {}\n  {}", k + 1, r2[k], r3[k]);
    }
}

/// Paper: "R1 fails to learn". On VMAS's dynamics ours still differs: R1 acquires far
/// more targets than the random policy on the same scenes (more than 5 standard errors of
/// the difference).
#[test]
fn on_vmas_dynamics_r1_still_learns_far_above_random() {
    let (r1, random) = (find("paper-vmas", "R1", "ablation"), find("paper-vmas", "R1", "ablation-random"));
    assert_eq!(r1.metrics["spec"], random.metrics["spec"], "the same scenes as random's");
    let (a, b) = (num(r1, "final_targets_mean"), num(random, "final_targets_mean"));
    let se = se_diff(num(r1, "final_targets_std"), episodes(r1), num(random, "final_targets_std"), episodes(random));
    assert!(a - b > 5.0 * se, "paper-vmas R1: {a:.3} targets, random {b:.3} (se of the difference {se:.3})");
}
