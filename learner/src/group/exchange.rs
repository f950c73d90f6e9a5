//! The gradient exchange of a learner group over iceoryx2 ([`Exchange`], a
//! [`ShardChain`]): in each minibatch step the ranks of the iteration's chain fold their
//! shards onto the previous rank's sum, read in place from shared memory, and pass it on;
//! the last rank's sum is the minibatch's, which every rank reads. A fixed order of
//! additions, so the group sums as one learner does, bit for bit.
//!
//! A rank that waits longer than the timeout, or whose chain holds a rank that died,
//! loses the group: the leader goes on alone for the rest of the iteration
//! ([`ShardChain::chain`] returns `None`), any other rank fails the iteration.

use super::services::{GROUP_MAGIC, GroupServices, SumHeader, Svc};
use crate::algo::mappo::{Contribution, LossSums, ShardChain, ShardSum, SumRef, sum_into};
use crate::supervisor::Supervisor;
use anyhow::{Context, bail};
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::sample::Sample;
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
    sum_pub: Publisher<Svc, [f32], SumHeader>,
    /// Every rank's sums, by rank (this rank's own unused).
    subs: Vec<Subscriber<Svc, [f32], SumHeader>>,
    notifier: Notifier<Svc>,
    listener: Listener<Svc>,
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
    held: Option<Sample<Svc, [f32], SumHeader>>,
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
    /// The exchange of rank `rank` on `services`, for networks of `counts` parameters;
    /// waits give up after `timeout`.
    pub fn new(
        services: &GroupServices,
        run_hash: u64,
        rank: u32,
        counts: (usize, usize),
        timeout: Duration,
    ) -> anyhow::Result<Self> {
        let len = counts.0 + counts.1;
        let sum_pub = services.sums[rank as usize]
            .publisher_builder()
            .initial_max_slice_len(len)
            .max_loaned_samples(1)
            .create()
            .context("the group's sum publisher")?;
        let subs = services
            .sums
            .iter()
            .map(|s| s.subscriber_builder().create().context("a group sum subscriber"))
            .collect::<anyhow::Result<Vec<_>>>()?;
        let notifier = services.wake.notifier_builder().create().context("the group's wake notifier")?;
        let listener = services.wake.listener_builder().create().context("the group's wake listener")?;
        Ok(Exchange {
            rank,
            run: run_hash,
            sum_pub,
            subs,
            notifier,
            listener,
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
        })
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

    /// Wakes every rank's listener.
    pub fn wake(&self) {
        let _ = self.notifier.notify();
    }

    /// Sleeps until a wake-up or `max` passes.
    pub fn sleep(&self, max: Duration) {
        let _ = self.listener.timed_wait(|_| {}, max.max(Duration::from_micros(10)));
    }

    /// Waits for `from`'s sum of this step (a total or a prefix), dropping older ones.
    fn wait_sum(&mut self, from: u32) -> Result<Sample<Svc, [f32], SumHeader>, Lost> {
        let t0 = Instant::now();
        let mut last_reap = Instant::now();
        loop {
            loop {
                let sample = match self.subs[from as usize].receive() {
                    Ok(Some(s)) => s,
                    Ok(None) => break,
                    Err(e) => return Err(Lost { rank: from, why: format!("cannot read its sums: {e}") }),
                };
                let h = *sample.user_header();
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
            if let Some(sup) = &mut self.local_ranks
                && last_reap.elapsed() >= LOOK
            {
                last_reap = Instant::now();
                if let Some((r, status)) = sup.reap().into_iter().find(|(r, _)| self.members.contains(r)) {
                    return Err(Lost { rank: r, why: format!("its process exited ({status})") });
                }
            }
            self.sleep((self.timeout - waited).min(LOOK));
        }
    }

    /// Sends this rank's sum of the step: `mine` folded onto `prefix`, written straight
    /// into a loaned sample (`total`: the minibatch's).
    fn send(&mut self, prefix: Option<SumRef<'_>>, mine: &Contribution<'_>, total: bool) -> anyhow::Result<()> {
        let (na, len) = (self.counts.0, self.counts.0 + self.counts.1);
        let mut sample = self.sum_pub.loan_slice_uninit(len).context("cannot loan a sum sample")?;
        let (actor, critic) = sample.payload_mut().split_at_mut(na);
        sum_into(prefix.map(|p| p.actor), &mine.actor, actor);
        sum_into(prefix.map(|p| p.critic), &mine.critic, critic);
        let sums = mine.sums_onto(prefix.as_ref().map(|p| &p.sums));
        *sample.user_header_mut() = SumHeader {
            magic: GROUP_MAGIC,
            run: self.run,
            iteration: self.iteration,
            step: self.step,
            rank: self.rank,
            total: total as u32,
            words: sums.to_words(),
        };
        // SAFETY: `sum_into` wrote every element of both halves of the payload.
        let sample = unsafe { sample.assume_init() };
        sample.send().context("cannot send a sum")?;
        self.wake();
        Ok(())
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
        self.send(prefix.as_ref().map(|s| view_of(s, self.counts.0)), mine, last)?;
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

/// A sum sample read in place.
fn view_of(s: &Sample<Svc, [f32], SumHeader>, actor: usize) -> SumRef<'_> {
    let (a, c) = s.payload().split_at(actor);
    let words: [f64; LossSums::WORDS] = s.user_header().words;
    SumRef { actor: a, critic: c, sums: LossSums::from_words(&words) }
}
