//! `skein deploy EXPORT`: the team run decentralised, as on robots. A world process (this
//! one) runs the sim and plays every robot's sensors; each agent is its own process
//! (`skein deploy-agent`, [`agent`]) with its own copy of the exported policy and safety
//! filter, seeing only its own observation and the beacons of the agents within r_c,
//! all over Zenoh. The world is a Zenoh router on one endpoint; agents are clients of it
//! (started here, or by hand on other hosts with `--external`).
//!
//! Each step: the world sends agent i its sensors (`sensor/i`: observation row and
//! state); agent i sends its beacon (`beacon/i`) to every agent, waits for the others'
//! of the same step until the radio deadline, acts and filters (`command/i`); the world
//! steps the sim under the commanded movements once all n are in. Scene k is env k of
//! `skein eval`'s seed, so without radio faults a deployment's trajectories are
//! `skein eval`'s, action for action.

pub mod agent;
pub mod policy;
pub mod radio;
pub mod wire;

use anyhow::{Context, bail};
use policy::export_config;
use serde::Serialize;
use sim::safety_filter::FilterOutcome;
use sim::{StepOutput, VecEnv};
use std::collections::BTreeMap;
use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::{Child, Command as Process, Stdio};
use std::sync::mpsc::{RecvTimeoutError, channel};
use std::time::{Duration, Instant};
use wire::{Command, Observed};
use zenoh::Wait;

/// `skein deploy` options.
#[derive(Debug, Clone, clap::Args)]
pub struct DeployArgs {
    /// The export's directory (`skein export RUN` writes RUN/export), or a run directory
    /// that holds one.
    pub export: PathBuf,
    /// Scenes to run: env 0..N of the evaluation seed, one episode each.
    #[arg(long, default_value_t = 20)]
    pub scenes: u32,
    /// Steps per episode at most (default: `skein eval`'s, the paper's 100).
    #[arg(long)]
    pub steps: Option<usize>,
    /// Seed of the scenes (default: `skein eval`'s, 1000003 + train.seed).
    #[arg(long)]
    pub seed: Option<u64>,
    /// Config overrides for the world and every agent, KEY=VALUE (e.g.
    /// env.safety.filter="braking").
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub sets: Vec<String>,
    /// The world's Zenoh endpoint (port 0: a free one): quic/HOST:PORT (mutual TLS over
    /// QUIC) or, on loopback or with --insecure, tcp/HOST:PORT.
    #[arg(long, default_value = "tcp/127.0.0.1:0")]
    pub listen: String,
    /// With a quic/ endpoint: the world's credentials (default: EXPORT/tls, made there
    /// with a CA of its own when missing); and --insecure for plain TCP off loopback.
    #[command(flatten)]
    pub link: crate::bridge::LinkArgs,
    /// More names (hostnames, addresses) for the world's certificate, which agents
    /// check when they connect.
    #[arg(long = "tls-name", value_name = "NAME")]
    pub tls_names: Vec<String>,
    /// Start no agents: print their command lines and wait for them to join (robots,
    /// or other hosts).
    #[arg(long)]
    pub external: bool,
    /// How long the agents may take to join.
    #[arg(long, default_value = "60s", value_parser = radio::positive_duration)]
    pub join_timeout: Duration,
    /// How long the world waits for an agent's command before it stops, naming it.
    #[arg(long, default_value = "10s", value_parser = radio::positive_duration)]
    pub agent_timeout: Duration,
    #[command(flatten)]
    pub radio: radio::RadioArgs,
    /// Write every step's positions, velocities and filter scales (JSON).
    #[arg(long)]
    pub trace: Option<PathBuf>,
    /// Print the report as JSON.
    #[arg(long)]
    pub json: bool,
}

/// The Zenoh keys of deployment `session`.
pub struct DeployKeys(String);

impl DeployKeys {
    pub fn new(session: &str) -> Self {
        DeployKeys(format!("skein/deploy/{session}"))
    }
    pub fn sensor(&self, i: usize) -> String {
        format!("{}/sensor/{i}", self.0)
    }
    pub fn beacon(&self, i: usize) -> String {
        format!("{}/beacon/{i}", self.0)
    }
    pub fn beacons(&self) -> String {
        format!("{}/beacon/*", self.0)
    }
    pub fn command(&self, i: usize) -> String {
        format!("{}/command/{i}", self.0)
    }
    pub fn commands(&self) -> String {
        format!("{}/command/*", self.0)
    }
    pub fn stop(&self) -> String {
        format!("{}/stop", self.0)
    }
    pub fn world_alive(&self) -> String {
        format!("{}/alive/world", self.0)
    }
    /// Agent i's token, naming the hash of the config it acts under and a mark of its
    /// process (two processes holding one index differ in it).
    pub fn agent_alive(&self, i: usize, config: u64, nonce: u64) -> String {
        format!("{}/alive/agent/{i}/{config:016x}/{nonce:016x}", self.0)
    }
    pub fn agents_alive(&self) -> String {
        format!("{}/alive/agent/*/*/*", self.0)
    }
    /// Agent i's second token: it has heard every other agent and been heard by each.
    pub fn agent_ready(&self, i: usize) -> String {
        format!("{}/ready/{i}", self.0)
    }
    pub fn agents_ready(&self) -> String {
        format!("{}/ready/*", self.0)
    }
    /// Agent i's hello to the others before the scenes (whom it has heard).
    pub fn hello(&self, i: usize) -> String {
        format!("{}/hello/{i}", self.0)
    }
    pub fn hellos(&self) -> String {
        format!("{}/hello/*", self.0)
    }
    /// Agent i's radio counts, sent once the scenes are done.
    pub fn report(&self, i: usize) -> String {
        format!("{}/report/{i}", self.0)
    }
    pub fn reports(&self) -> String {
        format!("{}/report/*", self.0)
    }
}

/// The hash of a resolved config (its TOML), which the world and every agent must share.
pub fn config_hash(cfg: &shared::config::Config) -> anyhow::Result<u64> {
    Ok(session_hash(&cfg.to_toml()?))
}

/// The 64-bit id of a deployment's frames (FNV-1a of its name).
pub fn session_hash(session: &str) -> u64 {
    session.bytes().fold(0xcbf2_9ce4_8422_2325, |h, b| (h ^ u64::from(b)).wrapping_mul(0x0100_0000_01b3))
}

/// One scene's outcome.
#[derive(Debug, Clone, Serialize)]
pub struct SceneReport {
    pub scene: u32,
    pub steps: u32,
    pub targets_acquired: u32,
    pub collisions: u32,
    pub interventions: u32,
    pub infeasible: u32,
}

/// What `skein deploy` reports.
#[derive(Debug, Clone, Serialize)]
pub struct DeployReport {
    pub export: String,
    pub filter: String,
    pub seed: u64,
    pub scenes: u32,
    pub max_steps: usize,
    pub radio_latency_ms: f64,
    pub radio_loss: f64,
    pub radio_deadline_ms: f64,
    /// Targets acquired per scene, mean, of n_t.
    pub targets_acquired_mean: f64,
    pub n_targets: u32,
    /// Collisions summed over scenes, and scenes with at least one.
    pub collisions: u32,
    pub scenes_with_collision: u32,
    /// Steps where an agent's filter scaled its movement down (alpha < 1), summed.
    pub interventions: u32,
    /// The agents' radios, summed over those that sent their counts.
    pub beacons: agent::RadioCounts,
    /// How many agents sent their radio counts (all of them, unless one failed).
    pub radio_reports: usize,
    /// The process of each agent this deployment started (empty with --external).
    pub agent_pids: Vec<u32>,
    pub seconds: f64,
    pub per_scene: Vec<SceneReport>,
}

/// One step of a trace: per agent, position and velocity (the sim's f32 buffers, before
/// an episode's reset) and the filter's alpha, each written as the f64 of that f32 (so
/// the JSON gives back the exact value).
#[derive(Debug, Clone, Serialize)]
pub struct TraceStep {
    pub pos: Vec<[f64; 2]>,
    pub vel: Vec<[f64; 2]>,
    pub alpha: Vec<f64>,
}

/// How long the world waits for a step's commands before it sends the sensors again.
const RESEND: Duration = Duration::from_secs(1);

/// How long the world waits for radio reports once every agent has left.
const REPORT_GRACE: Duration = Duration::from_millis(500);

/// Child processes killed when dropped (a world that fails leaves no agent behind).
struct Agents(Vec<Child>);

impl Drop for Agents {
    fn drop(&mut self) {
        for c in &mut self.0 {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

/// The export directory `target` names: itself, or RUN/export.
fn export_dir(target: &Path) -> anyhow::Result<PathBuf> {
    if target.join("policy.json").is_file() {
        return Ok(target.to_path_buf());
    }
    if target.join("export/policy.json").is_file() {
        return Ok(target.join("export"));
    }
    crate::usage_bail!(
        "{}: no exported policy there (policy.json); write one with `skein export RUN` and deploy RUN/export",
        target.display()
    );
}

/// `a` as a POSIX shell reads it back: as it is when plain, else in single quotes.
fn shell_quoted(a: &str) -> String {
    if !a.is_empty() && a.chars().all(|c| c.is_ascii_alphanumeric() || "-_./:=@%+,".contains(c)) {
        a.to_string()
    } else {
        format!("'{}'", a.replace('\'', "'\\''"))
    }
}

/// A deployment's link: `quic/HOST:PORT` (mutual TLS 1.3 over QUIC, with the same
/// credentials as the run's tls/ links) or `tcp/HOST:PORT`. Not zenoh's tls/ link: the
/// published one dropped under a deployment's steady two-way traffic ("handshake not
/// complete" within seconds: it read and wrote one rustls stream from two tasks,
/// eclipse-zenoh/zenoh#2557), so deployments were built and tested on QUIC (quinn keeps
/// its streams apart). skein's patched tls/ link (`learner/vendor/zenoh-link-tls`)
/// fixes that race, but no deployment has run over it yet.
///
/// Returns how `endpoint` (given by `flag`) is secured: the credentials of `tls_dir`
/// for quic/, none for tcp/ on loopback or with `insecure` (else a usage error).
pub fn link_security(
    flag: &str,
    endpoint: &str,
    link: &crate::bridge::LinkArgs,
) -> anyhow::Result<crate::bridge::LinkSecurity> {
    if let Some(rest) = endpoint.strip_prefix("tls/") {
        crate::usage_bail!(
            "{flag} {endpoint}: a deployment's link is quic/{rest} (the same mutual TLS, over QUIC): deployments are \
             built and tested on QUIC, not on the tls/ link of training runs"
        );
    }
    if let Some(rest) = endpoint.strip_prefix("tcp/")
        && !link.insecure
        && !crate::bridge::tls::split_endpoint(endpoint).is_some_and(|(_, h)| crate::bridge::tls::is_loopback(h))
    {
        crate::usage_bail!(
            "{flag} {endpoint}: plain TCP on a non-loopback address lets any host that reaches it read the robots' \
             sensors and send them commands; use quic/{rest} (mutual TLS with the deployment's credentials), or pass \
             --insecure on a network nobody else can reach"
        );
    }
    // The rules of the run's links, with quic/ standing where tls/ does.
    let as_tls = endpoint.strip_prefix("quic/").map(|rest| format!("tls/{rest}"));
    link.security(flag, as_tls.as_deref().unwrap_or(endpoint))
}

/// Applies `security` to the Zenoh config `c` of a deployment: its credentials, and
/// QUIC as the only link where they are given.
pub fn secure(c: &mut zenoh::Config, security: &crate::bridge::LinkSecurity) -> anyhow::Result<()> {
    crate::bridge::tls::apply(c, security)?;
    if matches!(security, crate::bridge::LinkSecurity::Tls(_)) {
        c.insert_json5("transport/link/protocols", "[\"quic\"]")
            .map_err(|e| anyhow::anyhow!("zenoh config transport/link/protocols: {e}"))?;
    }
    Ok(())
}

/// `listen` with a free port on its host where it names port 0 (UDP for quic/).
fn resolve_port(listen: &str) -> anyhow::Result<String> {
    let (proto, rest) = listen.split_once('/').context("PROTO/HOST:PORT")?;
    let (host, port) = rest.rsplit_once(':').context("HOST:PORT")?;
    if port != "0" {
        return Ok(listen.to_string());
    }
    let at = (host.trim_matches(['[', ']']), 0);
    let bound = if proto == "quic" {
        std::net::UdpSocket::bind(at).and_then(|s| s.local_addr())
    } else {
        std::net::TcpListener::bind(at).and_then(|l| l.local_addr())
    };
    let port = bound.with_context(|| format!("--listen {listen}: cannot bind {host}"))?.port();
    Ok(format!("{proto}/{host}:{port}"))
}

/// How the world's link is secured: a quic/ endpoint with `--tls-dir`, or EXPORT/tls
/// (a CA and the world's certificate made there when it holds none); a tcp/ one on
/// loopback, or elsewhere with `--insecure` (else a usage error naming the flags).
fn world_security(args: &DeployArgs, export: &Path, endpoint: &str) -> anyhow::Result<crate::bridge::LinkSecurity> {
    use crate::bridge::tls;
    if !endpoint.starts_with("quic/") {
        return link_security("--listen", endpoint, &args.link);
    }
    if let Some(d) = args.link.tls_dir.as_ref().filter(|d| !d.exists()) {
        crate::usage_bail!(
            "--tls-dir {}: no such directory (the deployment's credentials; leave the flag out to make them in {})",
            d.display(),
            export.join("tls").display()
        );
    }
    let dir = args.link.tls_dir.clone().unwrap_or_else(|| export.join("tls"));
    if !dir.join(tls::CA_CERT).exists() {
        let host = tls::split_endpoint(endpoint).map_or("", |(_, h)| h);
        let names = tls::learner_names(host, &args.tls_names);
        tls::make_run_credentials(&dir, &format!("deploy of {}", export.display()), &names)?;
        tracing::info!(
            "skein deploy: made the deployment's credentials in {} (a CA, and the world's certificate for {}); issue \
             a robot's with `skein credentials --tls-dir {} --out DIR`",
            dir.display(),
            names.join(", "),
            dir.display()
        );
    }
    let link = crate::bridge::LinkArgs { tls_dir: Some(dir), insecure: args.link.insecure };
    link_security("--listen", endpoint, &link)
}

/// What a deployment runs: resolved from its flags and the export.
struct Plan {
    dir: PathBuf,
    cfg: shared::config::Config,
    steps: usize,
    seed: u64,
    deadline: Duration,
    endpoint: String,
    /// How the world's link is secured (the agents it starts get the same credentials).
    security: crate::bridge::LinkSecurity,
    session: String,
    n: usize,
}

/// Runs `skein deploy`.
pub fn run(args: &DeployArgs) -> anyhow::Result<DeployReport> {
    let dir = export_dir(&args.export)?;
    let cfg = export_config(&dir, &args.sets)?;
    let steps = crate::eval::default_steps(args.steps, &cfg);
    crate::usage_ensure!(args.scenes >= 1, "--scenes 0: deploy at least one scene");
    crate::usage_ensure!(
        steps >= 1 && steps <= cfg.env.max_steps as usize,
        "--steps {steps}: from 1 to env.max_steps = {}",
        cfg.env.max_steps
    );
    // (The link's rules are checked on the endpoint as given, port 0 and all.)
    let security = world_security(args, &dir, &args.listen)?;
    let deadline = args.radio.radio_deadline.unwrap_or(Duration::from_secs_f64(cfg.env.dt));
    if args.radio.radio_latency >= deadline {
        tracing::warn!(
            "skein deploy: --radio-latency {:?} is not below the radio deadline {deadline:?}: beacons will be late \
             and every robot will act as if alone",
            args.radio.radio_latency
        );
    }
    if let Some(path) = &args.trace {
        // Checked before anything runs (the file is written at the end).
        std::fs::File::create(path).with_context(|| format!("--trace {}: cannot write it", path.display()))?;
    }
    let plan = Plan {
        seed: args.seed.unwrap_or(1_000_003 + cfg.train.seed),
        deadline,
        security,
        endpoint: resolve_port(&args.listen)?,
        session: format!("{}-{}", std::process::id(), shared::stats::unix_now_s().to_bits() % 1_000_000_007),
        n: (cfg.env.agents.n_holonomic + cfg.env.agents.n_diff_drive) as usize,
        dir,
        cfg,
        steps,
    };
    let mut zc = zenoh::Config::default();
    secure(&mut zc, &plan.security)?;
    let set = |c: &mut zenoh::Config, k: &str, v: String| {
        c.insert_json5(k, &v).map_err(|e| anyhow::anyhow!("zenoh config {k} = {v}: {e}"))
    };
    set(&mut zc, "mode", "\"router\"".into())?;
    set(&mut zc, "scouting/multicast/enabled", "false".into())?;
    set(&mut zc, "listen/endpoints", format!("[\"{}\"]", plan.endpoint))?;
    let session =
        zenoh::open(zc).wait().map_err(|e| anyhow::anyhow!("skein deploy: cannot listen on {}: {e}", plan.endpoint))?;
    let report = serve(args, &plan, &session);
    // Closed before the agents' tokens go (zenoh logs an error for a token it no longer
    // knows when a session is dropped mid-way).
    let _ = session.close().wait();
    report
}

/// The agents' command line (after `skein`).
fn agent_args(args: &DeployArgs, plan: &Plan, i: usize) -> Vec<String> {
    let mut a = vec![
        "deploy-agent".to_string(),
        plan.dir.display().to_string(),
        "--agent".into(),
        i.to_string(),
        "--connect".into(),
        plan.endpoint.clone(),
        "--session".into(),
        plan.session.clone(),
    ];
    for s in &args.sets {
        a.extend(["--set".to_string(), s.clone()]);
    }
    a.extend(args.radio.to_args(plan.deadline));
    match &plan.security {
        // This host's agents use the world's own certificate; a robot elsewhere, its own
        // (`skein credentials`), in place of this directory.
        crate::bridge::LinkSecurity::Tls(dir) => a.extend(["--tls-dir".to_string(), dir.display().to_string()]),
        crate::bridge::LinkSecurity::Plain if args.link.insecure => a.push("--insecure".into()),
        crate::bridge::LinkSecurity::Plain => {}
    }
    a
}

/// Starts the agents (or prints their command lines with `--external`).
fn start_agents(args: &DeployArgs, plan: &Plan) -> anyhow::Result<Agents> {
    let mut agents = Agents(Vec::new());
    if args.external {
        for i in 0..plan.n {
            let line: Vec<String> = agent_args(args, plan, i).iter().map(|a| shell_quoted(a)).collect();
            eprintln!("skein deploy: waiting for agent {i}: skein {}", line.join(" "));
        }
        return Ok(agents);
    }
    let exe = std::env::current_exe().context("the skein binary's path")?;
    for i in 0..plan.n {
        // Its own process group: Ctrl-C in the terminal reaches the world, which stops
        // the agents itself (an agent that took it first would look like one that died).
        let child = Process::new(&exe)
            .process_group(0)
            .args(agent_args(args, plan, i))
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .spawn()
            .with_context(|| format!("cannot start agent {i} ({})", exe.display()))?;
        agents.0.push(child);
    }
    Ok(agents)
}

/// The world's part on `session`: subscriptions, the agents, every scene, the report.
fn serve(args: &DeployArgs, plan: &Plan, session: &zenoh::Session) -> anyhow::Result<DeployReport> {
    let keys = DeployKeys::new(&plan.session);
    let (tx, rx) = channel();
    let t = tx.clone();
    let _commands = session
        .declare_subscriber(keys.commands())
        .callback(move |s: zenoh::sample::Sample| {
            let _ = t.send(WorldEvent::Command(s.payload().to_bytes().into_owned()));
        })
        .wait()
        .map_err(|e| anyhow::anyhow!("command subscriber: {e}"))?;
    let t = tx.clone();
    let _alive = session
        .liveliness()
        .declare_subscriber(keys.agents_alive())
        .history(true)
        .callback(move |s: zenoh::sample::Sample| {
            let mut parts = s.key_expr().as_str().rsplit('/');
            let mut hex = || parts.next().and_then(|x| u64::from_str_radix(x, 16).ok()).unwrap_or(0);
            let (nonce, config) = (hex(), hex());
            let id = parts.next().and_then(|x| x.parse().ok()).unwrap_or(usize::MAX);
            let up = s.kind() == zenoh::sample::SampleKind::Put;
            let _ = t.send(WorldEvent::Alive(Token { id, up, config, nonce }));
        })
        .wait()
        .map_err(|e| anyhow::anyhow!("liveliness subscriber: {e}"))?;
    // A query, so that the agent knows its report arrived before it leaves (a put just
    // before a session closes may go with it).
    let t = tx.clone();
    let _ready = session
        .liveliness()
        .declare_subscriber(keys.agents_ready())
        .history(true)
        .callback(move |s: zenoh::sample::Sample| {
            let id = s.key_expr().as_str().rsplit('/').next().and_then(|x| x.parse().ok()).unwrap_or(usize::MAX);
            if s.kind() == zenoh::sample::SampleKind::Put {
                let _ = t.send(WorldEvent::Ready(id));
            }
        })
        .wait()
        .map_err(|e| anyhow::anyhow!("liveliness subscriber: {e}"))?;
    let _reports = session
        .declare_queryable(keys.reports())
        .callback(move |q: zenoh::query::Query| {
            let key = q.key_expr().clone();
            let id = key.as_str().rsplit('/').next().and_then(|x| x.parse().ok()).unwrap_or(usize::MAX);
            let bytes = q.payload().map(|p| p.to_bytes().into_owned()).unwrap_or_default();
            let _ = tx.send(WorldEvent::Report(id, bytes));
            let _ = q.reply(key, "taken").wait();
        })
        .wait()
        .map_err(|e| anyhow::anyhow!("report queryable: {e}"))?;
    let _token = session
        .liveliness()
        .declare_token(keys.world_alive())
        .wait()
        .map_err(|e| anyhow::anyhow!("liveliness token: {e}"))?;
    let mut agents = start_agents(args, plan)?;
    let config = config_hash(&plan.cfg)?;
    let n = plan.n;
    let mut world = World {
        rx,
        n,
        config,
        session: session_hash(&plan.session),
        alive: BTreeMap::new(),
        agents: &mut agents,
        stale: 0,
        reports: BTreeMap::new(),
        sensors: (0..n)
            .map(|i| {
                session
                    .declare_publisher(keys.sensor(i))
                    .congestion_control(zenoh::qos::CongestionControl::Block)
                    .wait()
                    .map_err(|e| anyhow::anyhow!("sensor publisher: {e}"))
            })
            .collect::<anyhow::Result<_>>()?,
    };
    world.wait_for_agents(args.join_timeout)?;
    tracing::info!("skein deploy: {n} agents joined on {} (session {})", plan.endpoint, plan.session);
    let t0 = Instant::now();
    let mut per_scene = Vec::new();
    let mut trace: Vec<Vec<TraceStep>> = Vec::new();
    let mut ran = Ok(());
    for k in 0..args.scenes {
        match world.scene(plan, k, args.agent_timeout) {
            Ok((report, steps)) => {
                per_scene.push(report);
                trace.push(steps);
            }
            Err(e) => {
                ran = Err(e);
                break;
            }
        }
    }
    let seconds = t0.elapsed().as_secs_f64();
    // The agents stop too when a scene failed or Ctrl-C came (one that died or hung is
    // killed when `agents` goes).
    // The stop says why when it is not the end of the scenes.
    let why = ran.as_ref().err().map_or(String::new(), |e| format!("{e:#}"));
    let stopped = session.put(keys.stop(), why.into_bytes()).wait().map_err(|e| anyhow::anyhow!("stop: {e}"));
    // Until every agent has left (it got the stop: a world that closed its session at
    // once could take the stop with it, and its agents would see it gone instead).
    world.wait_for_departures(Duration::from_secs(5));
    ran?;
    stopped?;
    if world.stale > 0 {
        tracing::info!("skein deploy: {} commands of steps already stepped were dropped", world.stale);
    }
    let reports = std::mem::take(&mut world.reports);
    let agent_pids = agents.0.iter().map(Child::id).collect();
    agents.finish(Duration::from_secs(5));
    let mut beacons = agent::RadioCounts::default();
    for r in reports.values() {
        beacons.heard += r.heard;
        beacons.lost += r.lost;
        beacons.late += r.late;
    }
    let missing: Vec<usize> = (0..n).filter(|i| !reports.contains_key(i)).collect();
    if !missing.is_empty() {
        tracing::warn!("skein deploy: agents {missing:?} sent no radio counts; the beacon totals leave them out");
    }
    let scenes = per_scene.len() as f64;
    let report = DeployReport {
        export: plan.dir.display().to_string(),
        filter: format!("{:?}", plan.cfg.env.safety.filter).to_lowercase(),
        seed: plan.seed,
        scenes: args.scenes,
        max_steps: plan.steps,
        radio_latency_ms: args.radio.radio_latency.as_secs_f64() * 1e3,
        radio_loss: args.radio.radio_loss,
        radio_deadline_ms: plan.deadline.as_secs_f64() * 1e3,
        targets_acquired_mean: per_scene.iter().map(|s| f64::from(s.targets_acquired)).sum::<f64>() / scenes,
        n_targets: plan.cfg.env.targets.n_targets,
        collisions: per_scene.iter().map(|s| s.collisions).sum(),
        scenes_with_collision: per_scene.iter().filter(|s| s.collisions > 0).count() as u32,
        interventions: per_scene.iter().map(|s| s.interventions).sum(),
        beacons,
        radio_reports: reports.len(),
        agent_pids,
        seconds,
        per_scene,
    };
    // The report first: a trace that cannot be written (a full disk) loses only itself.
    if args.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        print!("{}", table(&report));
    }
    if let Some(path) = &args.trace {
        let json = serde_json::json!({ "seed": plan.seed, "scenes": trace });
        std::fs::write(path, serde_json::to_vec(&json)?)
            .with_context(|| format!("--trace {}: cannot write it (the report above is whole)", path.display()))?;
    }
    Ok(report)
}

/// An agent's liveliness token, up or gone.
struct Token {
    id: usize,
    up: bool,
    /// The hash of the config it acts under.
    config: u64,
    /// Its process's mark.
    nonce: u64,
}

enum WorldEvent {
    Command(Vec<u8>),
    Alive(Token),
    /// An agent's radio counts (JSON).
    Report(usize, Vec<u8>),
    /// An agent heard every other one and was heard by each.
    Ready(usize),
}

/// The world's side of the link: the agents' tokens and commands.
struct World<'a> {
    rx: std::sync::mpsc::Receiver<WorldEvent>,
    n: usize,
    /// The id of the deployment's frames.
    session: u64,
    /// Each agent's sensor publisher.
    sensors: Vec<zenoh::pubsub::Publisher<'static>>,
    /// The hash of the world's config: every agent must act under the same.
    config: u64,
    /// The agents in the team: index -> its process's mark.
    alive: BTreeMap<usize, u64>,
    /// The radio counts the agents sent at the end.
    reports: BTreeMap<usize, agent::RadioCounts>,
    agents: &'a mut Agents,
    /// Commands of steps already stepped (an agent's duplicate), dropped.
    stale: u64,
}

impl World<'_> {
    /// Waits until every agent's token is up, failing early when a started one exits.
    fn wait_for_agents(&mut self, timeout: Duration) -> anyhow::Result<()> {
        let t = Instant::now();
        let mut ready = std::collections::BTreeSet::new();
        while self.alive.len() < self.n || ready.len() < self.n {
            if let Some(e) = self.agents.exited() {
                bail!("{e} before the team was up");
            }
            if shared::services::stop_requested() {
                bail!("interrupted (Ctrl-C or SIGTERM) while the agents joined");
            }
            if t.elapsed() > timeout {
                let missing: Vec<usize> = (0..self.n).filter(|i| !self.alive.contains_key(i)).collect();
                let deaf: Vec<usize> = (0..self.n).filter(|i| !ready.contains(i)).collect();
                if missing.is_empty() {
                    bail!(
                        "agents {deaf:?} joined but did not hear every other agent within {timeout:?} (--join-timeout)"
                    );
                }
                bail!("agents {missing:?} did not join within {timeout:?} (--join-timeout)");
            }
            match self.rx.recv_timeout(Duration::from_millis(100)) {
                Ok(WorldEvent::Alive(tok)) => {
                    if let Some(i) = self.on_token(tok)? {
                        bail!("agent {i} left before the team was up (its process exited, or its link was cut)");
                    }
                }
                Ok(WorldEvent::Ready(i)) => {
                    ready.insert(i);
                }
                Ok(_) | Err(RecvTimeoutError::Timeout) => {}
                Err(RecvTimeoutError::Disconnected) => bail!("the Zenoh session closed"),
            }
        }
        Ok(())
    }

    /// Takes an agent's token: one that joins under another config, or under an index
    /// another process holds, is refused (the deployment stops naming it); returns the
    /// index of a member whose token went.
    fn on_token(&mut self, tok: Token) -> anyhow::Result<Option<usize>> {
        let Token { id, up, config, nonce } = tok;
        if id >= self.n {
            tracing::warn!("skein deploy: a token of agent {id}, in a team of agents 0 to {}: ignored", self.n - 1);
            return Ok(None);
        }
        if !up {
            return Ok((self.alive.get(&id) == Some(&nonce)).then(|| {
                self.alive.remove(&id);
                id
            }));
        }
        if config != self.config {
            bail!(
                "agent {id} acts under another config (hash {config:016x}, the world's {:016x}): give it the world's \
                 export and --set flags",
                self.config
            );
        }
        match self.alive.get(&id) {
            Some(&held) if held != nonce => bail!(
                "agent {id} joined twice: two processes hold index {id} (give each robot its own --agent, 0 to {})",
                self.n - 1
            ),
            _ => {
                self.alive.insert(id, nonce);
                Ok(None)
            }
        }
    }

    /// Waits up to `grace` for every agent's token to go; says which stayed.
    fn wait_for_departures(&mut self, grace: Duration) {
        let t = Instant::now();
        // An agent that reported is done (it leaves once the world took its report); the
        // report and the end of a token come through different callbacks, so a report
        // may come just after its token went: a little longer for the missing ones.
        let mut all_left = None;
        loop {
            if t.elapsed() >= grace {
                break;
            }
            self.alive.retain(|i, _| !self.reports.contains_key(i));
            if self.alive.is_empty() {
                let since = *all_left.get_or_insert_with(Instant::now);
                if self.reports.len() == self.n || since.elapsed() >= REPORT_GRACE {
                    break;
                }
            }
            match self.rx.recv_timeout(Duration::from_millis(50)) {
                Ok(WorldEvent::Alive(tok)) if !tok.up => {
                    if self.alive.get(&tok.id) == Some(&tok.nonce) {
                        self.alive.remove(&tok.id);
                    }
                }
                Ok(WorldEvent::Report(i, b)) => match serde_json::from_slice::<agent::RadioCounts>(&b) {
                    Ok(r) if i < self.n => {
                        self.reports.insert(i, r);
                    }
                    _ => tracing::warn!("skein deploy: refused a radio report of agent {i}"),
                },
                Ok(_) | Err(RecvTimeoutError::Timeout) => {}
                Err(RecvTimeoutError::Disconnected) => return,
            }
        }
        if !self.alive.is_empty() {
            let stayed: Vec<&usize> = self.alive.keys().collect();
            tracing::warn!("skein deploy: agents {stayed:?} did not leave within {grace:?} of the stop");
        }
    }

    /// Scene `k`, one episode of at most `plan.steps` steps: its report and trace.
    fn scene(&mut self, plan: &Plan, k: u32, timeout: Duration) -> anyhow::Result<(SceneReport, Vec<TraceStep>)> {
        let n = self.n;
        let mut envs = VecEnv::with_env_range(&plan.cfg.env, plan.seed, u64::from(k)..u64::from(k) + 1)?;
        let lay = envs.layout();
        let (od, ad) = (lay.obs_dim, lay.act_dim);
        let mut out = StepOutput::new(lay);
        envs.observe(out.buffers())?;
        let mut actions = vec![0f32; lay.actions_len()];
        let mut outcomes = vec![FilterOutcome { u: sim::Vec2::zeros(), alpha: 1.0, infeasible: false }; n];
        let mut steps = Vec::new();
        let mut finished = None;
        for t in 0..plan.steps as u32 {
            let frames: Vec<Vec<u8>> = (0..n)
                .map(|i| {
                    let o = Observed {
                        scene: k,
                        step: t,
                        agent: i as u32,
                        obs: out.obs[i * od..(i + 1) * od].to_vec(),
                        state: envs.env(0).agents()[i].clone(),
                    };
                    o.encode(self.session)
                })
                .collect();
            for (p, f) in self.sensors.iter().zip(&frames) {
                p.put(f.clone()).wait().map_err(|e| anyhow::anyhow!("sensor frame: {e}"))?;
            }
            for c in self.commands(k, t, ad, timeout, &frames)? {
                let i = c.agent as usize;
                actions[i * ad..(i + 1) * ad].copy_from_slice(&c.action);
                outcomes[i] = c.outcome;
            }
            envs.step_commanded(&actions, &outcomes, out.buffers())?;
            let done = out.done[0] == 1;
            let (pos, vel) = if done { (&out.final_pos, &out.final_vel) } else { (&out.pos, &out.vel) };
            steps.push(TraceStep {
                pos: (0..n).map(|i| [f64::from(pos[2 * i]), f64::from(pos[2 * i + 1])]).collect(),
                vel: (0..n).map(|i| [f64::from(vel[2 * i]), f64::from(vel[2 * i + 1])]).collect(),
                alpha: out.alpha[..n].iter().map(|&a| f64::from(a)).collect(),
            });
            if done {
                finished = Some(envs.last_episode(0).clone());
                break;
            }
        }
        let m = finished.unwrap_or_else(|| envs.episode(0).clone());
        let report = SceneReport {
            scene: k,
            steps: steps.len() as u32,
            targets_acquired: m.targets_acquired,
            collisions: m.collisions,
            interventions: m.interventions.iter().sum(),
            infeasible: m.infeasible.iter().sum(),
        };
        Ok((report, steps))
    }

    /// Every agent's command of step `t` of scene `k`, by agent; the sensor `frames` of
    /// the step go again, every [`RESEND`], to the agents still silent (a frame that a
    /// link lost, or that came before the agent's subscription was in place: an agent
    /// answers a step it already acted on with the same command).
    fn commands(
        &mut self,
        k: u32,
        t: u32,
        act_dim: usize,
        timeout: Duration,
        frames: &[Vec<u8>],
    ) -> anyhow::Result<Vec<Command>> {
        let session = self.session;
        let mut sent = Instant::now();
        if shared::services::stop_requested() {
            bail!("interrupted (Ctrl-C or SIGTERM) at step {t} of scene {k}");
        }
        let mut got: BTreeMap<u32, Command> = BTreeMap::new();
        let since = Instant::now();
        while got.len() < self.n {
            let left = timeout.saturating_sub(since.elapsed());
            if left.is_zero() {
                let missing: Vec<usize> = (0..self.n).filter(|i| !got.contains_key(&(*i as u32))).collect();
                bail!(
                    "agents {missing:?} sent no command for step {t} of scene {k} within {timeout:?} (--agent-timeout)"
                );
            }
            if sent.elapsed() >= RESEND {
                for (i, (p, f)) in self.sensors.iter().zip(frames).enumerate() {
                    if !got.contains_key(&(i as u32)) {
                        tracing::debug!("skein deploy: step {t} of scene {k}: sensors sent again to agent {i}");
                        p.put(f.clone()).wait().map_err(|e| anyhow::anyhow!("sensor frame: {e}"))?;
                    }
                }
                sent = Instant::now();
            }
            match self.rx.recv_timeout(left.min(Duration::from_millis(200))) {
                Ok(WorldEvent::Command(b)) => match Command::decode(&b, session, self.n, act_dim) {
                    Ok(c) if (c.scene, c.step) == (k, t) => {
                        got.insert(c.agent, c);
                    }
                    Ok(_) => self.stale += 1,
                    Err(e) => tracing::warn!("skein deploy: refused a command: {e}"),
                },
                Ok(WorldEvent::Alive(tok)) => {
                    if let Some(i) = self.on_token(tok)? {
                        bail!("agent {i} left at step {t} of scene {k} (its process exited, or its link was cut)")
                    }
                }
                Ok(_) => {}
                Err(RecvTimeoutError::Timeout) => {
                    if let Some(e) = self.agents.exited() {
                        bail!("{e} at step {t} of scene {k}");
                    }
                }
                Err(RecvTimeoutError::Disconnected) => bail!("the Zenoh session closed"),
            }
        }
        Ok(got.into_values().collect())
    }
}

impl Agents {
    /// The first started agent that exited, as "agent i exited (status)".
    fn exited(&mut self) -> Option<String> {
        self.0.iter_mut().enumerate().find_map(|(i, c)| match c.try_wait() {
            Ok(Some(s)) => Some(format!("agent {i} exited ({s})")),
            _ => None,
        })
    }

    /// Waits up to `grace` for the agents to exit, and kills the rest.
    fn finish(&mut self, grace: Duration) {
        let t = Instant::now();
        for (i, mut c) in std::mem::take(&mut self.0).into_iter().enumerate() {
            while t.elapsed() < grace && matches!(c.try_wait(), Ok(None)) {
                std::thread::sleep(Duration::from_millis(10));
            }
            if matches!(c.try_wait(), Ok(None)) {
                tracing::warn!("skein deploy: agent {i} did not stop within {grace:?}; killed");
                let _ = c.kill();
            }
            let _ = c.wait();
        }
    }
}

/// The report as a table.
pub fn table(r: &DeployReport) -> String {
    format!(
        "skein deploy: {} scenes x <= {} steps, filter {}, radio latency {} ms, loss {}, deadline {} ms\n\
         targets acquired {:.2} of {} per scene; collisions {} ({} scenes); interventions {}\n\
         beacons heard {}, lost {}, late {}; {:.1} s\n",
        r.scenes,
        r.max_steps,
        r.filter,
        r.radio_latency_ms,
        r.radio_loss,
        r.radio_deadline_ms,
        r.targets_acquired_mean,
        r.n_targets,
        r.collisions,
        r.scenes_with_collision,
        r.interventions,
        r.beacons.heard,
        r.beacons.lost,
        r.beacons.late,
        r.seconds
    )
}
