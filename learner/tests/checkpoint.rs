//! Checkpoints: exact round trip, resume equality, and clear errors for checkpoints that
//! do not fit.

use actor::Collector;
use learner::algo::mappo::Mappo;
use learner::run::checkpoint;
use shared::config::Config;
use std::path::Path;
use std::process::Command;

fn cfg(sets: &[&str]) -> Config {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/tests/learn_single.toml");
    let mut all = vec!["mappo.epochs=1".to_string()];
    all.extend(sets.iter().map(|s| s.to_string()));
    Config::resolve(Some(&path), &all).unwrap()
}

#[path = "support/scratch.rs"]
mod scratch;
use scratch::Scratch;

/// A fresh directory, removed when the test passes.
fn tmp(name: &str) -> Scratch {
    Scratch::dir("ckpt", name)
}

fn trained(c: &Config) -> (Mappo, Collector) {
    let mut collector = Collector::new(c, 0..c.train.n_envs as u64, c.train.frames_per_batch / c.train.n_envs).unwrap();
    let mut mappo = Mappo::new(c).unwrap();
    let layout = collector.chunk_layout();
    let mut chunk = vec![0f32; layout.len()];
    collector.collect(mappo.policy(), &mut chunk).unwrap();
    let batch = mappo
        .prepare(&[shared::rollout::Chunk { layout, data: &chunk, sampled_in: mappo.precision(), lag: 0 }])
        .unwrap();
    mappo.update(&batch).unwrap();
    (mappo, collector)
}

/// The envs go to `envs.bin`, not into `meta.json`; a checkpoint written before
/// `envs.bin` (its envs as JSON inside `meta.json`, no checksums) loads the same envs.
#[test]
fn envs_are_binary_and_checkpoints_with_json_envs_still_load() {
    let c = cfg(&[]);
    let (mappo, collector) = trained(&c);
    let dir = tmp("envs-bin");
    let path = checkpoint::save(&dir, &mappo, Some(collector.snapshot()), 1, 2560, &c.to_toml().unwrap()).unwrap();
    let meta_text = std::fs::read_to_string(path.join("meta.json")).unwrap();
    assert!(!meta_text.contains("\"collector\""), "envs stay out of meta.json");
    let bin = std::fs::metadata(path.join("envs.bin")).unwrap().len() as usize;
    let json = serde_json::to_vec(&collector.snapshot()).unwrap().len();
    assert!(bin * 2 < json, "envs.bin {bin} bytes against {json} as JSON");
    // The old layout: the envs inside meta.json, no envs.bin.
    // (Spliced as text: the random streams' u128 state does not fit a serde_json::Value.)
    let envs = serde_json::to_string(&collector.snapshot()).unwrap();
    let old = format!("{},\"collector\":{envs}}}", meta_text.trim_end().strip_suffix('}').unwrap());
    std::fs::write(path.join("meta.json"), old).unwrap();
    std::fs::remove_file(path.join("envs.bin")).unwrap();
    std::fs::remove_file(path.join("checksums.json")).unwrap();
    let mut fresh = Mappo::new(&c).unwrap();
    let mut fresh_collector = Collector::new(&c, 0..64, 40).unwrap();
    checkpoint::load(&path, &mut fresh, Some(&mut fresh_collector)).unwrap();
    assert_eq!(fresh_collector.snapshot(), collector.snapshot());
}

#[test]
fn checkpoint_round_trip_is_exact() {
    let c = cfg(&[]);
    let (mappo, collector) = trained(&c);
    let dir = tmp("roundtrip");
    let path = checkpoint::save(&dir, &mappo, Some(collector.snapshot()), 1, 2560, &c.to_toml().unwrap()).unwrap();
    let mut fresh = Mappo::new(&c).unwrap();
    let mut fresh_collector = Collector::new(&c, 0..64, 40).unwrap();
    assert_ne!(fresh.actor.data, mappo.actor.data);
    let meta = checkpoint::load(&path, &mut fresh, Some(&mut fresh_collector)).unwrap();
    assert_eq!(meta.iteration, 1);
    assert_eq!(fresh.actor.data, mappo.actor.data);
    assert_eq!(fresh.critic.data, mappo.critic.data);
    assert_eq!(fresh.actor_opt.t, mappo.actor_opt.t);
    assert_eq!(fresh.actor_opt, mappo.actor_opt);
    assert_eq!(fresh.critic_opt, mappo.critic_opt);
    assert_eq!(fresh_collector.snapshot(), collector.snapshot());
    assert_eq!(checkpoint::latest(&dir).unwrap(), Some(path));
}

#[test]
fn another_architecture_or_a_truncated_file_is_refused_clearly() {
    let c = cfg(&[]);
    let (mappo, collector) = trained(&c);
    let dir = tmp("bad");
    let path = checkpoint::save(&dir, &mappo, Some(collector.snapshot()), 1, 2560, &c.to_toml().unwrap()).unwrap();
    let other = cfg(&["model.gat_hidden=64"]);
    let mut m = Mappo::new(&other).unwrap();
    let mut col = Collector::new(&other, 0..64, 40).unwrap();
    let e = format!("{:#}", checkpoint::load(&path, &mut m, Some(&mut col)).unwrap_err());
    assert!(
        e.contains("another architecture")
            && e.contains("actor/gat.att has shape [1, 128], this config builds [1, 64]"),
        "{e}"
    );

    let mut m = Mappo::new(&c).unwrap();
    let mut col = Collector::new(&c, 0..64, 40).unwrap();
    let w = path.join("weights.safetensors");
    let bytes = std::fs::read(&w).unwrap();
    std::fs::write(&w, &bytes[..bytes.len() / 2]).unwrap();
    let e = format!("{:#}", checkpoint::load(&path, &mut m, Some(&mut col)).unwrap_err());
    assert!(e.contains("weights.safetensors is damaged"), "{e}");
    // Without checksums (a checkpoint of older skein) the parsers still say what is wrong.
    std::fs::remove_file(path.join("checksums.json")).unwrap();
    let e = format!("{:#}", checkpoint::load(&path, &mut m, Some(&mut col)).unwrap_err());
    assert!(e.contains("weights.safetensors is truncated or not a safetensors file"), "{e}");

    let meta = path.join("meta.json");
    let bytes = std::fs::read(&meta).unwrap();
    std::fs::write(&meta, &bytes[..bytes.len() / 2]).unwrap();
    let e = format!("{:#}", checkpoint::load(&path, &mut m, Some(&mut col)).unwrap_err());
    assert!(e.contains("meta.json is truncated or not a skein checkpoint sidecar"), "{e}");
}

/// 64 bytes XOR-flipped in the middle of the weights (parameters and Adam moments), of
/// the sidecar (random streams), of the envs or of the checksums: eval and resume refuse,
/// naming the damaged file and the newest intact checkpoint, and write nothing.
#[test]
fn bit_damage_in_any_file_of_a_checkpoint_is_refused_and_the_intact_one_named() {
    for file in ["weights.safetensors", "meta.json", "envs.bin", "checksums.json"] {
        let dir = tmp(&format!("damaged-{file}"));
        let out = train_quick(dir.to_str().unwrap(), 2);
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        let damaged = dir.join("checkpoints/00000002").join(file);
        let mut bytes = std::fs::read(&damaged).unwrap();
        let mid = bytes.len() / 2 - 32;
        for b in &mut bytes[mid..mid + 64] {
            *b ^= 0x5a;
        }
        std::fs::write(&damaged, &bytes).unwrap();
        let rows = std::fs::read_to_string(dir.join("metrics.csv")).unwrap();
        for args in [
            vec!["eval", dir.to_str().unwrap(), "--episodes", "2"],
            vec!["train", "--resume", dir.to_str().unwrap(), "--workers", "0", "--iterations", "3"],
        ] {
            let out = skein(&args);
            let err = String::from_utf8_lossy(&out.stderr);
            assert_eq!(out.status.code(), Some(1), "{file}, {args:?}: {err}");
            assert!(err.contains(&format!("{file} is damaged")), "{file}, {args:?}: {err}");
            assert!(err.contains("newest intact checkpoint is") && err.contains("00000001"), "{file}: {err}");
        }
        assert!(!dir.join("checkpoints/00000003").exists(), "{file}: a resume went on from a damaged checkpoint");
        assert_eq!(std::fs::read_to_string(dir.join("metrics.csv")).unwrap(), rows, "{file}: metrics changed");
        assert!(checkpoint::verify(&dir.join("checkpoints/00000001")).is_ok());
    }
}

fn skein(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_skein")).args(args).output().unwrap()
}

/// `skein train` of the one-agent test config into `run_dir` (one epoch per iteration,
/// a checkpoint every iteration), `iterations` of them.
fn train_quick(run_dir: &str, iterations: u32) -> std::process::Output {
    let config = concat!(env!("CARGO_MANIFEST_DIR"), "/../configs/tests/learn_single.toml");
    let n = iterations.to_string();
    skein(&[
        "train",
        "--workers",
        "0",
        "--config",
        config,
        "--set",
        "mappo.epochs=1",
        "--set",
        "train.checkpoint_every=1",
        "--iterations",
        &n,
        "--run-dir",
        run_dir,
        "--force",
    ])
}

#[test]
fn an_interrupted_and_resumed_run_ends_with_the_same_weights() {
    let config = concat!(env!("CARGO_MANIFEST_DIR"), "/../configs/tests/learn_single.toml");
    let (a, b) = (tmp("whole"), tmp("resumed"));
    let common =
        ["train", "--workers", "0", "--config", config, "--set", "mappo.epochs=1", "--set", "train.checkpoint_every=2"];
    let run = |dir: &Path, iters: &str| {
        let mut args = common.to_vec();
        args.extend(["--iterations", iters, "--run-dir", dir.to_str().unwrap()]);
        let out = skein(&args);
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    };
    run(&a, "4");
    run(&b, "2");
    // A row written after the checkpoint (as a crash mid-iteration would leave) is redone.
    let out = skein(&["train", "--workers", "0", "--resume", b.to_str().unwrap(), "--iterations", "4"]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    assert!(String::from_utf8_lossy(&out.stderr).contains("resuming"));
    let wa = std::fs::read(a.join("checkpoints/00000004/weights.safetensors")).unwrap();
    let wb = std::fs::read(b.join("checkpoints/00000004/weights.safetensors")).unwrap();
    assert!(wa == wb, "resumed weights differ from the uninterrupted run's");
    let csv = |d: &Path| std::fs::read_to_string(d.join("metrics.csv")).unwrap();
    let drop_timing = |s: String| {
        s.lines()
            .map(|l| l.split(',').filter(|x| !x.is_empty()).take(5).collect::<Vec<_>>().join(","))
            .collect::<Vec<_>>()
    };
    assert_eq!(drop_timing(csv(&a)), drop_timing(csv(&b)));
    assert_eq!(csv(&b).lines().count(), 5, "header + 4 rows, none twice");
}

/// A run stopped before its first checkpoint: where it finished no iteration (Ctrl-C
/// while it started), `--resume` trains it from iteration 1, as the message of the
/// interrupted session promised; where its metrics record iterations, the resume is
/// refused (starting over would delete them) and says how to start over.
#[test]
fn resuming_a_run_without_checkpoints_starts_it_or_says_why_not() {
    let tiny = concat!(env!("CARGO_MANIFEST_DIR"), "/../configs/tests/tiny_team.toml");
    let d = tmp("empty");
    let c = Config::resolve(Some(Path::new(tiny)), &[]).unwrap();
    std::fs::write(d.join("config.toml"), c.to_toml().unwrap()).unwrap();
    std::fs::create_dir_all(d.join("checkpoints")).unwrap();
    let dir = d.to_str().unwrap();
    let out = skein(&["train", "--resume", dir, "--workers", "0", "--iterations", "2"]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{err}");
    assert!(err.contains("finished no iteration: it starts at iteration 1"), "{err}");
    assert!(d.join("checkpoints/00000002/meta.json").exists(), "{err}");
    // Iterations recorded, no checkpoint left: refused, nothing changed.
    for c in checkpoint::list(&d.join("checkpoints")).unwrap() {
        std::fs::remove_dir_all(c.1).unwrap();
    }
    let rows = std::fs::read_to_string(d.join("metrics.csv")).unwrap();
    let out = skein(&["train", "--resume", dir, "--workers", "0", "--iterations", "3"]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{err}");
    assert!(err.contains("holds no checkpoint to resume from, yet the run's metrics record 2 iterations"), "{err}");
    assert!(err.contains("--force"), "{err}");
    assert_eq!(std::fs::read_to_string(d.join("metrics.csv")).unwrap(), rows, "a refused resume changed the metrics");
}

/// Weights that are not finite numbers (an edited file, or damage that no
/// checksums.json caught) are refused, naming the tensor.
#[test]
fn a_checkpoint_with_non_finite_weights_is_refused() {
    let c = cfg(&[]);
    let (mappo, collector) = trained(&c);
    let dir = tmp("nan");
    let path = checkpoint::save(&dir, &mappo, Some(collector.snapshot()), 1, 2560, &c.to_toml().unwrap()).unwrap();
    let w = path.join("weights.safetensors");
    let mut tensors = candle_core::safetensors::load(&w, &candle_core::Device::Cpu).unwrap();
    let name = "actor/gat.att".to_string();
    let shape = tensors[&name].dims().to_vec();
    let n: usize = shape.iter().product();
    let mut v = vec![0.5f32; n];
    v[n - 1] = f32::NAN;
    tensors.insert(name, candle_core::Tensor::from_vec(v, shape, &candle_core::Device::Cpu).unwrap());
    candle_core::safetensors::save(&tensors, &w).unwrap();
    std::fs::remove_file(path.join("checksums.json")).unwrap();
    let mut m = Mappo::new(&c).unwrap();
    let e = format!("{:#}", checkpoint::load(&path, &mut m, None).unwrap_err());
    assert!(e.contains("actor/gat.att holds NaN") && e.contains("damaged"), "{e}");
}

/// Rows written after the newest checkpoint (a crash between the two) are cut back and
/// redone, so every iteration is in the metrics exactly once; metrics that do not reach
/// the checkpoint (rows missing) are refused and left as they were.
#[test]
fn resume_cuts_rows_past_the_checkpoint_and_refuses_metrics_that_do_not_fit_it() {
    let dir = tmp("cut-back");
    let d = dir.to_str().unwrap();
    let out = train_quick(d, 3);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    // As if the process died after writing row 3 but before its checkpoint.
    std::fs::remove_dir_all(dir.join("checkpoints/00000003")).unwrap();
    let out = skein(&["train", "--workers", "0", "--resume", d, "--iterations", "4"]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    for file in ["metrics.csv", "metrics.jsonl"] {
        let text = std::fs::read_to_string(dir.join(file)).unwrap();
        let rows = text.lines().filter(|l| !l.starts_with("iteration,")).count();
        assert_eq!(rows, 4, "{file}: {text}");
    }
    let csv = std::fs::read_to_string(dir.join("metrics.csv")).unwrap();
    let firsts: Vec<&str> = csv.lines().skip(1).map(|l| l.split(',').next().unwrap()).collect();
    assert_eq!(firsts, ["1", "2", "3", "4"]);

    // Rows 2-3 lost (as when another run's files were mixed in): refused, unchanged.
    let lines: Vec<&str> = csv.lines().collect();
    let broken = [lines[0], lines[1], lines[4]].join("\n") + "\n";
    std::fs::write(dir.join("metrics.csv"), &broken).unwrap();
    let jsonl = std::fs::read_to_string(dir.join("metrics.jsonl")).unwrap();
    let out = skein(&["train", "--workers", "0", "--resume", d, "--iterations", "5"]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{err}");
    assert!(err.contains("metrics.csv: holds iterations 1, 4") && err.contains("resume refused"), "{err}");
    assert_eq!(std::fs::read_to_string(dir.join("metrics.csv")).unwrap(), broken);
    assert_eq!(std::fs::read_to_string(dir.join("metrics.jsonl")).unwrap(), jsonl);
    assert!(!dir.join("checkpoints/00000005").exists());
}

/// A run begun by a skein that wrote fewer metrics columns (before `logp_recomputed` and
/// `logp_foreign`) resumes: its CSV gets the new columns ("nan" in the old rows) so every
/// row has the header's width, and its JSONL rows without them still read.
#[test]
fn a_run_with_an_earlier_versions_metrics_resumes_with_the_new_columns() {
    let config = concat!(env!("CARGO_MANIFEST_DIR"), "/../configs/tests/learn_single.toml");
    let dir = tmp("old-columns");
    let d = dir.to_str().unwrap();
    let sets = ["--set", "mappo.epochs=1", "--set", "train.checkpoint_every=1"];
    let out = skein(
        &[&["train", "--workers", "0", "--config", config, "--iterations", "1", "--run-dir", d][..], &sets].concat(),
    );
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    // What an earlier skein wrote: the same files without the two last columns.
    let csv = std::fs::read_to_string(dir.join("metrics.csv")).unwrap();
    let old_csv: String = csv.lines().map(|l| l.rsplitn(3, ',').nth(2).unwrap().to_string() + "\n").collect();
    assert!(old_csv.starts_with("iteration,") && old_csv.lines().next().unwrap().ends_with(",collector_bytes_copied"));
    std::fs::write(dir.join("metrics.csv"), &old_csv).unwrap();
    let jsonl = std::fs::read_to_string(dir.join("metrics.jsonl")).unwrap();
    let mut row: serde_json::Map<String, serde_json::Value> = serde_json::from_str(jsonl.trim()).unwrap();
    assert!(row.remove("logp_recomputed").is_some() && row.remove("logp_foreign").is_some());
    std::fs::write(dir.join("metrics.jsonl"), serde_json::to_string(&row).unwrap() + "\n").unwrap();

    let out = skein(&["train", "--workers", "0", "--resume", d, "--iterations", "2"]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let csv = std::fs::read_to_string(dir.join("metrics.csv")).unwrap();
    let lines: Vec<Vec<&str>> = csv.lines().map(|l| l.split(',').collect()).collect();
    assert_eq!(lines.len(), 3, "{csv}");
    let width = lines[0].len();
    assert_eq!(&lines[0][width - 2..], ["logp_recomputed", "logp_foreign"], "{csv}");
    assert!(lines.iter().all(|l| l.len() == width), "rows of another width than the header: {csv}");
    assert_eq!(&lines[1][width - 2..], ["nan", "nan"], "{csv}");
    assert_eq!(&lines[2][width - 2..], ["0", "0"], "in-process collection samples in the learner's arithmetic: {csv}");
    let rows: Vec<shared::metrics::MetricsRow> = std::fs::read_to_string(dir.join("metrics.jsonl"))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).expect("every row reads"))
        .collect();
    assert_eq!(rows.iter().map(|r| r.iteration).collect::<Vec<_>>(), [1, 2]);
}

/// `skein slim`: the newest checkpoint becomes policy-only, older ones go; evaluation
/// gives the same numbers from it, a resume is refused, saying why.
#[test]
fn a_slimmed_run_evaluates_the_same_and_refuses_a_resume() {
    let dir = tmp("slim");
    let d = dir.to_str().unwrap();
    assert!(train_quick(d, 3).status.success());
    let eval = |name: &str| {
        let out = skein(&["eval", d, "--episodes", "8", "--name", name]);
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        let v: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(dir.join(format!("eval/{name}/metrics.json"))).unwrap())
                .unwrap();
        v["summary"].clone()
    };
    let before = eval("full");
    let out = skein(&["slim", d]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    assert!(String::from_utf8_lossy(&out.stdout).contains("is policy-only"));
    let left = checkpoint::list(&dir.join("checkpoints")).unwrap();
    assert_eq!(left.iter().map(|(i, _)| *i).collect::<Vec<_>>(), [3], "only the newest is kept");
    let ckpt = &left[0].1;
    assert!(!ckpt.join("envs.bin").exists());
    assert!(checkpoint::verify(ckpt).is_ok() && checkpoint::read_meta(ckpt).unwrap().policy_only);
    let after = eval("slim");
    assert_eq!(before, after, "the policy-only checkpoint evaluates to the same numbers");
    let resume = skein(&["train", "--resume", d, "--workers", "0", "--iterations", "4"]);
    let err = String::from_utf8_lossy(&resume.stderr);
    assert_eq!(resume.status.code(), Some(1), "{err}");
    assert!(err.contains("policy-only checkpoint"), "{err}");
    // A second slim keeps it as it is; one with no checkpoint says so.
    assert!(skein(&["slim", d]).status.success());
    assert!(checkpoint::read_meta(ckpt).unwrap().policy_only);
    let empty = tmp("slim-empty");
    std::fs::create_dir_all(empty.join("checkpoints")).unwrap();
    let none = skein(&["slim", empty.to_str().unwrap()]);
    assert!(!none.status.success() && String::from_utf8_lossy(&none.stderr).contains("holds no checkpoint"));
}
