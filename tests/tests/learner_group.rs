//! Learner groups (`skein train --learners N`) as a user runs them: the same weights as
//! one learner, byte for byte, and the group's faults (a rank killed, a rank hung).

mod common;
use common::*;
use std::path::Path;
use std::process::Command;
use std::time::Duration;

fn weights(run_dir: &Path, it: u32) -> Vec<u8> {
    std::fs::read(run_dir.join(format!("checkpoints/{it:08}/weights.safetensors")))
        .unwrap_or_else(|e| panic!("{}: no checkpoint {it}: {e}", run_dir.display()))
}

/// The same run by one learner.
fn one_learner(name: &str, shards: &str, iterations: &str) -> common::Scratch {
    let dir = scratch(name);
    let (ok, err) = finish(start_train(&dir, &group_args(shards, &["--iterations", iterations])));
    assert!(ok, "one learner: {err}");
    dir
}

/// Two and three ranks end with one learner's weights and losses, byte for byte (the
/// three split four shards unevenly: 1, 1 and 2).
#[test]
fn learner_groups_of_two_and_three_end_with_the_weights_of_one_learner() {
    let one = one_learner("group-one", "train.learner_shards=4", "3");
    for n in ["2", "3"] {
        let dir = scratch(&format!("group-{n}"));
        let (ok, err) =
            finish(start_train(&dir, &group_args("train.learner_shards=4", &["--iterations", "3", "--learners", n])));
        assert!(ok, "{n} learners: {err}");
        assert!(err.contains(&format!("a learner group of {n} ranks")), "{err}");
        // Every step went through the chain: the leader never had to go on alone.
        assert!(!err.contains("lost rank") && !err.contains("failed iteration"), "{err}");
        assert!(weights(&dir, 3) == weights(&one, 3), "{n} learners trained other weights than one");
        for (a, b) in metrics(&one).iter().zip(&metrics(&dir)) {
            assert_eq!(a["policy_loss"], b["policy_loss"], "{n} learners");
            assert_eq!(a["value_loss"], b["value_loss"], "{n} learners");
        }
        assert!(pids_with(&["learner-rank", "--run"]).iter().all(|&p| !alive(p) || !is_rank_of(p, &dir)));
    }
}

/// Whether process `pid` is a rank of the run in `dir` (its run id is the directory's).
fn is_rank_of(pid: u32, dir: &Path) -> bool {
    let id = learner::run::options::run_id_of(dir);
    std::fs::read(format!("/proc/{pid}/cmdline"))
        .is_ok_and(|c| c.split(|&b| b == 0).any(|a| a == id.as_bytes()) && c.windows(12).any(|w| w == b"learner-rank"))
}

/// The pid of rank `rank` of run `id`, once it runs.
fn rank_pid(id: &str, rank: &str) -> u32 {
    let mut found = None;
    assert!(
        wait_for(Duration::from_secs(60), || {
            found = pids_with(&["learner-rank", "--run", id, "--rank", rank]).into_iter().find(|&p| alive(p));
            found.is_some()
        }),
        "rank {rank} of {id} never ran"
    );
    found.unwrap()
}

/// A fault drill: a group of `learners` trains 6 iterations; after iteration 2 `fault`
/// hits rank `rank`. The group goes on without it and ends with one learner's weights.
fn drill(name: &str, learners: &str, rank: &str, fault: impl Fn(u32)) -> String {
    let one = one_learner(&format!("{name}-one"), "train.learner_shards=4", "6");
    let dir = scratch(name);
    let child = start_train(
        &dir,
        &group_args(
            "train.learner_shards=4",
            &["--iterations", "6", "--learners", learners, "--learner-timeout", "1s"],
        ),
    );
    let pid = rank_pid(&learner::run::options::run_id_of(&dir), rank);
    assert!(wait_for(Duration::from_secs(120), || metrics(&dir).len() >= 2), "no iteration 2");
    fault(pid);
    let (ok, err) = finish(child);
    assert!(ok, "{err}");
    assert_eq!(metrics(&dir).len(), 6, "{err}");
    assert!(weights(&dir, 6) == weights(&one, 6), "after the fault the group trained other weights than one learner");
    assert!(!alive(pid), "rank {rank} (pid {pid}) outlived the run");
    err
}

/// SIGKILL of a rank mid-run: the leader sees it exit, drops it, re-splits the shards
/// over the ranks left, and the run ends with one learner's weights.
#[test]
fn a_killed_rank_is_dropped_and_the_group_ends_with_one_learners_weights() {
    let err = drill("group-kill", "3", "2", kill9);
    assert!(err.contains("learner rank 2"), "{err}");
    assert!(err.contains("the learner group is now ranks [0, 1]"), "{err}");
}

/// SIGSTOP of a rank mid-run: the group waits no longer than --learner-timeout, drops
/// it (and kills it), and ends with one learner's weights.
#[test]
fn a_hung_rank_is_dropped_after_the_timeout_and_the_group_ends_with_one_learners_weights() {
    let err = drill("group-hang", "2", "1", |pid| {
        let _ = Command::new("kill").args(["-STOP", &pid.to_string()]).status();
    });
    assert!(err.contains("learner rank 1"), "{err}");
    assert!(err.contains("the learner group is now ranks [0]"), "{err}");
}

/// With worker processes collecting, a group also trains one learner's weights.
#[test]
fn a_learner_group_with_worker_processes_trains_one_learners_weights() {
    let mut args = group_args("train.learner_shards=2", &["--iterations", "2"]);
    args[1] = "2";
    let (a, b) = (scratch("group-workers-one"), scratch("group-workers-two"));
    let (oka, ea) = finish(start_train(&a, &args));
    args.extend_from_slice(&["--learners", "2"]);
    let (okb, eb) = finish(start_train(&b, &args));
    assert!(oka && okb, "{ea}\n{eb}");
    assert!(weights(&a, 2) == weights(&b, 2), "with 2 workers, 2 learners trained other weights than one");
}

/// A rank started by hand with a bad rank or group size is refused as a usage error.
#[test]
fn a_rank_with_a_bad_rank_or_group_size_is_refused() {
    for (rank, n) in [("0", "2"), ("2", "2"), ("1", "1"), ("1", "17")] {
        let out = skein().args(["learner-rank", "--run", "nobody", "--rank", rank, "--learners", n]).output().unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "--rank {rank} --learners {n}: {err}");
        assert!(err.contains("--rank") || err.contains("--learners"), "{err}");
    }
}

/// A bad --learners is refused before anything runs, naming the flag.
#[test]
fn a_bad_learner_count_is_refused() {
    for bad in ["0", "17", "two"] {
        let dir = scratch(&format!("group-bad-{bad}"));
        let out = skein()
            .args(["train", "--run-dir", dir.to_str().unwrap(), "--learners", bad, "--iterations", "1"])
            .output()
            .unwrap();
        assert_eq!(out.status.code(), Some(2), "--learners {bad}");
        assert!(
            String::from_utf8_lossy(&out.stderr).contains("--learners"),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
    }
    let dir = scratch("group-bad-timeout");
    let out = start_train(&dir, &group_args("train.learner_shards=2", &["--learners", "2", "--learner-timeout", "0s"]))
        .wait_with_output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{err}");
    assert!(err.contains("--learner-timeout"), "{err}");
    assert!(!dir.join("config.toml").exists(), "a refused run wrote into {}", dir.display());
}

/// `skein status` beside a learner group shows each rank: its pid, host, rows per
/// minibatch step and gradient-exchange time.
#[test]
fn status_shows_each_rank_of_a_learner_group() {
    let dir = scratch("group-status");
    let run = format!("group-status-{}", std::process::id());
    let child = start_train(
        &dir,
        &group_args("train.learner_shards=2", &["--iterations", "100000", "--learners", "2", "--run-id", &run]),
    );
    assert!(wait_for(Duration::from_secs(120), || metrics(&dir).len() >= 2), "no iterations in {}", dir.display());
    let out = skein().args(["status", "--run", &run, "--json"]).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let st: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let ranks = st["ranks"].as_array().unwrap_or_else(|| panic!("no ranks in {st}"));
    assert_eq!(ranks.len(), 2, "{st}");
    let rank1 = rank_pid(&run, "1");
    for (k, r) in ranks.iter().enumerate() {
        assert_eq!(r["rank"], k as u64, "{st}");
        // The minibatch of the small config (640 frames) split over 2 shards.
        assert_eq!(r["rows_per_step"], 320.0, "{st}");
        assert!(r["exchange_s"].as_f64().is_some_and(|x| x > 0.0), "{st}");
        assert!(r["host"].as_str().is_some_and(|h| !h.is_empty()), "{st}");
    }
    assert_eq!(ranks[0]["pid"], child.id(), "{st}");
    assert_eq!(ranks[1]["pid"], rank1, "{st}");
    let text = skein().args(["status", "--run", &run]).output().unwrap();
    let text = String::from_utf8_lossy(&text.stdout);
    assert!(text.contains("learner rank 1 pid"), "{text}");
    let _ = Command::new("kill").args(["-INT", &child.id().to_string()]).status();
    let (ok, err) = finish(child);
    assert!(ok, "{err}");
    assert!(!alive(rank1), "rank 1 outlived the run");
}

/// SIGKILL of the leader: its ranks notice within seconds and exit (none is left
/// behind), and `--resume` with a group continues the run to the weights of one learner
/// that was never interrupted.
#[test]
fn ranks_exit_when_the_leader_is_killed_and_the_run_resumes_as_a_group() {
    let one = one_learner("group-resume-one", "train.learner_shards=2", "5");
    let dir = scratch("group-resume");
    let child = start_train(
        &dir,
        &group_args(
            "train.learner_shards=2",
            &["--iterations", "5", "--learners", "2", "--set", "train.checkpoint_every=1"],
        ),
    );
    let rank1 = rank_pid(&learner::run::options::run_id_of(&dir), "1");
    assert!(wait_for(Duration::from_secs(120), || metrics(&dir).len() >= 2), "no iteration 2");
    kill9(child.id());
    let _ = finish(child);
    assert!(wait_for(Duration::from_secs(10), || !alive(rank1)), "rank 1 outlived its leader");
    let resumed = skein()
        .args(["train", "--resume", dir.to_str().unwrap(), "--learners", "2"])
        .stdout(std::process::Stdio::null())
        .output()
        .unwrap();
    assert!(resumed.status.success(), "{}", String::from_utf8_lossy(&resumed.stderr));
    assert!(weights(&dir, 5) == weights(&one, 5), "the resumed group trained other weights than one learner");
}

/// `len` bytes of parameter data from the middle of a checkpoint's `weights.safetensors`
/// (past its header), 4-byte aligned: a pattern that, in a replica's memory, is where
/// that replica holds those parameters.
fn parameter_bytes(weights: &[u8], len: usize) -> Vec<u8> {
    let header = u64::from_le_bytes(weights[..8].try_into().unwrap()) as usize;
    let data = 8 + header;
    let at = (data + (weights.len() - data) / 2) & !3;
    weights[at..at + len].to_vec()
}

/// Flips the lowest mantissa bit of the first f32 at every place `pattern` occurs in the
/// private writable memory of process `pid` (stopped), as a faulty DIMM would: through
/// `/proc/PID/mem`, so the process itself is not changed. Shared-memory mappings (the
/// group's iceoryx2 samples, which the leader reads too) are left alone. Returns how
/// many places it changed.
fn flip_a_bit_where(pid: u32, pattern: &[u8]) -> usize {
    use std::io::{Read, Seek, SeekFrom, Write};
    let maps = std::fs::read_to_string(format!("/proc/{pid}/maps")).expect("the rank's memory map");
    let mut mem = std::fs::OpenOptions::new()
        .read(true)
        .write(true)
        .open(format!("/proc/{pid}/mem"))
        .expect("/proc/PID/mem opens read-write (the drill needs root or ptrace rights over the rank)");
    let mut flipped = 0;
    for line in maps.lines() {
        let mut f = line.split_whitespace();
        let (Some(range), Some(perms)) = (f.next(), f.next()) else { continue };
        if !perms.starts_with("rw") || perms.as_bytes()[3] != b'p' {
            continue;
        }
        let (a, b) = range.split_once('-').unwrap();
        let (a, b) = (u64::from_str_radix(a, 16).unwrap(), u64::from_str_radix(b, 16).unwrap());
        let mut buf = vec![0u8; (b - a) as usize];
        if mem.seek(SeekFrom::Start(a)).is_err() || mem.read_exact(&mut buf).is_err() {
            continue;
        }
        let mut i = 0;
        while let Some(at) = buf[i..].windows(pattern.len()).position(|w| w == pattern) {
            let at = i + at;
            mem.seek(SeekFrom::Start(a + at as u64)).unwrap();
            mem.write_all(&[buf[at] ^ 1]).expect("a write into the rank's memory");
            flipped += 1;
            i = at + pattern.len();
        }
    }
    flipped
}

/// A replica that really diverges: a bit of rank 1's parameters flipped in its memory
/// between two iterations (rank 1 stopped while the leader collects). The group's state
/// hashes disagree after the next iteration, the run stops naming rank 1, before that
/// iteration's checkpoint, and `--resume` from the last one ends with the weights of one
/// learner that was never hit.
#[test]
fn a_replica_whose_memory_is_corrupted_stops_the_group_naming_it_and_the_run_resumes() {
    let one = one_learner("group-diverge-one", "train.learner_shards=2", "6");
    let dir = scratch("group-diverge");
    let child = start_train(
        &dir,
        &group_args(
            "train.learner_shards=2",
            &["--iterations", "6", "--learners", "2", "--learner-timeout", "60s", "--set", "train.checkpoint_every=1"],
        ),
    );
    let rank1 = rank_pid(&learner::run::options::run_id_of(&dir), "1");
    let signal = |sig: &str| {
        let _ = Command::new("kill").args([sig, &rank1.to_string()]).status();
    };
    // After checkpoint k, until the job of iteration k + 1 arrives, rank 1 holds the
    // parameters that checkpoint holds. Stopped in that window, a bit of them is
    // flipped; a rank already at work (the pattern is gone) is let go and tried again.
    let mut hit = None;
    for k in 1..=4 {
        let ck = dir.join(format!("checkpoints/{k:08}/weights.safetensors"));
        if !wait_for(Duration::from_secs(120), || ck.exists() && metrics(&dir).len() as u32 >= k) {
            break;
        }
        signal("-STOP");
        let flipped = flip_a_bit_where(rank1, &parameter_bytes(&weights(&dir, k), 64));
        signal("-CONT");
        if flipped > 0 {
            hit = Some(k);
            break;
        }
    }
    let (ok, err) = finish(child);
    let k = hit.unwrap_or_else(|| panic!("rank 1 never idled between iterations long enough to be hit: {err}"));
    assert!(!ok, "the run went on with a diverged replica: {err}");
    assert!(
        err.contains(&format!("learner rank 1's state after iteration {}", k + 1)) && err.contains("diverged"),
        "{err}"
    );
    assert!(!dir.join(format!("checkpoints/{:08}", k + 1)).exists(), "the diverged iteration was checkpointed");
    assert!(wait_for(Duration::from_secs(10), || !alive(rank1)), "rank 1 outlived the stopped run");
    let resumed = skein()
        .args(["train", "--resume", dir.to_str().unwrap(), "--learners", "2"])
        .stdout(std::process::Stdio::null())
        .output()
        .unwrap();
    assert!(resumed.status.success(), "{}", String::from_utf8_lossy(&resumed.stderr));
    assert!(weights(&dir, 6) == weights(&one, 6), "resumed after the divergence, the group trained other weights");
}
