//! The committed reproduction of the paper (`tests/reproduction/paper/`, issue 18): every
//! scheme's committed checkpoint, evaluated again with the protocol and seed its committed
//! evaluation names, gives the committed numbers back exactly. Evaluation only: seconds.

mod common;

use common::{scratch, skein};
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
        out.push(Committed { scheme, checkpoint, metrics });
    }
    out.sort_by(|a, b| a.scheme.cmp(&b.scheme));
    out
}

/// A copy of the checkpoint in a scratch run directory (evaluating writes `eval/` into
/// the run, and the committed tree must stay as it is).
fn scratch_copy(c: &Committed) -> PathBuf {
    let dst = scratch(&format!("repro-{}", c.scheme)).join("checkpoints").join(c.checkpoint.file_name().unwrap());
    std::fs::create_dir_all(&dst).unwrap();
    for f in std::fs::read_dir(&c.checkpoint).unwrap() {
        let f = f.unwrap().path();
        std::fs::copy(&f, dst.join(f.file_name().unwrap())).unwrap();
    }
    dst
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
        let spec = &c.metrics["spec"];
        let mut cmd = skein();
        cmd.arg("eval").arg(scratch_copy(c)).arg("--json").arg("-q");
        for key in ["episodes", "steps", "seed"] {
            cmd.arg(format!("--{key}")).arg(spec[key].to_string());
        }
        for set in c.metrics["sets"].as_array().expect("sets") {
            cmd.arg("--set").arg(set.as_str().expect("a --set string"));
        }
        let out = cmd.output().expect("skein eval");
        assert!(out.status.success(), "{}: skein eval failed: {}", c.scheme, String::from_utf8_lossy(&out.stderr));
        let again: Value = serde_json::from_slice(&out.stdout).expect("--json prints metrics.json");
        let (again, committed) = (comparable(again), comparable(c.metrics.clone()));
        if again != committed {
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
