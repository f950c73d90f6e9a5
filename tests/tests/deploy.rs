//! `skein deploy` as a user runs it: a trained team exported, then run decentralised
//! (a world process, one process per agent with its own exported policy and safety
//! filter, over Zenoh), against `skein eval` on the same scenes.

mod common;
use common::*;
use learner::eval::{PolicyChoice, default_steps, load_policy};
use std::path::{Path, PathBuf};

/// The trained heterogeneous team the tests deploy (the VMAS reproduction's R4).
fn trained_run() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("reproduction/paper-vmas/R4")
}

/// `skein export` of the trained run into `dir`.
fn export(dir: &Path) -> PathBuf {
    let out = dir.join("export");
    let r = skein().args(["export"]).arg(trained_run()).arg("--out").arg(&out).output().unwrap();
    assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
    out
}

/// Per scene, per step, per agent: (position, velocity, alpha) as f64 of the sim's f32.
type Trace = Vec<Vec<Vec<([f64; 2], [f64; 2], f64)>>>;

/// `skein eval`'s trajectories of env 0..scenes (its default seed and steps), up to each
/// episode's end, with the targets acquired and collisions of each.
fn eval_trace(scenes: usize, sets: &[String]) -> (Trace, Vec<(u32, u32)>) {
    let loaded = load_policy(Some(&trained_run()), None, sets, PolicyChoice::Trained, "eval").unwrap();
    let cfg = &loaded.cfg;
    let spec =
        actor::eval::EvalSpec { episodes: scenes, steps: default_steps(None, cfg), seed: 1_000_003 + cfg.train.seed };
    let n = cfg.env.agents.n_holonomic as usize + cfg.env.agents.n_diff_drive as usize;
    let mut trace: Trace = vec![Vec::new(); scenes];
    let mut over = vec![false; scenes];
    let ev = actor::eval::evaluate_with(cfg, loaded.policy(PolicyChoice::Trained), spec, |_, _, out| {
        for e in 0..scenes {
            if over[e] {
                continue;
            }
            let done = out.done[e] == 1;
            let (pos, vel) = if done { (&out.final_pos, &out.final_vel) } else { (&out.pos, &out.vel) };
            let at = |b: &[f32], i: usize| [f64::from(b[(e * n + i) * 2]), f64::from(b[(e * n + i) * 2 + 1])];
            trace[e].push((0..n).map(|i| (at(pos, i), at(vel, i), f64::from(out.alpha[e * n + i]))).collect());
            over[e] = done;
        }
    })
    .unwrap();
    let outcomes = ev.episodes.iter().map(|m| (m.targets_acquired, m.collisions)).collect();
    (trace, outcomes)
}

/// A deploy trace file as a `Trace`.
fn read_trace(path: &Path) -> Trace {
    let v: serde_json::Value = serde_json::from_slice(&std::fs::read(path).unwrap()).unwrap();
    let f = |x: &serde_json::Value| x.as_f64().unwrap();
    v["scenes"]
        .as_array()
        .unwrap()
        .iter()
        .map(|scene| {
            scene
                .as_array()
                .unwrap()
                .iter()
                .map(|step| {
                    let alpha = step["alpha"].as_array().unwrap();
                    (0..alpha.len())
                        .map(|i| {
                            let (p, w) = (&step["pos"][i], &step["vel"][i]);
                            ([f(&p[0]), f(&p[1])], [f(&w[0]), f(&w[1])], f(&alpha[i]))
                        })
                        .collect()
                })
                .collect()
        })
        .collect()
}

/// `skein deploy` of `export` with `extra` flags; (report, stderr).
fn deploy(export: &Path, extra: &[&str]) -> (serde_json::Value, String) {
    let out = skein().arg("deploy").arg(export).args(["--json"]).args(extra).output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr).into_owned();
    assert!(out.status.success(), "{err}");
    (serde_json::from_slice(&out.stdout).unwrap_or_else(|e| panic!("{e}: {err}")), err)
}

/// 20 scenes, each agent in its own process, under both filters: the same trajectories
/// as `skein eval`, step for step and bit for bit (positions, velocities, the filter's
/// scale), and the same targets and collisions.
#[test]
fn a_deployed_team_acts_as_skein_eval_on_twenty_scenes_under_both_filters() {
    let dir = scratch("deploy-same");
    let exported = export(&dir);
    for filter in ["paper", "braking"] {
        let set = format!("env.safety.filter=\"{filter}\"");
        let trace = dir.join(format!("trace-{filter}.json"));
        // A generous deadline: on a loaded machine no beacon may miss it here.
        let (report, err) = deploy(
            &exported,
            &["--scenes", "20", "--radio-deadline", "20s", "--set", &set, "--trace", trace.to_str().unwrap()],
        );
        let pids = report["agent_pids"].as_array().unwrap();
        assert_eq!(pids.len(), 3, "{report}");
        assert!(pids.iter().all(|p| p.as_u64().unwrap() as u32 != std::process::id()), "{report}");
        assert_eq!(report["beacons"]["lost"], 0, "{report}");
        assert_eq!(report["beacons"]["late"], 0, "{report}");
        let got = read_trace(&trace);
        let (want, outcomes) = eval_trace(20, std::slice::from_ref(&set));
        assert_eq!(got.len(), 20);
        for (k, (g, w)) in got.iter().zip(&want).enumerate() {
            assert_eq!(
                g.len(),
                w.len(),
                "{filter}: scene {k} lasted {} steps deployed, {} in eval: {err}",
                g.len(),
                w.len()
            );
            for (t, (gs, ws)) in g.iter().zip(w).enumerate() {
                assert_eq!(gs, ws, "{filter}: scene {k} parts at step {t}");
            }
            let s = &report["per_scene"][k];
            assert_eq!(
                (s["targets_acquired"].as_u64().unwrap() as u32, s["collisions"].as_u64().unwrap() as u32),
                outcomes[k]
            );
        }
        // The filter acted somewhere, so its decentralised copy was put to work.
        assert!(report["interventions"].as_u64().unwrap() > 0 || filter == "paper", "{report}");
    }
}

/// A beacon lost, or later than the radio deadline, is a neighbour out of range, never
/// an older value taken for this step's: with every beacon lost (and again with every
/// one late) a deployed team acts as `skein eval` does where no agent is within r_c of
/// another (the paper's filter; r_c enters the braking one's speed bound).
#[test]
fn with_every_beacon_lost_or_late_the_agents_act_as_if_alone() {
    let dir = scratch("deploy-alone");
    let exported = export(&dir);
    let (want, _) = eval_trace(5, &["env.comm.comm_radius=0.0".to_string()]);
    let radios: [&[&str]; 2] =
        [&["--radio-loss", "1", "--radio-deadline", "2ms"], &["--radio-latency", "40ms", "--radio-deadline", "20ms"]];
    for radio in radios {
        let trace = dir.join("trace.json");
        let (report, _) =
            deploy(&exported, &[&["--scenes", "5", "--trace", trace.to_str().unwrap()][..], radio].concat());
        assert_eq!(report["beacons"]["heard"], 0, "{radio:?}: {report}");
        assert!(report["beacons"]["lost"].as_u64().unwrap() + report["beacons"]["late"].as_u64().unwrap() > 0);
        assert_eq!(read_trace(&trace), want, "{radio:?}: agents that heard nothing did not act alone");
    }
}

/// An agent killed mid-run stops the deployment at once with an error naming it, and
/// no agent process is left behind.
#[test]
fn a_killed_agent_stops_the_deployment_naming_it() {
    let dir = scratch("deploy-kill");
    let exported = export(&dir);
    let child = skein()
        .arg("deploy")
        .arg(&exported)
        .args(["--scenes", "200", "--agent-timeout", "60s"])
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let export_arg = exported.to_str().unwrap().to_string();
    let agent = |i: &str| pids_with(&["deploy-agent", &export_arg, "--agent", i]);
    assert!(wait_for(std::time::Duration::from_secs(60), || agent("1").len() == 1), "agent 1 never ran");
    let all: Vec<u32> = ["0", "1", "2"].iter().flat_map(|i| agent(i)).collect();
    std::thread::sleep(std::time::Duration::from_secs(1));
    kill9(agent("1")[0]);
    let t = std::time::Instant::now();
    let (ok, err) = finish(child);
    assert!(!ok, "{err}");
    assert!(t.elapsed() < std::time::Duration::from_secs(30), "the world took {:?} to notice", t.elapsed());
    assert!(err.contains("agent 1 "), "{err}");
    assert!(
        wait_for(std::time::Duration::from_secs(10), || all.iter().all(|&p| !alive(p))),
        "an agent outlived the world"
    );
}

/// What is not an export, a bad radio setting or a team without its policy is refused
/// before anything starts, naming what is wrong.
#[test]
fn bad_deploy_input_is_refused_naming_it() {
    let dir = scratch("deploy-bad");
    let exported = export(&dir);
    let run = |args: &[&str]| {
        let out = skein().args(args).output().unwrap();
        (out.status.code(), String::from_utf8_lossy(&out.stderr).into_owned())
    };
    let empty = dir.join("empty");
    std::fs::create_dir_all(&empty).unwrap();
    let (code, err) = run(&["deploy", empty.to_str().unwrap()]);
    assert_eq!(code, Some(2), "{err}");
    assert!(err.contains("skein export RUN"), "{err}");
    let (code, err) = run(&["deploy", exported.to_str().unwrap(), "--radio-loss", "1.5"]);
    assert_eq!(code, Some(2), "{err}");
    assert!(err.contains("fraction from 0 to 1"), "{err}");
    let (code, err) = run(&["deploy", exported.to_str().unwrap(), "--scenes", "0"]);
    assert_eq!(code, Some(2), "{err}");
    for (flags, says) in [
        (&["--radio-deadline", "0ms"][..], "above 0"),
        (&["--agent-timeout", "0s"][..], "above 0"),
        (&["--listen", "quic/127.0.0.1:0", "--tls-dir", "/nonexistent/creds"][..], "no such directory"),
        (&["--trace", "/nonexistent/dir/t.json"][..], "--trace"),
    ] {
        let (code, err) = run(&[&["deploy", exported.to_str().unwrap()][..], flags].concat());
        assert!(code == Some(2) || flags[0] == "--trace" && code == Some(1), "{flags:?}: {err}");
        assert!(err.contains(says), "{flags:?}: {err}");
        assert!(!err.contains("joined"), "{flags:?} started the agents: {err}");
    }
    // A config.toml edited to another team than the one trained is refused, named.
    let edited = dir.join("edited");
    std::fs::create_dir_all(&edited).unwrap();
    for f in ["policy.json", "holonomic.onnx", "diff_drive.onnx"] {
        std::fs::copy(exported.join(f), edited.join(f)).unwrap();
    }
    let toml = std::fs::read_to_string(exported.join("config.toml")).unwrap();
    assert!(toml.contains("n_holonomic = 2"), "{toml}");
    std::fs::write(edited.join("config.toml"), toml.replace("n_holonomic = 2", "n_holonomic = 3")).unwrap();
    let (code, err) = run(&["deploy", edited.to_str().unwrap(), "--scenes", "1"]);
    assert_ne!(code, Some(0), "{err}");
    assert!(err.contains("n_holonomic = 3") && err.contains("trained with 2"), "{err}");
    std::fs::remove_file(exported.join("diff_drive.onnx")).unwrap();
    let (code, err) = run(&["deploy", exported.to_str().unwrap(), "--scenes", "1"]);
    assert_ne!(code, Some(0), "{err}");
    assert!(err.contains("diff_drive.onnx"), "{err}");
}

/// `--external`: the world starts no agent and prints each one's command line; agents
/// started from those lines by hand (as on robots) join and the scenes run.
#[test]
fn agents_started_by_hand_from_the_printed_lines_join_an_external_deployment() {
    let dir = scratch("deploy-external");
    let exported = export(&dir);
    let report = dir.join("report.json");
    let world = Watched::new(
        skein()
            .arg("deploy")
            .arg(&exported)
            .args(["--external", "--scenes", "2", "--json", "--set", "env.safety.filter=\"braking\""])
            .stdout(std::fs::File::create(&report).unwrap())
            .stderr(std::process::Stdio::piped())
            .spawn()
            .unwrap(),
    );
    assert!(wait_for(std::time::Duration::from_secs(30), || world.said("waiting for agent 2")), "{}", world.log());
    let mut agents: Vec<_> = (0..3)
        .map(|i| {
            // The line as a user pastes it into a shell (with a filter set, so it has quotes).
            let line = agent_line(&world, i);
            std::process::Command::new("sh").args(["-c", &line]).stdout(std::process::Stdio::null()).spawn().unwrap()
        })
        .collect();
    let (ok, err) = world.finish();
    assert!(ok, "{err}");
    for a in &mut agents {
        assert!(a.wait().unwrap().success(), "an agent failed: {err}");
    }
    let r: serde_json::Value = serde_json::from_slice(&std::fs::read(&report).unwrap()).unwrap();
    assert_eq!(r["per_scene"].as_array().unwrap().len(), 2, "{r}");
    assert_eq!(r["agent_pids"].as_array().unwrap().len(), 0, "{r}");
    assert_eq!(r["filter"], "braking", "{r}");
    // The agents' radio counts reach the world's report, started by hand as they are.
    assert_eq!(r["radio_reports"], 3, "{r}");
    assert!(r["beacons"]["heard"].as_u64().unwrap() > 0, "{r}");
}

/// An `--external` deployment of one scene, once it has printed every agent's line.
fn external_world(exported: &Path) -> Watched {
    let world = Watched::new(
        skein()
            .arg("deploy")
            .arg(exported)
            .args(["--external", "--scenes", "1", "--join-timeout", "30s"])
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::piped())
            .spawn()
            .unwrap(),
    );
    assert!(wait_for(std::time::Duration::from_secs(30), || world.said("waiting for agent 2")), "{}", world.log());
    world
}

/// The shell line `world` printed for agent `i`, with this build's binary for `skein`.
fn agent_line(world: &Watched, i: usize) -> String {
    let marker = format!("waiting for agent {i}: skein ");
    let line = world.log().lines().find_map(|l| l.split_once(marker.as_str()).map(|(_, c)| c.to_string()));
    format!("{} {}", env!("CARGO_BIN_EXE_skein-e2e"), line.unwrap_or_else(|| panic!("no line for agent {i}")))
}

/// A robot set up with another filter than the world's is refused when it joins, named.
#[test]
fn an_agent_under_another_config_is_refused_naming_it() {
    let dir = scratch("deploy-mismatch");
    let exported = export(&dir);
    let world = external_world(&exported);
    let line = agent_line(&world, 0);
    let line = format!("{line} --set env.safety.filter='\"off\"'");
    let mut agent =
        std::process::Command::new("sh").args(["-c", &line]).stdout(std::process::Stdio::null()).spawn().unwrap();
    let (ok, err) = world.finish();
    assert!(!ok, "{err}");
    assert!(err.contains("agent 0 acts under another config"), "{err}");
    // The agent leaves once the world is gone, and says it did not end well.
    let mut status = None;
    assert!(
        wait_for(std::time::Duration::from_secs(40), || {
            status = agent.try_wait().unwrap();
            status.is_some()
        }),
        "the agent stayed"
    );
    assert!(!status.unwrap().success(), "an agent whose world failed exited 0");
}

/// Off loopback the world's link is mutual TLS over QUIC: `--listen quic/...` makes
/// the deployment's CA and the world's certificate in EXPORT/tls (keys 0600), and its
/// agents join and act as over plain TCP, run after run; zenoh's tls/ link (which drops
/// under this traffic) is refused, naming quic/; plain TCP on an address others reach
/// needs --insecure.
#[test]
fn a_deployment_runs_over_mutual_tls_on_quic_and_plain_tcp_off_loopback_is_refused() {
    use std::os::unix::fs::PermissionsExt;
    let dir = scratch("deploy-quic");
    let exported = export(&dir);
    let plain = dir.join("plain.json");
    deploy(&exported, &["--scenes", "3", "--radio-deadline", "20s", "--trace", plain.to_str().unwrap()]);
    let mut err = String::new();
    for run in 0..3 {
        let quic = dir.join(format!("quic-{run}.json"));
        let (report, e) = deploy(
            &exported,
            &[
                "--listen",
                "quic/127.0.0.1:0",
                "--scenes",
                "3",
                "--radio-deadline",
                "20s",
                "--trace",
                quic.to_str().unwrap(),
            ],
        );
        assert_eq!(report["radio_reports"], 3, "{report}");
        assert_eq!(report["beacons"]["late"], 0, "{report}");
        assert!(read_trace(&quic) == read_trace(&plain), "run {run} over QUIC acted otherwise than over TCP: {e}");
        err.push_str(&e);
    }
    assert!(err.contains("made the deployment's credentials"), "{err}");
    for key in ["ca.key", "host.key"] {
        let mode = std::fs::metadata(exported.join("tls").join(key)).unwrap().permissions().mode() & 0o777;
        assert_eq!(mode, 0o600, "{key}");
    }
    for (listen, says) in [("tcp/0.0.0.0:0", "--insecure"), ("tls/127.0.0.1:0", "quic/127.0.0.1:0")] {
        let out = skein().arg("deploy").arg(&exported).args(["--listen", listen]).output().unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{err}");
        assert!(err.contains(says) && err.contains("quic/"), "{err}");
    }
}

/// Ctrl-C stops a deployment within a second or two: the world tells its agents to
/// stop, says it was interrupted, and leaves no agent behind.
#[test]
fn ctrl_c_stops_a_deployment_and_its_agents() {
    let dir = scratch("deploy-int");
    let exported = export(&dir);
    let world = Watched::new(
        skein()
            .arg("deploy")
            .arg(&exported)
            .args(["--scenes", "200"])
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::piped())
            .spawn()
            .unwrap(),
    );
    assert!(wait_for(std::time::Duration::from_secs(60), || world.said("agents joined")), "{}", world.log());
    let export_arg = exported.to_str().unwrap().to_string();
    let agents = pids_with(&["deploy-agent", &export_arg]);
    assert_eq!(agents.len(), 3, "{agents:?}");
    std::thread::sleep(std::time::Duration::from_millis(500));
    world.interrupt();
    let t = std::time::Instant::now();
    let (ok, err) = world.finish();
    assert!(!ok && err.contains("interrupted"), "{err}");
    assert!(t.elapsed() < std::time::Duration::from_secs(10), "Ctrl-C took {:?}", t.elapsed());
    assert!(wait_for(std::time::Duration::from_secs(5), || agents.iter().all(|&p| !alive(p))), "an agent stayed");
}

/// Two robots started with one index: the second is refused by name, before or during
/// the run, and the deployment stops (a newcomer never replaces a member).
#[test]
fn an_agent_index_held_twice_is_refused_naming_it() {
    let dir = scratch("deploy-twice");
    let exported = export(&dir);
    let world = external_world(&exported);
    let line = agent_line(&world, 0);
    let start =
        || std::process::Command::new("sh").args(["-c", &line]).stderr(std::process::Stdio::null()).spawn().unwrap();
    let mut twins = [start(), start()];
    let (ok, err) = world.finish();
    assert!(!ok, "{err}");
    assert!(err.contains("agent 0 joined twice"), "{err}");
    for t in &mut twins {
        assert!(wait_for(std::time::Duration::from_secs(30), || t.try_wait().unwrap().is_some()), "an agent stayed");
    }
}
