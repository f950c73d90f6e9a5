//! Training across hosts: `skein bridge` relays a run over Zenoh. The two-host test puts
//! the learner and a worker host in two network namespaces joined by a veth pair, each
//! with its own iceoryx2 root (a project-local `config/iceoryx2.toml` in its working
//! directory), so that only the network can carry data between them. It needs root and
//! iproute2 (as in CI) and says so when it skips.

mod common;
use common::*;
use learner::bridge::netns::{VethPair, iceoryx2_host_root};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::Duration;
use zenoh::Wait;

/// The tiny team config: iterations of a fraction of a second.
fn tiny_config() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/tests/tiny_team.toml")
}

/// Remote workers' ids start here (`skein worker --remote`); the learner host's are 0, 1, ...
const REMOTE_IDS: u32 = shared::wire::REMOTE_WORKER_IDS;

fn remote_frames(row: &serde_json::Value) -> u64 {
    frames_by_worker(row).iter().filter(|(w, _)| *w >= REMOTE_IDS).map(|(_, f)| f).sum()
}

fn sigterm(child: &Child) {
    let _ = Command::new("kill").args(["-TERM", &child.id().to_string()]).status();
}

/// Two hosts: network namespaces joined by a veth pair, each with a directory holding
/// its own iceoryx2 root (removed when dropped), the learner host's run directory and the
/// endpoint its learner listens on.
struct TwoHosts {
    net: VethPair,
    dir: Scratch,
    side_a: PathBuf,
    side_b: PathBuf,
    run_dir: PathBuf,
    endpoint: String,
    names: [String; 2],
}

impl TwoHosts {
    /// Hosts named learner-host-`tag` and worker-host-`tag` (and namespaces tagged `tag`)
    /// in a scratch directory `name`; None, after saying SKIPPED, without root or iproute2.
    fn new(tag: &str, name: &str) -> Option<Self> {
        let net = match VethPair::create(tag, true) {
            Ok(h) => h,
            Err(e) => {
                eprintln!("SKIPPED: two network namespaces need root and iproute2 ({e})");
                return None;
            }
        };
        let dir = scratch(name);
        let names = [format!("learner-host-{tag}"), format!("worker-host-{tag}")];
        let (side_a, side_b) = (host_dir(&dir, &names[0]), host_dir(&dir, &names[1]));
        let run_dir = side_a.join("run");
        let endpoint = format!("tcp/{}:7447", net.ip_a);
        Some(TwoHosts { net, dir, side_a, side_b, run_dir, endpoint, names })
    }

    /// `skein train` of the tiny team on the learner host, 1 local worker, listening for
    /// worker hosts, a 3 s worker timeout, stderr to `log`.
    fn train(&self, log: &Path) -> Child {
        let cfg = tiny_config();
        let args = ["train", "--config", cfg.to_str().unwrap(), "--run-dir", self.run_dir.to_str().unwrap()];
        let rest = ["--workers", "1", "--listen", &self.endpoint, "--iterations", "1000000"];
        let args = [&args[..], &rest[..], &["--set", "train.worker_timeout_s=3"][..]].concat();
        skein_on(&self.net, true, &self.side_a, &args, log)
    }

    /// `skein worker --remote` with 1 worker on the worker host, stderr to `log`.
    fn remote_worker(&self, run: &str, log: &Path) -> Child {
        let args = ["worker", "--run", run, "--remote", &self.endpoint, "--workers", "1"];
        skein_on(&self.net, false, &self.side_b, &args, log)
    }
}

impl Drop for TwoHosts {
    fn drop(&mut self) {
        for name in &self.names {
            let _ = std::fs::remove_dir_all(iceoryx2_host_root(name));
        }
    }
}

#[test]
fn a_remote_worker_counts_toward_the_batch_and_rejoins_after_the_link_is_cut() {
    let Some(hosts) = TwoHosts::new("c", "bridge-two-hosts") else { return };
    let (run_dir, dir) = (&hosts.run_dir, &hosts.dir);
    let (log_a, log_b) = (dir.join("learner.log"), dir.join("worker-host.log"));
    let mut train = hosts.train(&log_a);
    let logs = || {
        format!(
            "--- learner host:\n{}\n--- worker host:\n{}",
            std::fs::read_to_string(&log_a).unwrap_or_default(),
            std::fs::read_to_string(&log_b).unwrap_or_default()
        )
    };
    assert!(wait_for(Duration::from_secs(60), || !metrics(run_dir).is_empty()), "training never started\n{}", logs());
    let run = learner::run::options::run_id_of(run_dir);
    let mut worker = hosts.remote_worker(&run, &log_b);

    // Three iterations with the remote worker's frames in the batch.
    let with_remote = |rows: &[serde_json::Value]| rows.iter().filter(|r| remote_frames(r) > 0).count();
    assert!(
        wait_for(Duration::from_secs(90), || with_remote(&metrics(run_dir)) >= 3),
        "no 3 iterations with remote frames\n{}",
        logs()
    );
    let rows = metrics(run_dir);
    let r = rows.iter().rev().find(|r| remote_frames(r) > 0).unwrap();
    assert_eq!(frames_by_worker(r).len(), 2, "{r}");
    assert_eq!(frames_by_worker(r).iter().map(|(_, f)| f).sum::<u64>(), 320, "{r}");

    // `skein status` on the learner's host lists the remote worker, alive, with its host.
    let out = hosts
        .net
        .command(true, Path::new(env!("CARGO_BIN_EXE_skein-e2e")))
        .args(["status", "--run", &run, "--json"])
        .current_dir(&hosts.side_a)
        .output()
        .expect("skein status runs");
    let status: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap_or_default();
    let remote =
        status["workers"].as_array().into_iter().flatten().find(|w| w["id"].as_u64() >= Some(REMOTE_IDS as u64));
    let remote = remote.unwrap_or_else(|| panic!("no remote worker in `skein status`: {status}\n{}", logs()));
    assert_eq!(remote["alive"], true, "{remote}");
    assert!(remote["chunks"].as_u64() > Some(0) && !remote["host"].as_str().unwrap_or("").is_empty(), "{remote}");
    let id = remote["id"].as_u64().unwrap().to_string();
    assert_eq!(pids_with(&["worker", "--worker-id", &id]), [remote["pid"].as_u64().unwrap() as u32], "{remote}");

    // Cut the link for a few seconds: the batch fills from the local worker.
    hosts.net.set_link(false).expect("link down");
    let at_cut = metrics(run_dir).len();
    std::thread::sleep(Duration::from_secs(5));
    let during = metrics(run_dir);
    hosts.net.set_link(true).expect("link up");
    assert!(
        during[at_cut..].iter().any(|r| remote_frames(r) == 0 && frames_by_worker(r).len() == 1),
        "training did not go on without the remote worker during the cut ({} rows before, {} after)\n{}",
        at_cut,
        during.len(),
        logs()
    );
    // The link is back: the remote worker rejoins by itself.
    let at_up = metrics(run_dir).len();
    assert!(
        wait_for(Duration::from_secs(60), || metrics(run_dir)[at_up..].iter().any(|r| remote_frames(r) > 0)),
        "the remote worker did not rejoin after the link came back\n{}",
        logs()
    );

    // A remote worker that hangs (SIGSTOP: its host and link stay up, its bridge keeps
    // its token) is declared hung by the learner, which fills the batch locally; woken,
    // it is heard of again and contributes.
    let remote_pid = pids_with(&["worker", "--worker-id", &id]);
    assert_eq!(remote_pid.len(), 1, "{remote_pid:?}");
    let signal = |sig: &str| Command::new("kill").args([sig, &remote_pid[0].to_string()]).status().unwrap().success();
    assert!(signal("-STOP"));
    let hung = format!("worker {id} is hung");
    assert!(
        wait_for(Duration::from_secs(30), || std::fs::read_to_string(&log_a).unwrap_or_default().contains(&hung)),
        "the stopped remote worker was never declared hung\n{}",
        logs()
    );
    let at_hung = metrics(run_dir).len();
    assert!(
        wait_for(Duration::from_secs(30), || metrics(run_dir)[at_hung..].iter().any(|r| remote_frames(r) == 0)),
        "training did not go on without the hung remote worker\n{}",
        logs()
    );
    assert!(signal("-CONT"));
    let at_wake = metrics(run_dir).len();
    assert!(
        wait_for(Duration::from_secs(60), || metrics(run_dir)[at_wake..].iter().any(|r| remote_frames(r) > 0)),
        "the woken remote worker never contributed again\n{}",
        logs()
    );

    // A stop reaches the worker host: everything exits by itself.
    sigterm(&train);
    let a = wait_exit(&mut train, Duration::from_secs(60));
    let b = wait_exit(&mut worker, Duration::from_secs(30));
    let all = logs();
    assert!(a.is_some_and(|s| s.success()), "learner: {a:?}\n{all}");
    assert!(b.is_some_and(|s| s.success()), "worker host: {b:?}\n{all}");
    // Joined, left at the cut, joined again.
    assert!(all.matches("skein bridge: remote worker").count() >= 3, "{all}");
    assert!(all.contains("left") && all.contains("lost the learner host"), "{all}");
    assert!(!all.contains("refused a chunk"), "the learner refused relayed chunks\n{all}");
}

/// A learner that dies while a worker host waits for it (its patience: 60 s) and is
/// resumed: the new session's plans start again at epoch 1 and its weights at the
/// checkpoint's version, below what the worker host's bridge forwarded before, and the
/// remote worker must still take part again. The first session re-splits several times
/// (hand-started local workers join and are killed), so that the old epoch is well above
/// what the new session reaches in the time allowed.
#[test]
fn a_remote_worker_takes_part_again_when_its_dead_learner_is_resumed() {
    let Some(hosts) = TwoHosts::new("r", "bridge-learner-resumed") else { return };
    let (run_dir, dir) = (&hosts.run_dir, &hosts.dir);
    let (log_a, log_a2, log_b) =
        (dir.join("learner.log"), dir.join("learner-resumed.log"), dir.join("worker-host.log"));
    let mut train = hosts.train(&log_a);
    let logs = || {
        [("learner host", &log_a), ("learner host, resumed", &log_a2), ("worker host", &log_b)]
            .map(|(name, log)| format!("--- {name}:\n{}", std::fs::read_to_string(log).unwrap_or_default()))
            .join("\n")
    };
    assert!(wait_for(Duration::from_secs(60), || !metrics(run_dir).is_empty()), "training never started\n{}", logs());
    let run = learner::run::options::run_id_of(run_dir);
    let mut worker = hosts.remote_worker(&run, &log_b);
    let with_remote =
        |from: usize| metrics(run_dir).get(from..).unwrap_or(&[]).iter().filter(|r| remote_frames(r) > 0).count();
    assert!(wait_for(Duration::from_secs(90), || with_remote(0) >= 2), "no remote frames\n{}", logs());
    // Six re-splits more: a local worker started by hand joins, then is killed.
    for k in 0..3 {
        let extra_log = dir.join(format!("extra-{k}.log"));
        let mut extra = skein_on(&hosts.net, true, &hosts.side_a, &["worker", "--run", &run], &extra_log);
        let joined = std::fs::read_to_string(&log_a).unwrap_or_default().matches("joined").count();
        assert!(
            wait_for(Duration::from_secs(30), || std::fs::read_to_string(&log_a)
                .unwrap_or_default()
                .matches("joined")
                .count()
                > joined),
            "the extra worker never joined\n{}",
            logs()
        );
        let _ = extra.kill();
        let _ = extra.wait();
        std::thread::sleep(Duration::from_millis(500));
    }
    assert!(
        wait_for(Duration::from_secs(60), || with_remote(metrics(run_dir).len().saturating_sub(1)) >= 1
            || with_remote(0) >= 3),
        "no remote frames after the re-splits\n{}",
        logs()
    );
    // The learner dies (no stop reaches the worker host, which waits for it).
    kill9(train.id());
    let _ = wait_exit(&mut train, Duration::from_secs(10));
    assert!(
        wait_for(Duration::from_secs(30), || pids_with(&["bridge", "--run", &run, "--listen", &hosts.endpoint])
            .is_empty()),
        "the dead learner's bridge did not leave\n{}",
        logs()
    );
    let at_death = metrics(run_dir).len();
    let args = ["train", "--resume", run_dir.to_str().unwrap(), "--workers", "1", "--listen", &hosts.endpoint];
    let mut resumed =
        skein_on(&hosts.net, true, &hosts.side_a, &[&args[..], &["--iterations", "1000000"]].concat(), &log_a2);
    assert!(
        wait_for(Duration::from_secs(60), || with_remote(at_death) >= 2),
        "the remote worker did not take part in the resumed session\n{}",
        logs()
    );
    sigterm(&resumed);
    let a = wait_exit(&mut resumed, Duration::from_secs(60));
    let b = wait_exit(&mut worker, Duration::from_secs(30));
    assert!(a.is_some_and(|s| s.success()), "learner: {a:?}\n{}", logs());
    assert!(b.is_some_and(|s| s.success()), "worker host: {b:?}\n{}", logs());
}

fn zenoh_peer(endpoint: &str) -> zenoh::Session {
    let mut c = zenoh::Config::default();
    c.insert_json5("mode", "\"peer\"").unwrap();
    c.insert_json5("scouting/multicast/enabled", "false").unwrap();
    c.insert_json5("connect/endpoints", &format!("[\"{endpoint}\"]")).unwrap();
    zenoh::open(c).wait().expect("zenoh session")
}

#[test]
fn malformed_and_foreign_frames_are_refused_and_counted() {
    use shared::bridge::{FrameKind, encode};
    use shared::wire::{MAGIC, RolloutHeader, run_hash};
    let dir = scratch("bridge-refuse");
    let port = 20_000 + std::process::id() % 20_000;
    let endpoint = format!("tcp/127.0.0.1:{port}");
    let log = dir.join("train.log");
    let cfg = tiny_config();
    let run_dir = dir.join("run");
    let mut train = skein()
        .args(["train", "--config", cfg.to_str().unwrap(), "--workers", "1", "--listen", &endpoint])
        .args(["--iterations", "1000000", "--run-dir", run_dir.to_str().unwrap()])
        .stdout(Stdio::null())
        .stderr(std::fs::File::create(&log).unwrap())
        .spawn()
        .unwrap();
    let text = || std::fs::read_to_string(&log).unwrap_or_default();
    assert!(wait_for(Duration::from_secs(60), || text().contains("relaying run")), "no bridge\n{}", text());
    let run = learner::run::options::run_id_of(&run_dir);
    let session = zenoh_peer(&endpoint);
    std::thread::sleep(Duration::from_millis(500));
    let put = |key: &str, bytes: Vec<u8>| session.put(format!("skein/{run}/{key}"), bytes).wait().unwrap();
    let h = RolloutHeader { magic: MAGIC, worker: 5, payload_len: 4, ..Default::default() };
    let ok_run = run_hash(&run);
    // Not a frame at all; another run's frame; a truncated frame; an unknown key; a
    // well-formed chunk of a worker that is not alive; a stats frame with a payload.
    put("up/rollouts", b"GET / HTTP/1.1\r\nHost: x\r\n\r\n".to_vec());
    put("up/rollouts", encode(FrameKind::Rollout, run_hash("another-run"), 5, &h, &[0u8; 16]));
    let mut short = encode(FrameKind::Rollout, ok_run, 5, &h, &[0u8; 16]);
    short.truncate(short.len() - 3);
    put("up/rollouts", short);
    put("up/bogus", encode(FrameKind::Rollout, ok_run, 5, &h, &[0u8; 16]));
    put("up/rollouts", encode(FrameKind::Rollout, ok_run, 5, &h, &[0u8; 16]));
    put(
        "up/stats",
        encode(
            FrameKind::Stats,
            ok_run,
            5,
            &<shared::stats::StatsRecord as bytemuck::Zeroable>::zeroed(),
            &[1, 2, 3, 4],
        ),
    );
    assert!(
        wait_for(Duration::from_secs(10), || text().matches("skein bridge: refused a frame").count() >= 5),
        "{}",
        text()
    );
    let rows_then = metrics(&run_dir).len();
    assert!(
        wait_for(Duration::from_secs(30), || metrics(&run_dir).len() > rows_then + 2),
        "training stopped\n{}",
        text()
    );
    drop(session);
    // `--remote` on the learner's own host is a mistake with a clear message.
    let same = skein().args(["worker", "--run", &run, "--remote", &endpoint]).output().unwrap();
    assert_eq!(same.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&same.stderr).contains("runs on this host"), "{same:?}");
    let _ = Command::new("kill").args(["-TERM", &train.id().to_string()]).status();
    let status = wait_exit(&mut train, Duration::from_secs(60));
    let t = text();
    assert!(status.is_some_and(|s| s.success()), "{status:?}\n{t}");
    // One refusal per bad frame, by cause, in the bridge's final line.
    assert!(t.contains("refused 6"), "{t}");
    for cause in ["not a skein bridge frame", "another run", "declares", "on the key for", "not a live remote worker"] {
        assert!(t.contains(cause), "no refusal for {cause:?}\n{t}");
    }
    assert!(!t.contains("refused a chunk"), "a bad frame reached the learner\n{t}");
}
