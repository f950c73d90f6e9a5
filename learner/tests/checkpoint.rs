//! Checkpoints: exact round trip, resume equality, and clear errors for checkpoints that
//! do not fit.

use actor::Collector;
use learner::checkpoint;
use learner::mappo::Mappo;
use shared::config::Config;
use std::path::{Path, PathBuf};
use std::process::Command;

fn cfg(sets: &[&str]) -> Config {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/tests/learn_single.toml");
    let mut all = vec!["mappo.epochs=1".to_string()];
    all.extend(sets.iter().map(|s| s.to_string()));
    Config::resolve(Some(&path), &all).unwrap()
}

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("skein-ckpt-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn trained(c: &Config) -> (Mappo, Collector) {
    let mut collector = Collector::new(c, 0..c.train.n_envs as u64, c.train.frames_per_batch / c.train.n_envs).unwrap();
    let mut mappo = Mappo::new(c).unwrap();
    let layout = collector.chunk_layout();
    let mut chunk = vec![0f32; layout.len()];
    collector.collect(mappo.policy(), &mut chunk).unwrap();
    let batch = mappo.prepare(&[shared::rollout::Chunk { layout, data: &chunk }]).unwrap();
    mappo.update(&batch).unwrap();
    (mappo, collector)
}

#[test]
fn checkpoint_round_trip_is_exact() {
    let c = cfg(&[]);
    let (mappo, collector) = trained(&c);
    let dir = tmp("roundtrip");
    let path = checkpoint::save(&dir, &mappo, Some(&collector), 1, 2560, &c.to_toml().unwrap()).unwrap();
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
    let path = checkpoint::save(&dir, &mappo, Some(&collector), 1, 2560, &c.to_toml().unwrap()).unwrap();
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
    assert!(e.contains("weights.safetensors is truncated or not a safetensors file"), "{e}");

    let meta = path.join("meta.json");
    let bytes = std::fs::read(&meta).unwrap();
    std::fs::write(&meta, &bytes[..bytes.len() / 2]).unwrap();
    let e = format!("{:#}", checkpoint::load(&path, &mut m, Some(&mut col)).unwrap_err());
    assert!(e.contains("meta.json is truncated or not a skein checkpoint sidecar"), "{e}");
}

fn skein(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_skein")).args(args).output().unwrap()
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

#[test]
fn resuming_a_run_without_checkpoints_says_so() {
    let d = tmp("empty");
    std::fs::write(d.join("config.toml"), Config::paper().to_toml().unwrap()).unwrap();
    std::fs::create_dir_all(d.join("checkpoints")).unwrap();
    let out = skein(&["train", "--resume", d.to_str().unwrap()]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("holds no checkpoint to resume from"));
}
