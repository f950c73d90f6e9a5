//! The gradient exchange of a learner group ([`Exchange`], a [`ShardChain`]) over its
//! [`GroupLink`]: in each minibatch step the ranks of the iteration's chain fold their
//! shards onto the previous rank's sum (read in place from shared memory on one host,
//! copied once out of the network's bytes across hosts) and pass it on; the last rank's
//! sum is the minibatch's, which every rank reads. A fixed order of additions, so the
//! group sums as one learner does, bit for bit.
//!
//! A rank that waits longer than the timeout, or whose chain holds a rank that died,
//! loses the group: the leader goes on alone for the rest of the iteration
//! ([`ShardChain::chain`] returns `None`), any other rank fails the iteration.

use super::link::{GroupLink, SumMsg};
use super::services::{GROUP_MAGIC, SumHeader};
use crate::algo::mappo::{Contribution, LossSums, ShardChain, ShardSum, SumRef, sum_into};
use crate::supervisor::Supervisor;
use anyhow::{Context, bail};
use std::ops::Range;
use std::time::{Duration, Instant};

/// Longest sleep between looks while waiting (the leader reaps its local ranks then).
const LOOK: Duration = Duration::from_millis(20);

/// Why a wait ended without its sum.
#[derive(Debug)]
pub struct Lost {
    /// The rank waited for.
    pub rank: u32,
    /// What happened.
    pub why: String,
}

/// One rank's ends of the exchange.
pub struct Exchange {
    rank: u32,
    run: u64,
    /// The group's messages: sums, and the jobs and reports the leader and ranks use.
    pub link: Box<dyn GroupLink>,
    timeout: Duration,
    /// Parameter counts (actor, critic).
    counts: (usize, usize),
    /// The iteration's chain: ranks in order, and this rank's place in it.
    members: Vec<u32>,
    place: usize,
    iteration: u64,
    step: u64,
    /// The leader lost the group in this iteration and computes every shard itself.
    alone: bool,
    /// The leader's sum where it goes on alone.
    own: ShardSum,
    /// The minibatch's sum, held in place until the next step.
    held: Option<SumMsg>,
    /// The leader's local ranks, reaped while it waits (a dead one is lost at once).
    pub local_ranks: Option<Supervisor>,
    /// Why the group was lost in this iteration, if it was.
    pub lost: Option<Lost>,
    /// Seconds in the exchange in this iteration: waiting for sums, folding onto them,
    /// passing them on.
    pub exchange_s: f64,
    /// Minibatch steps in this iteration.
    pub steps: u64,
}

impl Exchange {
    /// The exchange of rank `rank` over `link`, for networks of `counts` parameters;
    /// waits give up after `timeout`.
    pub fn new(link: Box<dyn GroupLink>, run_hash: u64, rank: u32, counts: (usize, usize), timeout: Duration) -> Self {
        Exchange {
            rank,
            run: run_hash,
            link,
            timeout,
            counts,
            members: vec![rank],
            place: 0,
            iteration: 0,
            step: 0,
            alone: false,
            own: ShardSum::zeros(counts.0, counts.1),
            held: None,
            local_ranks: None,
            lost: None,
            exchange_s: 0.0,
            steps: 0,
        }
    }

    /// Starts iteration `iteration` with the chain `members` (this rank among them).
    pub fn begin(&mut self, iteration: u64, members: &[u32]) -> anyhow::Result<()> {
        let place = members.iter().position(|&r| r == self.rank).context("this rank is not in the job's chain")?;
        self.members = members.to_vec();
        self.place = place;
        self.iteration = iteration;
        self.step = 0;
        self.alone = members.len() == 1;
        self.held = None;
        self.lost = None;
        self.exchange_s = 0.0;
        self.steps = 0;
        Ok(())
    }

    /// Sleeps until something may have arrived or `max` passes.
    pub fn sleep(&mut self, max: Duration) {
        self.link.sleep(max);
    }

    /// Waits for `from`'s sum of this step (a total or a prefix), dropping older ones.
    fn wait_sum(&mut self, from: u32) -> Result<SumMsg, Lost> {
        let t0 = Instant::now();
        let mut last_reap = Instant::now();
        loop {
            loop {
                let sample = match self.link.receive_sum(from) {
                    Ok(Some(s)) => s,
                    Ok(None) => break,
                    Err(why) => return Err(Lost { rank: from, why }),
                };
                let h = *sample.header();
                if h.magic != GROUP_MAGIC || h.run != self.run || h.rank != from {
                    return Err(Lost { rank: from, why: "a sum of another group or version".into() });
                }
                if (h.iteration, h.step) == (self.iteration, self.step) {
                    if sample.payload().len() != self.counts.0 + self.counts.1 {
                        return Err(Lost {
                            rank: from,
                            why: format!(
                                "a sum of {} numbers, not {}",
                                sample.payload().len(),
                                self.counts.0 + self.counts.1
                            ),
                        });
                    }
                    return Ok(sample);
                }
                if (h.iteration, h.step) > (self.iteration, self.step) {
                    return Err(Lost {
                        rank: from,
                        why: format!(
                            "ahead: step {} of iteration {} while this rank is at step {}",
                            h.step, h.iteration, self.step
                        ),
                    });
                }
            }
            let waited = t0.elapsed();
            if waited >= self.timeout {
                return Err(Lost {
                    rank: from,
                    why: format!(
                        "no sum of step {} of iteration {} within {:?}",
                        self.step, self.iteration, self.timeout
                    ),
                });
            }
            if last_reap.elapsed() >= LOOK {
                last_reap = Instant::now();
                if let Some(sup) = &mut self.local_ranks
                    && let Some((r, status)) = sup.reap().into_iter().find(|(r, _)| self.members.contains(r))
                {
                    return Err(Lost { rank: r, why: format!("its process exited ({status})") });
                }
                if let Some(r) = self.link.gone().into_iter().find(|r| self.members.contains(r)) {
                    return Err(Lost {
                        rank: r,
                        why: "its link to the leader is gone (cut, or its process ended)".into(),
                    });
                }
                if self.rank != 0 && !self.link.leader_alive() {
                    return Err(Lost {
                        rank: 0,
                        why: "the group's leader is gone (its process ended, or the link to it was cut)".into(),
                    });
                }
            }
            self.sleep((self.timeout - waited).min(LOOK));
        }
    }

    /// Sends this rank's sum of the step: `mine` folded onto `prefix`, written straight
    /// into the link's buffer (`total`: the minibatch's, for all; else for rank `to`).
    fn send(&mut self, prefix: Option<SumRef<'_>>, mine: &Contribution<'_>, to: Option<u32>) -> anyhow::Result<()> {
        let (na, len) = (self.counts.0, self.counts.0 + self.counts.1);
        let sums = mine.sums_onto(prefix.as_ref().map(|p| &p.sums));
        let header = SumHeader {
            magic: GROUP_MAGIC,
            run: self.run,
            iteration: self.iteration,
            step: self.step,
            rank: self.rank,
            total: to.is_none() as u32,
            words: sums.to_words(),
        };
        let mut fill = |out: &mut [std::mem::MaybeUninit<f32>]| {
            let (actor, critic) = out.split_at_mut(na);
            sum_into(prefix.map(|p| p.actor), &mine.actor, actor);
            sum_into(prefix.map(|p| p.critic), &mine.critic, critic);
        };
        self.link.send_sum(header, to, len, &mut fill)
    }

    /// This rank's turn in the chain: the previous rank's sum in, `mine` folded onto it
    /// and passed on, the minibatch's sum (the last rank's, its own included: a rank
    /// reads its own samples too) held in place. False: the leader lost the group.
    fn pass_on(&mut self, mine: &Contribution<'_>) -> anyhow::Result<bool> {
        let last = self.place + 1 == self.members.len();
        let prefix = match self.place {
            0 => None,
            p => match self.wait_sum(self.members[p - 1]) {
                Ok(s) => Some(s),
                Err(lost) => {
                    self.lose(lost)?;
                    return Ok(false);
                }
            },
        };
        let to = (!last).then(|| self.members[self.place + 1]);
        self.send(prefix.as_ref().map(|s| view_of(s, self.counts.0)), mine, to)?;
        drop(prefix);
        match self.wait_sum(*self.members.last().expect("a chain has ranks")) {
            Ok(s) => {
                self.held = Some(s);
                Ok(true)
            }
            Err(lost) => {
                self.lose(lost)?;
                Ok(false)
            }
        }
    }

    /// The step's end: a lost group is the leader's to go on without, anyone else's error.
    fn lose(&mut self, lost: Lost) -> anyhow::Result<()> {
        let text = format!("learner rank {}: {}", lost.rank, lost.why);
        self.lost = Some(lost);
        if self.rank == 0 {
            self.alone = true;
            return Ok(());
        }
        bail!("{text}")
    }
}

impl ShardChain for Exchange {
    fn shards(&self, n: usize) -> Range<usize> {
        if self.alone {
            return 0..n;
        }
        let m = self.members.len();
        (self.place * n / m)..((self.place + 1) * n / m)
    }

    fn chain(&mut self, mine: &Contribution<'_>) -> anyhow::Result<Option<SumRef<'_>>> {
        let t0 = Instant::now();
        self.held = None;
        self.steps += 1;
        let summed = if self.alone {
            mine.fold_onto(None, &mut self.own);
            true
        } else {
            self.pass_on(mine)?
        };
        self.step += 1;
        self.exchange_s += t0.elapsed().as_secs_f64();
        Ok(summed.then(|| match &self.held {
            Some(s) => view_of(s, self.counts.0),
            None => self.own.view(),
        }))
    }
}

/// A sum read in place.
fn view_of(s: &SumMsg, actor: usize) -> SumRef<'_> {
    let (a, c) = s.payload().split_at(actor);
    let words: [f64; LossSums::WORDS] = s.header().words;
    SumRef { actor: a, critic: c, sums: LossSums::from_words(&words) }
}
