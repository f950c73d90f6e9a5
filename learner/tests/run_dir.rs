//! A newcomer's path through `skein train` and `skein eval`, as a user runs them: what a
//! run directory holds, that it is never mixed up with another run, checkpoint rotation,
//! TensorBoard files, eval defaults and exit statuses.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn skein(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_skein")).args(args).output().expect("skein runs")
}

fn text(b: &[u8]) -> String {
    String::from_utf8_lossy(b).into_owned()
}

fn config(name: &str) -> String {
    format!("{}/../configs/tests/{name}", env!("CARGO_MANIFEST_DIR"))
}

#[path = "support/scratch.rs"]
mod scratch;
use scratch::Scratch;

/// A fresh path under the temp directory (not created), removed when the test passes.
fn temp(name: &str) -> Scratch {
    Scratch::path("run-dir", name)
}

fn read(p: &Path) -> String {
    std::fs::read_to_string(p).unwrap_or_else(|e| panic!("{}: {e}", p.display()))
}

/// Every file under `dir` and its bytes.
fn snapshot(dir: &Path) -> Vec<(PathBuf, Vec<u8>)> {
    let mut out = Vec::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                stack.push(p);
            } else {
                out.push((p.clone(), std::fs::read(&p).unwrap()));
            }
        }
    }
    out.sort();
    out
}

fn checkpoints(dir: &Path) -> Vec<u64> {
    let mut v: Vec<u64> = std::fs::read_dir(dir.join("checkpoints"))
        .unwrap()
        .filter_map(|e| e.ok()?.file_name().to_str()?.parse().ok())
        .collect();
    v.sort();
    v
}

fn train(dir: &Path, cfg: &str, extra: &[&str]) -> Output {
    let mut args = vec!["train", "--config", cfg, "--run-dir", dir.to_str().unwrap(), "--workers", "0"];
    args.extend_from_slice(extra);
    skein(&args)
}

#[test]
fn a_run_directory_explains_itself_refuses_a_second_run_and_resumes() {
    let dir = temp("explains");
    let cfg = config("learn_single.toml");
    let out = train(&dir, &cfg, &["--iterations", "2", "--set", "mappo.epochs=1"]);
    let err = text(&out.stderr);
    assert!(out.status.success(), "{err}");
    assert!(err.contains("seed 7") && err.contains(&format!("run directory {}", dir.display())), "{err}");
    // Not a terminal: one summary line per iteration, and never NaN.
    assert!(err.contains("iteration 1/2:") && err.contains("iteration 2/2:"), "{err}");
    assert!(!err.to_lowercase().contains("nan"), "{err}");

    let command = read(&dir.join("command.txt"));
    assert!(command.contains("train --config") && command.contains("--set mappo.epochs=1"), "{command}");
    let diff = read(&dir.join("config-diff.toml"));
    let diff_keys: toml::Table = toml::from_str(&diff).unwrap();
    assert_eq!(diff_keys["mappo"]["epochs"].as_integer(), Some(1), "{diff}");
    assert_eq!(diff_keys["env"]["max_steps"].as_integer(), Some(40), "{diff}");
    assert!(!diff.contains("gamma"), "unchanged keys stay out:\n{diff}");
    let info: serde_json::Value = serde_json::from_str(&read(&dir.join("run.json"))).unwrap();
    let rev = info["sessions"][0]["git_revision"].as_str().unwrap();
    assert!(rev == "unknown" || rev.trim_end_matches("-dirty").len() == 40, "{info}");
    assert_eq!(info["seed"], 7);
    assert_eq!(info["iterations"], 2);
    assert_eq!(info["sessions"][0]["outcome"], "done");
    assert_eq!(info["sessions"][0]["last_iteration"], 2);
    assert!(info["sessions"][0]["ended"].is_string() && info["sessions"][0]["cores"].as_u64() >= Some(1));
    let log = read(&dir.join("train.log"));
    for want in ["seed 7", "iteration 1/2:", "iteration 2/2:", "2/2 it", "done, 5120 frames"] {
        assert!(log.contains(want), "train.log lacks {want:?}:\n{log}");
    }

    // A new run into it is refused before anything is touched.
    let before = snapshot(&dir);
    let again = train(&dir, &cfg, &["--iterations", "2"]);
    assert_eq!(again.status.code(), Some(2), "{}", text(&again.stderr));
    assert!(text(&again.stderr).contains("--resume"), "{}", text(&again.stderr));
    assert_eq!(snapshot(&dir), before, "a refused run changed the run directory");

    // A resume without --iterations continues to the 2 it was started for: nothing left.
    let nothing = skein(&["train", "--resume", dir.to_str().unwrap(), "--workers", "0"]);
    assert_eq!(nothing.status.code(), Some(2), "{}", text(&nothing.stderr));
    assert!(text(&nothing.stderr).contains("nothing to do"), "{}", text(&nothing.stderr));
    // Without --workers a resume collects as the run's last session did (here in the
    // learner's process, whatever this machine's default).
    let resumed = skein(&["train", "--resume", dir.to_str().unwrap(), "--iterations", "3"]);
    assert!(resumed.status.success(), "{}", text(&resumed.stderr));
    assert!(
        text(&resumed.stderr).contains("0 worker processes, as the run's last session"),
        "{}",
        text(&resumed.stderr)
    );
    let rows = read(&dir.join("metrics.csv")).lines().count();
    assert_eq!(rows, 4, "a header and iterations 1-3");
    let info: serde_json::Value = serde_json::from_str(&read(&dir.join("run.json"))).unwrap();
    let sessions = info["sessions"].as_array().unwrap();
    assert_eq!(sessions.last().unwrap()["first_iteration"], 3);
    assert_eq!(sessions.last().unwrap()["worker_processes"], 0);
    assert_eq!(sessions.last().unwrap()["outcome"], "done");
    // The resume with nothing to do did not count as a session.
    assert_eq!(read(&dir.join("command.txt")).matches("--resume").count(), 1);

    // --force starts over.
    let forced = train(&dir, &cfg, &["--iterations", "1", "--force"]);
    assert!(forced.status.success(), "{}", text(&forced.stderr));
    assert_eq!(read(&dir.join("metrics.csv")).lines().count(), 2);
    assert_eq!(checkpoints(&dir), vec![1]);
}

#[test]
fn rotation_keeps_the_newest_n_and_the_final_checkpoint_and_tensorboard_has_every_iteration() {
    let dir = temp("rotation");
    let out = train(&dir, &config("tiny_team.toml"), &["--iterations", "5", "--set", "train.keep_checkpoints=2"]);
    assert!(out.status.success(), "{}", text(&out.stderr));
    // checkpoint_every = 1: 4 periodic checkpoints of which the newest 2 stay, + the final.
    assert_eq!(checkpoints(&dir), vec![3, 4, 5]);

    let files = learner::run::tensorboard::event_files(&dir).unwrap();
    assert_eq!(files.len(), 1, "{files:?}");
    let events = learner::run::tensorboard::read_events(&files[0]).unwrap();
    assert_eq!(events[0].file_version.as_deref(), Some("brain.Event:2"));
    let steps: Vec<i64> = events.iter().filter(|e| !e.scalars.is_empty()).map(|e| e.step).collect();
    assert_eq!(steps, vec![1, 2, 3, 4, 5]);
    let csv = read(&dir.join("metrics.csv"));
    let header: Vec<&str> = csv.lines().next().unwrap().split(',').collect();
    let last: Vec<&str> = csv.lines().last().unwrap().split(',').collect();
    let value_of = |col: &str| last[header.iter().position(|h| *h == col).unwrap()].parse::<f32>().unwrap();
    let scalars = &events.last().unwrap().scalars;
    for (tag, col) in [
        ("losses/value_loss", "value_loss"),
        ("losses/entropy_holonomic", "entropy_holonomic"),
        ("perf/frames_per_s", "frames_per_s"),
        ("safety/collisions", "collisions"),
        ("perf/frames", "frames"),
    ] {
        let (_, x) = scalars.iter().find(|(t, _)| t == tag).unwrap_or_else(|| panic!("no {tag}: {scalars:?}"));
        assert_eq!(*x, value_of(col), "{tag}");
    }

    // keep_checkpoints = 0 keeps all; a resume writes a second event file that starts a
    // new session at its first iteration.
    let all = temp("rotation-all");
    let out = train(&all, &config("tiny_team.toml"), &["--iterations", "3", "--set", "train.keep_checkpoints=0"]);
    assert!(out.status.success(), "{}", text(&out.stderr));
    assert_eq!(checkpoints(&all), vec![1, 2, 3]);
    std::thread::sleep(std::time::Duration::from_millis(1100));
    let out = skein(&["train", "--resume", all.to_str().unwrap(), "--workers", "0", "--iterations", "4"]);
    assert!(out.status.success(), "{}", text(&out.stderr));
    let files = learner::run::tensorboard::event_files(&all).unwrap();
    assert_eq!(files.len(), 2, "{files:?}");
    let second = learner::run::tensorboard::read_events(&files[1]).unwrap();
    assert!(second.iter().any(|e| e.session_start && e.step == 4), "{second:?}");
}

/// Where Python's tensorboard package is installed, its own reader sees our scalars.
#[test]
fn tensorboards_event_accumulator_reads_the_files_where_it_is_installed() {
    let has = Command::new("python3").args(["-c", "import tensorboard"]).output().is_ok_and(|o| o.status.success());
    if !has {
        eprintln!("SKIPPED: python3 with the tensorboard package is not installed");
        return;
    }
    let dir = temp("accumulator");
    let out = train(&dir, &config("tiny_team.toml"), &["--iterations", "2"]);
    assert!(out.status.success(), "{}", text(&out.stderr));
    let script = "import sys\n\
        from tensorboard.backend.event_processing.event_accumulator import EventAccumulator\n\
        a = EventAccumulator(sys.argv[1]); a.Reload()\n\
        tags = a.Tags()['scalars']\n\
        print(len(tags), [e.step for e in a.Scalars('losses/value_loss')], 'perf/frames_per_s' in tags)\n";
    let py = Command::new("python3").args(["-c", script, dir.to_str().unwrap()]).output().unwrap();
    assert!(py.status.success(), "{}", text(&py.stderr));
    let said = text(&py.stdout);
    let n: usize = said.split_whitespace().next().unwrap().parse().unwrap();
    // No episode finishes in 2 iterations of 20 steps: the charts/ and safety/ means are
    // NaN and left out; the losses/ and perf/ scalars are there.
    assert!(n >= 15, "{said}");
    assert!(said.contains("[1, 2] True"), "{said}");
}

#[test]
fn eval_with_no_flags_works_on_a_run_of_every_test_config() {
    let dir = std::fs::read_dir(format!("{}/../configs/tests", env!("CARGO_MANIFEST_DIR"))).unwrap();
    let mut names: Vec<String> =
        dir.filter_map(|e| e.ok()?.file_name().into_string().ok()).filter(|n| n.ends_with(".toml")).collect();
    names.sort();
    assert!(names.len() >= 2, "{names:?}");
    for name in names {
        let run = temp(&format!("eval-{name}"));
        let out = train(&run, &config(&name), &["--iterations", "1", "--set", "mappo.epochs=1"]);
        assert!(out.status.success(), "{name}: {}", text(&out.stderr));
        let out = skein(&["eval", run.to_str().unwrap()]);
        assert!(out.status.success(), "eval of a {name} run: {}", text(&out.stderr));
        let report: serde_json::Value = serde_json::from_str(&read(
            &std::fs::read_dir(run.join("eval")).unwrap().next().unwrap().unwrap().path().join("metrics.json"),
        ))
        .unwrap();
        let max_steps = toml::from_str::<toml::Table>(&read(&run.join("config.toml"))).unwrap()["env"]["max_steps"]
            .as_integer()
            .unwrap();
        let steps = report["spec"]["steps"].as_i64().unwrap();
        assert_eq!(steps, max_steps.min(100), "{name}: {report}");
        // An explicit --steps above env.max_steps is still refused, as a usage error.
        let over = (max_steps + 1).to_string();
        let out = skein(&["eval", run.to_str().unwrap(), "--steps", &over, "--episodes", "2"]);
        assert_eq!(out.status.code(), Some(2), "{name}: {}", text(&out.stderr));
        assert!(text(&out.stderr).contains("exceeds env.max_steps"), "{}", text(&out.stderr));
    }
}

#[test]
fn exit_statuses_are_2_for_usage_errors_and_1_for_failures_while_running() {
    let taken = temp("exit-taken");
    std::fs::create_dir_all(&taken).unwrap();
    std::fs::write(taken.join("config.toml"), "").unwrap();
    let fresh = temp("exit-fresh");
    let fresh_s = fresh.to_str().unwrap().to_string();
    let huge = "9223372036854775808";
    let tiny = config("tiny_team.toml");
    let bad_toml = std::env::temp_dir().join(format!("skein-exit-{}.toml", std::process::id()));
    std::fs::write(&bad_toml, "[train\nn_envs = 3").unwrap();
    let usage: Vec<Vec<&str>> = vec![
        vec!["train", "--no-such-flag"],
        vec!["train", "--set", "mappo.epochs", "--run-dir", &fresh_s],
        vec!["train", "--set", "mappo.epochs=0", "--run-dir", &fresh_s],
        vec!["train", "--set", "env.no_such_key=1", "--run-dir", &fresh_s],
        vec!["train", "--config", bad_toml.to_str().unwrap(), "--run-dir", &fresh_s],
        vec!["train", "--config", "/no/such/config.toml", "--run-dir", &fresh_s],
        vec!["train", "--iterations", "0", "--run-dir", &fresh_s],
        vec!["train", "--workers", "100000", "--run-dir", &fresh_s],
        vec!["train", "--workers", "2", "--envs-per-worker", "7", "--run-dir", &fresh_s],
        vec!["train", "--workers", "2", "--envs-per-worker", huge, "--run-dir", &fresh_s],
        vec!["train", "--workers", "2", "--envs-per-worker", "0", "--run-dir", &fresh_s],
        vec!["train", "--workers", "0", "--monitor", "--run-dir", &fresh_s],
        // tiny_team has 16 envs: a 17th worker would have none.
        vec!["train", "--config", &tiny, "--workers", "17", "--run-dir", &fresh_s],
        vec!["train", "--workers", "0", "--envs-per-worker", "4", "--run-dir", &fresh_s],
        vec!["train", "--set", "train.worker_timeout_s=1e30", "--run-dir", &fresh_s],
        // (stdout is a pipe here: no terminal for the dashboard)
        vec!["train", "--config", &tiny, "--workers", "1", "--monitor", "--run-dir", &fresh_s],
        vec!["train", "--workers", "0", "--listen", "bogus", "--run-dir", &fresh_s],
        vec!["train", "--resume", &fresh_s, "--envs-per-worker", "4"],
        vec!["train", "--run-dir", taken.to_str().unwrap()],
        vec!["train", "--force"],
        vec!["eval"],
        vec!["eval", "--policy", "greedy", "--episodes", "0"],
        vec!["eval", "--policy", "greedy", "--steps", "101"],
        vec!["eval", "--policy", "greedy", "--episodes", "1", "--name", "../escape"],
        vec!["eval", "--policy", "greedy", "--episodes", "1", "--name", "/tmp/abs"],
        vec!["eval", "--policy", "greedy", "--episodes", "1", "--name", ""],
        vec!["render", "--policy", "random", "--out", "x.bmp"],
        vec!["bench", "sim", "--envs", "0"],
        vec!["ablate", "--schemes", "R9"],
        vec!["bridge", "--run", "r", "--listen", "localhost:7447"],
        vec!["bridge", "--run", "r", "--listen", "tcp/127.0.0.1:0", "--timeout", "1e30"],
    ];
    for args in &usage {
        let out = skein(args);
        assert_eq!(out.status.code(), Some(2), "skein {}: {}", args.join(" "), text(&out.stderr));
        let err = text(&out.stderr);
        assert!(!err.contains("panicked"), "skein {}: {err}", args.join(" "));
        assert!(!fresh.exists(), "skein {} created the run directory", args.join(" "));
    }
    let failures: Vec<Vec<&str>> = vec![
        vec!["status", "--run", "no-such-run-anywhere"],
        vec!["eval", "/no/such/run"],
        vec!["report", "/no/such/run"],
        vec!["bridge", "--run", "no-such-run-anywhere", "--listen", "tcp/127.0.0.1:0", "--timeout", "0.5"],
    ];
    for args in &failures {
        let out = skein(args);
        assert_eq!(out.status.code(), Some(1), "skein {}: {}", args.join(" "), text(&out.stderr));
    }
    let help = text(&skein(&["--help"]).stdout);
    assert!(help.contains("Exit status") && help.contains("2  a usage error"), "{help}");
    let _ = std::fs::remove_file(&bad_toml);
}

#[test]
fn an_interrupted_run_keeps_its_real_position_and_says_how_it_ended() {
    let dir = temp("interrupted");
    let mut child = Command::new(env!("CARGO_BIN_EXE_skein"))
        .args(["train", "--config", &config("tiny_team.toml"), "--workers", "0", "--iterations", "100000"])
        .args(["--run-dir", dir.to_str().unwrap(), "--set", "train.keep_checkpoints=2"])
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let rows = || std::fs::read_to_string(dir.join("metrics.csv")).map_or(0, |t| t.lines().count().saturating_sub(1));
    let t = std::time::Instant::now();
    while rows() < 3 && t.elapsed() < std::time::Duration::from_secs(120) {
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
    let status = Command::new("kill").args(["-INT", &child.id().to_string()]).status().unwrap();
    assert!(status.success());
    assert!(child.wait().unwrap().success());
    let done = rows() as u64;
    assert!(done >= 3, "{done} rows");
    let info: serde_json::Value = serde_json::from_str(&read(&dir.join("run.json"))).unwrap();
    assert_eq!(info["iterations"], 100000);
    assert_eq!(info["sessions"][0]["outcome"], "interrupted");
    assert_eq!(info["sessions"][0]["last_iteration"], done);
    let log = read(&dir.join("train.log"));
    // The bar's final state is the iteration reached, not the end of the run.
    assert!(log.contains(&format!("\n{done}/100000 it ")), "{log}");
    assert!(!log.contains("100000/100000"), "{log}");
    assert!(log.contains(&format!("interrupted after iteration {done}")), "{log}");
    // Rotation kept 2 periodic checkpoints, and the last completed iteration is one.
    let ckpts = checkpoints(&dir);
    assert_eq!(*ckpts.last().unwrap(), done, "{ckpts:?}");
    assert!(ckpts.len() <= 3, "{ckpts:?}");
}

/// A session that fails mid-run (here a checkpoint that cannot be written: its folder
/// was replaced by a file, as a full disk would fail it) records the iterations it
/// finished, names what failed, and leaves no half-written checkpoint.
#[test]
fn a_failed_session_records_the_iterations_it_finished() {
    let dir = temp("failed");
    let mut child = Command::new(env!("CARGO_BIN_EXE_skein"))
        .args(["train", "--config", &config("tiny_team.toml"), "--workers", "0", "--iterations", "100000"])
        .args(["--run-dir", dir.to_str().unwrap(), "--set", "train.checkpoint_every=1"])
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    wait_rows(&dir, 2);
    let blocker = dir.join("blocker");
    std::fs::write(&blocker, "not a folder").unwrap();
    std::fs::rename(dir.join("checkpoints"), dir.join("checkpoints.moved")).unwrap();
    // The learner may make the folder again between the two renames: then once more.
    for _ in 0..10 {
        if std::fs::rename(&blocker, dir.join("checkpoints")).is_ok() {
            break;
        }
        let _ = std::fs::remove_dir_all(dir.join("checkpoints"));
    }
    assert!(dir.join("checkpoints").is_file(), "the checkpoints folder could not be replaced");
    let status = child.wait().unwrap();
    let mut err = String::new();
    std::io::Read::read_to_string(&mut child.stderr.take().unwrap(), &mut err).unwrap();
    assert_eq!(status.code(), Some(1), "{err}");
    // (Where the save stood when its folder went decides which file the error names.)
    assert!(err.contains(&format!("{}/checkpoints", dir.display())), "the error names the path: {err}");
    let info: serde_json::Value = serde_json::from_str(&read(&dir.join("run.json"))).unwrap();
    assert_eq!(info["sessions"][0]["outcome"], "failed", "{info}");
    assert_eq!(info["sessions"][0]["last_iteration"].as_u64(), Some(rows_of(&dir) as u64), "{info}");
}

fn wait_rows(dir: &Path, n: usize) {
    let rows = || std::fs::read_to_string(dir.join("metrics.csv")).map_or(0, |t| t.lines().count().saturating_sub(1));
    let t = std::time::Instant::now();
    while rows() < n && t.elapsed() < std::time::Duration::from_secs(120) {
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
    assert!(rows() >= n, "no {n} metrics rows in {}", dir.display());
}

fn signal(child: &std::process::Child, sig: &str) {
    assert!(Command::new("kill").args([sig, &child.id().to_string()]).status().unwrap().success());
}

#[test]
fn a_second_start_on_a_running_runs_directory_is_refused_before_it_writes_a_byte() {
    let dir = temp("locked");
    let mut running = Command::new(env!("CARGO_BIN_EXE_skein"))
        .args(["train", "--config", &config("tiny_team.toml"), "--workers", "0", "--iterations", "100000"])
        .args(["--run-dir", dir.to_str().unwrap()])
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    wait_rows(&dir, 1);
    // Frozen, so that its own writes do not change the files while we compare them.
    signal(&running, "-STOP");
    std::thread::sleep(std::time::Duration::from_millis(200));
    let before = snapshot(&dir);
    let d = dir.to_str().unwrap();
    for args in [
        vec!["train", "--resume", d, "--workers", "0"],
        vec!["train", "--run-dir", d, "--workers", "0", "--config", &config("tiny_team.toml")],
        vec!["train", "--run-dir", d, "--workers", "0", "--force", "--config", &config("tiny_team.toml")],
    ] {
        let out = skein(&args);
        let err = text(&out.stderr);
        assert!(!out.status.success(), "{args:?}: {err}");
        assert!(!err.contains("panicked"), "{err}");
        assert_eq!(snapshot(&dir), before, "{args:?} changed the running run's files");
    }
    let out = skein(&["train", "--resume", d, "--workers", "0"]);
    assert!(text(&out.stderr).contains(&format!("pid {}", running.id())), "{}", text(&out.stderr));
    signal(&running, "-CONT");
    signal(&running, "-INT");
    assert!(running.wait().unwrap().success());
    // Once it has stopped, the lock is free: the run resumes.
    let out = skein(&["train", "--resume", d, "--workers", "0", "--iterations", &(rows_of(&dir) + 1).to_string()]);
    assert!(out.status.success(), "{}", text(&out.stderr));
}

fn rows_of(dir: &Path) -> usize {
    read(&dir.join("metrics.csv")).lines().count() - 1
}

#[test]
fn default_run_directories_of_runs_started_together_differ_and_both_finish() {
    let cwd = temp("default-dirs");
    std::fs::create_dir_all(&cwd).unwrap();
    let start = || {
        Command::new(env!("CARGO_BIN_EXE_skein"))
            .args(["train", "--config", &config("tiny_team.toml"), "--workers", "0", "--iterations", "1"])
            .current_dir(&cwd)
            .output()
    };
    let (a, b) = std::thread::scope(|s| {
        let a = s.spawn(start);
        let b = s.spawn(start);
        (a.join().unwrap().unwrap(), b.join().unwrap().unwrap())
    });
    assert!(a.status.success() && b.status.success(), "{}\n{}", text(&a.stderr), text(&b.stderr));
    let runs: Vec<PathBuf> = std::fs::read_dir(cwd.join("runs")).unwrap().map(|e| e.unwrap().path()).collect();
    assert_eq!(runs.len(), 2, "{runs:?}");
    for r in &runs {
        assert_eq!(rows_of(r), 1, "{}", r.display());
    }
}

#[test]
fn a_run_id_that_a_live_run_uses_is_refused_with_how_to_pick_another() {
    let (scratch_a, scratch_b) = (temp("clash-a"), temp("clash-b"));
    let (a, b) = (scratch_a.join("exp").join("run1"), scratch_b.join("exp").join("run1"));
    let mut first = Command::new(env!("CARGO_BIN_EXE_skein"))
        .args(["train", "--config", &config("tiny_team.toml"), "--workers", "1", "--iterations", "100000"])
        .args(["--run-dir", a.to_str().unwrap()])
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    wait_rows(&a, 1);
    let second = skein(&[
        "train",
        "--config",
        &config("tiny_team.toml"),
        "--workers",
        "1",
        "--iterations",
        "1",
        "--run-dir",
        b.to_str().unwrap(),
    ]);
    let err = text(&second.stderr);
    assert_eq!(second.status.code(), Some(2), "{err}");
    assert!(err.contains("run id exp-run1 is taken") && err.contains("--run-id"), "{err}");
    assert!(!b.exists(), "the refused run left {}", b.display());
    // With an id of its own it trains beside the first.
    let own = skein(&[
        "train",
        "--config",
        &config("tiny_team.toml"),
        "--workers",
        "1",
        "--iterations",
        "1",
        "--run-dir",
        b.to_str().unwrap(),
        "--run-id",
        &format!("clash-b-{}", std::process::id()),
    ]);
    assert!(own.status.success(), "{}", text(&own.stderr));
    let info: serde_json::Value = serde_json::from_str(&read(&b.join("run.json"))).unwrap();
    assert_eq!(info["run_id"], format!("clash-b-{}", std::process::id()));
    // --force on it without an id of its own is refused before it deletes anything.
    let args = ["train", "--config", &config("tiny_team.toml"), "--workers", "1", "--iterations", "1"];
    let forced = skein(&[&args[..], &["--run-dir", b.to_str().unwrap(), "--force"]].concat());
    assert_eq!(forced.status.code(), Some(2), "{}", text(&forced.stderr));
    assert!(b.join("run.json").is_file() && b.join("metrics.csv").is_file(), "--force deleted the run it refused");
    signal(&first, "-INT");
    assert!(first.wait().unwrap().success());
    let bad = skein(&["train", "--run-id", "a/b", "--iterations", "1"]);
    assert_eq!(bad.status.code(), Some(2), "{}", text(&bad.stderr));
}

#[test]
fn a_run_whose_shared_memory_does_not_fit_is_refused_before_any_process_starts() {
    let run = temp("shm-too-big");
    let run_s = run.to_str().unwrap();
    // 1e6 envs x 1000 steps: a chunk of over a TiB per rollout sample.
    let huge = ["--set", "train.n_envs=1000000", "--set", "train.frames_per_batch=1000000000"];
    let out = skein(&[&["train", "--workers", "2", "--run-dir", run_s][..], &huge[..]].concat());
    let err = text(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{err}");
    assert!(err.contains("into shared memory") && err.contains("/dev/shm"), "{err}");
    assert!(err.contains("500000 of train.n_envs = 1000000 envs x 1000 steps"), "{err}");
    assert!(!err.contains("panicked") && !err.contains("UnableToCreateDataSegment"), "{err}");
    assert!(!run.exists(), "the refused run created its directory");
    // Past what an iteration's frames are counted in (u32): refused by the config, never
    // wrapped, whether workers or the learner's process collect.
    let absurd = ["--set", "train.n_envs=1000000", "--set", "train.frames_per_batch=9000000000000000000"];
    for workers in ["1", "0"] {
        let out = skein(&[&["train", "--workers", workers, "--run-dir", run_s][..], &absurd[..]].concat());
        let err = text(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{err}");
        assert!(err.contains("train.frames_per_batch = 9000000000000000000: must be <= 4294967295"), "{err}");
        assert!(!run.exists());
    }
}
