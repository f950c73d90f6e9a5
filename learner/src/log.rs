//! The one path for what skein says (not for results, which go to stdout): `tracing`'s
//! events, formatted as plain lines (`warning: `, `error: `, `debug: ` before the
//! others' levels), go to stderr (above the progress bar while one is drawn) and to the
//! run directory's `train.log` (the lines said before the directory opened included), so
//! a run started under `nohup` or in a closed terminal can be read back. The lines of the worker processes a learner starts
//! come through here too ([`forward`]).
//!
//! `-q` shows only warnings and errors on the terminal, `-v` adds debug lines; the log
//! file always gets info and above (and debug under `-v`).

use std::fs::File;
use std::io::{BufRead, Write};
use std::path::Path;
use std::sync::Mutex;
use std::sync::atomic::{AtomicI8, Ordering};
use tracing::Level;
use tracing_subscriber::fmt::format::Writer;
use tracing_subscriber::fmt::{FmtContext, FormatEvent, FormatFields, MakeWriter};
use tracing_subscriber::registry::LookupSpan;

/// Installs the process's `tracing` subscriber: `verbosity` 0 shows info and above on
/// the terminal, below 0 (`-q`) warnings and errors only, 1 (`-v`) debug, 2+ trace. A
/// second call (a test that trains twice in one process) changes nothing.
pub fn init(verbosity: i8) {
    let _ = VERBOSITY.compare_exchange(i8::MIN, verbosity, Ordering::SeqCst, Ordering::SeqCst);
    let terminal = match verbosity {
        i8::MIN..=-1 => Level::WARN,
        0 => Level::INFO,
        1 => Level::DEBUG,
        _ => Level::TRACE,
    };
    let max = terminal.max(Level::INFO);
    let subscriber =
        tracing_subscriber::fmt().event_format(PlainLines).with_writer(ToLog { terminal }).with_max_level(max).finish();
    let _ = tracing::subscriber::set_global_default(subscriber);
}

/// The verbosity [`init`] was first called with (`i8::MIN`: not yet).
static VERBOSITY: AtomicI8 = AtomicI8::new(i8::MIN);

/// The flag that gives a child process (a worker this process starts) the same
/// verbosity: `-q`, `-v`, `-vv`, or none.
pub fn child_flag() -> Option<&'static str> {
    match VERBOSITY.load(Ordering::SeqCst) {
        i8::MIN => None,
        v if v < 0 => Some("-q"),
        0 => None,
        1 => Some("-v"),
        _ => Some("-vv"),
    }
}

/// An event as one plain line: its level where it is not info, then its message.
struct PlainLines;

impl<S, N> FormatEvent<S, N> for PlainLines
where
    S: tracing::Subscriber + for<'a> LookupSpan<'a>,
    N: for<'a> FormatFields<'a> + 'static,
{
    fn format_event(
        &self,
        ctx: &FmtContext<'_, S, N>,
        mut writer: Writer<'_>,
        event: &tracing::Event<'_>,
    ) -> std::fmt::Result {
        match *event.metadata().level() {
            Level::ERROR => write!(writer, "error: ")?,
            Level::WARN => write!(writer, "warning: ")?,
            Level::INFO => {}
            _ => write!(writer, "debug: ")?,
        }
        ctx.field_format().format_fields(writer.by_ref(), event)?;
        writeln!(writer)
    }
}

/// Hands each formatted event to [`line`] (or [`file_only`] below the terminal's level).
struct ToLog {
    terminal: Level,
}

/// One event's text, sent on when the formatter is done with it (dropped).
struct EventText {
    buf: Vec<u8>,
    terminal: bool,
    /// False: said by a library below a warning, and dropped (Zenoh's session notes).
    keep: bool,
    /// A warning of zenoh's TLS link (`zenoh_link_tls`): a refused handshake among them.
    tls_link: bool,
}

/// Connections zenoh's TLS listener refused in this process (see [`tls_refusals`]).
static TLS_REFUSALS: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);

/// How many connections zenoh's TLS listener refused in this process so far: its
/// accept loop warns once per failed handshake (target `zenoh_link_tls`, the patched
/// crate in `learner/vendor/zenoh-link-tls`), which is where this count comes from.
pub fn tls_refusals() -> u64 {
    TLS_REFUSALS.load(Ordering::SeqCst)
}

/// The peer and the reason of a refused handshake in the patched TLS link's warning
/// ("TLS handshake with ADDR refused: WHY"); `None` for its other warnings.
fn refused_handshake(text: &str) -> Option<(&str, &str)> {
    let (_, rest) = text.split_once("TLS handshake with ")?;
    rest.split_once(" refused: ")
}

impl Write for EventText {
    fn write(&mut self, b: &[u8]) -> std::io::Result<usize> {
        self.buf.extend_from_slice(b);
        Ok(b.len())
    }
    fn flush(&mut self) -> std::io::Result<()> {
        Ok(())
    }
}

impl Drop for EventText {
    fn drop(&mut self) {
        let text = String::from_utf8_lossy(&self.buf);
        let text = text.trim_end_matches(['\n', '\r']);
        if text.is_empty() || !self.keep {
            return;
        }
        if self.tls_link
            && let Some((peer, why)) = refused_handshake(text)
        {
            TLS_REFUSALS.fetch_add(1, Ordering::SeqCst);
            line(&format!(
                "warning: skein: refused a TLS connection from {peer} ({why}): the peer has no certificate from this run's CA"
            ));
            return;
        }
        if self.terminal { line(text) } else { file_only(text) }
    }
}

impl<'a> MakeWriter<'a> for ToLog {
    type Writer = EventText;
    fn make_writer(&'a self) -> EventText {
        EventText { buf: Vec::new(), terminal: true, keep: true, tls_link: false }
    }
    fn make_writer_for(&'a self, meta: &tracing::Metadata<'_>) -> EventText {
        // Zenoh's info lines (sessions opened and closed) are noise to a user; `-v` shows them.
        let library_note = meta.target().starts_with("zenoh") && *meta.level() > Level::WARN;
        EventText {
            buf: Vec::new(),
            terminal: *meta.level() <= self.terminal,
            keep: !library_note || self.terminal >= Level::DEBUG,
            tls_link: meta.target().starts_with("zenoh_link_tls") && *meta.level() == Level::WARN,
        }
    }
}

struct Sink {
    file: Option<File>,
    /// The lines said before the first log file opened (at most [`EARLY_LINES`]): a
    /// run's first lines (a notice while its config is resolved) come before its
    /// directory is known, and the file gets them when it opens.
    early: Option<Vec<String>>,
    bar: Option<indicatif::ProgressBar>,
    /// Whether lines go to the terminal too (not while a dashboard owns it).
    terminal: bool,
}

static SINK: Mutex<Sink> = Mutex::new(Sink { file: None, early: Some(Vec::new()), bar: None, terminal: true });

/// How many lines said before the first log file opened it gets.
const EARLY_LINES: usize = 256;

fn sink() -> std::sync::MutexGuard<'static, Sink> {
    // A thread that panicked while printing leaves nothing half-done that matters here.
    SINK.lock().unwrap_or_else(|e| e.into_inner())
}

/// Appends this process's lines to `path` from now on (created if missing), the first
/// file opened beginning with the lines said before it; installs the default subscriber
/// if none is (a library caller that did not call [`init`]).
pub fn open(path: &Path) -> anyhow::Result<()> {
    init(0);
    let mut file = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(path)
        .map_err(|e| anyhow::anyhow!("cannot open {}: {e}", path.display()))?;
    let mut s = sink();
    for line in s.early.take().unwrap_or_default() {
        writeln!(file, "{line}").map_err(|e| anyhow::anyhow!("cannot write {}: {e}", path.display()))?;
    }
    s.file = Some(file);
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
    if let Some(early) = &mut s.early
        && early.len() < EARLY_LINES
    {
        early.push(line.to_string());
    }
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
