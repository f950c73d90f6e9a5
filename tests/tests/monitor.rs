//! `skein monitor` in a real terminal (tmux) against a real training, and `skein status`.

mod common;
use common::*;
use std::process::Command;
use std::time::Duration;

fn tmux(args: &[&str]) -> std::process::Output {
    Command::new("tmux").args(args).output().expect("tmux is installed (.ci/run installs it)")
}

fn pane(session: &str) -> String {
    String::from_utf8_lossy(&tmux(&["capture-pane", "-p", "-t", session]).stdout).into_owned()
}

/// The iteration the dashboard's header shows.
fn shown_iteration(screen: &str) -> Option<u64> {
    let rest = screen.split("iteration ").nth(1)?;
    rest.split('/').next()?.trim().parse().ok()
}

#[test]
fn the_dashboard_follows_a_training_marks_a_killed_worker_dead_and_quits_on_q() {
    let dir = scratch("monitor");
    let child = start_train(&dir, &["--workers", "2", "--iterations", "400"]);
    let run = learner::run::options::run_id_of(&dir);
    assert!(wait_for(Duration::from_secs(60), || !metrics(&dir).is_empty()), "training never got going");
    let session = format!("skein-test-{}", std::process::id());
    let exe = env!("CARGO_BIN_EXE_skein-e2e");
    let started = tmux(&["new-session", "-d", "-s", &session, "-x", "180", "-y", "50", exe, "monitor", "--run", &run]);
    assert!(started.status.success(), "{}", String::from_utf8_lossy(&started.stderr));
    let alive_rows = |s: &str| s.lines().filter(|l| l.contains("alive")).count();
    // Workers in the node list have rows at once; the header waits for the learner's
    // first iteration record.
    assert!(
        wait_for(Duration::from_secs(20), || {
            let p = pane(&session);
            alive_rows(&p) == 2 && shown_iteration(&p).is_some()
        }),
        "no two live workers and an iteration:\n{}",
        pane(&session)
    );
    let first = shown_iteration(&pane(&session));
    assert!(first.is_some(), "no iteration in the header:\n{}", pane(&session));
    assert!(
        wait_for(Duration::from_secs(30), || shown_iteration(&pane(&session)) > first),
        "the iteration counter did not advance from {first:?}:\n{}",
        pane(&session)
    );
    // `skein status --json` on the live run reports the current iteration.
    let out = skein().args(["status", "--run", &run, "--json"]).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let st: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let done = metrics(&dir).len() as u64;
    let it = st["iteration"].as_u64().expect("an iteration");
    assert!(it + 1 >= done && it <= done + 1, "status says iteration {it}, metrics hold {done} rows");
    assert_eq!(st["workers"].as_array().unwrap().len(), 2, "{st}");
    // Kill a worker: the table marks it dead.
    let workers = pids_with(&["worker", "--run", &run]);
    kill9(workers[0]);
    assert!(
        wait_for(Duration::from_secs(10), || pane(&session).lines().any(|l| l.contains("dead"))),
        "the killed worker is not marked dead:\n{}",
        pane(&session)
    );
    let _ = tmux(&["send-keys", "-t", &session, "q"]);
    assert!(
        wait_for(Duration::from_secs(5), || !tmux(&["has-session", "-t", &session]).status.success()),
        "the monitor did not quit on q"
    );
    kill9(child.id());
    let _ = finish(child);
}

#[test]
fn status_names_the_runs_alive_when_asked_for_a_dead_one() {
    let out = skein().args(["status", "--run", "no-such-run-here"]).output().unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("no training with run id no-such-run-here is alive"), "{err}");
}

/// A run that collects in the learner's own process (`--workers 0`, the reproductions'
/// recipe) starts no worker, and is as visible to `skein status` as any: it is listed as
/// alive, and its iterations are reported.
#[test]
fn status_sees_a_run_that_collects_in_the_learner_process() {
    let run_dir = scratch("status-in-process");
    let run = format!("status-in-process-{}", std::process::id());
    let child = start_train(&run_dir, &["--workers", "0", "--iterations", "100000", "--run-id", &run]);
    assert!(
        wait_for(Duration::from_secs(60), || metrics(&run_dir).len() >= 2),
        "no iterations in {}",
        run_dir.display()
    );
    // Alone or among other tests' runs: named by its id.
    let listed = skein().args(["status", "--run", "no-such-run-here"]).output().unwrap();
    assert!(String::from_utf8_lossy(&listed.stderr).contains(&run), "{}", String::from_utf8_lossy(&listed.stderr));
    let out = skein().args(["status", "--run", &run, "--json"]).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let st: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let it = st["iteration"].as_u64().unwrap_or_else(|| panic!("no iteration in {st}"));
    assert!(it >= 2, "status says iteration {it}");
    assert_eq!(st["workers"], serde_json::json!([]), "{st}");
    let _ = Command::new("kill").args(["-INT", &child.id().to_string()]).status();
    let (ok, err) = finish(child);
    assert!(ok, "{err}");
    // Once it has stopped, it is no longer listed.
    let after = skein().args(["status", "--run", &run]).output().unwrap();
    assert!(!after.status.success(), "{}", String::from_utf8_lossy(&after.stdout));
}

#[test]
fn train_with_monitor_shows_the_dashboard_and_q_stops_the_training_with_a_checkpoint() {
    let dir = scratch("train-monitor");
    let session = format!("skein-test-train-{}", std::process::id());
    let exe = env!("CARGO_BIN_EXE_skein-e2e");
    let cfg = small_config();
    let started = tmux(&[
        "new-session",
        "-d",
        "-s",
        &session,
        "-x",
        "180",
        "-y",
        "50",
        exe,
        "train",
        "--config",
        cfg.to_str().unwrap(),
        "--run-dir",
        dir.to_str().unwrap(),
        "--workers",
        "2",
        "--iterations",
        "100000",
        "--monitor",
    ]);
    assert!(started.status.success(), "{}", String::from_utf8_lossy(&started.stderr));
    assert!(
        wait_for(Duration::from_secs(60), || shown_iteration(&pane(&session)).is_some_and(|i| i >= 2)),
        "the dashboard never showed an iteration:\n{}",
        pane(&session)
    );
    assert!(pane(&session).contains("workers"), "{}", pane(&session));
    let _ = tmux(&["send-keys", "-t", &session, "q"]);
    assert!(
        wait_for(Duration::from_secs(20), || !tmux(&["has-session", "-t", &session]).status.success()),
        "q did not stop the training:\n{}",
        pane(&session)
    );
    let done = metrics(&dir).len();
    assert!((2..100000).contains(&done), "{done} iterations");
    let ckpt = dir.join("checkpoints").join(format!("{done:08}"));
    assert!(ckpt.join("meta.json").is_file(), "no final checkpoint at {}", ckpt.display());
}
