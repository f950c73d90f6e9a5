//! Learner groups across hosts, over Zenoh: a rank on another host (a network namespace
//! joined by a veth pair, with its own iceoryx2 root, so only the network carries its
//! data) joins with `skein learner-rank --remote`, and the group ends with one learner's
//! weights, byte for byte; a cut link drops the rank and the leader trains on alone to
//! the same weights. The namespace tests need root and iproute2 (as in CI) and say so
//! when they skip. One host's group over Zenoh (loopback) needs neither.

mod common;
use common::*;
use learner::bridge::netns::{VethPair, iceoryx2_host_root};
use std::path::{Path, PathBuf};
use std::process::Child;
use std::time::{Duration, Instant};

/// The group runs of `learner_group.rs`: 4 shards per minibatch.
fn group_args<'a>(extra: &[&'a str]) -> Vec<&'a str> {
    common::group_args("train.learner_shards=4", extra)
}

fn weights(run_dir: &Path, it: u32) -> Vec<u8> {
    std::fs::read(run_dir.join(format!("checkpoints/{it:08}/weights.safetensors")))
        .unwrap_or_else(|e| panic!("{}: no checkpoint {it}: {e}", run_dir.display()))
}

/// A port of its own for each test of this process.
fn port(offset: u32) -> u32 {
    17_000 + (std::process::id() % 4_000) * 4 + offset
}

/// The same run by one learner, `iterations` long.
fn one_learner(name: &str, iterations: &str) -> Scratch {
    let dir = scratch(name);
    let (ok, err) = finish(start_train(&dir, &group_args(&["--iterations", iterations])));
    assert!(ok, "one learner: {err}");
    dir
}

/// Three ranks of one host talking over Zenoh (the leader listening on loopback; rank 1's
/// sums reach rank 2 through the leader's router) end with one learner's weights.
#[test]
fn a_group_over_zenoh_on_one_host_ends_with_the_weights_of_one_learner() {
    let one = one_learner("net-group-one", "3");
    let dir = scratch("net-group-3");
    let listen = format!("tcp/127.0.0.1:{}", port(0));
    let (ok, err) =
        finish(start_train(&dir, &group_args(&["--iterations", "3", "--learners", "3", "--learner-listen", &listen])));
    assert!(ok, "{err}");
    assert!(err.contains("a learner group of 3 ranks"), "{err}");
    assert!(!err.contains("lost rank") && !err.contains("failed iteration"), "{err}");
    assert!(weights(&dir, 3) == weights(&one, 3), "over Zenoh the group trained other weights than one learner");
    // Zenoh's own session notes stay out of the user's terminal.
    assert!(!err.contains("zid"), "{err}");
}

/// A rank from another host that dies after it took its seat, before the group starts,
/// gives the seat back: a rank that asks for the same seat is let in (not refused as
/// "taken"), and the group of 3 (the leader and 2 ranks "from other hosts", here over
/// loopback Zenoh) ends with one learner's weights.
#[test]
fn a_rank_that_dies_before_the_group_starts_gives_its_seat_back() {
    let one = one_learner("net-seat-one", "3");
    let (dir, logs) = (scratch("net-seat"), scratch("net-seat-logs"));
    let listen = format!("tcp/127.0.0.1:{}", port(2));
    let args = group_args(&["--iterations", "3", "--remote-learners", "2", "--learner-listen", &listen]);
    let leader = Watched::new(start_train(&dir, &args));
    let run = learner::run::options::run_id_of(&dir);
    let rank = |n: &str, log: &str| {
        skein()
            .args(["learner-rank", "--run", &run, "--remote", &listen, "--rank", n, "--join-timeout", "60"])
            .stdout(std::process::Stdio::null())
            .stderr(std::fs::File::create(logs.join(log)).unwrap())
            .spawn()
            .unwrap()
    };
    let mut first = rank("1", "rank1-first.log");
    if !wait_for(Duration::from_secs(120), || leader.said("learner rank 1 joined")) {
        leader.interrupt();
        let (_, log) = leader.finish();
        panic!("rank 1 never joined: {}\nleader: {log}", read(&logs.join("rank1-first.log")));
    }
    first.kill().unwrap();
    let _ = first.wait();
    if !wait_for(Duration::from_secs(60), || leader.said("its seat is open again")) {
        leader.interrupt();
        panic!("the leader kept the dead rank's seat: {}", leader.finish().1);
    }
    let (mut again, mut second) = (rank("1", "rank1-again.log"), rank("2", "rank2.log"));
    let (ok, log) = leader.finish();
    let (a, b) = (wait_exit(&mut again, Duration::from_secs(30)), wait_exit(&mut second, Duration::from_secs(30)));
    assert!(ok, "leader: {log}\nrank 1 again: {}", read(&logs.join("rank1-again.log")));
    assert!(a.is_some_and(|s| s.success()) && b.is_some_and(|s| s.success()), "{log}");
    assert!(!log.contains("lost rank") && !log.contains("failed iteration"), "{log}");
    assert!(weights(&dir, 3) == weights(&one, 3), "the re-seated group trained other weights than one learner");
}

/// A leader host and a rank host: namespaces joined by a veth pair, each with its own
/// iceoryx2 root.
struct TwoHosts {
    net: VethPair,
    _dir: Scratch,
    side_a: PathBuf,
    side_b: PathBuf,
    run_dir: PathBuf,
    endpoint: String,
    names: [String; 2],
}

impl TwoHosts {
    /// None, after saying SKIPPED, without root or iproute2.
    fn new(tag: &str, name: &str) -> Option<Self> {
        let net = match VethPair::create(tag, true) {
            Ok(h) => h,
            Err(e) => {
                eprintln!("SKIPPED: two network namespaces need root and iproute2 ({e})");
                return None;
            }
        };
        let dir = scratch(name);
        let names = [format!("leader-host-{tag}"), format!("rank-host-{tag}")];
        let (side_a, side_b) = (host_dir(&dir, &names[0]), host_dir(&dir, &names[1]));
        let run_dir = side_a.join("run");
        // The secure recipe: mutual TLS, the run's credentials made by `skein train`.
        let endpoint = format!("tls/{}:7449", net.ip_a);
        Some(TwoHosts { net, _dir: dir, side_a, side_b, run_dir, endpoint, names })
    }

    /// `skein ARGS` on side A or B, stderr to `log`.
    fn skein_on(&self, on_a: bool, args: &[&str], log: &Path) -> Child {
        let cwd = if on_a { &self.side_a } else { &self.side_b };
        common::skein_on(&self.net, on_a, cwd, args, log)
    }

    /// The leader: `iterations` of the group run, one rank expected from the other host.
    fn leader(&self, iterations: &str, log: &Path) -> Child {
        let cfg = small_config();
        let mut args = vec!["train", "--config", cfg.to_str().unwrap(), "--run-dir", self.run_dir.to_str().unwrap()];
        args.extend(group_args(&[
            "--iterations",
            iterations,
            "--remote-learners",
            "1",
            "--learner-listen",
            &self.endpoint,
            "--learner-timeout",
            "5s",
        ]));
        self.skein_on(true, &args, log)
    }

    /// The rank on the other host, with the credentials `skein credentials` issued it
    /// from the run's CA (once).
    fn rank(&self, log: &Path) -> Child {
        let run = learner::run::options::run_id_of(&self.run_dir);
        let creds = self.side_b.join("tls");
        if !creds.exists() {
            assert!(
                wait_for(Duration::from_secs(60), || self.run_dir.join("tls/ca.pem").exists()),
                "the leader made no credentials"
            );
            common::issue_credentials(&self.run_dir, &creds);
        }
        let args = ["learner-rank", "--run", &run, "--remote", &self.endpoint, "--tls-dir", creds.to_str().unwrap()];
        self.skein_on(false, &args, log)
    }
}

impl Drop for TwoHosts {
    fn drop(&mut self) {
        for name in &self.names {
            let _ = std::fs::remove_dir_all(iceoryx2_host_root(name));
        }
    }
}

fn read(log: &Path) -> String {
    std::fs::read_to_string(log).unwrap_or_default()
}

/// A rank on another host joins the group over Zenoh; the group ends with one learner's
/// weights and losses, and `train.log` names the rank's host.
#[test]
fn a_rank_on_another_host_joins_over_zenoh_and_the_group_ends_with_one_learners_weights() {
    let Some(hosts) = TwoHosts::new("lgj", "group-hosts-join") else { return };
    let one = one_learner("group-hosts-join-one", "3");
    let (la, lb) = (hosts.side_a.join("leader.log"), hosts.side_b.join("rank.log"));
    let mut leader = hosts.leader("3", &la);
    let mut rank = hosts.rank(&lb);
    let status = wait_exit(&mut leader, Duration::from_secs(240));
    assert!(status.is_some_and(|s| s.success()), "leader: {}\nrank: {}", read(&la), read(&lb));
    let rank_status = wait_exit(&mut rank, Duration::from_secs(20));
    assert!(rank_status.is_some_and(|s| s.success()), "the rank did not stop with the run: {}", read(&lb));
    let log = read(&la);
    assert!(log.contains("1 on other hosts"), "{log}");
    assert!(!log.contains("lost rank") && !log.contains("failed iteration"), "{log}");
    assert!(read(&lb).contains("rank 1 of a group of 2"), "{}", read(&lb));
    assert!(weights(&hosts.run_dir, 3) == weights(&one, 3), "across hosts the group trained other weights than one");
    for (a, b) in metrics(&one).iter().zip(&metrics(&hosts.run_dir)) {
        assert_eq!(a["policy_loss"], b["policy_loss"]);
        assert_eq!(a["value_loss"], b["value_loss"]);
    }
    let train_log = std::fs::read_to_string(hosts.run_dir.join("train.log")).unwrap();
    assert!(train_log.contains("learner rank 1 joined (run="), "{train_log}");
}

/// The link to the rank's host is cut mid-run: the leader drops the rank once its link's
/// lease runs out, computes the rest itself, and ends with one learner's weights; the
/// rank, cut off, exits with an error saying its leader is gone.
#[test]
fn a_rank_whose_link_is_cut_is_dropped_and_the_group_ends_with_one_learners_weights() {
    let Some(hosts) = TwoHosts::new("lgc", "group-hosts-cut") else { return };
    let one = one_learner("group-hosts-cut-one", "40");
    let (la, lb) = (hosts.side_a.join("leader.log"), hosts.side_b.join("rank.log"));
    let mut leader = hosts.leader("40", &la);
    let mut rank = hosts.rank(&lb);
    assert!(
        wait_for(Duration::from_secs(180), || metrics(&hosts.run_dir).len() >= 2),
        "no iteration 2: {}\n{}",
        read(&la),
        read(&lb)
    );
    hosts.net.set_link(false).expect("link down");
    let rank_status = wait_exit(&mut rank, Duration::from_secs(60));
    hosts.net.set_link(true).expect("link up");
    let status = wait_exit(&mut leader, Duration::from_secs(240));
    let (log, rank_log) = (read(&la), read(&lb));
    assert!(status.is_some_and(|s| s.success()), "leader: {log}\nrank: {rank_log}");
    assert!(rank_status.is_some_and(|s| !s.success()), "the cut-off rank did not fail: {rank_log}");
    assert!(rank_log.contains("leader is gone") || rank_log.contains("left this rank out"), "{rank_log}");
    assert!(
        log.contains("learner rank 1") && log.contains("goes on without it") || log.contains("lost rank 1"),
        "{log}"
    );
    assert_eq!(metrics(&hosts.run_dir).len(), 40, "{log}");
    assert!(weights(&hosts.run_dir, 40) == weights(&one, 40), "after the cut the group trained other weights than one");
}

/// Bad flags of a group across hosts are refused before anything runs, naming them; a
/// rank that finds no leader says where it looked.
#[test]
fn bad_cross_host_group_flags_are_refused_naming_them() {
    let dir = scratch("group-hosts-bad");
    let cfg = small_config();
    let train = |extra: &[&str]| {
        let mut c = skein();
        c.args(["train", "--config", cfg.to_str().unwrap(), "--run-dir", dir.to_str().unwrap(), "--iterations", "1"]);
        c.args(extra).output().unwrap()
    };
    let out = train(&["--remote-learners", "1"]);
    assert_eq!(out.status.code(), Some(2), "{}", String::from_utf8_lossy(&out.stderr));
    assert!(String::from_utf8_lossy(&out.stderr).contains("--learner-listen"));
    let out = train(&["--learner-listen", "tcp/127.0.0.1:7450"]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{err}");
    assert!(err.contains("--learner-listen") && err.contains("--learners"), "{err}");
    let out = train(&["--learners", "2", "--learner-listen", "127.0.0.1:7450"]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{err}");
    assert!(err.contains("tcp/HOST:PORT"), "{err}");
    assert!(!dir.join("checkpoints").exists(), "a refused run wrote its directory");
    let listen = format!("tcp/127.0.0.1:{}", port(1));
    let t = Instant::now();
    let out =
        skein().args(["learner-rank", "--run", "nobody", "--remote", &listen, "--join-timeout", "2"]).output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && err.contains(&listen), "{err}");
    assert!(t.elapsed() < Duration::from_secs(30), "a rank with no leader took {:?} to give up", t.elapsed());
}
