//! What carries a learner group's messages ([`GroupLink`]): iceoryx2 shared memory
//! between the processes of one host ([`ShmLink`]), or Zenoh where ranks run on other
//! hosts ([`super::net::NetLink`]). The chain, the jobs and the reports are the same over
//! both; only where the numbers live differs: read in place from shared memory, or
//! copied once out of the network's bytes.

use super::services::{Done, GroupServices, JobHeader, SumHeader, Svc};
use anyhow::Context;
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::sample::Sample;
use std::mem::MaybeUninit;
use std::time::Duration;

/// A message of a header and numbers: a shared-memory sample read in place, or one that
/// came over the network (its bytes copied out once, aligned).
pub enum Msg<H: Copy + bytemuck::Pod + std::fmt::Debug + iceoryx2::prelude::ZeroCopySend> {
    /// In place, in shared memory.
    Shm(Sample<Svc, [f32], H>),
    /// Received over the network: the header and the numbers.
    Net(Box<(H, Vec<f32>)>),
}

impl<H: Copy + bytemuck::Pod + std::fmt::Debug + iceoryx2::prelude::ZeroCopySend> Msg<H> {
    /// Its header.
    pub fn header(&self) -> &H {
        match self {
            Msg::Shm(s) => s.user_header(),
            Msg::Net(b) => &b.0,
        }
    }

    /// Its numbers.
    pub fn payload(&self) -> &[f32] {
        match self {
            Msg::Shm(s) => s.payload(),
            Msg::Net(b) => &b.1,
        }
    }
}

/// A rank's running sum of a minibatch step.
pub type SumMsg = Msg<SumHeader>;
/// One iteration's job.
pub type JobMsg = Msg<JobHeader>;

/// Fills every element of a message's numbers.
pub type Fill<'a> = &'a mut dyn FnMut(&mut [MaybeUninit<f32>]);

/// One rank's ends of its group's messages.
pub trait GroupLink: Send {
    /// Sends this rank's sum of a step: `header` and `len` numbers, every one written by
    /// `fill`, to the next rank of the chain `to` (a running sum) or, where
    /// `header.total` is set, to every rank, this one included: it reads it back with
    /// [`GroupLink::receive_sum`] of its own rank, as every other rank does.
    fn send_sum(&mut self, header: SumHeader, to: Option<u32>, len: usize, fill: Fill<'_>) -> anyhow::Result<()>;
    /// The oldest unread sum that rank `from` sent to this rank (a prefix for it, or a
    /// total), if one arrived; an error where the sums cannot be read.
    fn receive_sum(&mut self, from: u32) -> Result<Option<SumMsg>, String>;
    /// Sends a job to every rank (the leader): `header` and `len` numbers by `fill`.
    fn send_job(&mut self, header: JobHeader, len: usize, fill: Fill<'_>) -> anyhow::Result<()>;
    /// The oldest unread job, if one arrived.
    fn receive_job(&mut self) -> anyhow::Result<Option<JobMsg>>;
    /// Sends this rank's report to the leader.
    fn send_done(&mut self, done: Done) -> anyhow::Result<()>;
    /// The oldest unread report (the leader).
    fn receive_done(&mut self) -> anyhow::Result<Option<Done>>;
    /// Wakes every rank that sleeps in [`GroupLink::sleep`] (over iceoryx2: an event;
    /// over the network a message's arrival wakes its receiver by itself).
    fn wake(&self);
    /// Sleeps until something may have arrived, or `max` passes.
    fn sleep(&mut self, max: Duration);
    /// Whether the group's leader is still there (for the other ranks).
    fn leader_alive(&self) -> bool;
    /// Ranks whose link went since the last call (the leader; a local rank's process is
    /// watched by its supervisor instead).
    fn gone(&mut self) -> Vec<u32> {
        Vec::new()
    }
    /// Offers the seat of rank `rank`, which left before the group started, to the next
    /// rank that joins (the leader of a group across hosts); false where this link seats
    /// no ranks (a local rank is started by the leader's supervisor, not seated).
    fn reopen_seat(&mut self, _rank: u32) -> bool {
        false
    }
}

/// A group's link on one host: the iceoryx2 services of [`super::services`], read in
/// place.
pub struct ShmLink {
    sum_pub: Publisher<Svc, [f32], SumHeader>,
    /// Every rank's sums, by rank (this rank's own for the totals it sends).
    subs: Vec<Subscriber<Svc, [f32], SumHeader>>,
    job_pub: Option<Publisher<Svc, [f32], JobHeader>>,
    job_sub: Option<Subscriber<Svc, [f32], JobHeader>>,
    done_pub: Option<Publisher<Svc, Done, ()>>,
    done_sub: Option<Subscriber<Svc, Done, ()>>,
    notifier: Notifier<Svc>,
    listener: Listener<Svc>,
    /// The leader's node name (ranks look it up).
    leader: String,
}

impl ShmLink {
    /// Rank `rank`'s ports on `services` (of run `run`), for sums of `len` numbers and
    /// (the leader) jobs of at most `max_job_words`.
    pub fn new(
        services: &GroupServices,
        run: &str,
        rank: u32,
        len: usize,
        max_job_words: usize,
    ) -> anyhow::Result<Self> {
        let leader = rank == 0;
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
        let job_pub = leader
            .then(|| {
                services
                    .job
                    .publisher_builder()
                    .initial_max_slice_len(max_job_words.max(1))
                    .max_loaned_samples(1)
                    .create()
                    .context("the group's job publisher")
            })
            .transpose()?;
        let job_sub = (!leader)
            .then(|| services.job.subscriber_builder().create().context("the group's job subscriber"))
            .transpose()?;
        let done_pub = (!leader)
            .then(|| services.done.publisher_builder().create().context("the group's report publisher"))
            .transpose()?;
        let done_sub = leader
            .then(|| services.done.subscriber_builder().create().context("the group's report subscriber"))
            .transpose()?;
        Ok(ShmLink {
            sum_pub,
            subs,
            job_pub,
            job_sub,
            done_pub,
            done_sub,
            notifier: services.wake.notifier_builder().create().context("the group's wake notifier")?,
            listener: services.wake.listener_builder().create().context("the group's wake listener")?,
            leader: super::services::rank_node_name(run, 0),
        })
    }
}

impl GroupLink for ShmLink {
    fn send_sum(&mut self, header: SumHeader, _to: Option<u32>, len: usize, fill: Fill<'_>) -> anyhow::Result<()> {
        let mut sample = self.sum_pub.loan_slice_uninit(len).context("cannot loan a sum sample")?;
        fill(sample.payload_mut());
        *sample.user_header_mut() = header;
        // SAFETY: `fill` writes every element of the payload (its contract).
        let sample = unsafe { sample.assume_init() };
        sample.send().context("cannot send a sum")?;
        self.wake();
        Ok(())
    }

    fn receive_sum(&mut self, from: u32) -> Result<Option<SumMsg>, String> {
        let sub = self.subs.get(from as usize).ok_or_else(|| format!("rank {from} is not in this group"))?;
        sub.receive().map(|s| s.map(Msg::Shm)).map_err(|e| format!("cannot read its sums: {e}"))
    }

    fn send_job(&mut self, header: JobHeader, len: usize, fill: Fill<'_>) -> anyhow::Result<()> {
        let publisher = self.job_pub.as_ref().context("only the group's leader sends jobs")?;
        let mut sample = publisher.loan_slice_uninit(len).context("cannot loan the group's job sample")?;
        fill(sample.payload_mut());
        *sample.user_header_mut() = header;
        // SAFETY: `fill` writes every element of the payload (its contract).
        let sample = unsafe { sample.assume_init() };
        sample.send().context("cannot send the group's job")?;
        self.wake();
        Ok(())
    }

    fn receive_job(&mut self) -> anyhow::Result<Option<JobMsg>> {
        let sub = self.job_sub.as_ref().context("the group's leader receives no jobs")?;
        Ok(sub.receive().context("the group's jobs")?.map(Msg::Shm))
    }

    fn send_done(&mut self, done: Done) -> anyhow::Result<()> {
        let publisher = self.done_pub.as_ref().context("the group's leader sends no reports")?;
        publisher.send_copy(done).context("cannot send the rank's report")?;
        self.wake();
        Ok(())
    }

    fn receive_done(&mut self) -> anyhow::Result<Option<Done>> {
        let sub = self.done_sub.as_ref().context("only the group's leader receives reports")?;
        Ok(sub.receive().context("the group's reports")?.map(|s| *s.payload()))
    }

    fn wake(&self) {
        let _ = self.notifier.notify();
    }

    fn sleep(&mut self, max: Duration) {
        let _ = self.listener.timed_wait(|_| {}, max.max(Duration::from_micros(10)));
    }

    fn leader_alive(&self) -> bool {
        super::rank::node_alive(&self.leader)
    }
}

/// `out` zeroed, as numbers (for writers that take initialised slices).
pub fn zeroed(out: &mut [MaybeUninit<f32>]) -> &mut [f32] {
    out.fill(MaybeUninit::new(0.0));
    // SAFETY: every element was just written.
    unsafe { &mut *(out as *mut [MaybeUninit<f32>] as *mut [f32]) }
}

/// Writes `header`'s bytes and then `fill`'s `len` numbers into one buffer, ready to
/// send: no copy beyond the one `fill` makes (where the allocation is aligned for f32,
/// as the system allocator's always are; else through a second buffer).
pub fn encode<H: bytemuck::Pod>(header: &H, len: usize, fill: Fill<'_>) -> Vec<u8> {
    let h = std::mem::size_of::<H>();
    let n = h + 4 * len;
    let mut buf: Vec<u8> = Vec::with_capacity(n);
    buf.extend_from_slice(bytemuck::bytes_of(header));
    let spare = &mut buf.spare_capacity_mut()[..4 * len];
    if (spare.as_ptr() as usize).is_multiple_of(std::mem::align_of::<f32>()) {
        // SAFETY: `4 * len` bytes of spare capacity, aligned for f32 (checked above).
        let nums = unsafe { std::slice::from_raw_parts_mut(spare.as_mut_ptr() as *mut MaybeUninit<f32>, len) };
        fill(nums);
        // SAFETY: `fill` wrote every one of the `len` numbers (its contract).
        unsafe { buf.set_len(n) };
    } else {
        let mut nums = vec![0f32; len];
        // SAFETY: an f32 is a valid MaybeUninit<f32>; `fill` overwrites them.
        fill(unsafe { std::slice::from_raw_parts_mut(nums.as_mut_ptr() as *mut MaybeUninit<f32>, len) });
        buf.extend_from_slice(bytemuck::cast_slice(&nums));
    }
    buf
}

/// A message's header and numbers from `bytes` (as [`encode`] wrote them); `None` where
/// the bytes are too short for the header or not whole numbers after it.
pub fn decode<H: bytemuck::Pod>(bytes: &[u8]) -> Option<(H, Vec<f32>)> {
    decode_slices(bytes.len(), std::iter::once(bytes))
}

/// [`decode`] of `len` bytes that come in pieces (a network message's fragments),
/// copied once, straight into the numbers.
pub fn decode_slices<'a, H: bytemuck::Pod>(
    len: usize,
    pieces: impl Iterator<Item = &'a [u8]>,
) -> Option<(H, Vec<f32>)> {
    let h = std::mem::size_of::<H>();
    if len < h || !(len - h).is_multiple_of(4) {
        return None;
    }
    let mut header = H::zeroed();
    let mut nums = vec![0f32; (len - h) / 4];
    let (head, body): (&mut [u8], &mut [u8]) =
        (bytemuck::bytes_of_mut(&mut header), bytemuck::cast_slice_mut(&mut nums));
    let mut at = 0;
    for p in pieces {
        let mut p = p;
        if at < h {
            let n = (h - at).min(p.len());
            head[at..at + n].copy_from_slice(&p[..n]);
            (at, p) = (at + n, &p[n..]);
        }
        if p.is_empty() {
            continue;
        }
        if at + p.len() > len {
            return None;
        }
        body[at - h..at - h + p.len()].copy_from_slice(p);
        at += p.len();
    }
    (at == len).then_some((header, nums))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn header(rank: u32) -> SumHeader {
        SumHeader { rank, step: 7, total: 1, words: [1.5; crate::algo::mappo::LossSums::WORDS], ..SumHeader::default() }
    }

    /// What `encode` writes, `decode` reads back, also when the bytes come in pieces cut
    /// anywhere (inside the header too); short, ragged or overlong bytes are refused.
    #[test]
    fn messages_decode_to_what_was_encoded_in_whole_or_in_pieces() {
        let nums: Vec<f32> = (0..1000).map(|i| i as f32 * 0.25 - 3.0).collect();
        let bytes = encode(&header(3), nums.len(), &mut |out| {
            for (o, &x) in out.iter_mut().zip(&nums) {
                o.write(x);
            }
        });
        assert_eq!(bytes.len(), std::mem::size_of::<SumHeader>() + 4 * nums.len());
        let (h, v) = decode::<SumHeader>(&bytes).expect("decodes");
        assert_eq!((h.rank, h.step, h.total, h.words), (3, 7, 1, header(3).words));
        assert_eq!(v, nums);
        for cut in [1, 50, 144, 145, 4000] {
            let pieces = bytes.chunks(cut);
            let (h2, v2) = decode_slices::<SumHeader>(bytes.len(), pieces).expect("decodes in pieces");
            assert_eq!((h2.rank, v2), (3, nums.clone()), "pieces of {cut}");
        }
        assert!(decode::<SumHeader>(&bytes[..100]).is_none(), "shorter than the header");
        assert!(decode::<SumHeader>(&bytes[..bytes.len() - 1]).is_none(), "not whole numbers");
        assert!(decode_slices::<SumHeader>(bytes.len() - 4, bytes.chunks(512)).is_none(), "more bytes than said");
        assert!(decode_slices::<SumHeader>(bytes.len() + 4, bytes.chunks(512)).is_none(), "fewer bytes than said");
    }
}
