//! Training as users run it: a learner process and worker processes over iceoryx2, with
//! workers that die, join late, and learners that die. Every test uses its own run
//! directory, hence its own run id and services, so tests run in parallel.

mod common;
use common::*;
use std::time::Duration;

#[test]
fn a_learner_and_two_workers_train_and_both_contribute_frames() {
    let dir = scratch("two");
    let (ok, err) = finish(start_train(&dir, &["--workers", "2", "--iterations", "3"]));
    assert!(ok, "{err}");
    let rows = metrics(&dir);
    assert_eq!(rows.len(), 3, "{err}");
    for r in &rows {
        let by = frames_by_worker(r);
        assert_eq!(by.len(), 2, "row {r}: {err}");
        assert_eq!(by.iter().map(|(_, f)| f).sum::<u64>(), 2560);
    }
    assert!(err.contains("worker 0 joined") && err.contains("worker 1 joined"), "{err}");
    // Zero copy: the workers copy only the u8 adjacency and the two done flags into a
    // chunk, converted to f32 ((T + 1) E N² + 2 T E values; T = 40, E = 64, N = 1);
    // the sim and the policy write everything else in place.
    for r in &rows {
        assert_eq!(r["collector_bytes_copied"].as_u64(), Some(((41 * 64) + 2 * 40 * 64) * 4), "{r}");
        assert!(r["chunk_bytes"].as_u64().unwrap() > 15 * r["collector_bytes_copied"].as_u64().unwrap());
    }
}

#[test]
fn one_worker_and_three_workers_give_the_same_weights() {
    let (a, b) = (scratch("one"), scratch("three"));
    let ca = start_train(&a, &["--workers", "1", "--iterations", "2"]);
    let cb = start_train(&b, &["--workers", "3", "--iterations", "2"]);
    let ((oka, ea), (okb, eb)) = (finish(ca), finish(cb));
    assert!(oka && okb, "{ea}\n{eb}");
    let w =
        |d: &std::path::Path| std::fs::read(d.join("checkpoints/00000002/weights.safetensors")).expect("checkpoint");
    assert!(w(&a) == w(&b), "1 worker and 3 workers trained different weights");
    let (ra, rb) = (metrics(&a), metrics(&b));
    assert_eq!(frames_by_worker(&rb[0]).len(), 3);
    for (x, y) in ra.iter().zip(&rb) {
        assert_eq!(x["policy_loss"], y["policy_loss"]);
        assert_eq!(x["value_loss"], y["value_loss"]);
        // Episode sums arrive in other groupings: equal up to the order of additions.
        let (p, q) = (x["return_mean"].as_f64().unwrap(), y["return_mean"].as_f64().unwrap());
        assert!((p - q).abs() <= 1e-9 * (1.0 + p.abs()), "{p} vs {q}");
    }
}

#[test]
fn a_worker_killed_mid_run_is_replaced_and_the_run_completes() {
    let dir = scratch("kill-worker");
    let child = Watched::new(start_train(&dir, &["--workers", "2", "--iterations", "1000", "--respawn"]));
    let run = learner::run::options::run_id_of(&dir);
    assert!(wait_for(Duration::from_secs(60), || metrics(&dir).len() >= 2), "training never got going");
    let victims = pids_with(&["worker", "--run", &run, "--worker-id", "0"]);
    assert_eq!(victims.len(), 1, "worker 0 of run {run}: {victims:?}");
    kill9(victims[0]);
    let replaced = wait_for(Duration::from_secs(60), || {
        metrics(&dir).last().is_some_and(|r| frames_by_worker(r).iter().any(|(w, _)| *w >= 2))
    });
    child.interrupt();
    let (ok, err) = child.finish();
    assert!(ok, "{err}");
    assert!(replaced, "the replacement never contributed\n{err}");
    assert!(err.contains("worker 0 left"), "{err}");
    assert!(err.contains("in place of one that left"), "{err}");
    // Every iteration trained on exactly one batch's frames: no partial chunk went in.
    for r in metrics(&dir) {
        assert_eq!(frames_by_worker(&r).iter().map(|(_, f)| f).sum::<u64>(), 2560, "{r}");
    }
}

#[test]
fn a_worker_started_by_hand_joins_and_contributes() {
    let dir = scratch("join");
    let child = Watched::new(start_train(&dir, &["--workers", "1", "--iterations", "1000"]));
    let run = learner::run::options::run_id_of(&dir);
    assert!(wait_for(Duration::from_secs(60), || !metrics(&dir).is_empty()), "training never got going");
    let mut extra = skein().args(["worker", "--run", &run]).spawn().expect("worker starts");
    let joined =
        wait_for(Duration::from_secs(60), || metrics(&dir).last().is_some_and(|r| frames_by_worker(r).len() == 2));
    child.interrupt();
    let (ok, err) = child.finish();
    let _ = extra.wait();
    assert!(ok, "{err}");
    assert!(joined, "the hand-started worker did not contribute\n{err}");
    assert_eq!(frames_by_worker(&metrics(&dir)[0]).len(), 1);
}

#[test]
fn workers_exit_when_the_learner_is_killed_and_the_run_resumes() {
    let dir = scratch("kill-learner");
    let child = start_train(&dir, &["--workers", "2", "--iterations", "40", "--set", "train.checkpoint_every=1"]);
    let run = learner::run::options::run_id_of(&dir);
    assert!(wait_for(Duration::from_secs(60), || metrics(&dir).len() >= 2), "training never got going");
    let workers = pids_with(&["worker", "--run", &run]);
    assert_eq!(workers.len(), 2, "{workers:?}");
    kill9(child.id());
    let _ = finish(child);
    assert!(wait_for(Duration::from_secs(5), || workers.iter().all(|&p| !alive(p))), "workers outlived their learner");
    let done = metrics(&dir).len();
    let cmd = skein()
        .args(["train", "--resume", dir.to_str().unwrap(), "--workers", "2", "--iterations", &(done + 2).to_string()])
        .output()
        .expect("resume runs");
    let err = String::from_utf8_lossy(&cmd.stderr);
    assert!(cmd.status.success(), "{err}");
    assert!(err.contains("resuming"), "{err}");
    assert_eq!(metrics(&dir).len(), done + 2, "{err}");
    // The killed session could not say how it ended; the resume records that it died.
    let info: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("run.json")).unwrap()).unwrap();
    let outcomes: Vec<&str> =
        info["sessions"].as_array().unwrap().iter().map(|s| s["outcome"].as_str().unwrap()).collect();
    assert_eq!(outcomes, ["died", "done"], "{info}");
}

#[test]
fn two_runs_at_once_do_not_see_each_other() {
    let (a, b) = (scratch("run-a"), scratch("run-b"));
    let ca = start_train(&a, &["--workers", "2", "--iterations", "3"]);
    let cb = start_train(&b, &["--workers", "1", "--iterations", "3", "--set", "train.seed=99"]);
    let ((oka, ea), (okb, eb)) = (finish(ca), finish(cb));
    assert!(oka && okb, "{ea}\n{eb}");
    for r in metrics(&a) {
        assert_eq!(frames_by_worker(&r).len(), 2, "{r}");
    }
    for r in metrics(&b) {
        assert_eq!(frames_by_worker(&r).len(), 1, "{r}");
    }
    assert!(!ea.contains("refused") && !eb.contains("refused"), "{ea}\n{eb}");
}

#[test]
fn async_mode_trains_with_bounded_policy_lag() {
    let dir = scratch("async");
    let (ok, err) = finish(start_train(
        &dir,
        &["--workers", "2", "--iterations", "4", "--set", "train.mode=\"async\"", "--set", "train.max_policy_lag=2"],
    ));
    assert!(ok, "{err}");
    let rows = metrics(&dir);
    assert_eq!(rows.len(), 4);
    assert!(rows.iter().all(|r| r["policy_lag"].as_u64().unwrap() <= 2), "{rows:?}");
}

/// Async workers collect while the learner trains, but no further ahead than it takes:
/// with updates far longer than a chunk, each worker makes about one chunk per
/// iteration (its first two, then one for each batch it fed), none blocks on a full
/// queue or is given up, and batches are taken a version old (the overlap).
#[test]
fn async_workers_collect_one_chunk_ahead_of_a_slow_learner() {
    let dir = scratch("async-paced");
    let iterations = 6;
    let (ok, err) = finish(start_train(
        &dir,
        &[
            "--workers",
            "2",
            "--iterations",
            &iterations.to_string(),
            "--set",
            "train.mode=\"async\"",
            // Chunks of 10,240 frames, ~0.1 s a worker: longer than the learner's work
            // between publishing weights and gathering again (metrics, progress; tens of
            // ms on a loaded 2-core machine), or each worker's next chunk would be made
            // before the learner looks and replace its one made while training.
            "--set",
            "train.n_envs=512",
            "--set",
            "train.frames_per_batch=20480",
            // Updates of 3 passes over 20,480 frames: ~0.9 s, many chunks' time.
            "--set",
            "mappo.epochs=3",
            "--set",
            "mappo.minibatch_size=2048",
        ],
    ));
    assert!(ok, "{err}");
    assert!(!err.contains("not delivered"), "{err}");
    // Each worker's last line: "skein worker <id>: <n> chunks; <why it stopped>".
    let made: Vec<u64> = err
        .lines()
        .filter(|l| l.contains(" chunks; "))
        .filter_map(|l| l.split("skein worker ").nth(1)?.split(": ").nth(1)?.split(' ').next()?.parse().ok())
        .collect();
    assert_eq!(made.len(), 2, "each worker's last line names its chunks: {err}");
    // At most two unreceipted chunks, and each weights version receipts at most two (a
    // gather that waits for the other worker takes both of a worker's queued chunks):
    // iterations + 2 as a rule, 2 x iterations + 2 at most. Unpaced, ~60 each.
    assert!(made.iter().all(|&n| n <= 2 * iterations + 2), "chunks made {made:?} for {iterations} iterations: {err}");
    let rows = metrics(&dir);
    assert_eq!(rows.len() as u64, iterations);
    assert!(
        rows.iter().skip(1).any(|r| r["policy_lag"].as_u64() == Some(1)),
        "no batch collected while training: {rows:?}"
    );
}

/// Publishes one chunk per header change of `spoils` into `run`'s rollouts, as a foreign
/// process would; the publisher is returned, to be kept until the learner has looked (a
/// sample whose publisher is gone before the learner reads it may be lost: the learner
/// reads only while it gathers).
fn send_foreign_chunks(run: &str, spoils: &[&dyn Fn(&mut shared::wire::RolloutHeader)]) -> Box<dyn std::any::Any> {
    use shared::rollout::ChunkLayout;
    use shared::wire;
    let cfg = shared::config::Config::load(&small_config()).unwrap();
    let node = shared::services::node(&format!("skein-{run}-intruder")).unwrap();
    let services = shared::services::RunServices::open_or_create(&node, run).unwrap();
    let layout = ChunkLayout::for_config(&cfg, 2, 40);
    let publisher = services.rollouts.publisher_builder().initial_max_slice_len(layout.len()).create().unwrap();
    for spoil in spoils {
        let mut h = wire::RolloutHeader {
            magic: wire::MAGIC,
            schema: wire::rollout_schema(&layout),
            run: wire::run_hash(run),
            worker: 4242,
            n_steps: 40,
            n_envs: 2,
            n_agents: layout.n_agents as u32,
            obs_dim: layout.obs_dim as u32,
            act_dim: layout.act_dim as u32,
            payload_len: layout.len() as u64,
            ..Default::default()
        };
        spoil(&mut h);
        let mut s = publisher.loan_slice(layout.len()).unwrap();
        *s.user_header_mut() = h;
        s.send().unwrap();
    }
    Box::new((publisher, services, node))
}

#[test]
fn chunks_with_a_wrong_schema_or_a_lying_size_are_refused() {
    let dir = scratch("foreign");
    let child = Watched::new(start_train(&dir, &["--workers", "1", "--iterations", "1000"]));
    let run = learner::run::options::run_id_of(&dir);
    assert!(wait_for(Duration::from_secs(60), || !metrics(&dir).is_empty()), "training never got going");
    let (schema, size) =
        ("refused a chunk from worker 4242: schema hash", "refused a chunk from worker 4242: header says");
    let intruder = send_foreign_chunks(&run, &[&|h| h.schema ^= 0xdead, &|h| h.n_envs = 1000]);
    let refused = wait_for(Duration::from_secs(60), || child.said(schema) && child.said(size));
    drop(intruder);
    // Training goes on after the refusals.
    let after = metrics(&dir).len();
    let went_on = wait_for(Duration::from_secs(60), || metrics(&dir).len() >= after + 2);
    child.interrupt();
    let (ok, err) = child.finish();
    assert!(ok, "{err}");
    assert!(refused, "{err}");
    assert!(went_on, "no iteration after the refused chunks\n{err}");
    for r in metrics(&dir) {
        assert_eq!(frames_by_worker(&r), vec![(0, 2560)], "{r}");
    }
}

#[test]
fn ctrl_c_stops_every_process_with_a_final_checkpoint() {
    let dir = scratch("ctrl-c");
    let child = start_train(&dir, &["--workers", "2", "--iterations", "200"]);
    let run = learner::run::options::run_id_of(&dir);
    assert!(wait_for(Duration::from_secs(60), || metrics(&dir).len() >= 2), "training never got going");
    let workers = pids_with(&["worker", "--run", &run]);
    let _ = std::process::Command::new("kill").args(["-INT", &child.id().to_string()]).status();
    let (ok, err) = finish(child);
    assert!(ok, "{err}");
    assert!(err.contains("interrupted after iteration"), "{err}");
    let done = metrics(&dir).len();
    assert!(done < 200);
    assert!(dir.join(format!("checkpoints/{done:08}/weights.safetensors")).exists(), "no final checkpoint\n{err}");
    assert!(wait_for(Duration::from_secs(5), || workers.iter().all(|&p| !alive(p))), "workers left behind");
}

#[test]
fn the_machine_file_sets_the_worker_count_and_a_bad_one_is_refused() {
    let dir = scratch("machine");
    let host = std::fs::read_to_string("/proc/sys/kernel/hostname").unwrap().trim().to_string();
    let machines = dir.join("configs/machines");
    std::fs::create_dir_all(&machines).unwrap();
    std::fs::write(machines.join(format!("{host}.toml")), "workers = 1\n").unwrap();
    let run = dir.join("run");
    let cfg = small_config();
    let out = skein()
        .current_dir(&dir)
        .args(["train", "--config", cfg.to_str().unwrap(), "--run-dir", run.to_str().unwrap(), "--iterations", "1"])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{err}");
    assert!(err.contains("1 worker processes"), "{err}");
    assert_eq!(frames_by_worker(&metrics(&run)[0]).len(), 1);
    std::fs::write(machines.join(format!("{host}.toml")), "wrokers = 1\n").unwrap();
    let out = skein()
        .current_dir(&dir)
        .args(["train", "--config", cfg.to_str().unwrap(), "--run-dir", run.to_str().unwrap(), "--iterations", "1"])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(err.contains("is not a machine file") && err.contains("wrokers"), "{err}");
}

#[test]
fn a_stats_reader_attaching_mid_run_sees_every_worker_and_the_iterations() {
    use shared::stats::{IterationStats, WorkerStats};
    let dir = scratch("stats");
    let child = start_train(&dir, &["--workers", "2", "--iterations", "200"]);
    let run = learner::run::options::run_id_of(&dir);
    assert!(wait_for(Duration::from_secs(60), || !metrics(&dir).is_empty()), "training never got going");
    // A reader of the run's `stats` service, as a monitor is: it may attach at any time.
    shared::services::quiet_logs();
    let node = shared::services::node(&format!("skein-test-stats-reader-{}", std::process::id())).unwrap();
    let services = shared::services::RunServices::open_or_create(&node, &run).unwrap();
    let sub = services.stats.subscriber_builder().create().unwrap();
    let run_hash = shared::wire::run_hash(&run);
    let (mut workers, mut iterations, mut live) = (std::collections::BTreeMap::new(), Vec::new(), 0);
    let t = std::time::Instant::now();
    while t.elapsed() < Duration::from_secs(60) && (workers.len() < 2 || iterations.len() < 3 || live == 0) {
        while let Some(s) = sub.receive().unwrap() {
            let r = *s.payload();
            if let Ok(w) = WorkerStats::from_record(&r, run_hash) {
                assert!(r.pid > 0 && !r.host().is_empty());
                workers.insert(r.source, w);
            } else if let Ok(i) = IterationStats::from_record(&r, run_hash) {
                iterations.push(i.row.iteration);
            } else if let Ok(l) = shared::stats::LiveEnv::from_record(&r, run_hash) {
                // A reader besides the learner is attached: the workers stream env 0 of
                // their range.
                assert!(l.env == 0 || l.env == 32, "{l:?}");
                live += 1;
            } else {
                panic!("a record of no known kind on {run}'s stats: {r:?}");
            }
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    kill9(child.id());
    let _ = finish(child);
    assert_eq!(workers.keys().copied().collect::<Vec<_>>(), vec![0, 1], "workers seen: {workers:?}");
    for w in workers.values() {
        assert!(w.chunks >= 1.0 && w.frames_per_s > 0.0 && w.n_envs == 32.0, "{w:?}");
    }
    assert!(iterations.len() >= 3 && iterations.windows(2).all(|p| p[1] > p[0]), "iterations seen: {iterations:?}");
    assert!(live > 0, "no live env was streamed to an attached reader");
}

/// The hung-worker drill: a 2-worker run with `extra` flags and a 2 s worker timeout;
/// worker 1 is stopped (SIGSTOP: as a deadlock or a swapped-out process would leave
/// it) once the run trains, `while_hung(run id)` runs once worker 0 has collected every
/// env alone for 3 iterations, then worker 1 is woken (SIGCONT) and must contribute
/// again; the run is interrupted. Returns the learner's stderr, after checking that
/// every iteration trained on exactly one batch (nothing of an old plan went in) and that
/// every stale chunk the learner counted it also named.
fn hung_worker_drill(name: &str, extra: &[&str], while_hung: impl Fn(&str)) -> String {
    let dir = scratch(name);
    let flags = [&["--workers", "2", "--iterations", "400", "--set", "train.worker_timeout_s=2"][..], extra].concat();
    let child = start_train(&dir, &flags);
    let run = learner::run::options::run_id_of(&dir);
    assert!(wait_for(Duration::from_secs(60), || metrics(&dir).len() >= 2), "training never got going");
    let victim = pids_with(&["worker", "--run", &run, "--worker-id", "1"]);
    assert_eq!(victim.len(), 1, "{victim:?}");
    let signal = |sig: &str| {
        assert!(std::process::Command::new("kill").args([sig, &victim[0].to_string()]).status().unwrap().success())
    };
    signal("-STOP");
    let stopped_at = metrics(&dir).len();
    // Within the timeout and an iteration or two, worker 0 collects every env alone.
    let alone = |r: &serde_json::Value| frames_by_worker(r) == vec![(0, 2560)];
    assert!(
        wait_for(Duration::from_secs(60), || metrics(&dir).iter().skip(stopped_at).filter(|r| alone(r)).count() >= 3),
        "iterations did not go on without the hung worker"
    );
    while_hung(&run);
    signal("-CONT");
    let woken_at = metrics(&dir).len();
    assert!(
        wait_for(Duration::from_secs(60), || metrics(&dir)
            .iter()
            .skip(woken_at)
            .any(|r| frames_by_worker(r).len() == 2)),
        "the woken worker never contributed again"
    );
    let _ = std::process::Command::new("kill").args(["-INT", &child.id().to_string()]).status();
    let (ok, err) = finish(child);
    assert!(ok, "{err}");
    assert!(err.contains("worker 1 is hung") && err.contains("worker 1 is heard of again"), "{err}");
    for r in metrics(&dir) {
        assert_eq!(frames_by_worker(&r).iter().map(|(_, f)| f).sum::<u64>(), 2560, "{r}");
    }
    // Every stale chunk the learner counts it also names, with its worker and the reason.
    let named = err.lines().filter(|l| l.contains("skein train: dropped a stale chunk of worker")).count();
    let counted = err
        .lines()
        .find_map(|l| l.split(" stale chunks dropped").next().filter(|_| l.contains(" stale chunks dropped")))
        .map(|head| head.rsplit(' ').next().unwrap().parse::<usize>().expect("a count of stale chunks"))
        .unwrap_or(0);
    assert_eq!(named, counted, "stale chunks counted but not named (or named but not counted): {err}");
    err
}

/// A hung worker's envs go to the other worker, iterations go on, `skein status` says
/// hung; woken it is heard of again and rejoins with a new plan.
#[test]
fn a_hung_worker_is_dropped_from_the_plan_and_rejoins_when_it_wakes() {
    hung_worker_drill("hung-worker", &[], |run| {
        // The monitor's view: in the node list, silent, so hung.
        let status = || {
            let out = skein().args(["status", "--run", run, "--json"]).output().unwrap();
            String::from_utf8_lossy(&out.stdout).into_owned()
        };
        assert!(
            wait_for(Duration::from_secs(40), || status().contains("\"state\": \"hung\"")),
            "skein status never said hung: {}",
            status()
        );
    });
}

#[test]
fn a_two_worker_run_interrupted_and_resumed_ends_with_the_weights_of_one_that_was_not() {
    let flags = ["--iterations", "8", "--set", "train.checkpoint_every=3"];
    let whole = scratch("resume-whole");
    let (ok, err) = finish(start_train(&whole, &[&["--workers", "2"][..], &flags[..]].concat()));
    assert!(ok, "{err}");
    let weights = |d: &std::path::Path| std::fs::read(d.join("checkpoints/00000008/weights.safetensors")).unwrap();
    let resume = |d: &std::path::Path, workers: &str| {
        let out = skein().args(["train", "--resume", d.to_str().unwrap(), "--workers", workers]).output().unwrap();
        let err = String::from_utf8_lossy(&out.stderr).into_owned();
        assert!(out.status.success(), "{err}");
        assert!(err.contains("the workers take their envs from"), "{err}");
        assert!(!err.contains("holds no envs") && !err.contains("starting afresh"), "{err}");
        err
    };
    // Ctrl-C mid-run: the final checkpoint holds the workers' envs as they stood before
    // the chunk of the next iteration; resumed with another worker count.
    let cut = scratch("resume-cut");
    let child = start_train(&cut, &[&["--workers", "2"][..], &flags[..]].concat());
    assert!(wait_for(Duration::from_secs(60), || metrics(&cut).len() >= 2), "training never got going");
    let _ = std::process::Command::new("kill").args(["-INT", &child.id().to_string()]).status();
    let (ok, err) = finish(child);
    assert!(ok, "{err}");
    assert!(err.contains("interrupted after iteration"), "SIGINT came too late to interrupt: {err}");
    resume(&cut, "3");
    assert!(weights(&cut) == weights(&whole), "interrupted + resumed (3 workers) trained other weights");
    // A run that ended at an iteration and was taken further with one worker.
    let ended = scratch("resume-ended");
    let (ok, err) =
        finish(start_train(&ended, &["--workers", "2", "--iterations", "4", "--set", "train.checkpoint_every=3"]));
    assert!(ok, "{err}");
    let err = skein()
        .args(["train", "--resume", ended.to_str().unwrap(), "--iterations", "8", "--workers", "1"])
        .output()
        .unwrap();
    assert!(err.status.success() && String::from_utf8_lossy(&err.stderr).contains("the workers take their envs"));
    assert!(weights(&ended) == weights(&whole), "stopped at 4 + resumed (1 worker) trained other weights");
    for (a, b) in metrics(&whole).iter().zip(metrics(&ended).iter()) {
        assert_eq!(a["policy_loss"], b["policy_loss"], "iteration {}", a["iteration"]);
    }
}

/// The drill in async mode, where workers collect while the learner trains. A worker
/// stopped mid-chunk finishes that chunk when woken, and the learner refuses it as stale
/// (made under the plan before the re-split, or older than the lag limit); one stopped
/// while its chunks waited in the learner's queue has them dropped at the re-split; one
/// stopped while it waited for weights has none in flight. On a loaded machine the
/// learner may not take a chunk within the publishers' second of retries: then the
/// worker gives it up and says so. Whichever it was, no stale frame is in a batch (the
/// drill checks every iteration's frames), and every stale chunk the learner counts it
/// also names.
#[test]
fn in_async_mode_a_woken_hung_workers_stale_chunks_are_refused_and_counted() {
    let err = hung_worker_drill("hung-async", &["--set", "train.mode=\"async\""], |_| {});
    for l in err.lines().filter(|l| l.contains("dropped a stale chunk of worker 1 ")) {
        assert!(l.contains("made under plan") || l.contains("made with weights"), "{l}");
    }
}

/// A peer in the node list of a 1-worker run that only sends a waiting worker's
/// heartbeat on `stats`, saying it holds what `holds(newest plan epoch)` gives (plan
/// epoch, weights version), as a worker that lost a plan or the weights on the way, or
/// whose collector wedged behind a live heartbeat, would. The run must not stall: the
/// learner sends what it lacks again once, then leaves it out, and the real worker
/// collects every env; nothing of the stalled plans goes into a batch. Returns the
/// learner's stderr.
fn stalled_peer_drill(name: &str, holds: impl Fn(u64) -> (f64, f64)) -> String {
    use shared::stats::WorkerStats;
    let dir = scratch(name);
    let child = start_train(&dir, &["--workers", "1", "--iterations", "400", "--set", "train.worker_timeout_s=2"]);
    let run = learner::run::options::run_id_of(&dir);
    assert!(wait_for(Duration::from_secs(60), || metrics(&dir).len() >= 2), "training never got going");
    let rogue = 5;
    let node = shared::services::node(&shared::wire::worker_node(&run, rogue)).expect("a worker node");
    let services = shared::services::RunServices::open_or_create(&node, &run).expect("the run's services");
    let stats = services.stats.publisher_builder().create().expect("a stats publisher");
    let plans = services.plan.subscriber_builder().create().expect("a plan subscriber");
    let joined_at = metrics(&dir).len();
    let mut epoch = 0;
    let mut heartbeat = || {
        while let Some(p) = plans.receive().expect("plans") {
            epoch = p.payload().epoch;
        }
        let (plan_epoch, weights_version) = holds(epoch);
        let hb = WorkerStats {
            busy: 0.0,
            plan_epoch,
            weights_version,
            done_epoch: -1.0,
            done_version: -1.0,
            sent_unix_s: shared::stats::unix_now_s(),
            ..Default::default()
        };
        stats.send_copy(hb.to_record(shared::wire::run_hash(&run), rogue)).expect("a heartbeat");
    };
    // Heartbeats every 200 ms (a worker sends one a second) while the run goes on.
    let went_on = wait_for(Duration::from_secs(60), || {
        heartbeat();
        std::thread::sleep(Duration::from_millis(200));
        metrics(&dir).len() >= joined_at + 3
    });
    // Left out of the plan, it is idle to `skein status` (it still reports: heartbeats
    // go on while status listens).
    let mut state_of = |id: u32| {
        let mut status = skein().args(["status", "--run", &run, "--json"]).stdout(std::process::Stdio::piped()).spawn();
        let Ok(status) = status.as_mut() else { return "no status".to_string() };
        while status.try_wait().ok().flatten().is_none() {
            heartbeat();
            std::thread::sleep(Duration::from_millis(200));
        }
        let mut out = Vec::new();
        let _ = std::io::Read::read_to_end(status.stdout.as_mut().unwrap(), &mut out);
        let st: serde_json::Value = serde_json::from_slice(&out).unwrap_or_default();
        let w = st["workers"].as_array().and_then(|ws| ws.iter().find(|w| w["id"] == id).cloned());
        w.map_or("unseen".to_string(), |w| w["state"].as_str().unwrap_or("").to_string())
    };
    let mut last = String::new();
    let idle = went_on
        && wait_for(Duration::from_secs(30), || {
            last = state_of(rogue);
            last == "idle"
        });
    let worker0 = state_of(0);
    let _ = std::process::Command::new("kill").args(["-INT", &child.id().to_string()]).status();
    let (ok, err) = finish(child);
    assert!(went_on, "training stalled on a worker that reports but sends no rollouts\n{err}");
    assert!(idle, "skein status never said idle for the left-out worker (it said {last:?})\n{err}");
    assert_eq!(worker0, "alive");
    assert!(ok, "{err}");
    assert!(err.contains(&format!("worker {rogue} joined")), "{err}");
    assert!(err.contains(&format!("worker {rogue} reports but sent no rollouts in")), "{err}");
    assert!(err.contains(&format!("worker {rogue} reports but sent no rollouts again")), "{err}");
    assert!(err.contains("it is out of the plan for 30 s"), "{err}");
    for r in metrics(&dir) {
        assert_eq!(frames_by_worker(&r), vec![(0, 2560)], "{r}");
    }
    err
}

/// A worker that holds no plan (lost on the way) is sent the plan again, as a new epoch.
#[test]
fn a_worker_that_lacks_the_plan_is_sent_it_again_and_then_left_out() {
    let err = stalled_peer_drill("stalled-plan", |_| (-1.0, -1.0));
    assert!(err.contains("it has no plan; sending the plan again"), "{err}");
}

/// A worker that holds the newest plan but no weights is sent the weights again (the
/// plan stays: the other workers' chunks are kept).
#[test]
fn a_worker_that_lacks_the_weights_is_sent_them_again_and_then_left_out() {
    let err = stalled_peer_drill("stalled-weights", |epoch| (epoch as f64, -1.0));
    assert!(err.contains("it has no weights; sending the weights again"), "{err}");
}
