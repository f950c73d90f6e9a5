//! The worker processes one host starts: `skein worker --run RUN --worker-id ID` (the same
//! binary, with this process's `-q` / `-v`), reaped when they exit, stopped within a grace
//! time and killed after it. The learner's [`super::Cluster`] and `skein worker --remote`
//! ([`crate::bridge::remote_workers`]) both supervise their workers through it.

use anyhow::Context;
use shared::model::dense::kernels::FALLBACK_NOTICE_SHOWN_ENV;
use std::collections::BTreeMap;
use std::os::unix::process::CommandExt;
use std::process::{Child, Command, ExitStatus};
use std::time::{Duration, Instant};

/// How the workers' processes are attached to this one.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Attach {
    /// Their own process group (the terminal's Ctrl-C reaches this process only) and
    /// their stderr forwarded line by line through [`crate::log`]: the learner's workers.
    PipedOwnGroup,
    /// This process's terminal and group: a worker host's workers.
    Inherit,
}

/// The worker processes of this host.
pub struct Supervisor {
    run: String,
    attach: Attach,
    children: BTreeMap<u32, Child>,
    /// Whether the user has been told, by this process or a worker it started, what this
    /// host's workers would repeat at start (the bf16 fallback): later workers log it
    /// at debug level ([`FALLBACK_NOTICE_SHOWN_ENV`]).
    notices_shown: bool,
    /// Threads copying the workers' stderr into the log (joined at the stop, so a
    /// worker's last line is in train.log).
    log_threads: Vec<std::thread::JoinHandle<()>>,
}

impl Supervisor {
    /// No workers yet, of run `run`.
    pub fn new(run: &str, attach: Attach) -> Self {
        Supervisor {
            run: run.to_string(),
            attach,
            children: BTreeMap::new(),
            notices_shown: false,
            log_threads: Vec::new(),
        }
    }

    /// The same, where this process has already logged the notices a worker would (the
    /// learner, which resolved the precision for itself): no worker repeats them.
    pub fn with_notices_shown(self) -> Self {
        Supervisor { notices_shown: true, ..self }
    }

    /// Starts worker `id`.
    pub fn spawn(&mut self, id: u32) -> anyhow::Result<()> {
        let exe = std::env::current_exe().context("cannot find the skein binary to start workers")?;
        let mut cmd = Command::new(exe);
        cmd.args(["worker", "--run", &self.run, "--worker-id", &id.to_string()]).args(crate::log::child_flag());
        if self.notices_shown {
            cmd.env(FALLBACK_NOTICE_SHOWN_ENV, "1");
        }
        if self.attach == Attach::PipedOwnGroup {
            cmd.process_group(0).stderr(std::process::Stdio::piped());
        }
        let mut child = cmd.spawn().with_context(|| format!("cannot start worker process {id}"))?;
        self.notices_shown = true;
        if let Some(err) = child.stderr.take() {
            self.log_threads.push(crate::log::forward(err, &format!("worker-{id}"))?);
        }
        self.children.insert(id, child);
        Ok(())
    }

    /// The workers that exited since the last look, with their status; forgotten.
    pub fn reap(&mut self) -> Vec<(u32, ExitStatus)> {
        let exited: Vec<(u32, ExitStatus)> =
            self.children.iter_mut().filter_map(|(id, c)| Some((*id, c.try_wait().ok()??))).collect();
        for (id, _) in &exited {
            self.children.remove(id);
        }
        exited
    }

    /// Whether worker `id` is one of ours and not known to have exited.
    pub fn contains(&self, id: u32) -> bool {
        self.children.contains_key(&id)
    }

    /// Whether none is left.
    pub fn is_empty(&self) -> bool {
        self.children.is_empty()
    }

    /// Whether every worker started has exited (and at least one was started).
    pub fn all_exited(&mut self) -> bool {
        !self.children.is_empty() && self.children.values_mut().all(|c| matches!(c.try_wait(), Ok(Some(_))))
    }

    /// Kills worker `id` (a hung one) and waits for it; false if it is not ours.
    pub fn kill(&mut self, id: u32) -> bool {
        let Some(mut child) = self.children.remove(&id) else { return false };
        let _ = child.kill();
        let _ = child.wait();
        true
    }

    /// Waits up to `grace` for every worker to exit (calling `between` between looks),
    /// kills the rest (`who` names this process in the warning), then joins the log
    /// threads (every pipe has reached its end).
    pub fn stop(&mut self, grace: Duration, who: &str, mut between: impl FnMut()) {
        let t = Instant::now();
        while !self.children.is_empty() && t.elapsed() < grace {
            self.children.retain(|_, c| !matches!(c.try_wait(), Ok(Some(_))));
            if !self.children.is_empty() {
                between();
            }
        }
        for (id, c) in self.children.iter_mut() {
            tracing::warn!("{who}: worker {id} did not stop in time; killing it");
            let _ = c.kill();
            let _ = c.wait();
        }
        self.children.clear();
        for t in self.log_threads.drain(..) {
            let _ = t.join();
        }
    }
}
