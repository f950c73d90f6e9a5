//! One path for what a training prints: every line goes to stderr (above the progress bar
//! while one is drawn) and, once the run directory exists, is appended to its
//! `train.log`, so a run started under `nohup` or in a closed terminal can be read back.
//! The lines of the worker processes the learner starts come through here too.

use std::fs::File;
use std::io::{BufRead, Write};
use std::path::Path;
use std::sync::Mutex;

struct Sink {
    file: Option<File>,
    bar: Option<indicatif::ProgressBar>,
    /// Whether lines go to the terminal too (not while a dashboard owns it).
    terminal: bool,
}

static SINK: Mutex<Sink> = Mutex::new(Sink { file: None, bar: None, terminal: true });

fn sink() -> std::sync::MutexGuard<'static, Sink> {
    // A thread that panicked while printing leaves nothing half-done that matters here.
    SINK.lock().unwrap_or_else(|e| e.into_inner())
}

/// Appends this process's lines to `path` from now on (created if missing).
pub fn open(path: &Path) -> anyhow::Result<()> {
    let file = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(path)
        .map_err(|e| anyhow::anyhow!("cannot open {}: {e}", path.display()))?;
    sink().file = Some(file);
    Ok(())
}

/// Stops writing to the log file.
pub fn close() {
    sink().file = None;
}

/// Draws later lines above `bar` (`None`: plain stderr again).
pub fn set_bar(bar: Option<indicatif::ProgressBar>) {
    sink().bar = bar;
}

/// Whether lines go to stderr as well as to the log (`false` while `skein train
/// --monitor` draws its dashboard there).
pub fn set_terminal(on: bool) {
    sink().terminal = on;
}

/// Whether a progress bar is drawn on the terminal now.
pub fn bar_visible() -> bool {
    sink().bar.as_ref().is_some_and(|b| !b.is_hidden())
}

/// Prints `line` on stderr and appends it to the log.
pub fn line(line: &str) {
    let mut s = sink();
    match &s.bar {
        _ if !s.terminal => {}
        Some(bar) if !bar.is_hidden() => bar.println(line),
        // A closed stderr (the terminal went away) must not stop the training.
        _ => {
            let _ = writeln!(std::io::stderr(), "{line}");
        }
    }
    to_file(&mut s, line);
}

/// Appends `line` to the log only (what the bar already shows on the terminal).
pub fn file_only(line: &str) {
    to_file(&mut sink(), line);
}

fn to_file(s: &mut Sink, line: &str) {
    if let Some(f) = &mut s.file
        && writeln!(f, "{line}").is_err()
    {
        // A full disk: say so once and keep training (metrics and checkpoints fail loudly).
        s.file = None;
        let _ = writeln!(std::io::stderr(), "skein train: cannot write train.log any more; it stops here");
    }
}

/// Forwards the lines a child process writes to `from` (its piped stderr) through
/// [`line`], on a thread of its own, until the child closes it.
pub fn forward(from: impl std::io::Read + Send + 'static, name: &str) -> anyhow::Result<std::thread::JoinHandle<()>> {
    std::thread::Builder::new()
        .name(format!("skein-log-{name}"))
        .spawn(move || {
            let mut reader = std::io::BufReader::new(from);
            let mut buf = Vec::new();
            // Until end of file; on a read error the pipe is dropped, so the child's
            // writes fail (and are ignored there) rather than block on a full pipe.
            while matches!(reader.read_until(b'\n', &mut buf), Ok(n) if n > 0) {
                line(String::from_utf8_lossy(&buf).trim_end_matches(['\n', '\r']));
                buf.clear();
            }
        })
        .map_err(|e| anyhow::anyhow!("cannot start the log thread of {name}: {e}"))
}

/// `eprintln!` through the run's log: `say!("skein train: worker {id} joined")`.
#[macro_export]
macro_rules! say {
    ($($arg:tt)*) => {
        $crate::run::run_log::line(&format!($($arg)*))
    };
}
