//! `skein deploy-agent`: one robot. It holds its own copy of the exported policy and the
//! safety filter, hears its own sensors from the world, tells every agent its node
//! features and state (a beacon), and acts on the beacons of the same step that reached
//! it in time, within r_c. A beacon lost, or later than the radio deadline, is a
//! neighbour out of range: no value of an older step is ever taken for this one.

use super::policy::{Controller, export_config};
use super::radio::Radio;
use super::wire::{Command, Observed};
use super::{DeployKeys, session_hash};
use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::mpsc::{Receiver, RecvTimeoutError, Sender, channel};
use std::time::{Duration, Instant};
use zenoh::Wait;

/// `skein deploy-agent` options.
#[derive(Debug, Clone, clap::Args)]
pub struct AgentArgs {
    /// The export's directory (`skein export RUN` wrote it: the ONNX graphs,
    /// policy.json, config.toml).
    pub export: PathBuf,
    /// This robot's index in the team (holonomic agents first, as in the config).
    #[arg(long)]
    pub agent: usize,
    /// The world's Zenoh endpoint: quic/HOST:PORT (with --tls-dir), or tcp/HOST:PORT on
    /// loopback or with --insecure.
    #[arg(long)]
    pub connect: String,
    /// This robot's credentials for a quic/ endpoint (`skein credentials --tls-dir
    /// EXPORT/tls --out DIR` on the world's host), and --insecure for plain TCP.
    #[command(flatten)]
    pub link: crate::bridge::LinkArgs,
    /// The deployment's name (the world prints it).
    #[arg(long)]
    pub session: String,
    /// Config overrides, KEY=VALUE, as the world's (e.g. env.safety.filter="braking").
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub sets: Vec<String>,
    #[command(flatten)]
    pub radio: super::radio::RadioArgs,
    /// Exit when the world has sent nothing for this long.
    #[arg(long, default_value = "30s", value_parser = super::radio::positive_duration)]
    pub world_timeout: Duration,
}

/// What one agent saw of its radio, for the world's report.
#[derive(Debug, Default, Clone, Copy, serde::Serialize, serde::Deserialize, PartialEq)]
pub struct RadioCounts {
    /// Beacons of other agents taken (in time, whether in range or not).
    pub heard: u64,
    /// Lost on the way (the loss the radio was told to apply).
    pub lost: u64,
    /// Arrived after the deadline (with the radio's latency), so left out.
    pub late: u64,
}

/// Longest wait between looks at Ctrl-C.
const LOOK: Duration = Duration::from_millis(200);

/// Why an agent stops when the world leaves without saying stop.
const WORLD_GONE: &str =
    "the world is gone without a stop (its process died or hung past its link's lease, or the link was cut)";

/// How long an agent waits for the world of its session to show itself.
const WORLD_JOIN: Duration = Duration::from_secs(10);

/// The error of a world that stopped before its scenes were done, saying why.
fn stopped(why: &str) -> anyhow::Error {
    if why.is_empty() {
        anyhow::anyhow!("the world stopped while this agent acted")
    } else {
        anyhow::anyhow!("the world stopped: {why}")
    }
}

enum Event {
    Sensor(Vec<u8>),
    Beacon(Vec<u8>, Instant),
    /// The world's stop: empty when the scenes are done, else why it stopped.
    Stop(String),
    WorldUp,
    WorldGone,
    /// Agent j's hello: the agents it has heard, and those it knows heard it (bit k:
    /// agent k).
    Hello(usize, u64, u64),
}

/// What one wait of an agent brought, beyond the beacons and hellos it always takes
/// ([`Ear::hear`]).
enum Heard {
    /// This agent's sensor frame.
    Sensor(Vec<u8>),
    /// The world's token came.
    WorldUp,
    /// The world said stop with its scenes done.
    Finished,
    /// A beacon or a hello (taken), or nothing within the wait.
    Nothing,
}

/// Runs agent `args.agent` until the world says stop or is gone; its radio's counts.
pub fn run(args: &AgentArgs) -> anyhow::Result<RadioCounts> {
    let cfg = export_config(&args.export, &args.sets)?;
    let mut ctl = Controller::load(&args.export, &cfg, args.agent)?;
    let (n, id) = (ctl.n_agents(), args.agent);
    let (obs_dim, _) = ctl.dims();
    let session_id = session_hash(&args.session);
    let radio = Radio::new(&args.radio, id as u32)?;
    let security = super::link_security("--connect", &args.connect, &args.link)?;
    let mut zc = zenoh::Config::default();
    super::secure(&mut zc, &security)?;
    let set = |c: &mut zenoh::Config, k: &str, v: String| {
        c.insert_json5(k, &v).map_err(|e| anyhow::anyhow!("zenoh config {k} = {v}: {e}"))
    };
    set(&mut zc, "mode", "\"client\"".into())?;
    set(&mut zc, "scouting/multicast/enabled", "false".into())?;
    set(&mut zc, "connect/endpoints", format!("[\"{}\"]", args.connect))?;
    let session = zenoh::open(zc)
        .wait()
        .map_err(|e| anyhow::anyhow!("skein deploy-agent {id}: cannot reach the world at {}: {e}", args.connect))?;
    let ear = Ear { session: session_id, n, obs_dim, id, radio, counts: RadioCounts::default(), ..Ear::default() };
    let counts = serve(args, &cfg, &mut ctl, &session, ear);
    // Closed while the token is still known (a session dropped mid-way makes zenoh log
    // an error for the token it undeclares).
    let _ = session.close().wait();
    counts
}

/// The agent's part on `session`: its subscriptions and token, then one step after
/// another until the world says stop or is gone.
fn serve(
    args: &AgentArgs,
    cfg: &shared::config::Config,
    ctl: &mut Controller,
    session: &zenoh::Session,
    mut ear: Ear,
) -> anyhow::Result<RadioCounts> {
    let (n, id, session_id) = (ear.n, ear.id, ear.session);
    let keys = DeployKeys::new(&args.session);
    let (tx, rx) = channel();
    let _keep = subscribe(session, &keys, id, &tx)?;
    let beacon_pub = session
        .declare_publisher(keys.beacon(id))
        .congestion_control(zenoh::qos::CongestionControl::Block)
        .wait()
        .map_err(|e| anyhow::anyhow!("beacon publisher: {e}"))?;
    let command_pub = session
        .declare_publisher(keys.command(id))
        .congestion_control(zenoh::qos::CongestionControl::Block)
        .wait()
        .map_err(|e| anyhow::anyhow!("command publisher: {e}"))?;
    ear.hello = Some(
        session
            .declare_publisher(keys.hello(id))
            .congestion_control(zenoh::qos::CongestionControl::Block)
            .wait()
            .map_err(|e| anyhow::anyhow!("hello publisher: {e}"))?,
    );
    ear.wait_for_world(&rx, args.world_timeout.min(WORLD_JOIN), &args.session, &args.connect)?;
    // This process's own mark in its token: the world tells two holders of one index apart.
    let nonce = super::session_hash(&format!("{}-{:?}", std::process::id(), Instant::now()));
    let _token = session
        .liveliness()
        .declare_token(keys.agent_alive(id, super::config_hash(cfg)?, nonce))
        .wait()
        .map_err(|e| anyhow::anyhow!("liveliness token: {e}"))?;
    // Every agent hears every other, and is heard, before it says it is ready (the
    // world starts once all are): a subscription still on its way (over QUIC,
    // declarations and data travel apart) would lose the first beacons.
    ear.meet(&rx, args.world_timeout)?;
    let _ready = session
        .liveliness()
        .declare_token(keys.agent_ready(id))
        .wait()
        .map_err(|e| anyhow::anyhow!("liveliness token: {e}"))?;
    // The last command sent: a step's sensors that come again (the world's command was
    // lost, or its first sensors were) get it again.
    let mut last: Option<((u32, u32), Vec<u8>)> = None;
    loop {
        let Some(own) = ear.next_sensor(&rx, args.world_timeout)? else {
            // The scenes are done: the world sums every agent's radio counts.
            let counts = serde_json::to_vec(&ear.counts)?;
            // A query: its answer says the world has them (a put just before the session
            // closes may go with it).
            let replies = session
                .get(keys.report(id))
                .payload(counts)
                .timeout(Duration::from_secs(2))
                .wait()
                .map_err(|e| anyhow::anyhow!("report: {e}"))?;
            if replies.recv().is_err() {
                tracing::warn!("skein deploy-agent {id}: the world did not take its radio counts");
            }
            return Ok(ear.counts);
        };
        anyhow::ensure!(own.agent as usize == id, "the world sent agent {}'s sensors on agent {id}'s key", own.agent);
        let at = (own.scene, own.step);
        if ear.done_upto.is_some_and(|d| at <= d) {
            if let Some((_, bytes)) = last.as_ref().filter(|(l, _)| *l == at) {
                command_pub.put(bytes.clone()).wait().map_err(|e| anyhow::anyhow!("command: {e}"))?;
            }
            continue;
        }
        beacon_pub.put(own.encode(session_id)).wait().map_err(|e| anyhow::anyhow!("beacon: {e}"))?;
        let deadline = Instant::now() + ear.radio.deadline();
        // Wait until every other agent's beacon of this step arrived, or the deadline.
        while ear.pending.get(&at).map_or(0, |m| m.len()) + 1 < n {
            let now = Instant::now();
            if now >= deadline {
                break;
            }
            // (A sensor frame now is this step's, sent again: the world sends the next
            // step's only once this one's commands are in.)
            if let Heard::Finished = ear.hear(&rx, deadline - now)? {
                return Err(stopped(""));
            }
        }
        let heard = ear.heard_by(at, deadline);
        let (action, outcome, _) = ctl.act(&own, &heard)?;
        let c = Command { scene: own.scene, step: own.step, agent: id as u32, action, outcome }.encode(session_id);
        command_pub.put(c.clone()).wait().map_err(|e| anyhow::anyhow!("command: {e}"))?;
        last = Some((at, c));
    }
}

/// An agent's receiving side: the beacons of steps not yet acted on, through the radio.
#[derive(Default)]
struct Ear {
    session: u64,
    n: usize,
    obs_dim: usize,
    id: usize,
    radio: Radio,
    counts: RadioCounts,
    /// (scene, step) -> sender -> (beacon, when the radio lets it be seen).
    pending: BTreeMap<(u32, u32), BTreeMap<u32, (Observed, Instant)>>,
    /// The last step acted on: a beacon of it or before that comes later is stale.
    done_upto: Option<(u32, u32)>,
    /// The hellos: this agent's publisher, the agents it heard, and those that heard it.
    hello: Option<zenoh::pubsub::Publisher<'static>>,
    heard_from: u64,
    heard_by: u64,
}

impl Ear {
    /// Waits up to `wait` for one event: takes a beacon or a hello, fails on a stop with
    /// a reason, a world gone or a closed session, and hands on the rest.
    fn hear(&mut self, rx: &Receiver<Event>, wait: Duration) -> anyhow::Result<Heard> {
        match rx.recv_timeout(wait) {
            Ok(Event::Beacon(b, arrived)) => self.take_beacon(&b, arrived),
            Ok(Event::Hello(j, heard, by)) => self.on_hello(j, heard, by)?,
            Ok(Event::Sensor(b)) => return Ok(Heard::Sensor(b)),
            Ok(Event::WorldUp) => return Ok(Heard::WorldUp),
            Ok(Event::Stop(why)) if why.is_empty() => return Ok(Heard::Finished),
            Ok(Event::Stop(why)) => return Err(stopped(&why)),
            Ok(Event::WorldGone) => anyhow::bail!(WORLD_GONE),
            Err(RecvTimeoutError::Timeout) => {}
            Err(RecvTimeoutError::Disconnected) => anyhow::bail!("the Zenoh session closed"),
        }
        Ok(Heard::Nothing)
    }

    /// Sends this agent's hello: the agents it has heard.
    fn say_hello(&self) -> anyhow::Result<()> {
        if let Some(p) = &self.hello {
            let mut b = self.heard_from.to_le_bytes().to_vec();
            b.extend_from_slice(&self.heard_by.to_le_bytes());
            p.put(b).wait().map_err(|e| anyhow::anyhow!("hello: {e}"))?;
        }
        Ok(())
    }

    /// Takes agent j's hello; answers one whose sender has not heard this agent yet,
    /// or does not know yet that this agent heard it.
    fn on_hello(&mut self, j: usize, heard: u64, heard_by: u64) -> anyhow::Result<()> {
        if j >= self.n || j == self.id {
            return Ok(());
        }
        self.heard_from |= 1 << j;
        if heard >> self.id & 1 == 1 {
            self.heard_by |= 1 << j;
        }
        if (heard & heard_by) >> self.id & 1 == 0 { self.say_hello() } else { Ok(()) }
    }

    /// Says hello every [`LOOK`] until every other agent has been heard and has heard
    /// this one.
    fn meet(&mut self, rx: &Receiver<Event>, timeout: Duration) -> anyhow::Result<()> {
        let others = ((1u64 << self.n) - 1) & !(1 << self.id);
        let since = Instant::now();
        let mut said = None::<Instant>;
        while self.heard_from & others != others || self.heard_by & others != others {
            if shared::services::stop_requested() {
                anyhow::bail!("interrupted (Ctrl-C or SIGTERM)");
            }
            if since.elapsed() >= timeout {
                let missing: Vec<usize> = (0..self.n)
                    .filter(|&j| others >> j & 1 == 1 && (self.heard_from & self.heard_by) >> j & 1 == 0)
                    .collect();
                anyhow::bail!(
                    "agents {missing:?} were not heard within {timeout:?} (are they started, with this session?)"
                );
            }
            if said.is_none_or(|t| t.elapsed() >= LOOK / 2) {
                self.say_hello()?;
                said = Some(Instant::now());
            }
            if let Heard::Finished = self.hear(rx, LOOK / 2)? {
                return Err(stopped(""));
            }
        }
        Ok(())
    }

    /// Waits up to `timeout` for the world's token of `session` (taking beacons meanwhile).
    fn wait_for_world(
        &mut self,
        rx: &Receiver<Event>,
        timeout: Duration,
        session: &str,
        at: &str,
    ) -> anyhow::Result<()> {
        let since = Instant::now();
        loop {
            if shared::services::stop_requested() {
                anyhow::bail!("interrupted (Ctrl-C or SIGTERM)");
            }
            let left = timeout.saturating_sub(since.elapsed());
            if left.is_zero() {
                anyhow::bail!(
                    "no world of session {session} at {at} within {timeout:?} (is --session the one the world printed, \
                     and is it still running?)"
                );
            }
            match self.hear(rx, LOOK.min(left))? {
                Heard::WorldUp => return Ok(()),
                Heard::Finished => return Err(stopped("")),
                Heard::Sensor(_) | Heard::Nothing => {}
            }
        }
    }

    /// Waits for this agent's next sensor frame, taking the beacons that come
    /// meanwhile; `None` when the world said stop or is gone.
    fn next_sensor(&mut self, rx: &Receiver<Event>, timeout: Duration) -> anyhow::Result<Option<Observed>> {
        let since = Instant::now();
        loop {
            if shared::services::stop_requested() {
                anyhow::bail!("interrupted (Ctrl-C or SIGTERM)");
            }
            if since.elapsed() >= timeout {
                anyhow::bail!("the world sent nothing for {timeout:?} (it is hung, or the link is cut)");
            }
            match self.hear(rx, LOOK.min(timeout.saturating_sub(since.elapsed())))? {
                Heard::Sensor(b) => {
                    let o = Observed::decode(&b, self.session, self.n, self.obs_dim)
                        .map_err(|e| anyhow::anyhow!("a sensor frame: {e}"))?;
                    return Ok(Some(o));
                }
                Heard::Finished => return Ok(None),
                Heard::WorldUp | Heard::Nothing => {}
            }
        }
    }

    /// Checks a beacon, puts it through the radio (loss, latency) and keeps it for its
    /// step, unless it is this agent's own or its step is already acted on.
    fn take_beacon(&mut self, b: &[u8], arrived: Instant) {
        let o = match Observed::decode(b, self.session, self.n, self.obs_dim) {
            Ok(o) if o.agent as usize == self.id => return,
            Ok(o) => o,
            Err(e) => return tracing::warn!("skein deploy-agent {}: refused a beacon: {e}", self.id),
        };
        let at = (o.scene, o.step);
        if self.done_upto.is_some_and(|d| at <= d) {
            self.counts.late += 1;
            return;
        }
        match self.radio.deliver(o.agent, o.scene, o.step, arrived) {
            Some(visible) => {
                self.pending.entry(at).or_default().insert(o.agent, (o, visible));
            }
            None => self.counts.lost += 1,
        }
    }

    /// The beacons of step `at` seen by `deadline` (the others are late: out of range);
    /// the step is then done, and everything of it or before is forgotten.
    fn heard_by(&mut self, at: (u32, u32), deadline: Instant) -> Vec<Observed> {
        let mut heard = Vec::new();
        for (o, visible) in self.pending.remove(&at).unwrap_or_default().into_values() {
            if visible <= deadline {
                heard.push(o);
            } else {
                self.counts.late += 1;
            }
        }
        self.counts.heard += heard.len() as u64;
        self.done_upto = Some(at);
        self.pending.retain(|k, _| *k > at);
        heard
    }
}

/// The subscriptions of agent `id`: its sensors, every beacon, the world's stop and
/// liveliness. Returns what must be kept alive.
fn subscribe(
    session: &zenoh::Session,
    keys: &DeployKeys,
    id: usize,
    tx: &Sender<Event>,
) -> anyhow::Result<Vec<Box<dyn std::any::Any>>> {
    let mut keep: Vec<Box<dyn std::any::Any>> = Vec::new();
    let t = tx.clone();
    keep.push(Box::new(
        session
            .declare_subscriber(keys.sensor(id))
            .callback(move |s: zenoh::sample::Sample| {
                let _ = t.send(Event::Sensor(s.payload().to_bytes().into_owned()));
            })
            .wait()
            .map_err(|e| anyhow::anyhow!("sensor subscriber: {e}"))?,
    ));
    let t = tx.clone();
    keep.push(Box::new(
        session
            .declare_subscriber(keys.beacons())
            .callback(move |s: zenoh::sample::Sample| {
                let _ = t.send(Event::Beacon(s.payload().to_bytes().into_owned(), Instant::now()));
            })
            .wait()
            .map_err(|e| anyhow::anyhow!("beacon subscriber: {e}"))?,
    ));
    let t = tx.clone();
    keep.push(Box::new(
        session
            .declare_subscriber(keys.hellos())
            .callback(move |s: zenoh::sample::Sample| {
                let j = s.key_expr().as_str().rsplit('/').next().and_then(|x| x.parse().ok()).unwrap_or(usize::MAX);
                let b = s.payload().to_bytes();
                if let Ok(m) = <[u8; 16]>::try_from(&b[..]) {
                    let word = |k: usize| u64::from_le_bytes(m[8 * k..8 * k + 8].try_into().unwrap());
                    let _ = t.send(Event::Hello(j, word(0), word(1)));
                }
            })
            .wait()
            .map_err(|e| anyhow::anyhow!("hello subscriber: {e}"))?,
    ));
    let t = tx.clone();
    keep.push(Box::new(
        session
            .declare_subscriber(keys.stop())
            .callback(move |s: zenoh::sample::Sample| {
                let _ = t.send(Event::Stop(String::from_utf8_lossy(&s.payload().to_bytes()).into_owned()));
            })
            .wait()
            .map_err(|e| anyhow::anyhow!("stop subscriber: {e}"))?,
    ));
    let t = tx.clone();
    keep.push(Box::new(
        session
            .liveliness()
            .declare_subscriber(keys.world_alive())
            // (With the token's history: zenoh logs an error for the end of a token it
            // never saw begin.)
            .history(true)
            .callback(move |s: zenoh::sample::Sample| {
                let _ = t.send(if s.kind() == zenoh::sample::SampleKind::Delete {
                    Event::WorldGone
                } else {
                    Event::WorldUp
                });
            })
            .wait()
            .map_err(|e| anyhow::anyhow!("liveliness subscriber: {e}"))?,
    ));
    Ok(keep)
}
