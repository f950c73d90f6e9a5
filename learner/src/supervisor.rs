//! The worker processes one host starts: `skein worker --run RUN --worker-id ID` (the same
//! binary, with this process's `-q` / `-v`), reaped when they exit, stopped within a grace
//! time and killed after it. The learner's [`crate::cluster::Cluster`] and `skein worker --remote`
//! ([`crate::bridge::remote_workers`]) both supervise their workers through it, and a
//! learner group's leader its local ranks (`skein learner-rank`, [`Children::Ranks`]).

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

/// What the children are.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Children {
    /// Environment workers: `skein worker --run RUN --worker-id ID`.
    Workers,
    /// Ranks of a learner group of `ranks` with `threads` learner threads each and waits
    /// of `timeout_ms`: `skein learner-rank --run RUN --rank ID ...`, joining over Zenoh
    /// at `remote` where the group has ranks on other hosts.
    Ranks { ranks: usize, threads: usize, timeout_ms: u64, remote: Option<(String, Vec<String>)> },
}

/// The worker processes of this host.
pub struct Supervisor {
    run: String,
    attach: Attach,
    children_are: Children,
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
            children_are: Children::Workers,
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

    /// The same, of a learner group's ranks (their stderr piped into the log), that join
    /// the leader over Zenoh at `remote` where it is given.
    pub fn of_ranks(
        self,
        ranks: usize,
        threads: usize,
        timeout: Duration,
        remote: Option<(String, Vec<String>)>,
    ) -> Self {
        let timeout_ms = timeout.as_millis() as u64;
        Supervisor { children_are: Children::Ranks { ranks, threads, timeout_ms, remote }, ..self }
    }

    /// What a child is called in messages.
    fn child_name(&self) -> &'static str {
        match self.children_are {
            Children::Workers => "worker",
            Children::Ranks { .. } => "learner rank",
        }
    }

    /// Starts worker (or rank) `id`.
    pub fn spawn(&mut self, id: u32) -> anyhow::Result<()> {
        let exe = std::env::current_exe().context("cannot find the skein binary to start workers")?;
        let mut cmd = Command::new(exe);
        match &self.children_are {
            Children::Workers => cmd.args(["worker", "--run", &self.run, "--worker-id", &id.to_string()]),
            Children::Ranks { ranks, threads, timeout_ms, remote } => {
                cmd.args(["learner-rank", "--run", &self.run, "--rank", &id.to_string()]);
                cmd.args(["--threads", &threads.to_string()]);
                match remote {
                    Some((endpoint, link)) => cmd.args(["--remote", endpoint]).args(link),
                    None => cmd.args(["--learners", &ranks.to_string(), "--timeout-ms", &timeout_ms.to_string()]),
                }
            }
        };
        cmd.args(crate::log::child_flag());
        if self.notices_shown {
            cmd.env(FALLBACK_NOTICE_SHOWN_ENV, "1");
        }
        if self.attach == Attach::PipedOwnGroup {
            cmd.process_group(0).stderr(std::process::Stdio::piped());
        }
        let what = self.child_name();
        let mut child = cmd.spawn().with_context(|| format!("cannot start {what} process {id}"))?;
        self.notices_shown = true;
        if let Some(err) = child.stderr.take() {
            let prefix = if what == "worker" { format!("worker-{id}") } else { format!("rank-{id}") };
            self.log_threads.push(crate::log::forward(err, &prefix)?);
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

    /// The process id of child `id`, if it is ours.
    pub fn pid(&self, id: u32) -> Option<u32> {
        self.children.get(&id).map(|c| c.id())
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
        let what = self.child_name();
        for (id, c) in self.children.iter_mut() {
            tracing::warn!("{who}: {what} {id} did not stop in time; killing it");
            let _ = c.kill();
            let _ = c.wait();
        }
        self.children.clear();
        for t in self.log_threads.drain(..) {
            let _ = t.join();
        }
    }
}
