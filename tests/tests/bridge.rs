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
        // The secure recipe: mutual TLS, the run's credentials made by `skein train`.
        let endpoint = format!("tls/{}:7447", net.ip_a);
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

    /// `skein worker --remote` with 1 worker on the worker host, stderr to `log`, with
    /// the credentials `skein credentials` issued it from the run's CA (once).
    fn remote_worker(&self, run: &str, log: &Path) -> Child {
        let creds = self.side_b.join("tls");
        if !creds.exists() {
            issue_credentials(&self.run_dir, &creds);
        }
        self.remote_worker_with(run, &creds, log)
    }

    /// `skein worker --remote` with the credentials in `creds`.
    fn remote_worker_with(&self, run: &str, creds: &Path, log: &Path) -> Child {
        let args = ["worker", "--run", run, "--remote", &self.endpoint, "--workers", "1", "--tls-dir"];
        let args = [&args[..], &[creds.to_str().unwrap()]].concat();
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

/// The learner host's log and the worker host's, for a failure message.
fn both_logs(learner: &Path, worker: &Path) -> String {
    format!(
        "--- learner host:\n{}\n--- worker host:\n{}",
        std::fs::read_to_string(learner).unwrap_or_default(),
        std::fs::read_to_string(worker).unwrap_or_default()
    )
}

#[test]
fn a_remote_worker_counts_toward_the_batch_and_rejoins_after_the_link_is_cut() {
    let Some(hosts) = TwoHosts::new("c", "bridge-two-hosts") else { return };
    let (run_dir, dir) = (&hosts.run_dir, &hosts.dir);
    let (log_a, log_b) = (dir.join("learner.log"), dir.join("worker-host.log"));
    let mut train = Reaper(hosts.train(&log_a));
    let logs = || both_logs(&log_a, &log_b);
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
    let mut train = Reaper(hosts.train(&log_a));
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
    let mut train = Reaper(
        skein()
            .args(["train", "--config", cfg.to_str().unwrap(), "--workers", "1", "--listen", &endpoint])
            .args(["--iterations", "1000000", "--run-dir", run_dir.to_str().unwrap()])
            .stdout(Stdio::null())
            .stderr(std::fs::File::create(&log).unwrap())
            .spawn()
            .unwrap(),
    );
    let text = || std::fs::read_to_string(&log).unwrap_or_default();
    assert!(wait_for(Duration::from_secs(60), || text().contains("relaying run")), "no bridge\n{}", text());
    let run = learner::run::options::run_id_of(&run_dir);
    // Plain TCP (loopback) carries the config in the clear: what the TLS test's tap
    // would read without TLS.
    let tap = Tap::start(format!("127.0.0.1:{port}").parse().unwrap());
    let tapped = zenoh_peer(&format!("tcp/127.0.0.1:{}", tap.port));
    assert!(wait_for(Duration::from_secs(20), || latest_config(&tapped, &run).is_some()), "no config over plain TCP");
    assert!(tap.saw(b"frames_per_batch"), "plain TCP did not carry the config's text through the tap");
    drop(tapped);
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

/// A zenoh peer that connects to `endpoint` over TLS with the CA certificate of `creds`
/// and, where `creds` has one, its host certificate and key (a worker host's session).
fn tls_peer(endpoint: &str, creds: &Path) -> zenoh::Session {
    let mut c = zenoh::Config::default();
    c.insert_json5("mode", "\"peer\"").unwrap();
    c.insert_json5("scouting/multicast/enabled", "false").unwrap();
    c.insert_json5("connect/endpoints", &format!("[\"{endpoint}\"]")).unwrap();
    c.insert_json5("connect/timeout_ms", "3000").unwrap();
    c.insert_json5("connect/exit_on_failure", "false").unwrap();
    let path = |f: &str| serde_json::to_string(&creds.join(f).to_string_lossy()).unwrap();
    c.insert_json5("transport/link/tls/root_ca_certificate", &path("ca.pem")).unwrap();
    if creds.join("host.pem").exists() {
        // Zenoh's client shows its certificate only under mTLS.
        c.insert_json5("transport/link/tls/enable_mtls", "true").unwrap();
        c.insert_json5("transport/link/tls/connect_certificate", &path("host.pem")).unwrap();
        c.insert_json5("transport/link/tls/connect_private_key", &path("host.key")).unwrap();
    }
    zenoh::open(c).wait().expect("zenoh session")
}

/// The config frame the learner host's bridge answers a worker host's query with.
fn latest_config(session: &zenoh::Session, run: &str) -> Option<Vec<u8>> {
    let replies = session.get(format!("skein/{run}/latest/*")).timeout(Duration::from_secs(3)).wait().ok()?;
    while let Ok(Some(reply)) = replies.recv_timeout(Duration::from_secs(3)) {
        if let Ok(s) = reply.result()
            && s.key_expr().as_str().ends_with("/config")
        {
            return Some(s.payload().to_bytes().into_owned());
        }
    }
    None
}

/// The link as someone on the network sees it: through a tap, a worker host's TLS
/// session gets the run's config, and the tap's bytes never hold its text; a peer that
/// trusts the run's CA but shows no certificate of its own gets nothing, and the
/// learner host's bridge counts and logs the refusal.
#[test]
fn over_tls_a_tap_reads_no_config_and_a_peer_without_a_certificate_is_refused() {
    let dir = scratch("bridge-tls-tap");
    let port = 20_000 + (std::process::id() + 9_973) % 20_000;
    let endpoint = format!("tls/127.0.0.1:{port}");
    let (log, run_dir, cfg) = (dir.join("train.log"), dir.join("run"), tiny_config());
    let mut train = Reaper(
        skein()
            .args(["train", "--config", cfg.to_str().unwrap(), "--workers", "1", "--listen", &endpoint])
            .args(["--iterations", "1000000", "--run-dir", run_dir.to_str().unwrap()])
            .stdout(Stdio::null())
            .stderr(std::fs::File::create(&log).unwrap())
            .spawn()
            .unwrap(),
    );
    let text = || std::fs::read_to_string(&log).unwrap_or_default();
    assert!(wait_for(Duration::from_secs(60), || text().contains("relaying run")), "no bridge\n{}", text());
    let run = learner::run::options::run_id_of(&run_dir);
    let creds = dir.join("worker-host-tls");
    issue_credentials(&run_dir, &creds);
    let tap = Tap::start(format!("127.0.0.1:{port}").parse().unwrap());
    let session = tls_peer(&format!("tls/127.0.0.1:{}", tap.port), &creds);
    let mut config = None;
    assert!(wait_for(Duration::from_secs(20), || {
        config = latest_config(&session, &run);
        config.is_some()
    }));
    let config = config.unwrap();
    let needle = b"frames_per_batch";
    assert!(config.windows(needle.len()).any(|w| w == needle), "the config frame holds the config's text");
    assert!(tap.bytes() > config.len(), "the config did not cross the tap ({} bytes)", tap.bytes());
    assert!(!tap.saw(needle), "the config crossed the link in the clear");
    assert!(!tap.saw(run.as_bytes()), "the run id crossed the link in the clear");
    drop(session);
    // A CA file replaced on disk does not change the running listener (documented: the
    // credentials are read when the bridge starts): the host it issued still joins.
    let other = dir.join("other-run-tls");
    learner::bridge::tls::make_run_credentials(&other, "another-run", &["x".into()]).unwrap();
    std::fs::copy(other.join("ca.pem"), run_dir.join("tls/ca.pem")).unwrap();
    let again = tls_peer(&endpoint, &creds);
    assert!(
        wait_for(Duration::from_secs(20), || latest_config(&again, &run).is_some()),
        "a replaced CA file changed the running listener"
    );
    drop(again);
    // The CA's certificate but no host certificate: refused before any service answers.
    let bare = dir.join("no-certificate");
    std::fs::create_dir_all(&bare).unwrap();
    std::fs::copy(creds.join("ca.pem"), bare.join("ca.pem")).unwrap();
    // Each refusal is logged with the peer's address (the patched TLS link's warning).
    let refusals = || text().matches("refused a TLS connection").count();
    let named = || text().matches("refused a TLS connection from 127.0.0.1:").count();
    for _ in 0..3 {
        let before = refusals();
        let stranger = tls_peer(&endpoint, &bare);
        assert_eq!(latest_config(&stranger, &run), None, "a peer without a certificate read the config");
        drop(stranger);
        assert!(
            wait_for(Duration::from_secs(10), || refusals() > before),
            "this stranger's refusal was not logged\n{}",
            text()
        );
        assert_eq!(named(), refusals(), "a refusal did not name the peer's address\n{}", text());
    }
    sigterm(&train);
    let status = wait_exit(&mut train, Duration::from_secs(60));
    let t = text();
    assert!(status.is_some_and(|s| s.success()), "{status:?}\n{t}");
    assert!(t.contains("tls-handshake"), "the bridge's final line counts no TLS refusal\n{t}");
}

/// A worker host whose certificate another run's CA signed is refused: it adds no
/// frame to any batch, and the learner host's bridge counts the refusal; the run goes on.
#[test]
fn a_worker_host_with_another_runs_certificate_is_refused_and_contributes_no_chunk() {
    let Some(hosts) = TwoHosts::new("f", "bridge-foreign-ca") else { return };
    let (run_dir, dir) = (&hosts.run_dir, &hosts.dir);
    let (log_a, log_b) = (dir.join("learner.log"), dir.join("worker-host.log"));
    let mut train = Reaper(hosts.train(&log_a));
    let logs = || both_logs(&log_a, &log_b);
    assert!(wait_for(Duration::from_secs(60), || !metrics(run_dir).is_empty()), "training never started\n{}", logs());
    let run = learner::run::options::run_id_of(run_dir);
    // Credentials of another run: its own CA, a host certificate it signed.
    let other = hosts.side_b.join("other-run-tls");
    learner::bridge::tls::make_run_credentials(&other, "another-run", &["another-host".into()]).unwrap();
    let foreign = hosts.side_b.join("foreign-tls");
    learner::bridge::tls::issue(&other, &foreign, &["worker-host".into()], Duration::from_secs(3600)).unwrap();
    let mut worker = hosts.remote_worker_with(&run, &foreign, &log_b);
    let rows_then = metrics(run_dir).len();
    // The host retries, and each refusal is logged with the worker host's address.
    let refusal = format!("refused a TLS connection from {}:", hosts.net.ip_b);
    let learner_log = || std::fs::read_to_string(&log_a).unwrap_or_default();
    assert!(
        wait_for(Duration::from_secs(60), || metrics(run_dir).len() > rows_then + 5
            && learner_log().contains(&refusal)),
        "no refusal, or training stopped\n{}",
        logs()
    );
    let t = learner_log();
    assert_eq!(t.matches(&refusal).count(), t.matches("refused a TLS connection").count(), "a refusal unnamed\n{t}");
    let rows = metrics(run_dir);
    assert!(rows.iter().all(|r| remote_frames(r) == 0), "a refused host's frames entered a batch\n{}", logs());
    let _ = worker.kill();
    let _ = worker.wait();
    sigterm(&train);
    let status = wait_exit(&mut train, Duration::from_secs(60));
    assert!(status.is_some_and(|s| s.success()), "learner: {status:?}\n{}", logs());
    assert!(logs().contains("tls-handshake"), "the bridge's final line counts no TLS refusal\n{}", logs());
}

/// A worker host's certificate that expires mid-run: its link closes at the expiry (the
/// learner host's bridge watches its peers' certificates) and it cannot join again, so
/// its frames stop; the run goes on with the learner host's own worker.
#[test]
fn a_worker_hosts_certificate_that_expires_mid_run_ends_its_part() {
    let Some(hosts) = TwoHosts::new("x", "bridge-expiry") else { return };
    let (run_dir, dir) = (&hosts.run_dir, &hosts.dir);
    let (log_a, log_b) = (dir.join("learner.log"), dir.join("worker-host.log"));
    let mut train = Reaper(hosts.train(&log_a));
    let logs = || both_logs(&log_a, &log_b);
    assert!(wait_for(Duration::from_secs(60), || !metrics(run_dir).is_empty()), "training never started\n{}", logs());
    let run = learner::run::options::run_id_of(run_dir);
    let creds = hosts.side_b.join("short-tls");
    let o = skein()
        .args(["credentials", "--run-dir", run_dir.to_str().unwrap(), "--out", creds.to_str().unwrap()])
        .args(["--valid-for", "20s"])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let issued = std::time::Instant::now();
    let mut worker = hosts.remote_worker_with(&run, &creds, &log_b);
    let with_remote = |rows: &[serde_json::Value]| rows.iter().filter(|r| remote_frames(r) > 0).count();
    assert!(
        wait_for(Duration::from_secs(18), || with_remote(&metrics(run_dir)) >= 1),
        "the worker host never took part while its certificate was valid\n{}",
        logs()
    );
    // Past the expiry, and the link lease and a batch after it.
    while issued.elapsed() < Duration::from_secs(28) {
        std::thread::sleep(Duration::from_millis(200));
    }
    let rows_then = metrics(run_dir).len();
    assert!(
        wait_for(Duration::from_secs(60), || metrics(run_dir).len() > rows_then + 10),
        "training stopped\n{}",
        logs()
    );
    let late = &metrics(run_dir)[rows_then..];
    assert_eq!(with_remote(late), 0, "frames of an expired certificate's host entered batches\n{}", logs());
    let _ = worker.kill();
    let _ = worker.wait();
    sigterm(&train);
    let status = wait_exit(&mut train, Duration::from_secs(60));
    assert!(status.is_some_and(|s| s.success()), "learner: {status:?}\n{}", logs());
}

/// Megabytes both ways over one TLS link, as a learner host and a worker host trade
/// weights and rollouts. Zenoh's TLS link let its reading and its writing task share
/// one rustls session unsoundly (zenoh#2557): such traffic stalled the link, or crashed
/// the process, within seconds to minutes. skein's patched link takes turns
/// (`learner/vendor/zenoh-link-tls`); here every message arrives, intact and in order.
#[test]
fn over_tls_megabytes_both_ways_all_arrive_intact_and_in_order() {
    use learner::bridge::{LinkSecurity, Side, tls, zenoh_config};
    const MESSAGES: u32 = 300;
    const BYTES: usize = 1_400_000;
    let dir = scratch("bridge-tls-both-ways");
    let (learner_tls, worker_tls) = (dir.join("learner-tls"), dir.join("worker-tls"));
    tls::make_run_credentials(&learner_tls, "both-ways", &["127.0.0.1".into()]).unwrap();
    tls::issue(&learner_tls, &worker_tls, &["worker-host".into()], Duration::from_secs(3600)).unwrap();
    let port = 20_000 + (std::process::id() + 4_441) % 20_000;
    let endpoint = format!("tls/127.0.0.1:{port}");
    let open = |side: Side, creds: &Path| {
        zenoh::open(zenoh_config(&side, &LinkSecurity::Tls(creds.to_path_buf())).unwrap()).wait().unwrap()
    };
    let hosts = [
        ("learner", open(Side::Learner { listen: endpoint.clone() }, &learner_tls)),
        ("worker", open(Side::Workers { connect: endpoint }, &worker_tls)),
    ];
    // Message i from the host tagged t: i's 4 bytes, then t's own pattern.
    let patterns: Vec<std::sync::Arc<Vec<u8>>> =
        (0..2u8).map(|t| std::sync::Arc::new((0..BYTES).map(|k| (k % 251) as u8 ^ (t * 0x5a)).collect())).collect();
    let body = |i: u32, pattern: &[u8]| [&i.to_le_bytes()[..], &pattern[4..]].concat();
    let mut inboxes = Vec::new();
    for (tag, (me, session)) in hosts.iter().enumerate() {
        let (tx, rx) = std::sync::mpsc::channel::<String>();
        let arrived = std::sync::atomic::AtomicU32::new(0);
        let theirs = patterns[1 - tag].clone();
        let sub = session
            .declare_subscriber(format!("tls-both-ways/to-{me}"))
            .callback(move |s| {
                let got = s.payload().to_bytes();
                let next = arrived.fetch_add(1, std::sync::atomic::Ordering::SeqCst);
                let verdict = if got.len() == BYTES && got[..4] == next.to_le_bytes() && got[4..] == theirs[4..] {
                    "ok".to_string()
                } else {
                    format!("message {next} arrived wrong ({} bytes)", got.len())
                };
                let _ = tx.send(verdict);
            })
            .wait()
            .unwrap();
        inboxes.push((sub, rx));
    }
    let senders: Vec<_> = (0..hosts.len())
        .map(|tag| {
            let (session, to) = (hosts[tag].1.clone(), hosts[1 - tag].0);
            let mine = patterns[tag].clone();
            std::thread::spawn(move || {
                let publisher = session
                    .declare_publisher(format!("tls-both-ways/to-{to}"))
                    .congestion_control(zenoh::qos::CongestionControl::Block)
                    .wait()
                    .unwrap();
                let matched = wait_for(Duration::from_secs(30), || {
                    publisher.matching_status().wait().is_ok_and(|m| m.matching())
                });
                assert!(matched, "the {to} host's subscriber never showed over TLS");
                for i in 0..MESSAGES {
                    publisher.put(body(i, &mine)).wait().unwrap();
                }
            })
        })
        .collect();
    for (k, (_sub, rx)) in inboxes.iter().enumerate() {
        for i in 0..MESSAGES {
            match rx.recv_timeout(Duration::from_secs(30)) {
                Ok(v) => assert_eq!(v, "ok", "at the {} host", hosts[k].0),
                Err(_) => panic!("the link stalled: the {} host got {i} of {MESSAGES} messages", hosts[k].0),
            }
        }
    }
    for s in senders {
        s.join().expect("a sender failed");
    }
}
