//! What a real radio does to the beacons between robots: latency, loss, and a deadline
//! after which a robot acts without the beacons still missing.
//!
//! Departs from issue 38's recipe (netns + `tc netem` on the links): this kernel has no
//! netem (`CONFIG_NET_SCH_NETEM` is not set; tc answers "Specified qdisc kind is
//! unknown"). The receiving agent applies the link's latency and loss to each beacon
//! itself, as it arrives: seeded, so a run is repeatable, and only on the radio between
//! robots (a robot's own sensors and motors, the world's frames, are not on a radio).

use std::time::{Duration, Instant};

/// The radio's settings (`skein deploy` passes them to every agent).
#[derive(Debug, Clone, Default, clap::Args)]
pub struct RadioArgs {
    /// One-way latency added to every beacon between robots (e.g. 20ms).
    #[arg(long, default_value = "0ms", value_parser = duration)]
    pub radio_latency: Duration,
    /// Fraction of beacons lost, 0 to 1 (each one on its own, seeded).
    #[arg(long, default_value_t = 0.0, value_parser = loss_fraction)]
    pub radio_loss: f64,
    /// How long after its own sensor reading a robot waits for its neighbours' beacons
    /// of that step before it acts without them (default: the env's step, dt).
    #[arg(long, value_parser = positive_duration)]
    pub radio_deadline: Option<Duration>,
    /// Seed of the losses.
    #[arg(long, default_value_t = 0)]
    pub radio_seed: u64,
}

/// A duration such as 20ms or 1.5s.
pub fn duration(s: &str) -> Result<Duration, String> {
    humantime::parse_duration(s).map_err(|e| format!("{s:?}: {e} (a duration such as 20ms or 1.5s)"))
}

/// A duration above zero.
pub fn positive_duration(s: &str) -> Result<Duration, String> {
    match duration(s)? {
        d if d.is_zero() => Err(format!("{s:?}: a duration above 0, such as 100ms")),
        d => Ok(d),
    }
}

fn loss_fraction(s: &str) -> Result<f64, String> {
    match s.parse::<f64>() {
        Ok(p) if (0.0..=1.0).contains(&p) => Ok(p),
        _ => Err(format!("{s:?}: a fraction from 0 to 1 (0.05 loses 5% of the beacons)")),
    }
}

impl RadioArgs {
    /// The flags that give these settings to `skein deploy-agent`.
    pub fn to_args(&self, deadline: Duration) -> Vec<String> {
        vec![
            "--radio-latency".into(),
            format!("{}us", self.radio_latency.as_micros()),
            "--radio-loss".into(),
            self.radio_loss.to_string(),
            "--radio-deadline".into(),
            format!("{}us", deadline.as_micros()),
            "--radio-seed".into(),
            self.radio_seed.to_string(),
        ]
    }
}

/// The radio as one receiving agent sees it.
#[derive(Debug, Clone, Default)]
pub struct Radio {
    latency: Duration,
    loss: f64,
    deadline: Duration,
    seed: u64,
    receiver: u32,
}

/// SplitMix64's finaliser: a well-mixed 64-bit hash of `x`.
fn mix(mut x: u64) -> u64 {
    x = x.wrapping_add(0x9e37_79b9_7f4a_7c15);
    x = (x ^ (x >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    x = (x ^ (x >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    x ^ (x >> 31)
}

impl Radio {
    /// Agent `receiver`'s radio; the deadline must have been resolved (`skein deploy`
    /// passes the env's dt unless told).
    pub fn new(args: &RadioArgs, receiver: u32) -> anyhow::Result<Self> {
        let deadline = args.radio_deadline.unwrap_or(Duration::from_millis(100));
        Ok(Radio { latency: args.radio_latency, loss: args.radio_loss, deadline, seed: args.radio_seed, receiver })
    }

    /// How long a robot waits for the beacons of a step.
    pub fn deadline(&self) -> Duration {
        self.deadline
    }

    /// When the beacon of `sender` for `(scene, step)` that arrived at `arrived` can be
    /// seen, or `None` when the radio lost it.
    pub fn deliver(&self, sender: u32, scene: u32, step: u32, arrived: Instant) -> Option<Instant> {
        if self.loss > 0.0 {
            let h = mix(mix(mix(self.seed ^ u64::from(self.receiver) << 32 ^ u64::from(sender)) ^ u64::from(scene))
                ^ u64::from(step));
            // The top 53 bits as a uniform in [0, 1).
            if ((h >> 11) as f64 / (1u64 << 53) as f64) < self.loss {
                return None;
            }
        }
        Some(arrived + self.latency)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Losses are seeded and come close to the fraction asked for; latency is added.
    #[test]
    fn the_radio_loses_the_fraction_asked_for_and_adds_its_latency() {
        let args = RadioArgs { radio_loss: 0.05, radio_latency: Duration::from_millis(20), ..RadioArgs::default() };
        let r = Radio::new(&args, 1).unwrap();
        let t = Instant::now();
        let lost = (0..20_000).filter(|&s| r.deliver(0, s / 100, s % 100, t).is_none()).count();
        assert!((800..1200).contains(&lost), "{lost} of 20000 lost");
        let again = (0..20_000).filter(|&s| r.deliver(0, s / 100, s % 100, t).is_none()).count();
        assert_eq!(lost, again);
        let kept = (0..100).find_map(|s| r.deliver(0, 7, s, t)).expect("a beacon kept");
        assert_eq!(kept - t, Duration::from_millis(20));
        let none = Radio::new(&RadioArgs::default(), 1).unwrap();
        assert!((0..1000).all(|s| none.deliver(2, 0, s, t) == Some(t)));
        assert!(loss_fraction("1.5").is_err() && loss_fraction("x").is_err() && loss_fraction("0.05") == Ok(0.05));
    }
}
