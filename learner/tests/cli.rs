//! The `skein` binary as a user runs it: config commands and the simulator benchmark.

use std::process::{Command, Output};

fn skein(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_skein")).args(args).output().expect("skein runs")
}

fn text(b: &[u8]) -> String {
    String::from_utf8_lossy(b).into_owned()
}

#[path = "support/scratch.rs"]
mod scratch;
use scratch::Scratch;

/// `body` as `config.toml` in a fresh directory (removed when the test passes): the
/// directory and the file's path.
fn temp_file(name: &str, body: &str) -> (Scratch, std::path::PathBuf) {
    let dir = Scratch::dir("cli", name);
    let p = dir.join("config.toml");
    std::fs::write(&p, body).unwrap();
    (dir, p)
}

#[test]
fn config_show_prints_the_embedded_paper_config_which_checks_valid() {
    let out = skein(&["config", "show"]);
    assert!(out.status.success(), "{}", text(&out.stderr));
    let shown = text(&out.stdout);
    assert!(shown.contains("n_rays = 16") && shown.contains("scheme = \"R4\"") && shown.contains("filter = \"paper\""));
    let (_dir, f) = temp_file("show", &shown);
    let check = skein(&["config", "check", f.to_str().unwrap()]);
    assert!(check.status.success(), "{}", text(&check.stderr));
    assert!(text(&check.stdout).contains("valid"));
}

#[test]
fn config_check_prints_every_error_and_exits_1() {
    let (_dir, f) = temp_file("bad", "[env.sensing]\nn_rays = 0\n[env.comm]\ncomm_dim = 0\n");
    let out = skein(&["config", "check", f.to_str().unwrap()]);
    assert_eq!(out.status.code(), Some(1));
    let err = text(&out.stderr);
    assert!(err.contains("env.sensing.n_rays = 0: must be >= 1"), "{err}");
    assert!(err.contains("env.comm.comm_dim = 0: must be >= 1"), "{err}");
}

#[test]
fn config_check_of_a_missing_file_names_it() {
    let out = skein(&["config", "check", "/nonexistent/skein.toml"]);
    assert_eq!(out.status.code(), Some(2));
    assert!(text(&out.stderr).contains("cannot read config /nonexistent/skein.toml"));
}

#[test]
fn config_show_of_a_partial_file_resolves_the_rest_from_the_paper() {
    let (_dir, f) = temp_file("partial", "[env.safety]\nfilter = \"braking\"\n");
    let out = skein(&["config", "show", f.to_str().unwrap()]);
    assert!(out.status.success());
    let s = text(&out.stdout);
    assert!(s.contains("filter = \"braking\"") && s.contains("comm_radius = 4.5"), "{s}");
}

/// `config show FILE` says, before the TOML, which keys differ from the paper config,
/// with the paper's value and the file's comment on each; the output stays valid TOML.
#[test]
fn config_show_explains_every_key_that_differs_from_the_paper() {
    let printed = concat!(env!("CARGO_MANIFEST_DIR"), "/../configs/paper-printed.toml");
    let out = skein(&["config", "show", printed]);
    assert!(out.status.success(), "{}", text(&out.stderr));
    let s = text(&out.stdout);
    for (key, paper) in [
        ("env.dynamics = \"paper\"", "(paper: \"vmas\"): the printed equations"),
        ("env.agents.v_scale_holonomic = 4.0", "(paper: 0.4): the UAV's terminal speed on the printed equation"),
        ("env.agents.v_scale_diff_drive = 1.0", "(paper: 0.8)"),
        ("model.critic_output = \"per_agent\"", "(paper: \"shared\"): one value per agent"),
    ] {
        assert!(s.contains(&format!("#   {key} {paper}")), "{key}: {s}");
    }
    assert!(s.contains("4 keys differ"), "{s}");
    // A key that restates the paper's value is not listed as differing.
    let vmas = concat!(env!("CARGO_MANIFEST_DIR"), "/../configs/paper-vmas.toml");
    let s = text(&skein(&["config", "show", vmas]).stdout);
    assert!(s.contains("1 key differs") && s.contains("#   train.precision = \"f32\" (paper: \"bf16\")"), "{s}");
    // A key without a comment says so; the whole output reads back as the same config.
    let (_dir, f) = temp_file("uncommented", "[env.comm]\ncomm_radius = 6.0\n");
    let out = skein(&["config", "show", f.to_str().unwrap()]);
    let s = text(&out.stdout);
    assert!(s.contains("#   env.comm.comm_radius = 6.0 (paper: 4.5): (no comment in the file)"), "{s}");
    let (_dir2, g) = temp_file("shown", &s);
    assert!(skein(&["config", "check", g.to_str().unwrap()]).status.success());
}

#[test]
fn bench_sim_prints_one_json_object_with_the_promised_fields() {
    let out = skein(&["bench", "sim", "--envs", "16", "--steps", "20", "--repeats", "1", "--threads", "2", "--json"]);
    assert!(out.status.success(), "{}", text(&out.stderr));
    let v: serde_json::Value = serde_json::from_str(text(&out.stdout).trim()).expect("one JSON object");
    assert_eq!(v["n_envs"], 16);
    assert_eq!(v["threads"], 2);
    for k in ["env_steps_per_s", "ns_per_env_step_1thread"] {
        assert!(v[k].as_f64().is_some_and(|x| x > 0.0), "{k}: {}", v[k]);
    }
}

#[test]
fn bench_sim_refuses_zero_envs() {
    let out = skein(&["bench", "sim", "--envs", "0"]);
    assert!(!out.status.success());
    assert!(text(&out.stderr).contains("--envs must be >= 1"));
}

#[test]
fn train_writes_the_resolved_config_and_one_metrics_row_per_iteration() {
    let dir = Scratch::path("cli", "train");
    let config = concat!(env!("CARGO_MANIFEST_DIR"), "/../configs/tests/learn_single.toml");
    let out = skein(&[
        "train",
        "--config",
        config,
        "--iterations",
        "2",
        "--set",
        "mappo.epochs=1",
        "--set",
        "env.safety.filter=braking",
        "--run-dir",
        dir.to_str().unwrap(),
    ]);
    assert!(out.status.success(), "{}", text(&out.stderr));
    assert!(text(&out.stderr).contains("parameters"), "parameter counts are printed at start");
    let resolved = std::fs::read_to_string(dir.join("config.toml")).unwrap();
    assert!(resolved.contains("filter = \"braking\"") && resolved.contains("epochs = 1"));
    let csv = std::fs::read_to_string(dir.join("metrics.csv")).unwrap();
    let lines: Vec<&str> = csv.lines().collect();
    assert_eq!(lines.len(), 3, "a header and two rows:\n{csv}");
    for field in [
        "iteration",
        "frames_per_s",
        "return_mean",
        "entropy_holonomic",
        "clip_fraction",
        "approx_kl",
        "explained_variance",
    ] {
        assert!(lines[0].split(',').any(|h| h == field), "metrics.csv lacks {field}");
    }
    let jsonl = std::fs::read_to_string(dir.join("metrics.jsonl")).unwrap();
    let rows: Vec<serde_json::Value> = jsonl.lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    assert_eq!(rows.len(), 2);
    assert_eq!(rows[1]["iteration"], 2);
    assert_eq!(rows[1]["frames"], 2 * 2560);
    assert!(dir.join("checkpoints").is_dir());
}

#[test]
fn train_refuses_a_malformed_set_and_a_bad_value() {
    let out = skein(&["train", "--set", "mappo.epochs", "--iterations", "1"]);
    assert_eq!(out.status.code(), Some(2));
    assert!(text(&out.stderr).contains("expected key.path=value"), "{}", text(&out.stderr));
    let out = skein(&["train", "--set", "mappo.epochs=0", "--iterations", "1"]);
    assert!(text(&out.stderr).contains("mappo.epochs = 0: must be >= 1"), "{}", text(&out.stderr));
}

/// A batch far larger than the machine's memory (26 TB of learner memory here) is
/// refused before anything is allocated or written, naming the sizes: without the check
/// the kernel kills the run mid-iteration or an allocation aborts it, saying nothing.
#[test]
fn train_refuses_a_batch_larger_than_the_memory_up_front() {
    let dir = Scratch::dir("cli", "ram-preflight");
    let run = dir.join("run");
    let out = skein(&[
        "train",
        "--workers",
        "0",
        "--set",
        "train.n_envs=1000000",
        "--set",
        "train.frames_per_batch=4000000000",
        "--run-dir",
        run.to_str().unwrap(),
    ]);
    let err = text(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{err}");
    assert!(err.contains("the run needs about") && err.contains("available ("), "{err}");
    assert!(err.contains("train.n_envs = 1000000 envs x 4000 steps"), "{err}");
    assert!(!run.exists(), "the refused run left {}", run.display());
}

#[test]
fn bridge_and_remote_workers_refuse_bad_endpoints_and_say_when_no_run_is_there() {
    let out = skein(&["bridge", "--run", "r", "--listen", "localhost:7447"]);
    assert_eq!(out.status.code(), Some(2));
    assert!(text(&out.stderr).contains("expected tls/HOST:PORT"), "{}", text(&out.stderr));
    let out = skein(&["worker", "--run", "r", "--remote", "tcp/host:99999"]);
    assert_eq!(out.status.code(), Some(2));
    assert!(text(&out.stderr).contains("port from 0 to 65535"), "{}", text(&out.stderr));
    // Plain TCP off loopback, and TLS without credentials, are usage errors naming the fix.
    let out = skein(&["worker", "--run", "r", "--remote", "tcp/10.1.2.3:7447"]);
    assert_eq!(out.status.code(), Some(2));
    assert!(text(&out.stderr).contains("tls/10.1.2.3:7447") && text(&out.stderr).contains("--insecure"));
    let out = skein(&["worker", "--run", "r", "--remote", "tls/10.1.2.3:7447"]);
    assert_eq!(out.status.code(), Some(2));
    assert!(text(&out.stderr).contains("--tls-dir"), "{}", text(&out.stderr));
    // A key others can read is refused, naming the fix; so is a directory without one.
    let (dir, _) = temp_file("tls", "");
    let creds = dir.join("creds");
    std::fs::create_dir_all(&creds).unwrap();
    for f in ["ca.pem", "host.pem", "host.key"] {
        std::fs::write(creds.join(f), "-----BEGIN-----\n").unwrap();
    }
    std::fs::set_permissions(creds.join("host.key"), std::os::unix::fs::PermissionsExt::from_mode(0o644)).unwrap();
    let c = creds.to_str().unwrap();
    let out = skein(&["worker", "--run", "r", "--remote", "tls/10.1.2.3:7447", "--tls-dir", c]);
    assert_eq!(out.status.code(), Some(1), "{}", text(&out.stderr));
    assert!(text(&out.stderr).contains("chmod 600") && text(&out.stderr).contains("0644"), "{}", text(&out.stderr));
    std::fs::remove_file(creds.join("host.key")).unwrap();
    let out = skein(&["worker", "--run", "r", "--remote", "tls/10.1.2.3:7447", "--tls-dir", c]);
    assert!(text(&out.stderr).contains("host.key"), "{}", text(&out.stderr));
    // `skein train` refuses plain TCP off loopback before it takes the run directory.
    let run_dir = dir.join("run");
    let out = skein(&["train", "--listen", "tcp/0.0.0.0:7447", "--run-dir", run_dir.to_str().unwrap()]);
    assert_eq!(out.status.code(), Some(2), "{}", text(&out.stderr));
    assert!(text(&out.stderr).contains("--insecure"), "{}", text(&out.stderr));
    assert!(!run_dir.exists(), "a refused run took its directory");
    // Credentials are issued only from a run's CA.
    let out = skein(&["credentials", "--run-dir", run_dir.to_str().unwrap(), "--out", dir.join("w").to_str().unwrap()]);
    assert_eq!(out.status.code(), Some(1), "{}", text(&out.stderr));
    assert!(text(&out.stderr).contains("has no CA key"), "{}", text(&out.stderr));
    let out = skein(&["worker", "--run", "r", "--tls-dir", "/tmp"]);
    assert_eq!(out.status.code(), Some(2));
    assert!(text(&out.stderr).contains("go with --remote"), "{}", text(&out.stderr));
    let out = skein(&["bridge", "--run", "a/b", "--connect", "tcp/127.0.0.1:7447"]);
    assert!(text(&out.stderr).contains("cannot be part of a Zenoh key"), "{}", text(&out.stderr));
    // Neither side given: clap's usage error.
    let out = skein(&["bridge", "--run", "r"]);
    assert_eq!(out.status.code(), Some(2));
    assert!(text(&out.stderr).contains("--listen"), "{}", text(&out.stderr));
    // No training of that id on this host (nor, for a worker host, a learner here).
    let run = format!("no-such-run-{}", std::process::id());
    let out = skein(&["bridge", "--run", &run, "--listen", "tcp/127.0.0.1:0", "--timeout", "0.5"]);
    // A failure while running (no such run alive), not a usage error.
    assert_eq!(out.status.code(), Some(1));
    assert!(
        text(&out.stderr).contains(&format!("no training with run id {run} is running here")),
        "{}",
        text(&out.stderr)
    );
}

#[test]
fn a_set_is_blamed_for_its_own_mistakes_and_a_config_file_has_a_size_limit() {
    let tiny = concat!(env!("CARGO_MANIFEST_DIR"), "/../configs/tests/tiny_team.toml");
    let out = skein(&["train", "--config", tiny, "--set", "env.foo=1", "--iterations", "1"]);
    assert_eq!(out.status.code(), Some(2));
    let err = text(&out.stderr);
    assert!(
        err.contains("--set env.foo=1: env.foo: unknown field") && !err.contains("tiny_team.toml: env.foo"),
        "{err}"
    );
    let out = skein(&["train", "--config", tiny, "--set", "mappo.epochs=0", "--iterations", "1"]);
    assert!(text(&out.stderr).contains("with --set mappo.epochs=0"), "{}", text(&out.stderr));
    let t = std::time::Instant::now();
    let out = skein(&["config", "check", "/dev/zero"]);
    assert!(!out.status.success() && text(&out.stderr).contains("larger than 1048576 bytes"), "{}", text(&out.stderr));
    assert!(t.elapsed() < std::time::Duration::from_secs(10));
}

/// `-q` keeps the terminal to warnings and errors while train.log still gets every line;
/// without it the same lines reach the terminal.
#[test]
fn quiet_training_says_nothing_on_the_terminal_but_its_log_has_every_line() {
    let dir = Scratch::path("cli", "quiet");
    let config = concat!(env!("CARGO_MANIFEST_DIR"), "/../configs/tests/tiny_team.toml");
    let d = dir.to_str().unwrap();
    let out = skein(&["-q", "train", "--config", config, "--workers", "0", "--iterations", "1", "--run-dir", d]);
    assert!(out.status.success(), "{}", text(&out.stderr));
    let terminal = text(&out.stderr);
    assert!(!terminal.contains("skein train:"), "-q printed info lines: {terminal}");
    let log = std::fs::read_to_string(dir.join("train.log")).unwrap();
    assert!(log.contains("skein train: done"), "{log}");
    assert!(log.contains("iteration 1/1"), "{log}");
    let loud = skein(&["train", "--config", config, "--workers", "0", "--iterations", "1", "--run-dir", d, "--force"]);
    assert!(loud.status.success(), "{}", text(&loud.stderr));
    assert!(text(&loud.stderr).contains("skein train: done"), "{}", text(&loud.stderr));
}

/// `train.precision = "bf16"` where oneDNN is not available (forced with SKEIN_NO_ONEDNN)
/// says so once and trains exactly as f32 does: the same weights, byte for byte.
#[test]
fn bf16_without_onednn_falls_back_to_f32_results_with_a_notice() {
    let dir = Scratch::path("cli", "fallback");
    let config = concat!(env!("CARGO_MANIFEST_DIR"), "/../configs/tests/tiny_team.toml");
    let train = |name: &str, precision: &str| {
        let d = dir.join(name);
        let set = format!("train.precision=\"{precision}\"");
        let out = Command::new(env!("CARGO_BIN_EXE_skein"))
            .args(["train", "--config", config, "--set", &set, "--workers", "0", "--iterations", "2"])
            .args(["--run-dir", d.to_str().unwrap()])
            .env("SKEIN_NO_ONEDNN", "1")
            .output()
            .expect("skein runs");
        assert!(out.status.success(), "{}", text(&out.stderr));
        (std::fs::read(d.join("checkpoints/00000002/weights.safetensors")).unwrap(), text(&out.stderr))
    };
    let (w32, quiet) = train("f32", "f32");
    let (w16, notice) = train("bf16", "bf16");
    assert!(!quiet.contains("train.precision"), "{quiet}");
    assert_eq!(notice.matches("train.precision = \"bf16\"").count(), 1, "{notice}");
    assert!(notice.contains("SKEIN_NO_ONEDNN is set; the products run in f32"), "{notice}");
    assert!(w16 == w32, "the fallback's weights differ from f32's");
}

/// A run with worker processes tells of the bf16 fallback once, not once per process:
/// the learner warns, and the workers it starts on its machine (same CPU, same library)
/// log it at debug level only.
#[test]
fn the_bf16_fallback_notice_is_shown_once_per_run_with_workers() {
    let dir = Scratch::path("cli", "fallback-workers");
    let config = concat!(env!("CARGO_MANIFEST_DIR"), "/../configs/tests/tiny_team.toml");
    let out = Command::new(env!("CARGO_BIN_EXE_skein"))
        .args(["train", "--config", config, "--set", "train.precision=\"bf16\"", "--workers", "2"])
        .args(["--iterations", "1", "--run-dir", dir.to_str().unwrap()])
        .env("SKEIN_NO_ONEDNN", "1")
        .output()
        .expect("skein runs");
    let terminal = text(&out.stderr);
    assert!(out.status.success(), "{terminal}");
    assert_eq!(terminal.matches("train.precision = \"bf16\"").count(), 1, "{terminal}");
    let log = std::fs::read_to_string(dir.join("train.log")).unwrap();
    assert_eq!(log.matches("train.precision = \"bf16\"").count(), 1, "{log}");
    assert!(log.contains("2 worker processes"), "the run did not start its workers: {log}");
}

/// Ctrl-C stops a long evaluation within a second, saying so, and writes no results
/// (every command installs the handler that turns Ctrl-C into a flag; eval looks at it
/// every step).
#[test]
fn ctrl_c_stops_an_evaluation() {
    let dir = Scratch::dir("cli", "eval-int");
    let mut child = Command::new(env!("CARGO_BIN_EXE_skein"))
        .args(["eval", "--policy", "random", "--episodes", "200000", "--steps", "100", "--out"])
        .arg(&*dir)
        .stderr(std::process::Stdio::piped())
        .stdout(std::process::Stdio::null())
        .spawn()
        .unwrap();
    std::thread::sleep(std::time::Duration::from_millis(1500));
    assert!(child.try_wait().unwrap().is_none(), "the evaluation ended before Ctrl-C");
    let _ = Command::new("kill").args(["-INT", &child.id().to_string()]).status();
    let t = std::time::Instant::now();
    let out = child.wait_with_output().unwrap();
    let err = text(&out.stderr);
    assert!(!out.status.success() && err.contains("interrupted"), "{err}");
    assert!(t.elapsed() < std::time::Duration::from_secs(5), "Ctrl-C took {:?}", t.elapsed());
    assert!(!dir.join("eval").exists(), "an interrupted evaluation wrote results");
}
