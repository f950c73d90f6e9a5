#![allow(dead_code)]
//! Helpers of the multi-process integration tests: the binary under test, scratch
//! run directories, the small test config, and process lookups.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

/// `skein` as built for these tests (workers it starts are the same binary).
pub fn skein() -> Command {
    Command::new(env!("CARGO_BIN_EXE_skein-e2e"))
}

/// The small learning config of `configs/tests/`.
pub fn small_config() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/tests/learn_single.toml")
}

#[path = "../../../learner/tests/support/scratch.rs"]
mod scratch_dir;
pub use scratch_dir::Scratch;

/// A fresh directory under the system temp dir, unique to this process and `name`;
/// removed when the test passes, kept when it fails.
pub fn scratch(name: &str) -> Scratch {
    Scratch::dir("e2e", name)
}

/// The metrics rows of a run, as JSON.
pub fn metrics(run_dir: &Path) -> Vec<serde_json::Value> {
    std::fs::read_to_string(run_dir.join("metrics.jsonl"))
        .unwrap_or_default()
        .lines()
        .filter_map(|l| serde_json::from_str(l).ok())
        .collect()
}

/// Worker ids of a metrics row's `frames_by_worker`, with their frames.
pub fn frames_by_worker(row: &serde_json::Value) -> Vec<(u32, u64)> {
    row["frames_by_worker"]
        .as_str()
        .unwrap_or("")
        .split(';')
        .filter_map(|p| {
            let (w, f) = p.split_once(':')?;
            Some((w.parse().ok()?, f.parse().ok()?))
        })
        .collect()
}

/// Pids of the processes whose command line holds every one of `words`.
pub fn pids_with(words: &[&str]) -> Vec<u32> {
    let mut out = Vec::new();
    for e in std::fs::read_dir("/proc").into_iter().flatten().flatten() {
        let Some(pid) = e.file_name().to_str().and_then(|s| s.parse::<u32>().ok()) else { continue };
        let Ok(cmd) = std::fs::read(e.path().join("cmdline")) else { continue };
        let args: Vec<String> = cmd.split(|&b| b == 0).map(|a| String::from_utf8_lossy(a).into_owned()).collect();
        if words.iter().all(|w| args.iter().any(|a| a == w)) {
            out.push(pid);
        }
    }
    out
}

/// Whether process `pid` still runs (zombies count as gone).
pub fn alive(pid: u32) -> bool {
    std::fs::read_to_string(format!("/proc/{pid}/stat"))
        .map(|s| s.rsplit(')').next().is_some_and(|rest| !rest.trim_start().starts_with('Z')))
        .unwrap_or(false)
}

/// SIGKILL.
pub fn kill9(pid: u32) {
    let _ = Command::new("kill").args(["-9", &pid.to_string()]).status();
}

/// Waits until `cond` holds or `timeout` passes; returns whether it held.
pub fn wait_for(timeout: Duration, mut cond: impl FnMut() -> bool) -> bool {
    let t = Instant::now();
    while t.elapsed() < timeout {
        if cond() {
            return true;
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    cond()
}

/// Starts `skein train` on the small config with `args` into `run_dir`, stderr piped.
pub fn start_train(run_dir: &Path, args: &[&str]) -> Child {
    let cfg = small_config();
    let mut cmd = skein();
    cmd.args(["train", "--config", cfg.to_str().expect("utf-8 path"), "--run-dir", run_dir.to_str().expect("utf-8")]);
    cmd.args(args).stderr(Stdio::piped()).stdout(Stdio::null());
    cmd.spawn().expect("skein train starts")
}

/// Waits for a child and returns (success, stderr).
pub fn finish(child: Child) -> (bool, String) {
    let out = child.wait_with_output().expect("wait");
    (out.status.success(), String::from_utf8_lossy(&out.stderr).into_owned())
}

/// A child whose stderr a thread collects as it comes, so a test can wait for a line
/// and stop the run as soon as it has seen what it checks.
pub struct Watched {
    child: Child,
    log: std::sync::Arc<std::sync::Mutex<String>>,
    reader: Option<std::thread::JoinHandle<()>>,
}

impl Watched {
    /// Watches `child` (started with stderr piped).
    pub fn new(mut child: Child) -> Self {
        use std::io::BufRead;
        let log = std::sync::Arc::new(std::sync::Mutex::new(String::new()));
        let stderr = child.stderr.take().expect("stderr piped");
        let sink = log.clone();
        let reader = std::thread::spawn(move || {
            for line in std::io::BufReader::new(stderr).lines().map_while(Result::ok) {
                let mut l = sink.lock().unwrap();
                l.push_str(&line);
                l.push('\n');
            }
        });
        Watched { child, log, reader: Some(reader) }
    }

    /// Whether stderr so far holds `words`.
    pub fn said(&self, words: &str) -> bool {
        self.log.lock().unwrap().contains(words)
    }

    /// Its stderr so far.
    pub fn log(&self) -> String {
        self.log.lock().unwrap().clone()
    }

    /// Sends SIGINT (Ctrl-C).
    pub fn interrupt(&self) {
        let _ = Command::new("kill").args(["-INT", &self.child.id().to_string()]).status();
    }

    /// Waits for the child; returns (success, all of its stderr).
    pub fn finish(mut self) -> (bool, String) {
        let status = self.child.wait().expect("wait");
        if let Some(r) = self.reader.take() {
            let _ = r.join();
        }
        let log = self.log.lock().unwrap().clone();
        (status.success(), log)
    }
}

/// `skein ARGS` on side A or B of `hosts` (network namespaces), in `cwd`, stderr to `log`.
pub fn skein_on(hosts: &learner::bridge::netns::VethPair, on_a: bool, cwd: &Path, args: &[&str], log: &Path) -> Child {
    hosts
        .command(on_a, Path::new(env!("CARGO_BIN_EXE_skein-e2e")))
        .args(args)
        .current_dir(cwd)
        .stdout(Stdio::null())
        .stderr(std::fs::File::create(log).expect("log file"))
        .spawn()
        .expect("skein starts")
}

/// A host directory `dir/name` whose processes use their own iceoryx2 root and prefix.
pub fn host_dir(dir: &Path, name: &str) -> PathBuf {
    let d = dir.join(name);
    learner::bridge::netns::iceoryx2_host_dir(&d, name).expect("host dir");
    d
}

/// Waits up to `timeout` for `child` to exit; kills it after that (None).
pub fn wait_exit(child: &mut Child, timeout: Duration) -> Option<std::process::ExitStatus> {
    let t = Instant::now();
    while t.elapsed() < timeout {
        if let Ok(Some(s)) = child.try_wait() {
            return Some(s);
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    let _ = child.kill();
    let _ = child.wait();
    None
}

/// A learner group's runs: the small config's heterogeneous team in the learner's own
/// process, one thread per learner, `shards` (`train.learner_shards=K`) per minibatch.
pub fn group_args<'a>(shards: &'a str, extra: &[&'a str]) -> Vec<&'a str> {
    let mut a = vec![
        "--workers",
        "0",
        "--set",
        "env.agents.n_holonomic=2",
        "--set",
        "env.agents.n_diff_drive=1",
        "--set",
        "train.learner_threads=1",
        "--set",
        shards,
    ];
    a.extend_from_slice(extra);
    a
}

/// Issues a worker host's credentials into `out` with `skein credentials`, from the run
/// in `run_dir` (whose `skein train --listen tls/...` made its CA in RUN_DIR/tls).
pub fn issue_credentials(run_dir: &Path, out: &Path) {
    let o = skein()
        .args(["credentials", "--run-dir", run_dir.to_str().expect("utf-8"), "--out", out.to_str().expect("utf-8")])
        .output()
        .expect("skein credentials runs");
    assert!(o.status.success(), "skein credentials: {}", String::from_utf8_lossy(&o.stderr));
}

/// A TCP relay from a port of its own on 127.0.0.1 to `to`, keeping every byte that
/// crosses it either way: what someone listening in on the link would read.
pub struct Tap {
    pub port: u16,
    pub seen: std::sync::Arc<std::sync::Mutex<Vec<u8>>>,
}

impl Tap {
    /// Starts relaying (each connection on two threads of its own, for the process's life).
    pub fn start(to: std::net::SocketAddr) -> Tap {
        use std::io::{Read, Write};
        let listener = std::net::TcpListener::bind("127.0.0.1:0").expect("a port for the tap");
        let port = listener.local_addr().expect("the tap's address").port();
        let seen = std::sync::Arc::new(std::sync::Mutex::new(Vec::new()));
        let keep = seen.clone();
        std::thread::spawn(move || {
            for inbound in listener.incoming().map_while(Result::ok) {
                let Ok(outbound) = std::net::TcpStream::connect(to) else { continue };
                for (mut from, mut into) in
                    [(inbound.try_clone().expect("clone"), outbound.try_clone().expect("clone")), (outbound, inbound)]
                {
                    let keep = keep.clone();
                    std::thread::spawn(move || {
                        let mut buf = [0u8; 65536];
                        while let Ok(n) = from.read(&mut buf) {
                            // Kept before it goes on: what the far end has read, the tap
                            // has seen (a peer could answer before a late record).
                            keep.lock().expect("tap bytes").extend_from_slice(&buf[..n]);
                            if n == 0 || into.write_all(&buf[..n]).is_err() {
                                break;
                            }
                        }
                        let _ = into.shutdown(std::net::Shutdown::Both);
                    });
                }
            }
        });
        Tap { port, seen }
    }

    /// Whether `needle` crossed the tap in the clear.
    pub fn saw(&self, needle: &[u8]) -> bool {
        self.seen.lock().expect("tap bytes").windows(needle.len()).any(|w| w == needle)
    }

    /// Bytes that crossed it.
    pub fn bytes(&self) -> usize {
        self.seen.lock().expect("tap bytes").len()
    }
}

/// A child process killed when dropped, unless it has exited: a test that fails before
/// it stops its `skein train --iterations 1000000` must not leave it training (its
/// workers and bridge leave once it is gone).
pub struct Reaper(pub Child);

impl std::ops::Deref for Reaper {
    type Target = Child;
    fn deref(&self) -> &Child {
        &self.0
    }
}

impl std::ops::DerefMut for Reaper {
    fn deref_mut(&mut self) -> &mut Child {
        &mut self.0
    }
}

impl Drop for Reaper {
    fn drop(&mut self) {
        if matches!(self.0.try_wait(), Ok(None)) {
            let _ = self.0.kill();
            let _ = self.0.wait();
        }
    }
}
