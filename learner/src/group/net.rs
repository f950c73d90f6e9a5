//! A learner group's link across hosts ([`NetLink`]): Zenoh over TCP, the transport the
//! run's bridge already speaks. The leader's session is a Zenoh router listening on
//! `skein train --learner-listen ENDPOINT`; every other rank (on this host or another)
//! is a client of it, so any two ranks reach each other through the leader in at most
//! two hops, and the leader sees each rank's link in one place.
//!
//! Keys, under `skein/<run>/group/`:
//! - `join` (the leader's queryable): a rank asks for its rank number, the group's
//!   size, the exchange timeout and the config it trains with;
//! - `job`: one iteration's job, leader -> ranks ([`super::link::encode`]d);
//! - `sum/<to>/<from>`: rank `from`'s running sum for the next rank in the chain;
//! - `total/<from>`: the chain's last rank's sum, the minibatch's, for every rank;
//! - `done`: the ranks' reports;
//! - `alive/<rank>`: each rank's liveliness token: a rank whose link is cut or whose
//!   process died loses it after the link's lease ([`LINK_LEASE_MS`]).
//!
//! Every message is checked on arrival (size, run, sender) before a rank reads it; a
//! refused one is logged with its cause and dropped.
//!
//! Departs from DESIGN.md's picture of a remote host (workers <-> bridge <-- zenoh -->
//! bridge <-> learner): ranks talk Zenoh from their own processes, not through bridges,
//! which would add two processes, two copies and two wake-ups to every exchange
//! (ARCHITECTURE.md, "Between hosts").

use super::link::{Fill, GroupLink, JobMsg, Msg, SumMsg, decode, decode_slices, encode};
use super::services::{Done, GROUP_MAGIC, JobHeader, MAX_RANKS, SumHeader};
use crate::bridge::LinkSecurity;
use anyhow::{Context, bail};
use shared::config::Config;
use std::collections::VecDeque;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{Receiver, RecvTimeoutError, Sender};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use zenoh::Wait;
use zenoh::qos::{CongestionControl, Priority};
use zenoh::sample::Locality;

/// Zenoh link lease (ms): a rank whose link is cut loses its liveliness token this long
/// after the last message (keep-alives go 4 times per lease).
pub const LINK_LEASE_MS: u64 = 2000;

/// How long (ms) a rank seated by the leader has to show its liveliness token (it
/// declares it right after its seat's answer): one that shows none by then died or lost
/// its link in between, and its seat is offered again.
pub const SEAT_GRACE_MS: u64 = 30_000;

/// What a rank's session delivers to it.
enum Inbound {
    Sum(u32, SumMsg),
    Job(JobMsg),
    Done(Box<Done>),
    /// A rank's token went (its link or process is gone).
    Gone(u32),
    /// A rank's token came (the leader watches every rank's).
    Alive(u32),
}

/// The rank a joining rank is given, and what it trains with.
#[derive(Debug, Clone)]
pub struct Joined {
    /// Its rank.
    pub rank: u32,
    /// Ranks in the group.
    pub ranks: usize,
    /// How long an exchange wait may take.
    pub timeout: Duration,
    /// The group's config.
    pub config: Config,
}

/// The leader's record of the ranks that may still join.
struct Seats {
    /// Ranks not taken yet, lowest first.
    open: Vec<u32>,
    /// Ranks seated whose liveliness token has not come yet, and when each was seated.
    pending: Vec<(u32, Instant)>,
    /// What a join is answered with after the rank: `<ranks> <timeout ms>\n<config TOML>`.
    answer: String,
}

/// One rank's ends of a group's Zenoh link.
pub struct NetLink {
    session: zenoh::Session,
    rank: u32,
    prefix: String,
    rx: Receiver<Inbound>,
    /// Unread sums by sender rank.
    sums: Vec<VecDeque<SumMsg>>,
    jobs: VecDeque<JobMsg>,
    dones: VecDeque<Done>,
    gone: Vec<u32>,
    leader_alive: Arc<AtomicBool>,
    /// The leader's seats (the leader only), so a rank that leaves before the group
    /// starts gives its seat back.
    seats: Option<Arc<Mutex<Seats>>>,
    _keep: Vec<Box<dyn std::any::Any + Send>>,
}

/// The Zenoh settings of a group's session: the leader a router listening on `listen`,
/// the others clients connecting to `connect` (within `connect_timeout`); no multicast
/// scouting, the link lease, big receive buffers.
fn config(
    listen: Option<&str>,
    connect: Option<(&str, Duration)>,
    security: &LinkSecurity,
) -> anyhow::Result<zenoh::Config> {
    let mut c = zenoh::Config::default();
    crate::bridge::tls::apply(&mut c, security)?;
    let set = |c: &mut zenoh::Config, k: &str, v: String| {
        c.insert_json5(k, &v).map_err(|e| anyhow::anyhow!("zenoh config {k} = {v}: {e}"))
    };
    set(&mut c, "mode", if listen.is_some() { "\"router\"" } else { "\"client\"" }.into())?;
    set(&mut c, "scouting/multicast/enabled", "false".into())?;
    set(&mut c, "scouting/gossip/enabled", "false".into())?;
    set(&mut c, "transport/link/tx/lease", LINK_LEASE_MS.to_string())?;
    set(&mut c, "transport/link/tx/keep_alive", "4".into())?;
    set(&mut c, "transport/link/rx/buffer_size", (1 << 20).to_string())?;
    // A sum is 1.4 MB in 64 KB batches: the deepest queue Zenoh allows (16 batches, 2 by
    // default), so a put does not wait on its link's thread every other batch.
    set(&mut c, "transport/link/tx/queue/size/data_high", "16".into())?;
    if let Some(l) = listen {
        set(&mut c, "listen/endpoints", format!("[\"{l}\"]"))?;
    }
    if let Some((e, t)) = connect {
        set(&mut c, "connect/endpoints", format!("[\"{e}\"]"))?;
        set(&mut c, "connect/timeout_ms", t.as_millis().to_string())?;
        set(&mut c, "connect/exit_on_failure", "true".into())?;
    }
    Ok(c)
}

impl NetLink {
    /// The leader's link: a router on `listen` that seats ranks 1..ranks as they join,
    /// answering each with `timeout` and the config `config_toml`.
    pub fn lead(
        run: &str,
        listen: &str,
        security: &LinkSecurity,
        ranks: usize,
        timeout: Duration,
        config_toml: &str,
    ) -> anyhow::Result<Self> {
        crate::bridge::check_endpoint(listen)?;
        let session = zenoh::open(config(Some(listen), None, security)?)
            .wait()
            .map_err(|e| anyhow::anyhow!("cannot listen for learner ranks on {listen}: {e}"))?;
        let mut link = Self::with_session(session, run, 0)?;
        let seats = Arc::new(Mutex::new(Seats {
            open: (1..ranks as u32).collect(),
            pending: Vec::new(),
            answer: format!("{ranks} {}\n{config_toml}", timeout.as_millis()),
        }));
        link.seats = Some(seats.clone());
        let key = format!("{}/join", link.prefix);
        let q = link
            .session
            .declare_queryable(&key)
            .callback(move |q: zenoh::query::Query| {
                let ask = q.payload().map(|p| String::from_utf8_lossy(&p.to_bytes()).into_owned()).unwrap_or_default();
                match seat(&seats, &ask) {
                    Ok(answer) => {
                        let _ = q.reply(q.key_expr().clone(), answer).wait();
                    }
                    Err(why) => {
                        tracing::warn!("skein train: a learner rank asked to join ({ask}) and was refused: {why}");
                        let _ = q.reply_err(why).wait();
                    }
                }
            })
            .wait()
            .map_err(|e| anyhow::anyhow!("zenoh queryable {key}: {e}"))?;
        link._keep.push(Box::new(q));
        Ok(link)
    }

    /// A rank's link: connects to the leader at `endpoint` within `timeout` and joins the
    /// group of run `run` as `want` (a rank number), or as any free rank.
    pub fn join(
        run: &str,
        endpoint: &str,
        security: &LinkSecurity,
        want: Option<u32>,
        timeout: Duration,
    ) -> anyhow::Result<(Self, Joined)> {
        crate::bridge::check_endpoint(endpoint)?;
        let session = zenoh::open(config(None, Some((endpoint, timeout)), security)?).wait().map_err(|e| {
            anyhow::anyhow!(
                "no learner group answered at {endpoint} within {:.0} s (is `skein train --learner-listen {endpoint}` \
                 running there?): {e}",
                timeout.as_secs_f64()
            )
        })?;
        let prefix = format!("skein/{run}/group");
        let ask = format!(
            "run={run} rank={} host={} pid={}",
            want.map_or("any".to_string(), |r| r.to_string()),
            shared::stats::host_name(),
            std::process::id()
        );
        let t0 = Instant::now();
        let (rank, answer) = loop {
            match ask_to_join(&session, &prefix, &ask)? {
                Some(Ok(a)) => break a,
                Some(Err(refused)) => {
                    bail!("the learner group of run {run} at {endpoint} refused this rank: {refused}")
                }
                None if t0.elapsed() < timeout => std::thread::sleep(Duration::from_millis(200)),
                None => bail!(
                    "the learner at {endpoint} runs no group of run {run} (no answer to a join within {:.0} s)",
                    timeout.as_secs_f64()
                ),
            }
        };
        let joined = parse_answer(rank, &answer, &format!("the group's config from {endpoint}"))?;
        let link = Self::with_session(session, run, rank)?;
        // The leader's token arrives with the liveliness subscriber's history.
        let t1 = Instant::now();
        while !link.leader_alive() && t1.elapsed() < Duration::from_millis(LINK_LEASE_MS) {
            std::thread::sleep(Duration::from_millis(10));
        }
        Ok((link, joined))
    }

    /// The subscriptions and the liveliness token of rank `rank` on `session`.
    fn with_session(session: zenoh::Session, run: &str, rank: u32) -> anyhow::Result<Self> {
        let prefix = format!("skein/{run}/group");
        let (tx, rx) = std::sync::mpsc::channel();
        let run_hash = shared::wire::run_hash(run);
        let mut keep: Vec<Box<dyn std::any::Any + Send>> = Vec::new();
        let zerr = |what: String| move |e: zenoh::Error| anyhow::anyhow!("zenoh {what}: {e}");
        let sub = |key: String, tx: Sender<Inbound>, keep: &mut Vec<Box<dyn std::any::Any + Send>>| {
            let k = key.clone();
            let s = session
                .declare_subscriber(&key)
                .callback(move |s: zenoh::sample::Sample| match inbound(s.key_expr().as_str(), s.payload(), run_hash) {
                    Ok(m) => {
                        let _ = tx.send(m);
                    }
                    Err(why) => tracing::warn!("learner group: refused a message on {k}: {why}"),
                })
                .wait()
                .map_err(zerr(format!("subscriber {key}")))?;
            keep.push(Box::new(s));
            anyhow::Ok(())
        };
        sub(format!("{prefix}/sum/{rank}/*"), tx.clone(), &mut keep)?;
        sub(format!("{prefix}/total/*"), tx.clone(), &mut keep)?;
        if rank == 0 {
            sub(format!("{prefix}/done"), tx.clone(), &mut keep)?;
        } else {
            sub(format!("{prefix}/job"), tx.clone(), &mut keep)?;
        }
        let leader_alive = Arc::new(AtomicBool::new(rank == 0));
        let alive = leader_alive.clone();
        let gone_tx = tx.clone();
        let watch = if rank == 0 { format!("{prefix}/alive/*") } else { format!("{prefix}/alive/0") };
        let w = session
            .liveliness()
            .declare_subscriber(&watch)
            .history(true)
            .callback(move |s: zenoh::sample::Sample| {
                let put = s.kind() == zenoh::sample::SampleKind::Put;
                let Some(r) = s.key_expr().as_str().rsplit('/').next().and_then(|r| r.parse::<u32>().ok()) else {
                    return;
                };
                if r == 0 {
                    alive.store(put, Ordering::Release);
                } else {
                    let _ = gone_tx.send(if put { Inbound::Alive(r) } else { Inbound::Gone(r) });
                }
            })
            .wait()
            .map_err(zerr(format!("liveliness subscriber {watch}")))?;
        keep.push(Box::new(w));
        let token = session
            .liveliness()
            .declare_token(format!("{prefix}/alive/{rank}"))
            .wait()
            .map_err(zerr("liveliness token".into()))?;
        keep.push(Box::new(token));
        Ok(NetLink {
            session,
            rank,
            prefix,
            rx,
            sums: (0..MAX_RANKS).map(|_| VecDeque::new()).collect(),
            jobs: VecDeque::new(),
            dones: VecDeque::new(),
            gone: Vec::new(),
            leader_alive,
            seats: None,
            _keep: keep,
        })
    }

    /// Files what arrived into the queues; true if anything did.
    fn drain(&mut self) -> bool {
        let mut any = false;
        while let Ok(m) = self.rx.try_recv() {
            self.file(m);
            any = true;
        }
        any
    }

    fn file(&mut self, m: Inbound) {
        match m {
            Inbound::Sum(from, s) => self.sums[from as usize].push_back(s),
            Inbound::Job(j) => self.jobs.push_back(j),
            Inbound::Done(d) => self.dones.push_back(*d),
            Inbound::Gone(r) => self.gone.push(r),
            Inbound::Alive(r) => {
                if let Some(seats) = &self.seats
                    && let Ok(mut s) = seats.lock()
                {
                    s.pending.retain(|&(p, _)| p != r);
                    // A rank given up for late that shows up after all keeps its seat.
                    s.open.retain(|&o| o != r);
                }
            }
        }
    }

    /// Sends `bytes` on `key`, waiting for room rather than dropping (a sum that is lost
    /// would stall the chain): a cut link ends the wait after its lease.
    fn put(&self, key: String, bytes: Vec<u8>) -> anyhow::Result<()> {
        self.session
            .put(&key, bytes)
            .congestion_control(CongestionControl::Block)
            .priority(Priority::DataHigh)
            .express(true)
            .allowed_destination(Locality::Remote)
            .wait()
            .map_err(|e| anyhow::anyhow!("cannot send on {key}: {e}"))
    }
}

/// Seats a rank that asks `ask` (`run=R rank=N|any host=H pid=P`): its rank and the
/// answer, or why not.
fn seat(seats: &Mutex<Seats>, ask: &str) -> Result<String, String> {
    let mut s = seats.lock().map_err(|_| "the group's seats are poisoned".to_string())?;
    let want = ask.split_whitespace().find_map(|w| w.strip_prefix("rank=")).unwrap_or("any");
    let rank = match want {
        "any" => *s.open.first().ok_or("every rank of the group is taken")?,
        w => {
            let r: u32 = w.parse().map_err(|_| format!("rank {w:?} is not a number"))?;
            if !s.open.contains(&r) {
                return Err(format!("rank {r} is taken or not in the group"));
            }
            r
        }
    };
    s.open.retain(|&o| o != rank);
    s.pending.push((rank, Instant::now()));
    tracing::info!("skein train: learner rank {rank} joined ({ask})");
    Ok(format!("{rank} {}", s.answer))
}

/// Offers rank `rank`'s seat again (a rank that left before the group started); false
/// where the seats cannot be read.
fn reopen(seats: &Mutex<Seats>, rank: u32) -> bool {
    let Ok(mut s) = seats.lock() else { return false };
    if !s.open.contains(&rank) {
        s.open.push(rank);
        s.open.sort_unstable();
    }
    s.pending.retain(|&(p, _)| p != rank);
    true
}

/// Asks the leader for a seat: `None` where nobody answered, else its answer (the rank
/// and the rest) or the refusal.
fn ask_to_join(
    session: &zenoh::Session,
    prefix: &str,
    ask: &str,
) -> anyhow::Result<Option<Result<(u32, String), String>>> {
    let replies = session
        .get(format!("{prefix}/join"))
        .payload(ask.to_string())
        .timeout(Duration::from_secs(2))
        .wait()
        .map_err(|e| anyhow::anyhow!("cannot ask to join: {e}"))?;
    if let Ok(reply) = replies.recv() {
        return Ok(Some(match reply.result() {
            Ok(sample) => {
                let text = String::from_utf8_lossy(&sample.payload().to_bytes()).into_owned();
                let (rank, rest) = text.split_once(' ').context("a join answer without a rank")?;
                Ok((rank.parse().context("a join answer's rank is not a number")?, rest.to_string()))
            }
            Err(e) => Err(String::from_utf8_lossy(&e.payload().to_bytes()).into_owned()),
        }));
    }
    Ok(None)
}

/// The group's size, timeout and config from a join answer's rest (`<ranks> <ms>\n<TOML>`).
fn parse_answer(rank: u32, rest: &str, origin: &str) -> anyhow::Result<Joined> {
    let (head, toml) = rest.split_once('\n').context("a join answer without a config")?;
    let mut it = head.split_whitespace();
    let ranks: usize = it.next().and_then(|r| r.parse().ok()).context("a join answer without the group's size")?;
    let ms: u64 = it.next().and_then(|t| t.parse().ok()).context("a join answer without the timeout")?;
    anyhow::ensure!(
        (2..=MAX_RANKS).contains(&ranks) && (rank as usize) < ranks,
        "a join answer of rank {rank} of {ranks}"
    );
    Ok(Joined { rank, ranks, timeout: Duration::from_millis(ms), config: Config::from_toml_str(toml, origin)? })
}

/// What a message on `key` carries, checked: the sender in its key is the sender in its
/// header, the run is this one.
fn inbound(key: &str, bytes: &zenoh::bytes::ZBytes, run_hash: u64) -> Result<Inbound, String> {
    // `skein/<run>/group/<kind>[/<to>]/[<from>]`: the kind, and the sender last.
    let mut parts = key.splitn(4, '/').nth(3).unwrap_or("").split('/');
    let kind = parts.next().unwrap_or("");
    let last = parts.next_back().unwrap_or("");
    let magic_run = |magic: u64, run: u64| {
        if magic != GROUP_MAGIC || run != run_hash {
            Err(format!("a message of another run or version (magic {magic:#x}, run {run:#x})"))
        } else {
            Ok(())
        }
    };
    match kind {
        "sum" | "total" => {
            let (h, v) = decode_slices::<SumHeader>(bytes.len(), bytes.slices())
                .ok_or_else(|| format!("{} bytes: not a sum", bytes.len()))?;
            magic_run(h.magic, h.run)?;
            let from: u32 = last.parse().map_err(|_| format!("a sum from {last:?}"))?;
            if h.rank != from || from as usize >= MAX_RANKS || (kind == "total") != (h.total == 1) {
                return Err(format!("a sum of rank {} on the key of rank {from}", h.rank));
            }
            Ok(Inbound::Sum(from, Msg::Net(Box::new((h, v)))))
        }
        "job" => {
            let (h, v) = decode_slices::<JobHeader>(bytes.len(), bytes.slices())
                .ok_or_else(|| format!("{} bytes: not a job", bytes.len()))?;
            magic_run(h.magic, h.run)?;
            Ok(Inbound::Job(Msg::Net(Box::new((h, v)))))
        }
        "done" => {
            if bytes.len() != std::mem::size_of::<Done>() {
                return Err(format!("{} bytes: not a report", bytes.len()));
            }
            let d: Done = bytemuck::pod_read_unaligned(&bytes.to_bytes());
            magic_run(d.magic, d.run)?;
            Ok(Inbound::Done(Box::new(d)))
        }
        other => Err(format!("an unknown kind {other:?}")),
    }
}

impl GroupLink for NetLink {
    fn send_sum(&mut self, header: SumHeader, to: Option<u32>, len: usize, fill: Fill<'_>) -> anyhow::Result<()> {
        let bytes = encode(&header, len, fill);
        let total = header.total == 1;
        if total {
            // The last rank reads its own total as the others do: a copy kept here.
            let (h, v) = decode::<SumHeader>(&bytes).context("a sum that does not decode")?;
            self.sums[self.rank as usize].push_back(Msg::Net(Box::new((h, v))));
        }
        let key = match (total, to) {
            (true, _) => format!("{}/total/{}", self.prefix, self.rank),
            (false, Some(to)) => format!("{}/sum/{to}/{}", self.prefix, self.rank),
            (false, None) => bail!("a running sum with nobody to go to"),
        };
        self.put(key, bytes)
    }

    fn receive_sum(&mut self, from: u32) -> Result<Option<SumMsg>, String> {
        self.drain();
        let q = self.sums.get_mut(from as usize).ok_or_else(|| format!("rank {from} is not in this group"))?;
        Ok(q.pop_front())
    }

    fn send_job(&mut self, header: JobHeader, len: usize, fill: Fill<'_>) -> anyhow::Result<()> {
        let bytes = encode(&header, len, fill);
        self.put(format!("{}/job", self.prefix), bytes)
    }

    fn receive_job(&mut self) -> anyhow::Result<Option<JobMsg>> {
        self.drain();
        Ok(self.jobs.pop_front())
    }

    fn send_done(&mut self, done: Done) -> anyhow::Result<()> {
        self.put(format!("{}/done", self.prefix), bytemuck::bytes_of(&done).to_vec())
    }

    fn receive_done(&mut self) -> anyhow::Result<Option<Done>> {
        self.drain();
        Ok(self.dones.pop_front())
    }

    fn wake(&self) {}

    fn sleep(&mut self, max: Duration) {
        if self.drain() {
            return;
        }
        match self.rx.recv_timeout(max) {
            Ok(m) => self.file(m),
            Err(RecvTimeoutError::Timeout | RecvTimeoutError::Disconnected) => {}
        }
    }

    fn leader_alive(&self) -> bool {
        self.leader_alive.load(Ordering::Acquire)
    }

    fn gone(&mut self) -> Vec<u32> {
        self.drain();
        // A rank seated that never showed its token died (or lost its link) between its
        // seat and its first step: as gone as one whose token went.
        if let Some(seats) = &self.seats
            && let Ok(mut s) = seats.lock()
            && !s.pending.is_empty()
        {
            let grace = Duration::from_millis(SEAT_GRACE_MS);
            let (late, waiting): (Vec<_>, Vec<_>) = s.pending.iter().partition(|(_, at)| at.elapsed() > grace);
            s.pending = waiting;
            self.gone.extend(late.into_iter().map(|(r, _)| r));
        }
        std::mem::take(&mut self.gone)
    }

    fn reopen_seat(&mut self, rank: u32) -> bool {
        self.seats.as_ref().is_some_and(|s| reopen(s, rank))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sum_bytes(rank: u32, run: u64, total: bool) -> zenoh::bytes::ZBytes {
        let h = SumHeader { run, rank, total: total as u32, ..SumHeader::default() };
        encode(&h, 4, &mut |out| out.iter_mut().for_each(|o| _ = o.write(1.0))).into()
    }

    /// A message is taken only from the run it names, with its sender's rank on its key,
    /// and whole; anything else is refused with its cause.
    #[test]
    fn foreign_mislabelled_and_truncated_messages_are_refused() {
        let run = shared::wire::run_hash("r");
        let ok = inbound("skein/r/group/sum/1/0", &sum_bytes(0, run, false), run);
        assert!(matches!(ok, Ok(Inbound::Sum(0, _))), "a sum of rank 0 for rank 1");
        assert!(matches!(inbound("skein/r/group/total/1", &sum_bytes(1, run, true), run), Ok(Inbound::Sum(1, _))));
        let refused = |key: &str, bytes: zenoh::bytes::ZBytes| inbound(key, &bytes, run).err().unwrap_or_default();
        assert!(refused("skein/r/group/sum/1/0", sum_bytes(0, 99, false)).contains("another run"));
        assert!(refused("skein/r/group/sum/1/2", sum_bytes(0, run, false)).contains("rank 0 on the key of rank 2"));
        assert!(
            refused("skein/r/group/total/0", sum_bytes(0, run, false)).contains("on the key"),
            "a prefix as a total"
        );
        assert!(refused("skein/r/group/sum/1/0", vec![0u8; 10].into()).contains("not a sum"));
        assert!(refused("skein/r/group/done", vec![0u8; 10].into()).contains("not a report"));
        assert!(refused("skein/r/group/what", vec![0u8; 10].into()).contains("unknown kind"));
        let job = encode(&JobHeader { run: 99, ..JobHeader::default() }, 0, &mut |_| ());
        assert!(refused("skein/r/group/job", job.into()).contains("another run"));
    }

    /// Seats go lowest first to ranks that ask for any, to the rank asked for where it is
    /// free, and never twice.
    #[test]
    fn ranks_are_seated_once_each() {
        let seats = Mutex::new(Seats { open: vec![1, 2, 3], pending: Vec::new(), answer: "4 1000\n".into() });
        assert_eq!(seat(&seats, "run=r rank=2 host=h pid=1").unwrap(), "2 4 1000\n");
        assert_eq!(seat(&seats, "run=r rank=any host=h pid=2").unwrap(), "1 4 1000\n");
        assert!(seat(&seats, "run=r rank=2 host=h pid=3").unwrap_err().contains("taken"));
        assert!(seat(&seats, "run=r rank=x host=h pid=3").unwrap_err().contains("not a number"));
        assert_eq!(seat(&seats, "run=r rank=any").unwrap(), "3 4 1000\n");
        assert!(seat(&seats, "run=r rank=any").unwrap_err().contains("every rank"));
        // A rank that left before the group started gives its seat back, to a rank that
        // asks for it or for any.
        assert!(reopen(&seats, 2));
        assert_eq!(seat(&seats, "run=r rank=any").unwrap(), "2 4 1000\n");
        assert!(reopen(&seats, 1) && reopen(&seats, 1));
        assert_eq!(seat(&seats, "run=r rank=1").unwrap(), "1 4 1000\n");
        assert!(seat(&seats, "run=r rank=any").unwrap_err().contains("every rank"));
        let j = parse_answer(3, "4 1500\n", "test").unwrap();
        assert_eq!((j.rank, j.ranks, j.timeout), (3, 4, Duration::from_millis(1500)));
        assert!(parse_answer(5, "4 1500\n", "test").is_err(), "a rank outside the group");
    }
}
