//! The trained policy's entropy at the states an evaluation visits, split into its parts,
//! so that a logged entropy can be read: for z ~ N(μ, σ) and a = tanh(z) (LEARNING.md's
//! TanhNormal),
//!
//! H = E[-ln π(a)] = Σ_d (ln σ_d + ln(2πe)/2) + E[Σ_d ln(1 - tanh(z_d)²)],
//!
//! the Gaussian's entropy (it falls only as σ shrinks) plus the tanh Jacobian's term
//! (≤ 0; about -2|μ_d| + 2 ln 2 per entry once μ_d saturates tanh, for σ_d ≪ |μ_d|; a
//! wide σ_d lowers it too). Each is given per agent type for the movement entries (2), the
//! message entries (comm_dim) and all of them. The Jacobian term is a Monte-Carlo mean
//! over one fresh z per agent-step, as the training log's estimate is, drawn by a
//! generator of its own on the evaluation seed's policy streams: the rollout does not
//! use it, and the evaluation stays deterministic.

use crate::eval::kind_name;
use crate::sampler::Sampler;
use serde::Serialize;
use shared::model::dense::tanh_normal::log_jacobian_sum;
use sim::AgentKind;

/// ln(2πe) / 2: the entropy of N(0, 1), nats.
const HALF_LN_2PI_E: f64 = 1.418_938_533_204_672_7;

/// |μ| above which tanh(μ) is beyond ±0.99: the entry is saturated.
const SATURATED_LOC: f32 = 2.646_652_4;

/// An action's 2 movement entries come first, then its comm_dim message entries (sim's
/// layout: act_dim = 2 + comm_dim).
const MOVEMENT_DIMS: usize = 2;

/// One group of action entries of one agent type, averaged over agent-steps.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct EntropyPart {
    /// Action entries in the group.
    pub dims: usize,
    /// Agent-steps averaged over (steps of running episodes times agents of the type).
    pub samples: u64,
    /// E Σ_d (ln σ_d + ln(2πe)/2): the Gaussian's entropy, nats per agent-step.
    pub gaussian: f64,
    /// E Σ_d ln(1 - tanh(z_d)²): the tanh Jacobian's term, nats per agent-step (≤ 0).
    pub tanh_jacobian: f64,
    /// gaussian + tanh_jacobian: the entropy of the squashed action, nats per agent-step.
    pub total: f64,
    /// Mean over entries of |μ_d|.
    pub loc_abs_mean: f64,
    /// Mean over entries of ln σ_d.
    pub log_scale_mean: f64,
    /// Fraction of entries with |tanh(μ_d)| > 0.99.
    pub saturated_fraction: f64,
}

/// One agent type's parts.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct KindEntropy {
    /// "holonomic" or "diff_drive".
    pub kind: &'static str,
    /// The 2 movement entries.
    pub movement: EntropyPart,
    /// The comm_dim message entries.
    pub message: EntropyPart,
    /// Every entry: movement + message.
    pub all: EntropyPart,
}

/// Running sums of one group.
#[derive(Debug, Clone, Default)]
struct Sums {
    samples: u64,
    gaussian: f64,
    jacobian: f64,
    loc_abs: f64,
    log_scale: f64,
    saturated: u64,
}

impl Sums {
    /// One agent-step's entries: loc μ, scale σ and the fresh pre-tanh sample z.
    fn add(&mut self, loc: &[f32], scale: &[f32], z: &[f32]) {
        self.samples += 1;
        for (&m, &s) in loc.iter().zip(scale) {
            let ln_s = f64::from(s).ln();
            self.gaussian += ln_s + HALF_LN_2PI_E;
            self.log_scale += ln_s;
            self.loc_abs += f64::from(m.abs());
            self.saturated += u64::from(m.abs() > SATURATED_LOC);
        }
        self.jacobian += f64::from(log_jacobian_sum(z));
    }

    /// Two groups of the same agent-steps as one: every entry of both.
    fn joined(&self, other: &Sums) -> Sums {
        Sums {
            samples: self.samples,
            gaussian: self.gaussian + other.gaussian,
            jacobian: self.jacobian + other.jacobian,
            loc_abs: self.loc_abs + other.loc_abs,
            log_scale: self.log_scale + other.log_scale,
            saturated: self.saturated + other.saturated,
        }
    }

    fn part(&self, dims: usize) -> EntropyPart {
        let per = |x: f64| if self.samples == 0 { f64::NAN } else { x / self.samples as f64 };
        let per_entry = |x: f64| per(x) / dims.max(1) as f64;
        EntropyPart {
            dims,
            samples: self.samples,
            gaussian: per(self.gaussian),
            tanh_jacobian: per(self.jacobian),
            total: per(self.gaussian + self.jacobian),
            loc_abs_mean: per_entry(self.loc_abs),
            log_scale_mean: per_entry(self.log_scale),
            saturated_fraction: per_entry(self.saturated as f64),
        }
    }
}

/// Accumulates the parts over an evaluation's steps.
#[derive(Debug, Clone)]
pub struct EntropyMeter {
    /// Each agent's type.
    kinds: Vec<AgentKind>,
    act_dim: usize,
    /// [type][movement, message].
    sums: [[Sums; 2]; 2],
    sampler: Sampler,
    eps: Vec<f32>,
    z: Vec<f32>,
}

impl EntropyMeter {
    /// For `envs` envs of agents of `kinds` acting `act_dim` entries each; the fresh
    /// samples come from the policy streams of `seed`.
    pub fn new(seed: u64, envs: usize, kinds: Vec<AgentKind>, act_dim: usize) -> Self {
        EntropyMeter {
            kinds,
            act_dim,
            sums: Default::default(),
            sampler: Sampler::new(seed, 0..envs as u64),
            eps: Vec::new(),
            z: vec![0.0; act_dim],
        }
    }

    /// One step: `loc` and `scale` [env][agent][entry]; envs where `running(env)` is false
    /// (their episode is over) are left out.
    pub fn add_step(&mut self, loc: &[f32], scale: &[f32], running: impl Fn(usize) -> bool) {
        let (n, a) = (self.kinds.len(), self.act_dim);
        let envs = loc.len() / (n * a).max(1);
        self.eps.resize(envs * n * a, 0.0);
        self.sampler.fill_normal(&mut self.eps, n * a);
        for env in (0..envs).filter(|&env| running(env)) {
            for (i, &k) in self.kinds.iter().enumerate() {
                let r = (env * n + i) * a..(env * n + i + 1) * a;
                let (m, s) = (&loc[r.clone()], &scale[r.clone()]);
                for ((z, e), (&m, &s)) in self.z.iter_mut().zip(&self.eps[r]).zip(m.iter().zip(s)) {
                    *z = m + s * e;
                }
                let cut = MOVEMENT_DIMS.min(a);
                let [movement, message] = &mut self.sums[k.index()];
                movement.add(&m[..cut], &s[..cut], &self.z[..cut]);
                message.add(&m[cut..], &s[cut..], &self.z[cut..]);
            }
        }
    }

    /// The parts per agent type present.
    pub fn parts(&self) -> Vec<KindEntropy> {
        let cut = MOVEMENT_DIMS.min(self.act_dim);
        AgentKind::ALL
            .into_iter()
            .filter(|k| self.kinds.contains(k))
            .map(|k| {
                let [movement, message] = &self.sums[k.index()];
                KindEntropy {
                    kind: kind_name(k),
                    movement: movement.part(cut),
                    message: message.part(self.act_dim - cut),
                    all: movement.joined(message).part(self.act_dim),
                }
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The parts of one agent type whose every entry is N(loc, scale), over `steps` steps
    /// of 64 envs.
    fn meter_for(loc: f32, scale: f32, steps: usize) -> KindEntropy {
        let (envs, a) = (64, 3);
        let mut meter = EntropyMeter::new(7, envs, vec![AgentKind::Holonomic], a);
        let (l, s) = (vec![loc; envs * a], vec![scale; envs * a]);
        for _ in 0..steps {
            meter.add_step(&l, &s, |_| true);
        }
        meter.parts().remove(0)
    }

    #[test]
    fn an_unsaturated_wide_gaussian_is_mostly_its_gaussian_entropy() {
        // μ = 0, σ = 0.1: tanh is nearly the identity, E ln(1 - tanh² z) ≈ -σ² per entry.
        let p = meter_for(0.0, 0.1, 50);
        let gauss = (0.1f64.ln() + HALF_LN_2PI_E) * 3.0;
        assert!((p.all.gaussian - gauss).abs() < 1e-5, "{} against {gauss}", p.all.gaussian);
        assert!(p.all.tanh_jacobian < 0.0 && p.all.tanh_jacobian > -0.05, "{}", p.all.tanh_jacobian);
        assert_eq!((p.movement.dims, p.message.dims, p.all.dims), (2, 1, 3));
        assert_eq!(p.all.samples, 50 * 64);
        assert_eq!(p.all.saturated_fraction, 0.0);
    }

    #[test]
    fn a_saturated_mean_lowers_the_entropy_through_the_jacobian_only() {
        // μ = 5 (tanh 0.9999), σ = 0.1: the Gaussian part is the same as at μ = 0, the
        // Jacobian's is about -2|μ| + 2 ln 2 = -8.61 per entry.
        let (centre, edge) = (meter_for(0.0, 0.1, 50), meter_for(5.0, 0.1, 50));
        assert!((edge.all.gaussian - centre.all.gaussian).abs() < 1e-9);
        let per_entry = edge.all.tanh_jacobian / 3.0;
        assert!((per_entry - (-10.0 + 2.0 * std::f64::consts::LN_2)).abs() < 0.02, "{per_entry}");
        assert_eq!(edge.all.saturated_fraction, 1.0);
        assert!((edge.all.loc_abs_mean - 5.0).abs() < 1e-6);
        assert!((edge.all.total - (edge.all.gaussian + edge.all.tanh_jacobian)).abs() < 1e-9);
        // The groups add up to the whole.
        let sum = edge.movement.total + edge.message.total;
        assert!((sum - edge.all.total).abs() < 1e-6, "{sum} against {}", edge.all.total);
    }

    #[test]
    fn the_first_two_entries_are_the_movement_and_the_rest_the_message() {
        // Saturated movement (μ = 5), centred message (μ = 0), per agent of one env.
        let mut meter = EntropyMeter::new(3, 1, vec![AgentKind::Holonomic], 4);
        let (l, s) = ([5.0, -5.0, 0.0, 0.0], [0.1; 4]);
        for _ in 0..200 {
            meter.add_step(&l, &s, |_| true);
        }
        let p = meter.parts().remove(0);
        assert_eq!((p.movement.dims, p.message.dims), (2, 2));
        assert_eq!((p.movement.saturated_fraction, p.message.saturated_fraction), (1.0, 0.0));
        assert!((p.movement.loc_abs_mean - 5.0).abs() < 1e-9 && p.message.loc_abs_mean == 0.0);
        assert!(p.movement.tanh_jacobian < -17.0 && p.message.tanh_jacobian > -0.1, "{p:?}");
    }

    #[test]
    fn finished_episodes_and_absent_types_are_left_out() {
        let (envs, a) = (4, 2);
        let mut meter = EntropyMeter::new(1, envs, vec![AgentKind::DiffDrive; 2], a);
        let (l, s) = (vec![0.0; envs * 2 * a], vec![1.0; envs * 2 * a]);
        meter.add_step(&l, &s, |env| env < 3);
        let parts = meter.parts();
        assert_eq!(parts.len(), 1, "only the diff-drive type is present");
        assert_eq!(parts[0].kind, "diff_drive");
        assert_eq!(parts[0].all.samples, 3 * 2);
        assert_eq!(parts[0].message.dims, 0);
    }
}
