//! The dashboard drawn from recorded stats through ratatui's TestBackend: what a user
//! reads on the screen.

use learner::monitor::{MonitorState, draw};
use ratatui::Terminal;
use ratatui::backend::TestBackend;
use shared::metrics::MetricsRow;
use shared::stats::{IterationStats, LiveAgent, LiveEnv, LiveTarget, WorkerStats};
use std::collections::BTreeSet;
use std::time::Instant;

fn screen(state: &MonitorState, w: u16, h: u16) -> String {
    let mut term = Terminal::new(TestBackend::new(w, h)).unwrap();
    term.draw(|f| draw(f, state)).unwrap();
    let buf = term.backend().buffer().clone();
    (0..h).map(|y| (0..w).map(|x| buf[(x, y)].symbol().to_string()).collect::<String>() + "\n").collect()
}

fn recorded(run: &str) -> MonitorState {
    let hash = shared::wire::run_hash(run);
    let mut s = MonitorState::new(run);
    let now = Instant::now();
    for it in 1..=12 {
        let i = IterationStats {
            iterations: 40.0,
            policy_version: it as f64,
            live_workers: 2.0,
            elapsed_s: 14.0 * it as f64,
            row: MetricsRow {
                iteration: it,
                frames: 12000 * it,
                return_mean: 0.1 * it as f64,
                return_holonomic: 0.1 * it as f64,
                return_diff_drive: 0.05 * it as f64,
                targets_acquired: 0.2 * it as f64,
                entropy_holonomic: 12.0 - 0.1 * it as f64,
                entropy_diff_drive: 12.0 - 0.2 * it as f64,
                frames_per_s: 850.0,
                ..Default::default()
            },
            ..Default::default()
        };
        s.ingest(&i.to_record(hash, u32::MAX), now);
    }
    for w in [0u32, 1] {
        let ws = WorkerStats { n_envs: 300.0, chunks: 12.0, frames_per_s: 51_234.0 + w as f64, ..Default::default() };
        s.ingest(&ws.to_record(hash, w), now);
    }
    let live = LiveEnv {
        env: 300,
        t: 7,
        arena: 10.0,
        comm_radius: 4.5,
        policy_version: 12,
        agents: vec![
            LiveAgent { x: -2.0, y: 0.0, heading: 0.0, diff_drive: false },
            LiveAgent { x: 2.0, y: 0.0, heading: 0.0, diff_drive: false },
            LiveAgent { x: 0.0, y: 2.0, heading: 1.0, diff_drive: true },
        ],
        targets: vec![LiveTarget { x: 3.0, y: -3.0, acquired: false }],
    };
    s.ingest(&live.to_record(hash, 1).unwrap(), now);
    s
}

#[test]
fn the_header_worker_table_curves_and_arena_show_the_recorded_stats() {
    let mut s = recorded("unit-run");
    s.set_alive(&BTreeSet::from([0]));
    let text = screen(&s, 160, 48);
    assert!(text.contains("run unit-run") && text.contains("iteration 12/40"), "{text}");
    assert!(text.contains("policy v12"), "{text}");
    // Worker table: both workers, their envs and frames/s; worker 1 left the node list.
    let row = |id: &str| text.lines().find(|l| l.contains(&format!("│{id:<6}"))).unwrap_or_default().to_string();
    assert!(row("0").contains("300") && row("0").contains("51234") && row("0").contains("alive"), "{text}");
    assert!(row("1").contains("51235") && row("1").contains("dead"), "{text}");
    // Curves: titled panels with their axes' ends (iterations 1..12).
    for title in ["mean return", "targets per episode", "safety per episode", "entropy", "losses"] {
        assert!(text.contains(title), "no {title} panel:\n{text}");
    }
    assert!(text.contains("12") && text.contains("1.20"), "return axis ends missing:\n{text}");
    // Arena: the streamed env of worker 1, with its agents drawn (braille dots).
    assert!(text.contains("worker 1 env 300") && text.contains("t 7"), "{text}");
    let braille = text.chars().filter(|c| ('\u{2801}'..='\u{28ff}').contains(c)).count();
    assert!(braille > 50, "the arena and curves draw almost nothing ({braille} braille cells)");
}

#[test]
fn help_pause_and_records_of_another_run_are_handled() {
    let mut s = recorded("unit-run");
    s.help = true;
    s.paused = true;
    let text = screen(&s, 160, 48);
    assert!(text.contains("quit") && text.contains("watch the next worker"), "{text}");
    assert!(text.contains("(paused)"), "{text}");
    let foreign = WorkerStats::default().to_record(shared::wire::run_hash("another-run"), 9);
    s.ingest(&foreign, Instant::now());
    assert_eq!(s.refused, 1);
    assert!(!s.workers.contains_key(&9));
    assert_eq!(s.status().iteration, Some(12));
}

/// After a resume from iteration 113 of 834, the learner's own clock says ~14.3 s per
/// iteration over the 2 iterations it has run (elapsed 28.6 s): the ETA is the 721
/// iterations left at that rate, not elapsed / iteration x left, and `-` before the
/// learner has timed an iteration.
#[test]
fn the_status_eta_after_a_resume_counts_the_iterations_left_at_the_recent_rate() {
    let run = "resumed-run";
    let hash = shared::wire::run_hash(run);
    let mut s = MonitorState::new(run);
    let i = IterationStats {
        iterations: 834.0,
        elapsed_s: 28.6,
        eta_s: 721.0 * 14.3,
        row: MetricsRow { iteration: 113, ..Default::default() },
        ..Default::default()
    };
    s.ingest(&i.to_record(hash, u32::MAX), Instant::now());
    let eta = s.status().eta_s.unwrap();
    assert!((eta - 721.0 * 14.3).abs() < 1e-9, "{eta}");
    assert!(screen(&s, 160, 48).contains("ETA 2:51:50"), "{}", screen(&s, 160, 48));
    let mut fresh = MonitorState::new(run);
    let unknown = IterationStats { eta_s: f64::NAN, ..i.clone() };
    fresh.ingest(&unknown.to_record(hash, u32::MAX), Instant::now());
    assert_eq!(fresh.status().eta_s, None);
}

/// A worker whose last record was sent long ago (stopped, deadlocked) shows as hung, in
/// the table and in `skein status`; one that reported just now as alive.
#[test]
fn a_worker_silent_for_long_shows_as_hung() {
    let run = "hung-run";
    let hash = shared::wire::run_hash(run);
    let mut s = MonitorState::new(run);
    let now = shared::stats::unix_now_s();
    for (w, sent) in [(0u32, now), (1, now - 30.0)] {
        let ws = WorkerStats { n_envs: 32.0, sent_unix_s: sent, ..Default::default() };
        s.ingest(&ws.to_record(hash, w), Instant::now());
    }
    s.set_alive(&BTreeSet::from([0, 1]));
    let states: Vec<&str> = s.status().workers.iter().map(|w| w.state).collect();
    assert_eq!(states, ["alive", "hung"]);
    let text = screen(&s, 160, 48);
    assert!(text.contains("hung"), "{text}");
    s.set_alive(&BTreeSet::from([0]));
    assert_eq!(s.status().workers[1].state, "dead");
}

/// A worker that reports but that the learner's newest plan gives no envs (left out
/// after stalling) is idle in the table and in `skein status`; a stop plan says nothing
/// of who is idle.
#[test]
fn a_reporting_worker_left_out_of_the_plan_shows_as_idle() {
    let run = "idle-run";
    let hash = shared::wire::run_hash(run);
    let mut s = MonitorState::new(run);
    for w in [0u32, 1] {
        let ws = WorkerStats { n_envs: 32.0, sent_unix_s: shared::stats::unix_now_s(), ..Default::default() };
        s.ingest(&ws.to_record(hash, w), Instant::now());
    }
    s.set_alive(&BTreeSet::from([0, 1]));
    let states = |s: &MonitorState| s.status().workers.iter().map(|w| w.state).collect::<Vec<_>>();
    assert_eq!(states(&s), ["alive", "alive"], "no plan seen yet");
    let mut plan = shared::wire::Plan { run: hash, epoch: 3, n_workers: 1, ..Default::default() };
    plan.workers[..1].copy_from_slice(&shared::wire::split_envs(64, &[0]));
    s.set_plan(&plan);
    assert_eq!(states(&s), ["alive", "idle"]);
    let text = screen(&s, 160, 48);
    let row = text.lines().find(|l| l.contains("│1     ")).unwrap_or_default().to_string();
    assert!(row.contains("idle"), "{text}");
    plan.workers[..2].copy_from_slice(&shared::wire::split_envs(64, &[0, 1]));
    plan.n_workers = 2;
    s.set_plan(&plan);
    assert_eq!(states(&s), ["alive", "alive"]);
    // Another run's plan (or a foreign build's) is refused and counted, not taken.
    let refused = s.refused;
    s.set_plan(&shared::wire::Plan { run: hash ^ 1, epoch: 5, n_workers: 0, ..Default::default() });
    s.set_plan(&shared::wire::Plan { magic: 7, run: hash, epoch: 5, n_workers: 0, ..Default::default() });
    assert_eq!(states(&s), ["alive", "alive"]);
    assert_eq!(s.refused, refused + 2);
    s.set_plan(&shared::wire::Plan { run: hash, epoch: 4, stop: 1, ..Default::default() });
    assert_eq!(states(&s), ["alive", "alive"]);
}
