//! A run directory that explains itself and is never mixed up with another run.
//!
//! Beside `config.toml`, metrics and checkpoints, `skein train` writes:
//! - `command.txt`: each session's exact command line (a resume adds one), with its
//!   start time;
//! - `config-diff.toml`: only the keys of the resolved config that differ from the
//!   embedded paper config, each with the paper's value;
//! - `run.json`: skein's version and the git revision it was built from, host, cores,
//!   thread and worker counts, seed, the iterations asked for, and one entry per session
//!   (start, end, iterations done, how it ended);
//! - `train.log`: everything the run printed ([`crate::log`]).
//!
//! A new run goes only into a directory that does not exist or is empty; default
//! directories are `runs/run-<UTC date>-<time>`, with a suffix when taken. A training
//! holds `.lock` (an advisory lock, with its pid) for as long as it runs: a second
//! `skein train` on the directory is refused before it writes a byte.

use anyhow::Context;
use serde::{Deserialize, Serialize};
use shared::config::Config;
use std::path::{Path, PathBuf};
use std::time::SystemTime;

/// skein's version (Cargo) and the git revision of the build (`-dirty` with uncommitted
/// changes to tracked files; "unknown" outside a checkout).
pub const VERSION: &str = env!("CARGO_PKG_VERSION");
pub const GIT_REVISION: &str = env!("SKEIN_GIT_REVISION");

/// Files a run directory's own files: what marks a directory as a skein run.
const RUN_MARKERS: [&str; 4] = ["run.json", "metrics.csv", "metrics.jsonl", "checkpoints"];

/// What skein writes into a run directory (`--force` deletes these, their temporary
/// files `.<name>.tmp` of [`write_atomic`], and nothing else): names, and the
/// TensorBoard files' prefix.
const RUN_WRITES: [&str; 10] = [
    "config.toml",
    "config-diff.toml",
    "command.txt",
    "run.json",
    "metrics.csv",
    "metrics.jsonl",
    "train.log",
    "checkpoints",
    "figures",
    "eval",
];
const TENSORBOARD_PREFIX: &str = "events.out.tfevents.";

/// A time as RFC 3339 UTC, to the second.
pub fn timestamp(t: SystemTime) -> String {
    humantime::format_rfc3339_seconds(t).to_string()
}

/// Whether `dir` holds a file only a skein run writes (a `config.toml` alone may be
/// anyone's).
fn looks_like_a_run(dir: &Path) -> bool {
    RUN_MARKERS.iter().any(|f| dir.join(f).exists())
}

/// Whether `name` is a file or folder skein writes into a run directory.
fn written_by_a_run(name: &std::ffi::OsStr) -> bool {
    let name = name.to_string_lossy();
    let written = name.strip_prefix('.').and_then(|n| n.strip_suffix(".tmp")).unwrap_or(&name);
    RUN_WRITES.contains(&written) || name.starts_with(TENSORBOARD_PREFIX)
}

/// Takes the directory of a new run, and its lock: `dir`, which must not exist or be
/// empty (a stale `.lock` aside; with `force`, a run directory's contents are deleted
/// first, unless a training runs in it), or a fresh `runs/run-<date>-<time>[-k]`.
pub fn claim_new(dir: Option<&Path>, force: bool) -> anyhow::Result<(PathBuf, RunLock)> {
    let Some(dir) = dir else {
        let dir = claim_default(Path::new("runs"), SystemTime::now())?;
        let lock = RunLock::take(&dir)?;
        return Ok((dir, lock));
    };
    if dir.exists() && !dir.is_dir() {
        crate::usage_bail!("--run-dir {}: exists and is not a directory", dir.display());
    }
    // Nothing is written before every check has passed.
    RunLock::refuse_if_held(dir)?;
    let occupied = dir.is_dir()
        && std::fs::read_dir(dir)
            .with_context(|| format!("cannot read {}", dir.display()))?
            .any(|e| e.is_ok_and(|e| e.file_name() != ".lock"));
    if occupied {
        if !force {
            crate::usage_bail!(
                "--run-dir {d}: not empty{what}. Continue that run with `skein train --resume {d}`, \
                 start over with --force (deletes what is there), or pick another --run-dir",
                d = dir.display(),
                what = if looks_like_a_run(dir) { " (it holds a run)" } else { "" },
            );
        }
        if !looks_like_a_run(dir) {
            crate::usage_bail!(
                "--run-dir {}: not empty and not a skein run directory (no run.json, metrics or \
                 checkpoints); --force only empties run directories",
                dir.display()
            );
        }
        let lock = RunLock::take(dir)?;
        empty_dir(dir)?;
        return Ok((dir.to_path_buf(), lock));
    }
    std::fs::create_dir_all(dir).with_context(|| format!("cannot create run directory {}", dir.display()))?;
    Ok((dir.to_path_buf(), RunLock::take(dir)?))
}

/// Deletes what a run wrote inside `dir` (not its `.lock`, which this process holds),
/// and names what it leaves: files of the user's own.
fn empty_dir(dir: &Path) -> anyhow::Result<()> {
    let mut kept = Vec::new();
    for entry in std::fs::read_dir(dir).with_context(|| format!("cannot read {}", dir.display()))? {
        let path = entry?.path();
        let Some(name) = path.file_name() else { continue };
        if !written_by_a_run(name) {
            if name != ".lock" {
                kept.push(name.to_string_lossy().into_owned());
            }
            continue;
        }
        let r = if path.is_dir() { std::fs::remove_dir_all(&path) } else { std::fs::remove_file(&path) };
        r.with_context(|| format!("--force: cannot delete {}", path.display()))?;
    }
    if !kept.is_empty() {
        kept.sort();
        tracing::info!(
            "skein train: --force deleted the previous run in {} and kept what skein did not write: {}",
            dir.display(),
            kept.join(", ")
        );
    }
    Ok(())
}

/// `root/run-<YYYYMMDD>-<HHMMSS>` of `now` (UTC), or with `-2`, `-3`, ... appended when
/// another run took that name: `create_dir` is atomic, so two runs started in the same
/// second get two directories.
pub fn claim_default(root: &Path, now: SystemTime) -> anyhow::Result<PathBuf> {
    std::fs::create_dir_all(root).with_context(|| format!("cannot create {}", root.display()))?;
    // "2026-12-15T12:01:54Z" -> "20261215-120154".
    let stamp: String = timestamp(now).chars().filter(|c| c.is_ascii_digit() || *c == 'T').collect();
    let stamp = stamp.replace('T', "-");
    for k in 1..10_000 {
        let name = if k == 1 { format!("run-{stamp}") } else { format!("run-{stamp}-{k}") };
        let dir = root.join(name);
        match std::fs::create_dir(&dir) {
            Ok(()) => return Ok(dir),
            Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => continue,
            Err(e) => return Err(e).with_context(|| format!("cannot create run directory {}", dir.display())),
        }
    }
    anyhow::bail!("{}: every run-{stamp}-k name is taken", root.display())
}

/// One command-line argument as a POSIX shell reads it back.
fn shell_quote(arg: &str) -> String {
    let plain = !arg.is_empty() && arg.chars().all(|c| c.is_ascii_alphanumeric() || "_./=:,+-@%".contains(c));
    if plain { arg.to_string() } else { format!("'{}'", arg.replace('\'', r"'\''")) }
}

/// This process's command line, quoted for a shell.
pub fn command_line() -> String {
    std::env::args().map(|a| shell_quote(&a)).collect::<Vec<_>>().join(" ")
}

/// Dotted keys of a TOML document and their values (tables flattened, arrays whole).
fn flatten(prefix: &str, value: &toml::Value, out: &mut Vec<(String, toml::Value)>) {
    match value {
        toml::Value::Table(t) => {
            for (k, v) in t {
                let key = if prefix.is_empty() { k.clone() } else { format!("{prefix}.{k}") };
                flatten(&key, v, out);
            }
        }
        v => out.push((prefix.to_string(), v.clone())),
    }
}

/// A config key whose value differs between two configs: its dotted name and the value
/// in each (`None`: not in that one).
pub type KeyDiff = (String, Option<toml::Value>, Option<toml::Value>);

/// The dotted keys whose values differ between `a` and `b`, in `a`'s key order (then
/// those only `b` has).
pub fn differing_keys(a: &Config, b: &Config) -> anyhow::Result<Vec<KeyDiff>> {
    let as_value = |c: &Config| -> anyhow::Result<toml::Value> {
        toml::Value::try_from(c).context("cannot write the config as TOML")
    };
    let (mut ours, mut theirs) = (Vec::new(), Vec::new());
    flatten("", &as_value(a)?, &mut ours);
    flatten("", &as_value(b)?, &mut theirs);
    let mut theirs: std::collections::BTreeMap<String, toml::Value> = theirs.into_iter().collect();
    let mut out = Vec::new();
    for (key, value) in ours {
        let other = theirs.remove(&key);
        if other.as_ref() != Some(&value) {
            out.push((key, Some(value), other));
        }
    }
    out.extend(theirs.into_iter().map(|(k, v)| (k, None, Some(v))));
    Ok(out)
}

/// The keys of `cfg` that differ from the embedded paper config, as TOML with dotted keys
/// (a valid config fragment), each with the paper's value in a comment.
pub fn config_diff(cfg: &Config) -> anyhow::Result<String> {
    let mut text = String::from(
        "# The keys of this run's config.toml that differ from the embedded paper config\n\
         # (configs/paper.toml); every other key has the paper's value.\n",
    );
    let mut changed = 0;
    for (key, value, paper) in differing_keys(cfg, &Config::paper())? {
        let Some(value) = value else { continue };
        let was = paper.map_or("(not in the paper config)".to_string(), |v| format!("paper: {v}"));
        text.push_str(&format!("{key} = {value}  # {was}\n"));
        changed += 1;
    }
    if changed == 0 {
        text.push_str("# (none: this is the paper config)\n");
    }
    Ok(text)
}

/// Writes `text` to `path` through a temporary file, synced to disk, and a rename: a
/// reader sees the old file or the whole new one.
pub fn write_atomic(path: &Path, text: &str) -> anyhow::Result<()> {
    use std::io::Write as _;
    let name = path.file_name().map_or("file".into(), |n| n.to_string_lossy());
    let tmp = path.with_file_name(format!(".{name}.tmp"));
    let written = std::fs::File::create(&tmp).and_then(|mut f| {
        f.write_all(text.as_bytes())?;
        f.sync_all()
    });
    if let Err(e) = written {
        let _ = std::fs::remove_file(&tmp);
        return Err(e).with_context(|| format!("cannot write {}", tmp.display()));
    }
    std::fs::rename(&tmp, path).with_context(|| format!("cannot write {}", path.display()))
}

/// How a session of a run ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Outcome {
    /// Still running (or killed before it could say).
    Running,
    /// Reached the last iteration.
    Done,
    /// Stopped by Ctrl-C / SIGTERM / the dashboard, with a final checkpoint.
    Interrupted,
    /// Ended with an error.
    Failed,
    /// Ended without a word (SIGKILL, a crash, the machine gone): what a session still
    /// "running" is found to be when the run starts again, as its lock was free.
    Died,
}

/// One start of a run (the first, or a `--resume`).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Session {
    /// The command line, quoted for a shell.
    pub command: String,
    /// The working directory it ran in.
    pub cwd: String,
    /// skein's version and git revision.
    pub version: String,
    pub git_revision: String,
    /// Host, its cores, and the threads and processes used.
    pub host: String,
    pub cores: usize,
    pub learner_threads: usize,
    pub worker_processes: usize,
    /// RFC 3339 UTC.
    pub started: String,
    pub ended: Option<String>,
    /// First iteration of this session, and the last one it completed.
    pub first_iteration: u64,
    pub last_iteration: Option<u64>,
    pub outcome: Outcome,
}

/// `run.json`: what a run is and every session that worked on it.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct RunInfo {
    /// The run id of its iceoryx2 services.
    pub run_id: String,
    /// Seed of envs, initialisation and sampling (train.seed).
    pub seed: u64,
    /// Iterations the run was started for (`--iterations`, else train.iterations): a
    /// `--resume` without `--iterations` continues to this.
    pub iterations: u64,
    pub sessions: Vec<Session>,
}

impl RunInfo {
    /// The path of `run.json` in `run_dir`.
    pub fn path(run_dir: &Path) -> PathBuf {
        run_dir.join("run.json")
    }

    /// Reads `run_dir/run.json`; `None` where there is none (runs of older skein).
    pub fn read(run_dir: &Path) -> anyhow::Result<Option<RunInfo>> {
        let path = Self::path(run_dir);
        if !path.exists() {
            return Ok(None);
        }
        let text = std::fs::read_to_string(&path).with_context(|| format!("cannot read {}", path.display()))?;
        let info = serde_json::from_str(&text)
            .with_context(|| format!("{}: not a run.json of skein (delete it to resume without)", path.display()))?;
        Ok(Some(info))
    }

    /// Writes `run_dir/run.json` (a temporary file, synced, renamed over it).
    pub fn write(&self, run_dir: &Path) -> anyhow::Result<()> {
        let path = Self::path(run_dir);
        write_atomic(&path, &(serde_json::to_string_pretty(self)? + "\n"))
    }

    /// The session now starting in this process.
    pub fn session(first_iteration: u64, learner_threads: usize, worker_processes: usize) -> Session {
        Session {
            command: command_line(),
            cwd: std::env::current_dir().map_or_else(|_| "unknown".into(), |d| d.display().to_string()),
            version: VERSION.into(),
            git_revision: GIT_REVISION.into(),
            host: shared::stats::host_name(),
            cores: std::thread::available_parallelism().map_or(1, |n| n.get()),
            learner_threads,
            worker_processes,
            started: timestamp(SystemTime::now()),
            ended: None,
            first_iteration,
            last_iteration: None,
            outcome: Outcome::Running,
        }
    }

    /// Marks the newest session ended now.
    pub fn end_session(&mut self, last_iteration: Option<u64>, outcome: Outcome) {
        if let Some(s) = self.sessions.last_mut() {
            s.ended = Some(timestamp(SystemTime::now()));
            s.last_iteration = last_iteration;
            s.outcome = outcome;
        }
    }
}

/// An exclusive advisory lock on a run directory (`RUN_DIR/.lock`, holding the pid),
/// held while a learner trains in it. The OS releases it when the process ends, however
/// it ends, so a killed run never leaves its directory locked.
#[derive(Debug)]
pub struct RunLock {
    _file: std::fs::File,
}

impl RunLock {
    /// Refuses, naming its pid, if a training holds the lock of `run_dir`; creates
    /// nothing (a directory without `.lock` passes).
    pub fn refuse_if_held(run_dir: &Path) -> anyhow::Result<()> {
        let path = run_dir.join(".lock");
        let Ok(file) = std::fs::File::open(&path) else { return Ok(()) };
        match file.try_lock_shared() {
            Err(std::fs::TryLockError::WouldBlock) => Err(Self::in_use(run_dir, &file)),
            _ => Ok(()),
        }
    }

    fn in_use(run_dir: &Path, mut file: &std::fs::File) -> anyhow::Error {
        use std::io::Read;
        let mut pid = String::new();
        let _ = file.read_to_string(&mut pid);
        let pid = if pid.trim().is_empty() { "unknown".to_string() } else { pid.trim().to_string() };
        anyhow::anyhow!(
            "{} is in use: a training (pid {pid}) runs in it. Watch it with `skein monitor`, stop it with Ctrl-C \
             (kill -INT {pid}), or pick another --run-dir",
            run_dir.display()
        )
    }

    /// Takes the lock of `run_dir` (which exists), or refuses naming the pid that holds
    /// it. Writes nothing unless the lock is ours.
    pub fn take(run_dir: &Path) -> anyhow::Result<RunLock> {
        use std::io::{Seek, Write};
        let path = run_dir.join(".lock");
        let mut file = std::fs::OpenOptions::new()
            .read(true)
            .write(true)
            .create(true)
            .truncate(false)
            .open(&path)
            .with_context(|| format!("cannot open {}", path.display()))?;
        match file.try_lock() {
            Ok(()) => {}
            Err(std::fs::TryLockError::WouldBlock) => return Err(Self::in_use(run_dir, &file)),
            Err(std::fs::TryLockError::Error(e)) => {
                return Err(e).with_context(|| format!("cannot lock {}", path.display()));
            }
        }
        file.set_len(0)
            .and_then(|()| file.rewind())
            .and_then(|()| writeln!(file, "{}", std::process::id()))
            .with_context(|| format!("cannot write {}", path.display()))?;
        Ok(RunLock { _file: file })
    }
}

/// Appends this session's command line to `run_dir/command.txt`.
pub fn append_command(run_dir: &Path, session: &Session) -> anyhow::Result<()> {
    use std::io::Write;
    let path = run_dir.join("command.txt");
    let mut f = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(&path)
        .with_context(|| format!("cannot write {}", path.display()))?;
    writeln!(f, "# {} in {} on {}\n{}", session.started, session.cwd, session.host, session.command)
        .with_context(|| format!("cannot write {}", path.display()))?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn temp(name: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("skein-run-dir-{}-{name}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        d
    }

    #[test]
    fn default_directories_of_the_same_second_differ() {
        let root = temp("default");
        let now = SystemTime::UNIX_EPOCH + std::time::Duration::from_secs(1_797_336_114);
        let a = claim_default(&root, now).unwrap();
        let b = claim_default(&root, now).unwrap();
        assert_eq!(a.file_name().unwrap(), "run-20261215-120154");
        assert_eq!(b.file_name().unwrap(), "run-20261215-120154-2");
        let _ = std::fs::remove_dir_all(&root);
    }

    #[test]
    fn a_new_run_takes_only_an_empty_directory_and_force_empties_only_runs() {
        let d = temp("claim");
        assert_eq!(claim_new(Some(&d), false).unwrap().0, d);
        assert_eq!(claim_new(Some(&d), false).unwrap().0, d, "an empty directory (a stale .lock) is fine");
        std::fs::write(d.join("config.toml"), "x").unwrap();
        let e = claim_new(Some(&d), true).unwrap_err();
        assert!(format!("{e:#}").contains("not a skein run directory"), "a config.toml alone is not a run: {e:#}");
        std::fs::write(d.join("run.json"), "{}").unwrap();
        let e = claim_new(Some(&d), false).unwrap_err();
        assert!(format!("{e:#}").contains("--resume") && format!("{e:#}").contains("holds a run"), "{e:#}");
        assert!(e.is::<crate::usage::UsageError>());
        {
            let _held = RunLock::take(&d).unwrap();
            let e = claim_new(Some(&d), true).unwrap_err();
            assert!(format!("{e:#}").contains(&format!("pid {}", std::process::id())), "{e:#}");
            assert!(d.join("config.toml").exists(), "--force left a running run alone");
        }
        std::fs::create_dir_all(d.join("data")).unwrap();
        std::fs::write(d.join("data/set.bin"), "mine").unwrap();
        std::fs::write(d.join("events.out.tfevents.1.host.2"), "x").unwrap();
        let (_, lock) = claim_new(Some(&d), true).unwrap();
        let mut left: Vec<String> =
            std::fs::read_dir(&d).unwrap().map(|e| e.unwrap().file_name().to_string_lossy().into_owned()).collect();
        left.sort();
        assert_eq!(left, [".lock", "data"], "--force deletes the run's files and keeps the user's");
        assert!(d.join("data/set.bin").exists());
        drop(lock);
        std::fs::remove_dir_all(d.join("data")).unwrap();
        std::fs::write(d.join("notes.txt"), "mine").unwrap();
        let e = claim_new(Some(&d), true).unwrap_err();
        assert!(format!("{e:#}").contains("not a skein run directory"), "{e:#}");
        assert!(d.join("notes.txt").exists(), "--force leaves a foreign directory alone");
        let _ = std::fs::remove_dir_all(&d);
    }

    #[test]
    fn the_config_diff_lists_only_changed_keys_and_parses_as_toml() {
        let mut cfg = Config::paper();
        assert!(config_diff(&cfg).unwrap().contains("(none"));
        cfg.train.n_envs = 60;
        cfg.train.frames_per_batch = 1200;
        cfg.env.safety.filter = sim::config::FilterKind::Braking;
        let diff = config_diff(&cfg).unwrap();
        let table: toml::Table = toml::from_str(&diff).unwrap();
        assert_eq!(table["train"]["n_envs"].as_integer(), Some(60));
        assert_eq!(table["env"]["safety"]["filter"].as_str(), Some("braking"));
        let keys = diff.lines().filter(|l| !l.starts_with('#')).count();
        assert_eq!(keys, 3, "{diff}");
        assert!(diff.contains("train.n_envs = 60  # paper: 600"), "{diff}");
    }

    #[test]
    fn command_lines_quote_what_a_shell_would_split() {
        assert_eq!(shell_quote("--set"), "--set");
        assert_eq!(shell_quote("env.safety.filter=braking"), "env.safety.filter=braking");
        assert_eq!(shell_quote("a b"), "'a b'");
        assert_eq!(shell_quote("it's"), r"'it'\''s'");
        assert_eq!(shell_quote(""), "''");
    }
}
