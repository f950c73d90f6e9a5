//! Attaching to a live run's `stats` ([`StatsReader`]) and the two commands:
//! `skein status` (one summary) and `skein monitor` (the dashboard in this terminal).

use super::state::{MonitorState, SILENT_AFTER, TICK, hms};
use super::view::draw;
use anyhow::{Context, bail};
use shared::stats::StatsRecord;
use std::time::{Duration, Instant};

/// A reader of one run's `stats`, its `plan` (who has envs), and the node list for
/// liveness.
pub struct StatsReader {
    _node: iceoryx2::prelude::Node<iceoryx2::prelude::ipc::Service>,
    sub: iceoryx2::port::subscriber::Subscriber<iceoryx2::prelude::ipc::Service, StatsRecord, ()>,
    plans: iceoryx2::port::subscriber::Subscriber<iceoryx2::prelude::ipc::Service, shared::wire::Plan, ()>,
    run: String,
}

impl StatsReader {
    /// Attaches to `run` (which must be alive on this machine).
    pub fn attach(run: &str) -> anyhow::Result<Self> {
        let runs = shared::wire::live_runs();
        if !runs.iter().any(|r| r == run) {
            bail!("no training with run id {run} is alive on this machine (alive: {})", list(&runs));
        }
        let node = shared::services::node(&format!("skein-monitor-{}-{}", std::process::id(), unique()))?;
        let services = shared::services::RunServices::open_or_create(&node, run)?;
        let sub = services.stats.subscriber_builder().create().context("stats subscriber")?;
        // History 1: the newest plan arrives at once.
        let plans = services.plan.subscriber_builder().create().context("plan subscriber")?;
        Ok(StatsReader { _node: node, sub, plans, run: run.to_string() })
    }

    /// Feeds everything that arrived into `state`; marks liveness.
    pub fn poll(&self, state: &mut MonitorState) -> anyhow::Result<()> {
        let now = Instant::now();
        while let Some(s) = self.sub.receive().context("stats")? {
            state.ingest(s.payload(), now);
        }
        while let Some(p) = self.plans.receive().context("plan")? {
            state.set_plan(p.payload());
        }
        state.set_alive(&shared::wire::scan(&self.run).workers);
        Ok(())
    }
}

fn unique() -> u64 {
    static N: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
    N.fetch_add(1, std::sync::atomic::Ordering::Relaxed)
}

fn list(runs: &[String]) -> String {
    if runs.is_empty() { "none".into() } else { runs.join(", ") }
}

/// The run to attach to: `--run`, else the only one alive.
pub fn pick_run(run: Option<&str>) -> anyhow::Result<String> {
    if let Some(r) = run {
        return Ok(r.to_string());
    }
    let runs = shared::wire::live_runs();
    match runs.as_slice() {
        [] => bail!("no training is alive on this machine (start one with `skein train`)"),
        [one] => Ok(one.clone()),
        many => bail!("several runs are alive here, pick one with --run: {}", many.join(", ")),
    }
}

/// `skein status`: attaches, waits up to `wait` for the learner's newest record, prints.
pub fn status(run: Option<&str>, json: bool, wait: Duration) -> anyhow::Result<()> {
    let run = pick_run(run)?;
    let reader = StatsReader::attach(&run)?;
    let mut state = MonitorState::new(&run);
    let t = Instant::now();
    // History brings the learner's last iteration record and each worker's last
    // heartbeat within one relay tick; wait a little longer for stragglers.
    // A worker in the node list not heard from yet gets until SILENT_AFTER to speak
    // before it is called hung.
    let unheard = |s: &MonitorState| s.workers.values().any(|w| w.alive && w.last_seen.is_none());
    while t.elapsed() < wait
        && (state.latest().is_none()
            || t.elapsed() < Duration::from_millis(1200)
            || (unheard(&state) && t.elapsed() < SILENT_AFTER + Duration::from_millis(200)))
    {
        reader.poll(&mut state)?;
        std::thread::sleep(Duration::from_millis(20));
    }
    let st = state.status();
    if json {
        println!("{}", serde_json::to_string_pretty(&st)?);
    } else {
        match (st.iteration, st.iterations) {
            (Some(i), Some(n)) => println!(
                "run {}: iteration {i}/{n}, {} frames, {:.0} frames/s, return {:.3}, lag {}, elapsed {}, ETA {}",
                st.run,
                st.frames.unwrap_or(0),
                st.frames_per_s.unwrap_or(0.0),
                st.return_mean.unwrap_or(f64::NAN),
                st.policy_lag.unwrap_or(0),
                hms(st.elapsed_s.unwrap_or(0.0)),
                st.eta_s.map_or("-".into(), hms)
            ),
            _ => println!("run {}: no iteration finished yet", st.run),
        }
        for w in &st.workers {
            println!(
                "  worker {} pid {} on {}: {} envs, {:.0} frames/s, {} chunks, {}",
                w.id, w.pid, w.host, w.envs, w.frames_per_s, w.chunks, w.state
            );
        }
        for r in &st.ranks {
            println!(
                "  learner rank {} pid {} on {}: {:.0} rows per minibatch step, compute {:.2} s, gradient exchange {:.2} s \
                 ({:.0} us per step) in iteration {}",
                r.rank, r.pid, r.host, r.rows_per_step, r.compute_s, r.exchange_s, r.exchange_us_per_step, r.iteration
            );
        }
    }
    Ok(())
}

/// `skein monitor`: the dashboard until `q`, Esc or Ctrl-C.
pub fn monitor(run: Option<&str>) -> anyhow::Result<()> {
    monitor_until(run, &std::sync::atomic::AtomicBool::new(false))
}

/// The dashboard until `q`, Esc, Ctrl-C, or `done` is set (`skein train --monitor`).
pub fn monitor_until(run: Option<&str>, done: &std::sync::atomic::AtomicBool) -> anyhow::Result<()> {
    let run = pick_run(run)?;
    let reader = StatsReader::attach(&run)?;
    let mut state = MonitorState::new(&run);
    let mut terminal = ratatui::try_init().context("cannot take over the terminal (is this a terminal?)")?;
    let result = (|| -> anyhow::Result<()> {
        loop {
            reader.poll(&mut state)?;
            state.tick();
            terminal.draw(|f| draw(f, &state))?;
            if crossterm::event::poll(TICK)?
                && let crossterm::event::Event::Key(k) = crossterm::event::read()?
                && k.kind == crossterm::event::KeyEventKind::Press
            {
                use crossterm::event::KeyCode;
                let ctrl_c =
                    k.code == KeyCode::Char('c') && k.modifiers.contains(crossterm::event::KeyModifiers::CONTROL);
                match k.code {
                    _ if ctrl_c => return Ok(()),
                    KeyCode::Char('q') | KeyCode::Esc => return Ok(()),
                    KeyCode::Char('w') => state.next_watched(),
                    KeyCode::Char('p') => state.paused = !state.paused,
                    KeyCode::Char('?') => state.help = !state.help,
                    _ => {}
                }
            }
            if shared::services::stop_requested() || done.load(std::sync::atomic::Ordering::SeqCst) {
                return Ok(());
            }
        }
    })();
    ratatui::restore();
    result
}
