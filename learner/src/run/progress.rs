//! What `skein train` shows while it runs: running means over the last finished
//! episodes (an iteration of the paper config often finishes none: all envs reset
//! together every `env.max_steps` steps), and an ETA from the mean of recent iteration
//! times, counting only the iterations left.

use std::collections::VecDeque;
use std::fmt::Write as _;
use std::time::Duration;

/// Finished episodes the progress line averages over.
pub const EPISODE_WINDOW: u64 = 100;
/// Iterations whose mean duration gives the ETA.
pub const TIME_WINDOW: usize = 10;

/// One iteration's finished episodes: their count and sums.
#[derive(Debug, Clone, Copy, PartialEq)]
struct IterationEpisodes {
    episodes: u64,
    return_sum: f64,
    targets_sum: f64,
}

/// Means of the episode return and the targets acquired over the last `capacity`
/// finished episodes. Iterations report sums, not single episodes, so the oldest
/// iteration in the window counts with the share of its episodes that fits, at its mean
/// (the episodes of one iteration end within the same `frames_per_batch` frames).
#[derive(Debug, Clone)]
pub struct EpisodeWindow {
    capacity: u64,
    iterations: VecDeque<IterationEpisodes>,
}

/// Means over a window of finished episodes.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct WindowMean {
    /// Episodes averaged (at most the window's capacity).
    pub episodes: u64,
    /// Mean episode return (the team's sum of rewards).
    pub return_mean: f64,
    /// Mean targets acquired per episode.
    pub targets_mean: f64,
}

impl EpisodeWindow {
    /// A window of the last `capacity` (>= 1) finished episodes.
    pub fn new(capacity: u64) -> Self {
        EpisodeWindow { capacity: capacity.max(1), iterations: VecDeque::new() }
    }

    /// Adds one iteration: `episodes` finished, with these sums of return and targets.
    /// An iteration with none changes nothing.
    pub fn push(&mut self, episodes: u64, return_sum: f64, targets_sum: f64) {
        if episodes == 0 {
            return;
        }
        self.iterations.push_front(IterationEpisodes { episodes, return_sum, targets_sum });
        // Drop the oldest iterations that the newer ones already fill the window without.
        let mut covered = 0u64;
        let mut keep = 0;
        for it in &self.iterations {
            keep += 1;
            covered = covered.saturating_add(it.episodes);
            if covered >= self.capacity {
                break;
            }
        }
        self.iterations.truncate(keep);
    }

    /// The means, or `None` before the first finished episode.
    pub fn mean(&self) -> Option<WindowMean> {
        let (mut n, mut ret, mut tgt) = (0u64, 0.0, 0.0);
        for it in &self.iterations {
            let take = it.episodes.min(self.capacity - n);
            let share = take as f64 / it.episodes as f64;
            ret += it.return_sum * share;
            tgt += it.targets_sum * share;
            n += take;
            if n == self.capacity {
                break;
            }
        }
        (n > 0).then(|| WindowMean { episodes: n, return_mean: ret / n as f64, targets_mean: tgt / n as f64 })
    }
}

/// The ETA: the mean of the last `capacity` iteration times, times the iterations left.
/// Iterations of an earlier session (before a resume) do not count: only this process
/// timed them.
#[derive(Debug, Clone)]
pub struct IterationClock {
    capacity: usize,
    recent_s: VecDeque<f64>,
}

impl IterationClock {
    /// A clock over the last `capacity` (>= 1) iteration times.
    pub fn new(capacity: usize) -> Self {
        IterationClock { capacity: capacity.max(1), recent_s: VecDeque::new() }
    }

    /// Adds one iteration's wall time, s.
    pub fn push(&mut self, seconds: f64) {
        if !seconds.is_finite() || seconds < 0.0 {
            return;
        }
        if self.recent_s.len() == self.capacity {
            self.recent_s.pop_front();
        }
        self.recent_s.push_back(seconds);
    }

    /// Mean of the recent iteration times, s; `None` before the first.
    pub fn mean_s(&self) -> Option<f64> {
        (!self.recent_s.is_empty()).then(|| self.recent_s.iter().sum::<f64>() / self.recent_s.len() as f64)
    }

    /// Time for `left` more iterations at the recent mean.
    pub fn eta(&self, left: u64) -> Option<Duration> {
        // `None` past what a Duration holds (a run of ~u64::MAX iterations).
        self.mean_s().and_then(|m| Duration::try_from_secs_f64(m * left as f64).ok())
    }
}

/// `h:mm:ss`, or `-` when unknown.
pub fn hms(d: Option<Duration>) -> String {
    match d {
        Some(d) => {
            let s = d.as_secs();
            format!("{}:{:02}:{:02}", s / 3600, s / 60 % 60, s % 60)
        }
        None => "-".into(),
    }
}

/// A number for the progress line: `-` where none is known (NaN, e.g. no episode).
fn num(x: f64, decimals: usize) -> String {
    if x.is_finite() { format!("{x:.decimals$}") } else { "-".into() }
}

/// What the progress line and the one-line iteration summary say about one iteration.
#[derive(Debug, Clone, PartialEq)]
pub struct IterationLine {
    /// Iteration just finished (1-based) and the run's last.
    pub iteration: u64,
    pub iterations: u64,
    /// Frames per second of this iteration.
    pub frames_per_s: f64,
    /// Seconds collecting and learning.
    pub collect_s: f64,
    pub learn_s: f64,
    /// Episodes finished in this iteration, and their mean return and targets (NaN
    /// without any).
    pub episodes: u64,
    pub return_mean: f64,
    pub targets: f64,
    /// Entropy of the holonomic and diff-drive policies.
    pub entropy: [f64; 2],
    /// The window's means, if an episode finished yet.
    pub window: Option<WindowMean>,
    /// Time left.
    pub eta: Option<Duration>,
}

impl IterationLine {
    /// The running means as the bar shows them: `return 4.21  targets 1.50 (last 100 ep)`,
    /// or `return -  targets - (no episode finished yet)`.
    pub fn window_text(&self) -> String {
        match self.window {
            Some(w) => {
                format!("return {}  targets {} (last {} ep)", num(w.return_mean, 2), num(w.targets_mean, 2), w.episodes)
            }
            None => "return -  targets - (no episode finished yet)".into(),
        }
    }

    /// The progress bar's message (the bar itself shows the position).
    pub fn bar_message(&self, extra: &str) -> String {
        format!("{:.0} frames/s  {}{extra}  ETA {}", self.frames_per_s, self.window_text(), hms(self.eta))
    }

    /// The one-line summary of the iteration (train.log, and stderr when no bar is drawn).
    pub fn summary(&self, extra: &str) -> String {
        let mut s = format!(
            "iteration {}/{}: {:.0} frames/s, {:.1} s (collect {:.1}, learn {:.1}); {} episodes",
            self.iteration,
            self.iterations,
            self.frames_per_s,
            self.collect_s + self.learn_s,
            self.collect_s,
            self.learn_s,
            self.episodes
        );
        if self.episodes > 0 {
            let _ = write!(s, " (return {}, targets {})", num(self.return_mean, 2), num(self.targets, 2));
        }
        let _ = write!(
            s,
            "; {}; entropy {}/{}{extra}; ETA {}",
            self.window_text(),
            num(self.entropy[0], 3),
            num(self.entropy[1], 3),
            hms(self.eta)
        );
        s
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_window_is_empty_until_an_episode_finishes_and_iterations_without_any_change_nothing() {
        let mut w = EpisodeWindow::new(100);
        assert_eq!(w.mean(), None);
        w.push(0, 0.0, 0.0);
        assert_eq!(w.mean(), None);
        w.push(4, 8.0, 12.0);
        let before = w.mean();
        w.push(0, 0.0, 0.0);
        assert_eq!(w.mean(), before);
        assert_eq!(before, Some(WindowMean { episodes: 4, return_mean: 2.0, targets_mean: 3.0 }));
    }

    #[test]
    fn the_window_mean_matches_a_hand_computation() {
        // Capacity 10: iterations of 3 episodes (returns 3, 6, 9 in all; targets 1.5 in
        // all), then none, then 5 (return 20, targets 10), then 4 (return 4, targets 8).
        let mut w = EpisodeWindow::new(10);
        w.push(3, 18.0, 1.5);
        w.push(0, 0.0, 0.0);
        w.push(5, 20.0, 10.0);
        w.push(4, 4.0, 8.0);
        // The last 10 episodes: all 4 of the newest, all 5 before it, 1 of the 3 oldest
        // at that iteration's mean (return 6, targets 0.5).
        let m = w.mean().unwrap();
        assert_eq!(m.episodes, 10);
        assert!((m.return_mean - (4.0 + 20.0 + 6.0) / 10.0).abs() < 1e-12, "{m:?}");
        assert!((m.targets_mean - (8.0 + 10.0 + 0.5) / 10.0).abs() < 1e-12, "{m:?}");
        // One more iteration of 10 episodes fills the window alone.
        w.push(10, 50.0, 30.0);
        let m = w.mean().unwrap();
        assert_eq!((m.episodes, m.return_mean, m.targets_mean), (10, 5.0, 3.0));
        assert_eq!(w.iterations.len(), 1, "older iterations are dropped once covered");
    }

    #[test]
    fn the_eta_counts_only_the_iterations_left_at_the_recent_mean() {
        let mut c = IterationClock::new(3);
        assert_eq!(c.eta(10), None);
        for s in [100.0, 10.0, 12.0, 14.0] {
            c.push(s);
        }
        // The 100 s iteration left the window of 3.
        assert_eq!(c.mean_s(), Some(12.0));
        assert_eq!(c.eta(696), Some(Duration::from_secs_f64(12.0 * 696.0)));
        assert_eq!(c.eta(0), Some(Duration::ZERO));
    }

    #[test]
    fn the_eta_of_steady_iteration_times_with_jitter_moves_smoothly() {
        // 14 s iterations with +-3 s of jitter: consecutive ETAs differ by about one
        // iteration, never by hours (the per-redraw estimate jumped 25h -> 4h -> 17h).
        let times = [14.0, 11.0, 17.0, 12.5, 15.5, 13.0, 16.0, 11.5, 14.5, 17.0, 11.0, 14.0, 16.5, 12.0];
        let mut c = IterationClock::new(TIME_WINDOW);
        let mut last: Option<f64> = None;
        let total = 834u64;
        for (i, t) in times.iter().enumerate() {
            c.push(*t);
            let eta = c.eta(total - 1 - i as u64).unwrap().as_secs_f64();
            if let Some(prev) = last.filter(|_| i >= 3) {
                assert!((eta - prev).abs() < 0.1 * prev, "ETA jumped from {prev} to {eta} at iteration {i}");
            }
            last = Some(eta);
        }
        let hours = last.unwrap() / 3600.0;
        assert!((3.0..3.4).contains(&hours), "{hours} h for 820 iterations of ~14 s");
    }

    #[test]
    fn the_progress_line_shows_no_nan_before_the_first_episode() {
        let line = IterationLine {
            iteration: 1,
            iterations: 834,
            frames_per_s: 900.0,
            collect_s: 1.0,
            learn_s: 12.0,
            episodes: 0,
            return_mean: f64::NAN,
            targets: f64::NAN,
            entropy: [1.2, 1.3],
            window: None,
            eta: None,
        };
        for text in [line.bar_message(""), line.summary("")] {
            assert!(!text.to_lowercase().contains("nan"), "{text}");
            assert!(text.contains("return -") && text.contains("targets -"), "{text}");
        }
        let mut w = EpisodeWindow::new(EPISODE_WINDOW);
        w.push(600, 600.0 * 4.5, 600.0 * 1.25);
        let line = IterationLine {
            episodes: 600,
            return_mean: 4.5,
            targets: 1.25,
            window: w.mean(),
            eta: Some(Duration::from_secs(3 * 3600 + 61)),
            ..line
        };
        let msg = line.bar_message("");
        assert!(msg.contains("return 4.50  targets 1.25 (last 100 ep)") && msg.contains("ETA 3:01:01"), "{msg}");
    }
}
