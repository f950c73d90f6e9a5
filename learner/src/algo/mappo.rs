//! MAPPO as LEARNING.md writes it, top to bottom: values of the collected states, GAE,
//! then `epochs` passes of shuffled minibatches with the clipped surrogate, the value
//! MSE and the (optional) entropy bonus, separate Adam optimisers for actor and critic,
//! each with global gradient-norm clipping.
//!
//! The networks run as `shared::model::dense` code (hand-written backward, checked
//! against candle's autograd in `shared/tests/model_dense.rs`); the actor's and the
//! critic's forward and backward are independent, so they run side by side on the
//! learner's rayon pool.

use crate::algo::adam::{Adam, clip_factor, grad_norm};
use crate::algo::gae::{GaeInputs, GaeShape, gae};
use candle_core::Result;
use rand::seq::SliceRandom;
use rand_pcg::Pcg64;
use rayon::prelude::*;
use shared::config::{Config, MappoConfig, Precision};
use shared::model::Features;
use shared::model::dense::kernels::{Grads, add_into, effective_precision, simd, sized};
use shared::model::dense::tanh_normal::{
    log_jacobian_sum, log_prob_backward, log_prob_normal, log_prob_reparam, log_prob_reparam_backward, log_probs_into,
};
use shared::model::dense::{
    BlockedPolicyWork, CriticWork, DenseCritic, DensePolicy, FlatParams, HeadWork, PolicyInput, PolicyRef, PolicyWork,
    build_critic, build_policy,
};
use shared::model::features::{EDGE_DIM, GraphArrays};
use shared::rollout::{Chunk, Section};
use sim::AgentKind;
use sim::seeding::{Stream, env_rng, fill_normal, uniform};
use std::ops::Range;

/// The learner's networks and optimisers.
pub struct Mappo {
    cfg: Config,
    /// The policy's parameters (names and shapes of `shared::model::Policy`).
    pub actor: FlatParams,
    /// The critic's parameters (names and shapes of `shared::model::Critic`).
    pub critic: FlatParams,
    policy_net: DensePolicy,
    critic_net: DenseCritic,
    /// Adam of the actor.
    pub actor_opt: Adam,
    /// Adam of the critic.
    pub critic_opt: Adam,
    features: Features,
    n_holonomic: usize,
    /// Shuffling and the entropy estimate's fresh samples.
    pub rng: Pcg64,
    /// `train.learner_shards` of them: each computes the gradients of its share of a
    /// minibatch.
    shards: Vec<Shard>,
    /// ε of the entropy estimate's fresh samples [M, N, A].
    noise: Vec<f32>,
    /// The arithmetic of the networks' products here (`train.precision` where this
    /// machine has it).
    precision: Precision,
}

/// A prepared batch: every array has the frames first.
pub struct Batch {
    /// Network inputs of the states actions were chosen in.
    pub graph: GraphArrays,
    /// Pre-tanh actions [F, N, A].
    pub z: Vec<f32>,
    /// Σ_a ln(1 - tanh(z)²) [F, N]: the part of log π(z) that no parameter changes.
    pub log_jac: Vec<f32>,
    /// Behaviour log-probabilities [F, N].
    pub logp_old: Vec<f32>,
    /// Advantages [F, N].
    pub advantages: Vec<f32>,
    /// GAE returns (value targets) [F, N].
    pub returns: Vec<f32>,
    /// V(s_t) at collection [F, N] (for explained variance).
    pub values: Vec<f32>,
    /// Frames in the batch.
    pub frames: usize,
    /// Frames whose log π the learner recomputed: sampled with its current weights but
    /// in another arithmetic (a worker host without oneDNN under `bf16`).
    pub logp_recomputed: usize,
    /// Frames sampled in another arithmetic with older weights (async training): their
    /// stored log π is kept, as the weights they came from are gone.
    pub logp_foreign: usize,
}

/// The arrays of a prepared batch that an update reads, borrowed: a [`Batch`]'s own
/// ([`Batch::rows`]), or a learner group's job read in place from shared memory. Every
/// array has the frames first, with the widths of [`Batch`]'s.
#[derive(Debug, Clone, Copy)]
pub struct TrainRows<'a> {
    /// Frames F.
    pub frames: usize,
    /// Node features [F, N, obs_dim + 2].
    pub nodes: &'a [f32],
    /// Edge features [F, N, N, 5].
    pub edges: &'a [f32],
    /// Communication graph [F, N, N] (1: j's message reaches i).
    pub mask: &'a [u8],
    /// Critic inputs [F, N, obs_dim + 2 + 4].
    pub critic_in: &'a [f32],
    /// Pre-tanh actions [F, N, A].
    pub z: &'a [f32],
    /// Σ_a ln(1 - tanh(z)²) [F, N].
    pub log_jac: &'a [f32],
    /// Behaviour log-probabilities [F, N].
    pub logp_old: &'a [f32],
    /// Advantages [F, N].
    pub advantages: &'a [f32],
    /// GAE returns [F, N].
    pub returns: &'a [f32],
}

impl Batch {
    /// The arrays an update reads.
    pub fn rows(&self) -> TrainRows<'_> {
        TrainRows {
            frames: self.frames,
            nodes: &self.graph.nodes,
            edges: &self.graph.edges,
            mask: &self.graph.mask,
            critic_in: &self.graph.critic_in,
            z: &self.z,
            log_jac: &self.log_jac,
            logp_old: &self.logp_old,
            advantages: &self.advantages,
            returns: &self.returns,
        }
    }
}

/// What one minibatch step measured.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct StepStats {
    /// Clipped surrogate loss (to minimise).
    pub policy_loss: f64,
    /// Mean squared error of the values.
    pub value_loss: f64,
    /// Monte-Carlo entropy estimate -log π(a) per type [holonomic, diff drive]; NaN in a
    /// step that did not estimate it ([`Mappo::estimates_entropy`]).
    pub entropy: [f64; 2],
    /// mean(logp_old - logp).
    pub approx_kl: f64,
    /// Fraction of agent-samples with |ratio - 1| > ε.
    pub clip_fraction: f64,
    /// Mean probability ratio.
    pub ratio_mean: f64,
    /// Gradient norms before clipping, actor and critic.
    pub grad_norm: [f64; 2],
}

/// The frames of one shard of a minibatch, gathered from a batch (buffers reused
/// across steps).
#[derive(Default)]
struct Minibatch {
    frames: usize,
    graph: GraphArrays,
    z: Vec<f32>,
    log_jac: Vec<f32>,
    logp_old: Vec<f32>,
    adv: Vec<f32>,
    ret: Vec<f32>,
}

/// A learner thread's share of a minibatch step: its frames, activations, gradients
/// and loss sums.
#[derive(Default)]
struct Shard {
    mb: Minibatch,
    actor: PolicyWork,
    actor_grads: Vec<f32>,
    d_loc: Vec<f32>,
    d_scale: Vec<f32>,
    critic: CriticWork,
    critic_grads: Vec<f32>,
    d_values: Vec<f32>,
    sums: [TypeSums; 2],
    value_sq: f64,
}

/// Sums over one agent type's samples.
#[derive(Debug, Default, Clone, Copy, PartialEq)]
struct TypeSums {
    objective: f64,
    entropy: f64,
    kl: f64,
    clipped: f64,
    ratio: f64,
    count: usize,
}

/// The loss sums of consecutive shards: per agent type, and the squared value error.
#[derive(Debug, Default, Clone, Copy, PartialEq)]
pub struct LossSums {
    types: [TypeSums; 2],
    value_sq: f64,
}

impl LossSums {
    /// Adds a shard's sums.
    fn add(&mut self, sh: &Shard) {
        for (tt, st) in self.types.iter_mut().zip(&sh.sums) {
            tt.add(st);
        }
        self.value_sq += sh.value_sq;
    }

    /// The step's stats from the sums over all `count` agent-samples of the minibatch and
    /// the gradient norms.
    fn stats(&self, count: usize, estimate_entropy: bool, grad_norm: [f64; 2]) -> StepStats {
        let (t, c) = (&self.types, count as f64);
        let entropy = |s: &TypeSums| {
            if s.count == 0 || !estimate_entropy { f64::NAN } else { s.entropy / s.count as f64 }
        };
        StepStats {
            policy_loss: -(t[0].objective + t[1].objective) / c,
            value_loss: self.value_sq / c,
            entropy: [entropy(&t[0]), entropy(&t[1])],
            approx_kl: (t[0].kl + t[1].kl) / c,
            clip_fraction: (t[0].clipped + t[1].clipped) / c,
            ratio_mean: (t[0].ratio + t[1].ratio) / c,
            grad_norm,
        }
    }
}

/// What every shard needs besides its own frames.
struct StepContext<'a> {
    policy: &'a DensePolicy,
    actor: &'a [f32],
    critic_net: &'a DenseCritic,
    critic: &'a [f32],
    m: &'a MappoConfig,
    /// Agent-samples in the whole minibatch (losses are means over all of them).
    count: usize,
}

impl Mappo {
    /// Fresh networks initialised from `cfg.train.seed` and their optimisers.
    pub fn new(cfg: &Config) -> Result<Self> {
        let features = Features::new(&cfg.env);
        let n_h = cfg.env.agents.n_holonomic as usize;
        let (mut actor, policy_net) = build_policy(cfg)?;
        let (mut critic, critic_net) = build_critic(cfg)?;
        let mut init_rng = env_rng(cfg.train.seed, u64::MAX, Stream::Policy);
        for p in [&mut actor, &mut critic] {
            reinit(p, &mut init_rng);
        }
        let m = &cfg.mappo;
        Ok(Mappo {
            cfg: cfg.clone(),
            policy_net,
            critic_net,
            actor_opt: Adam::new(actor.len(), m.lr, m.adam_eps),
            critic_opt: Adam::new(critic.len(), m.lr, m.adam_eps),
            actor,
            critic,
            features,
            n_holonomic: n_h,
            rng: env_rng(cfg.train.seed, u64::MAX - 1, Stream::Policy),
            shards: (0..learner_shards(cfg)).map(|_| Shard::default()).collect(),
            noise: Vec::new(),
            precision: effective_precision(cfg.train.precision),
        })
    }

    /// The arithmetic the networks' products run in here: what a chunk's log π must
    /// have been computed in to be used as it is.
    pub fn precision(&self) -> Precision {
        self.precision
    }

    /// The current policy, to act with.
    pub fn policy(&self) -> PolicyRef<'_> {
        PolicyRef { net: &self.policy_net, params: &self.actor.data }
    }

    /// Shards of every minibatch (`train.learner_shards`, resolved).
    pub fn shard_count(&self) -> usize {
        self.shards.len()
    }

    /// Frames per minibatch (`mappo.minibatch_size`).
    pub fn minibatch_size(&self) -> usize {
        self.cfg.mappo.minibatch_size
    }

    /// Parameters of the policy and of the critic.
    pub fn parameter_counts(&self) -> (usize, usize) {
        (self.actor.len(), self.critic.len())
    }

    /// Agents per env, and how many of them (the first ones) are holonomic.
    pub fn agent_counts(&self) -> (usize, usize) {
        (self.features.n_agents, self.n_holonomic)
    }

    fn graph_of(&self, frames: usize, obs: &[f32], pos: &[f32], vel: &[f32], adj: &[u8]) -> GraphArrays {
        let n = self.features.n_agents;
        let types: Vec<u8> = (0..frames * n).map(|k| ((k % n) >= self.n_holonomic) as u8).collect();
        self.features.build_arrays(frames, obs, pos, vel, adj, &types)
    }

    /// V of every agent of `frames` frames of critic input.
    fn values_of(&mut self, critic_in: &[f32], frames: usize) -> Vec<f32> {
        self.critic_net.values_blocked(&self.critic.data, critic_in, frames, &mut CriticWork::default())
    }

    /// Values, GAE and the training arrays of a batch made of `chunks`.
    pub fn prepare(&mut self, chunks: &[Chunk<'_>]) -> Result<Batch> {
        let m = self.cfg.mappo.clone();
        let f = &self.features;
        let (n, nd, cd) = (f.n_agents, f.node_dim(), f.critic_dim());
        let mut batch = Batch {
            graph: GraphArrays::default(),
            z: Vec::new(),
            log_jac: Vec::new(),
            logp_old: Vec::new(),
            advantages: Vec::new(),
            returns: Vec::new(),
            values: Vec::new(),
            frames: 0,
            logp_recomputed: 0,
            logp_foreign: 0,
        };
        for c in chunks {
            let l = c.layout;
            if l.n_agents != n || l.obs_dim != self.features.obs_dim || l.act_dim != self.policy_net.act_dim() {
                candle_core::bail!(
                    "a chunk of {} agents, obs {} and actions {} does not fit this learner ({n} agents, obs {}, actions {})",
                    l.n_agents,
                    l.obs_dim,
                    l.act_dim,
                    self.features.obs_dim,
                    self.policy_net.act_dim()
                );
            }
            let (t_n, e) = (l.n_steps, l.n_envs);
            let states = (t_n + 1) * e;
            let adj: Vec<u8> = c.section(Section::Adjacency).iter().map(|&x| (x != 0.0) as u8).collect();
            let g =
                self.graph_of(states, c.section(Section::Obs), c.section(Section::Pos), c.section(Section::Vel), &adj);
            let v_states = self.values_of(&g.critic_in, states);
            let fin = self.graph_of(
                t_n * e,
                c.section(Section::FinalObs),
                c.section(Section::FinalPos),
                c.section(Section::FinalVel),
                &vec![0u8; t_n * e * n * n],
            );
            let v_final = self.values_of(&fin.critic_in, t_n * e);
            let per_t = e * n;
            let truncated = c.section(Section::Truncated);
            let terminated = c.section(Section::Terminated);
            let mut next_value = vec![0f32; t_n * per_t];
            for t in 0..t_n {
                for env in 0..e {
                    for i in 0..n {
                        let k = (t * e + env) * n + i;
                        next_value[k] = if truncated[t * e + env] != 0.0 { v_final[k] } else { v_states[k + per_t] };
                    }
                }
            }
            let done: Vec<f32> = terminated.iter().zip(truncated).map(|(a, b)| (a + b).min(1.0)).collect();
            let values = &v_states[..t_n * per_t];
            let (mut adv, mut ret) = (vec![0f32; t_n * per_t], vec![0f32; t_n * per_t]);
            let inputs = GaeInputs {
                reward: c.section(Section::Reward),
                value: values,
                next_value: &next_value,
                terminated,
                done: &done,
            };
            gae(GaeShape { steps: t_n, envs: e, agents: n }, &inputs, m.gamma, m.gae_lambda, &mut adv, &mut ret);
            // The states actions were taken in (the first T of the T + 1), env-major:
            // frame (env, t), so that a batch made of several workers' chunks (sorted by
            // first env) is the same batch as one chunk of all the envs.
            let z = c.section(Section::Z);
            let logp = c.section(Section::LogProb);
            let a = l.act_dim;
            for env in 0..e {
                for t in 0..t_n {
                    let s = t * e + env;
                    let row = |w: usize| s * w..(s + 1) * w;
                    batch.graph.nodes.extend_from_slice(&g.nodes[row(n * nd)]);
                    batch.graph.edges.extend_from_slice(&g.edges[row(n * n * EDGE_DIM)]);
                    batch.graph.mask.extend_from_slice(&g.mask[row(n * n)]);
                    batch.graph.critic_in.extend_from_slice(&g.critic_in[row(n * cd)]);
                    let zs = &z[row(n * a)];
                    batch.z.extend_from_slice(zs);
                    batch.log_jac.extend(zs.chunks_exact(a).map(log_jacobian_sum));
                    batch.logp_old.extend_from_slice(&logp[row(n)]);
                    batch.values.extend_from_slice(&values[row(n)]);
                    batch.advantages.extend_from_slice(&adv[row(n)]);
                    batch.returns.extend_from_slice(&ret[row(n)]);
                }
            }
            let frames = t_n * e;
            if c.sampled_in != self.precision {
                if c.lag == 0 {
                    let range = batch.frames..batch.frames + frames;
                    self.recompute_logp(&mut batch, range);
                    batch.logp_recomputed += frames;
                } else {
                    batch.logp_foreign += frames;
                }
            }
            batch.frames += frames;
        }
        Ok(batch)
    }

    /// log π(z) of the batch's `frames` under the current weights, in this learner's
    /// arithmetic and as a worker computes it (blocks of `train.inference_block`
    /// frames), in place of the stored one: the first minibatch then sees ratio 1.
    fn recompute_logp(&self, batch: &mut Batch, frames: std::ops::Range<usize>) {
        let f = &self.features;
        let (n, nd, a) = (f.n_agents, f.node_dim(), self.policy_net.act_dim());
        let g = &batch.graph;
        let input = PolicyInput {
            frames: frames.len(),
            nodes: &g.nodes[frames.start * n * nd..frames.end * n * nd],
            edges: &g.edges[frames.start * n * n * EDGE_DIM..frames.end * n * n * EDGE_DIM],
            mask: &g.mask[frames.start * n * n..frames.end * n * n],
        };
        let mut out = BlockedPolicyWork::default();
        self.policy_net.forward_blocked(&self.actor.data, &input, self.cfg.train.inference_block, &mut out);
        let z = &batch.z[frames.start * n * a..frames.end * n * a];
        log_probs_into(&out.loc, &out.scale, z, a, &mut batch.logp_old[frames.start * n..frames.end * n]);
    }

    /// Does the `b`-th minibatch step of an epoch estimate the policy entropy? Every step
    /// does when the entropy bonus is on (`mappo.entropy_coef > 0`: its gradient needs
    /// the estimate); otherwise the estimate is only a statistic, and the first step of
    /// each epoch makes it (45 estimates of 400 frames per paper iteration, not 1350: the
    /// fresh normal draws and -log π(a) were ~9% of a bf16 step).
    pub fn estimates_entropy(&self, b: usize) -> bool {
        self.entropy_bonus_on() || b == 0
    }

    /// Is the entropy bonus part of the loss (`mappo.entropy_coef > 0`)?
    fn entropy_bonus_on(&self) -> bool {
        self.cfg.mappo.entropy_coef > 0.0
    }

    /// One gradient step on the frames `idx` of `batch`; with `estimate_entropy`, the
    /// Monte-Carlo entropy estimate too (always where the entropy bonus is on).
    pub fn minibatch_step(&mut self, batch: &Batch, idx: &[u32], estimate_entropy: bool) -> Result<StepStats> {
        self.minibatch_step_alone(&batch.rows(), idx, estimate_entropy)
    }

    /// [`Mappo::minibatch_step`] on borrowed rows.
    fn minibatch_step_alone(&mut self, rows: &TrainRows<'_>, idx: &[u32], estimate_entropy: bool) -> Result<StepStats> {
        let k = self.shards.len();
        let (estimate_entropy, adv_norm) = self.begin_step(rows, idx, estimate_entropy)?;
        self.compute_shards(rows, idx, adv_norm, estimate_entropy, 0..k);
        Ok(self.sum_and_step(idx.len(), estimate_entropy))
    }

    /// Sums every shard's gradients into the first, in shard order, then takes one Adam
    /// step per network: the end of one learner's minibatch step of `frames` frames.
    fn sum_and_step(&mut self, frames: usize, estimate_entropy: bool) -> StepStats {
        let (first, rest) = self.shards.split_first_mut().expect("at least one shard");
        for other in rest.iter().filter(|s| s.mb.frames > 0) {
            add_into(&mut first.actor_grads, &other.actor_grads);
            add_into(&mut first.critic_grads, &other.critic_grads);
        }
        let mut sums = LossSums::default();
        for sh in &self.shards {
            sums.add(sh);
        }
        let (ag, cg) = (&self.shards[0].actor_grads, &self.shards[0].critic_grads);
        let norms = adam_steps(
            &mut self.actor_opt,
            &mut self.actor.data,
            ag,
            &mut self.critic_opt,
            &mut self.critic.data,
            cg,
            self.cfg.mappo.max_grad_norm,
        );
        sums.stats(frames * self.features.n_agents, estimate_entropy, norms)
    }

    /// [`Mappo::minibatch_step`] as one rank of a learner group: this learner computes
    /// the shards `chain.shards` gives it, `chain` sums every rank's in shard order (the
    /// order of one learner's sum), and each rank takes the same Adam step with the
    /// whole minibatch's gradients. Every rank must call it with the same arguments.
    /// Where the chain reports the group lost, this learner computes the other shards
    /// itself (with the same noise) and ends the step as one learner would.
    pub fn minibatch_step_in(
        &mut self,
        rows: &TrainRows<'_>,
        idx: &[u32],
        estimate_entropy: bool,
        chain: &mut dyn ShardChain,
    ) -> Result<StepStats> {
        let k = self.shards.len();
        let mine = chain.shards(k);
        assert!(mine.end <= k && mine.start < mine.end, "shards {mine:?} of {k}");
        let (estimate_entropy, adv_norm) = self.begin_step(rows, idx, estimate_entropy)?;
        self.compute_shards(rows, idx, adv_norm, estimate_entropy, mine.clone());
        let contribution = Contribution::of(&self.shards[mine.clone()], mine.start == 0);
        let total = chain
            .chain(&contribution)
            .map_err(|e| candle_core::Error::Msg(format!("the learner group's gradient exchange: {e:#}")))?;
        let Some(total) = total else {
            self.compute_shards(rows, idx, adv_norm, estimate_entropy, 0..mine.start);
            self.compute_shards(rows, idx, adv_norm, estimate_entropy, mine.end..k);
            return Ok(self.sum_and_step(idx.len(), estimate_entropy));
        };
        let norms = adam_steps(
            &mut self.actor_opt,
            &mut self.actor.data,
            total.actor,
            &mut self.critic_opt,
            &mut self.critic.data,
            total.critic,
            self.cfg.mappo.max_grad_norm,
        );
        Ok(total.sums.stats(idx.len() * self.features.n_agents, estimate_entropy, norms))
    }

    /// The widths of one frame's rows in each array of [`TrainRows`], in its field
    /// order (nodes, edges, mask, critic_in, z, log_jac, logp_old, advantages, returns).
    pub fn row_widths(&self) -> [usize; 9] {
        let f = &self.features;
        let (n, a) = (f.n_agents, self.policy_net.act_dim());
        [n * f.node_dim(), n * n * EDGE_DIM, n * n, n * f.critic_dim(), n * a, n, n, n, n]
    }

    /// Refuses rows whose arrays do not each hold `rows.frames` frames of this learner's
    /// widths ([`Mappo::row_widths`]), naming the first that does not.
    pub fn check_rows(&self, rows: &TrainRows<'_>) -> anyhow::Result<()> {
        let lens = [
            rows.nodes.len(),
            rows.edges.len(),
            rows.mask.len(),
            rows.critic_in.len(),
            rows.z.len(),
            rows.log_jac.len(),
            rows.logp_old.len(),
            rows.advantages.len(),
            rows.returns.len(),
        ];
        let names = ["nodes", "edges", "mask", "critic_in", "z", "log_jac", "logp_old", "advantages", "returns"];
        for ((len, w), name) in lens.iter().zip(self.row_widths()).zip(names) {
            anyhow::ensure!(
                *len == rows.frames * w,
                "the batch's {name} holds {len} numbers, not {} frames x {w}",
                rows.frames
            );
        }
        Ok(())
    }

    /// Checks minibatch `idx` against `rows` and draws the entropy estimate's noise for
    /// the whole minibatch (so every rank of a group draws the same); returns whether the
    /// step estimates the entropy, and the advantages' normalisation (mean, 1 / std).
    fn begin_step(&mut self, rows: &TrainRows<'_>, idx: &[u32], estimate_entropy: bool) -> Result<(bool, (f32, f32))> {
        if idx.is_empty() {
            candle_core::bail!("an empty minibatch");
        }
        if let Some(&bad) = idx.iter().find(|&&i| i as usize >= rows.frames) {
            candle_core::bail!("minibatch index {bad} outside a batch of {} frames", rows.frames);
        }
        let m = &self.cfg.mappo;
        let (n, a) = (self.features.n_agents, self.policy_net.act_dim());
        let adv_norm = if m.normalize_advantage { advantage_norm(rows.advantages, idx, n) } else { (0.0, 1.0) };
        let estimate_entropy = estimate_entropy || self.entropy_bonus_on();
        let noise = sized(&mut self.noise, if estimate_entropy { idx.len() * n * a } else { 0 });
        fill_normal(&mut self.rng, noise);
        Ok((estimate_entropy, adv_norm))
    }

    /// Gathers the frames of the shards `mine` of minibatch `idx` and computes their
    /// gradients and loss sums (the other shards are left as they are), with the noise
    /// [`Mappo::begin_step`] drew.
    fn compute_shards(
        &mut self,
        rows: &TrainRows<'_>,
        idx: &[u32],
        adv_norm: (f32, f32),
        estimate_entropy: bool,
        mine: Range<usize>,
    ) {
        let m = &self.cfg.mappo;
        let (n, a) = (self.features.n_agents, self.policy_net.act_dim());
        let ctx = StepContext {
            policy: &self.policy_net,
            actor: &self.actor.data,
            critic_net: &self.critic_net,
            critic: &self.critic.data,
            m,
            count: idx.len() * n,
        };
        // Contiguous shares of the minibatch, one per shard (the last ones may be empty).
        let per = idx.len().div_ceil(self.shards.len());
        let features = &self.features;
        let noise = &self.noise;
        let first = mine.start;
        self.shards[mine].par_iter_mut().enumerate().for_each(|(j, shard)| {
            let s = first + j;
            let lo = (s * per).min(idx.len());
            let hi = ((s + 1) * per).min(idx.len());
            shard.gather(rows, &idx[lo..hi], features, a, adv_norm);
            let noise = estimate_entropy.then(|| &noise[lo * n * a..hi * n * a]);
            shard.step(&ctx, noise);
        });
    }

    /// `epochs` passes over the batch in shuffled minibatches; returns the mean of every
    /// step's stats and the first step's stats.
    pub fn update(&mut self, batch: &Batch) -> Result<(StepStats, StepStats)> {
        self.update_with(&batch.rows(), |m, r, idx, e| m.minibatch_step_alone(r, idx, e))
    }

    /// [`Mappo::update`] as one rank of a learner group (see [`Mappo::minibatch_step_in`]):
    /// every rank shuffles alike, so each minibatch is the same on all of them.
    pub fn update_in(&mut self, rows: &TrainRows<'_>, chain: &mut dyn ShardChain) -> Result<(StepStats, StepStats)> {
        self.update_with(rows, |m, r, idx, e| m.minibatch_step_in(r, idx, e, chain))
    }

    /// The epochs of shuffled minibatches, each trained on by `step`.
    fn update_with(
        &mut self,
        rows: &TrainRows<'_>,
        mut step: impl FnMut(&mut Self, &TrainRows<'_>, &[u32], bool) -> Result<StepStats>,
    ) -> Result<(StepStats, StepStats)> {
        let m = self.cfg.mappo.clone();
        let mb = m.minibatch_size.min(rows.frames);
        if mb == 0 {
            candle_core::bail!("an empty batch cannot be trained on");
        }
        let per_epoch = rows.frames / mb;
        let mut order: Vec<u32> = (0..rows.frames as u32).collect();
        let mut sum = StepStats::default();
        let mut first = None;
        let mut steps = 0.0;
        let mut entropy_steps = [0.0; 2];
        for _ in 0..m.epochs {
            // A uniform permutation (rand's Fisher-Yates, no modulo bias) from the
            // learner's own stream.
            order.shuffle(&mut self.rng);
            for b in 0..per_epoch {
                let estimate = self.estimates_entropy(b);
                let s = step(self, rows, &order[b * mb..(b + 1) * mb], estimate)?;
                first.get_or_insert(s);
                sum.policy_loss += s.policy_loss;
                sum.value_loss += s.value_loss;
                for k in 0..2 {
                    if !s.entropy[k].is_nan() {
                        sum.entropy[k] += s.entropy[k];
                        entropy_steps[k] += 1.0;
                    }
                    sum.grad_norm[k] += s.grad_norm[k];
                }
                sum.approx_kl += s.approx_kl;
                sum.clip_fraction += s.clip_fraction;
                sum.ratio_mean += s.ratio_mean;
                steps += 1.0;
            }
        }
        let mean = StepStats {
            policy_loss: sum.policy_loss / steps,
            value_loss: sum.value_loss / steps,
            entropy: [sum.entropy[0] / entropy_steps[0], sum.entropy[1] / entropy_steps[1]],
            approx_kl: sum.approx_kl / steps,
            clip_fraction: sum.clip_fraction / steps,
            ratio_mean: sum.ratio_mean / steps,
            grad_norm: [sum.grad_norm[0] / steps, sum.grad_norm[1] / steps],
        };
        Ok((mean, first.unwrap_or_default()))
    }
}

/// The shards of every minibatch: `train.learner_shards`, 0 meaning one per learner
/// thread.
pub fn learner_shards(cfg: &Config) -> usize {
    match cfg.train.learner_shards {
        0 => learner_threads(cfg),
        s => s,
    }
}

/// One Adam step per network with its gradients `ag` and `cg`, each clipped to a global
/// norm of `max_norm`; returns the norms before clipping.
fn adam_steps(
    actor_opt: &mut Adam,
    actor: &mut [f32],
    ag: &[f32],
    critic_opt: &mut Adam,
    critic: &mut [f32],
    cg: &[f32],
    max_norm: f64,
) -> [f64; 2] {
    let (na, nc) = rayon::join(
        || {
            let norm = grad_norm(ag);
            actor_opt.step(actor, ag, clip_factor(norm, max_norm));
            norm
        },
        || {
            let norm = grad_norm(cg);
            critic_opt.step(critic, cg, clip_factor(norm, max_norm));
            norm
        },
    );
    [na, nc]
}

/// A sum of consecutive shards' gradients and loss sums in one minibatch step,
/// borrowed: what a rank of a learner group receives from the rank before it, or the
/// whole minibatch's. It is a left fold in shard order, so any split of the shards over
/// ranks sums in one learner's order, bit for bit.
#[derive(Clone, Copy)]
pub struct SumRef<'a> {
    /// Σ of the shards' actor gradients (each a share of the minibatch's mean loss).
    pub actor: &'a [f32],
    /// Σ of the shards' critic gradients.
    pub critic: &'a [f32],
    /// Σ of the shards' loss sums.
    pub sums: LossSums,
}

/// A [`SumRef`] that owns its buffers.
#[derive(Default, Clone)]
pub struct ShardSum {
    /// Σ of the actor gradients.
    pub actor: Vec<f32>,
    /// Σ of the critic gradients.
    pub critic: Vec<f32>,
    /// Σ of the loss sums.
    pub sums: LossSums,
}

impl ShardSum {
    /// Zeros for networks of `actor` and `critic` parameters.
    pub fn zeros(actor: usize, critic: usize) -> Self {
        ShardSum { actor: vec![0.0; actor], critic: vec![0.0; critic], sums: LossSums::default() }
    }

    /// Borrowed.
    pub fn view(&self) -> SumRef<'_> {
        SumRef { actor: &self.actor, critic: &self.critic, sums: self.sums }
    }
}

impl LossSums {
    /// Adds another's sums, field by field.
    fn add_sums(&mut self, o: &LossSums) {
        for (t, ot) in self.types.iter_mut().zip(&o.types) {
            t.add(ot);
        }
        self.value_sq += o.value_sq;
    }

    /// Numbers in [`LossSums::to_words`].
    pub const WORDS: usize = 13;

    /// The sums as numbers for the wire (counts are exact in f64 below 2^53).
    pub fn to_words(&self) -> [f64; Self::WORDS] {
        let mut w = [0.0; Self::WORDS];
        for (k, t) in self.types.iter().enumerate() {
            w[6 * k..6 * k + 6].copy_from_slice(&[t.objective, t.entropy, t.kl, t.clipped, t.ratio, t.count as f64]);
        }
        w[12] = self.value_sq;
        w
    }

    /// The sums [`LossSums::to_words`] wrote.
    pub fn from_words(w: &[f64; Self::WORDS]) -> Self {
        let t = |k: usize| TypeSums {
            objective: w[6 * k],
            entropy: w[6 * k + 1],
            kl: w[6 * k + 2],
            clipped: w[6 * k + 3],
            ratio: w[6 * k + 4],
            count: w[6 * k + 5] as usize,
        };
        LossSums { types: [t(0), t(1)], value_sq: w[12] }
    }
}

/// One rank's part of a minibatch step's sum, in shard order: the gradients of its
/// shards that have frames (and of the first of all shards, where it holds it: one
/// learner's sum starts from it), and every shard's loss sums.
pub struct Contribution<'a> {
    /// Its shards start the sum (it holds shard 0): no prefix comes before them.
    pub from_zero: bool,
    /// Actor gradients, in shard order.
    pub actor: Vec<&'a [f32]>,
    /// Critic gradients, in shard order.
    pub critic: Vec<&'a [f32]>,
    /// Each shard's loss sums, in shard order.
    sums: Vec<LossSums>,
}

impl<'a> Contribution<'a> {
    /// The part of `shards` (the first of all where `from_zero`).
    fn of(shards: &'a [Shard], from_zero: bool) -> Self {
        let with = |j: usize, sh: &Shard| (from_zero && j == 0) || sh.mb.frames > 0;
        let picked = || shards.iter().enumerate().filter(|(j, sh)| with(*j, sh)).map(|(_, sh)| sh);
        Contribution {
            from_zero,
            actor: picked().map(|sh| &sh.actor_grads[..]).collect(),
            critic: picked().map(|sh| &sh.critic_grads[..]).collect(),
            sums: shards.iter().map(|sh| LossSums { types: sh.sums, value_sq: sh.value_sq }).collect(),
        }
    }

    /// Its loss sums folded onto the prefix's (from zero without one).
    pub fn sums_onto(&self, prefix: Option<&LossSums>) -> LossSums {
        let mut acc = prefix.copied().unwrap_or_default();
        for s in &self.sums {
            acc.add_sums(s);
        }
        acc
    }

    /// The sum with the prefix (none where it starts the sum) into `out`.
    pub fn fold_onto(&self, prefix: Option<SumRef<'_>>, out: &mut ShardSum) {
        assert_eq!(prefix.is_none(), self.from_zero, "the first rank has no prefix, every other one has");
        let into = |base: Option<&[f32]>, grads: &[&[f32]], out: &mut Vec<f32>| {
            let (base, rest) = split_base(base, grads);
            out.clear();
            out.extend_from_slice(base);
            for g in rest {
                add_into(out, g);
            }
        };
        into(prefix.map(|p| p.actor), &self.actor, &mut out.actor);
        into(prefix.map(|p| p.critic), &self.critic, &mut out.critic);
        out.sums = self.sums_onto(prefix.as_ref().map(|p| &p.sums));
    }
}

/// Where a sum of gradients starts (the prefix, else the first of them) and what is
/// added to it.
fn split_base<'g>(prefix: Option<&'g [f32]>, grads: &'g [&'g [f32]]) -> (&'g [f32], &'g [&'g [f32]]) {
    match prefix {
        Some(p) => (p, grads),
        None => (grads[0], &grads[1..]),
    }
}

/// Writes `base + grads[0] + grads[1] + ...` (left to right, element by element; base:
/// the prefix, else the first of `grads`) into every element of `out`, a block at a time
/// so that each input is read once and `out` is written once: one learner's additions,
/// bit for bit, straight into a loaned shared-memory sample.
pub fn sum_into(prefix: Option<&[f32]>, grads: &[&[f32]], out: &mut [std::mem::MaybeUninit<f32>]) {
    /// Elements per block (16 KiB of f32: the block and its inputs stay in L1/L2).
    const BLOCK: usize = 4096;
    let (base, rest) = split_base(prefix, grads);
    assert!(base.len() == out.len() && rest.iter().all(|g| g.len() == out.len()), "gradients of another size");
    for (k, dst) in out.chunks_mut(BLOCK).enumerate() {
        let r = k * BLOCK..k * BLOCK + dst.len();
        let dst = dst.write_copy_of_slice(&base[r.clone()]);
        for g in rest {
            add_into(dst, &g[r.clone()]);
        }
    }
}

/// The exchange of a learner group: which shards this rank computes, and the chain that
/// sums every rank's in shard order.
pub trait ShardChain {
    /// This rank's shards of `n`: consecutive, rank 0's starting at 0, the ranks' in
    /// rank order covering 0..n.
    fn shards(&self, n: usize) -> Range<usize>;
    /// Folds this rank's part `mine` onto the previous rank's sum (none on rank 0),
    /// passes the result on to the next rank, and returns the whole minibatch's sum (the
    /// last rank's), the same on every rank. `None`: the group was lost in this step and
    /// this rank goes on alone (only a group's leader does; the others fail).
    fn chain(&mut self, mine: &Contribution<'_>) -> anyhow::Result<Option<SumRef<'_>>>;
}

/// The learner's thread count: `train.learner_threads`, 0 meaning every core.
pub fn learner_threads(cfg: &Config) -> usize {
    match cfg.train.learner_threads {
        0 => std::thread::available_parallelism().map_or(1, |n| n.get()),
        t => t,
    }
}

impl TypeSums {
    fn add(&mut self, o: &TypeSums) {
        self.objective += o.objective;
        self.entropy += o.entropy;
        self.kl += o.kl;
        self.clipped += o.clipped;
        self.ratio += o.ratio;
        self.count += o.count;
    }
}

/// (mean, 1 / (std + 1e-8)) of the advantages of the frames `idx`.
fn advantage_norm(adv: &[f32], idx: &[u32], n: usize) -> (f32, f32) {
    let values = || idx.iter().flat_map(|&i| adv[i as usize * n..(i as usize + 1) * n].iter().map(|&x| x as f64));
    let len = (idx.len() * n).max(1) as f64;
    let mean = values().sum::<f64>() / len;
    let var = values().map(|x| (x - mean).powi(2)).sum::<f64>() / len;
    (mean as f32, (1.0 / (var.sqrt() + 1e-8)) as f32)
}

impl Shard {
    /// Copies the frames `idx` of `rows` into this shard's buffers.
    fn gather(&mut self, rows: &TrainRows<'_>, idx: &[u32], f: &Features, a: usize, adv_norm: (f32, f32)) {
        let n = f.n_agents;
        fn pick<T: Copy>(dst: &mut Vec<T>, src: &[T], idx: &[u32], width: usize) {
            dst.clear();
            for &i in idx {
                let i = i as usize;
                dst.extend_from_slice(&src[i * width..(i + 1) * width]);
            }
        }
        let mb = &mut self.mb;
        mb.frames = idx.len();
        pick(&mut mb.graph.nodes, rows.nodes, idx, n * f.node_dim());
        pick(&mut mb.graph.edges, rows.edges, idx, n * n * EDGE_DIM);
        pick(&mut mb.graph.mask, rows.mask, idx, n * n);
        pick(&mut mb.graph.critic_in, rows.critic_in, idx, n * f.critic_dim());
        pick(&mut mb.z, rows.z, idx, n * a);
        pick(&mut mb.log_jac, rows.log_jac, idx, n);
        pick(&mut mb.logp_old, rows.logp_old, idx, n);
        pick(&mut mb.adv, rows.advantages, idx, n);
        pick(&mut mb.ret, rows.returns, idx, n);
        let (mean, inv) = adv_norm;
        if (mean, inv) != (0.0, 1.0) {
            for x in &mut mb.adv {
                *x = (*x - mean) * inv;
            }
        }
    }

    /// Gradients of this shard's share of the loss (a mean over the whole minibatch):
    /// the actor's into `actor_grads`, the critic's into `critic_grads`.
    fn step(&mut self, ctx: &StepContext<'_>, noise: Option<&[f32]>) {
        self.sums = [TypeSums::default(); 2];
        self.value_sq = 0.0;
        let grads = sized(&mut self.actor_grads, ctx.actor.len());
        grads.fill(0.0);
        let grads = sized(&mut self.critic_grads, ctx.critic.len());
        grads.fill(0.0);
        if self.mb.frames == 0 {
            return;
        }
        self.actor_step(ctx, noise);
        self.critic_step(ctx);
    }

    /// The clipped surrogate (and entropy bonus) and its gradient: the GATv2 forward,
    /// each type's head with its loss terms, then the GATv2 backward.
    fn actor_step(&mut self, ctx: &StepContext<'_>, noise: Option<&[f32]>) {
        let Shard { mb, actor: work, actor_grads, d_loc, d_scale, sums, .. } = self;
        let (net, params) = (ctx.policy, ctx.actor);
        let input =
            PolicyInput { frames: mb.frames, nodes: &mb.graph.nodes, edges: &mb.graph.edges, mask: &mb.graph.mask };
        net.forward_graph(params, &input, work);
        let (mut g_gat, g_heads) = net.split_grads(actor_grads);
        for (kind, g) in AgentKind::ALL.into_iter().zip(g_heads) {
            let Some(mut g) = g else { continue };
            let t = kind.index();
            sums[t] = type_step(ctx, kind, mb, &mut work.heads[t], d_loc, d_scale, noise, &mut g);
        }
        net.backward_graph(params, &input, work, &mut g_gat);
    }

    /// The value loss Σ (V - ret)² and `critic_coef` times the gradient of its mean.
    fn critic_step(&mut self, ctx: &StepContext<'_>) {
        let (mb, work) = (&self.mb, &mut self.critic);
        ctx.critic_net.forward(ctx.critic, &mb.graph.critic_in, mb.frames, work);
        let d = sized(&mut self.d_values, mb.ret.len());
        let scale = (2.0 * ctx.m.critic_coef / ctx.count as f64) as f32;
        let mut sq = 0.0f64;
        for q in 0..mb.ret.len() {
            let diff = work.values[q] - mb.ret[q];
            sq += (diff as f64) * (diff as f64);
            d[q] = scale * diff;
        }
        self.value_sq = sq;
        ctx.critic_net.backward(ctx.critic, &mb.graph.critic_in, mb.frames, work, d, &mut self.critic_grads);
    }
}

/// `kind`'s head on a shard: its loss terms, their gradients with respect to loc and
/// scale, and the head's backward (into its part of the gradients). `noise` (ε of the
/// entropy estimate, [frames, agents, A]) is given in the steps that estimate it.
#[allow(clippy::too_many_arguments)]
fn type_step(
    ctx: &StepContext<'_>,
    kind: AgentKind,
    mb: &Minibatch,
    hw: &mut HeadWork,
    d_loc: &mut Vec<f32>,
    d_scale: &mut Vec<f32>,
    noise: Option<&[f32]>,
    grads: &mut Grads<'_>,
) -> TypeSums {
    let (net, params, m) = (ctx.policy, ctx.actor, ctx.m);
    let mut sums = TypeSums::default();
    let (f, a) = (mb.frames, net.act_dim());
    let (start, count) = net.type_rows(kind);
    let n = mb.logp_old.len() / f.max(1);
    net.forward_head(kind, params, f, hw);
    let rows = f * count;
    let d_loc = sized(d_loc, rows * a);
    let d_scale = sized(d_scale, rows * a);
    d_loc.fill(0.0);
    d_scale.fill(0.0);
    let (lo, hi) = ((1.0 - m.clip_epsilon) as f32, (1.0 + m.clip_epsilon) as f32);
    let inv = 1.0 / ctx.count as f32;
    let ent_coef = m.entropy_coef as f32;
    simd(
        #[inline(always)]
        || {
            for fr in 0..f {
                for c in 0..count {
                    // q: the agent-sample in the shard; h: its row in this head.
                    let (q, h) = (fr * n + start + c, fr * count + c);
                    let (hr, qr) = (h * a..(h + 1) * a, q * a..(q + 1) * a);
                    let (loc, scale, z) = (&hw.loc[hr.clone()], &hw.scale[hr.clone()], &mb.z[qr.clone()]);
                    let lp = log_prob_normal(loc, scale, z) - mb.log_jac[q];
                    let ratio = (lp - mb.logp_old[q]).exp();
                    let adv = mb.adv[q];
                    let (surr1, surr2) = (ratio * adv, ratio.clamp(lo, hi) * adv);
                    sums.objective += surr1.min(surr2) as f64;
                    // min(surr1, surr2) follows surr1 where it is the smaller; surr2 is flat in θ
                    // wherever it is the smaller one (the ratio is then outside the clip range).
                    if surr1 <= surr2 {
                        log_prob_backward(
                            loc,
                            scale,
                            z,
                            -adv * ratio * inv,
                            &mut d_loc[hr.clone()],
                            &mut d_scale[hr.clone()],
                        );
                    }
                    if let Some(noise) = noise {
                        let eps = &noise[qr];
                        sums.entropy -= log_prob_reparam(loc, scale, eps) as f64;
                        if ent_coef > 0.0 {
                            log_prob_reparam_backward(
                                loc,
                                scale,
                                eps,
                                ent_coef * inv,
                                &mut d_loc[hr.clone()],
                                &mut d_scale[hr],
                            );
                        }
                    }
                    sums.kl += (mb.logp_old[q] - lp) as f64;
                    sums.clipped += f64::from(u8::from((ratio - 1.0).abs() > m.clip_epsilon as f32));
                    sums.ratio += ratio as f64;
                    sums.count += 1;
                }
            }
        },
    );
    net.backward_head(kind, params, f, hw, d_loc, d_scale, grads);
    sums
}

/// Explained variance 1 - Var(ret - V) / Var(ret).
pub fn explained_variance(values: &[f32], returns: &[f32]) -> f64 {
    let n = returns.len().max(1) as f64;
    let mean = |v: &mut dyn Iterator<Item = f64>| v.sum::<f64>() / n;
    let mr = mean(&mut returns.iter().map(|&x| x as f64));
    let var_r = mean(&mut returns.iter().map(|&x| (x as f64 - mr).powi(2)));
    let md = mean(&mut returns.iter().zip(values).map(|(r, v)| (*r - *v) as f64));
    let var_d = mean(&mut returns.iter().zip(values).map(|(r, v)| ((*r - *v) as f64 - md).powi(2)));
    if var_r == 0.0 { f64::NAN } else { 1.0 - var_d / var_r }
}

/// Draws every weight from our own seeded stream, in name order (candle's initialisers
/// draw from a global RNG): weights uniform in ±1/sqrt(fan_in) as torch's Linear, biases
/// 0, attention vectors ±1/sqrt(width).
fn reinit(p: &mut FlatParams, rng: &mut Pcg64) {
    for k in 0..p.names().len() {
        let fan_in = *p.shape_of(k).last().unwrap_or(&1) as f64;
        let bound = if p.names()[k].ends_with("bias") { 0.0 } else { 1.0 / fan_in.sqrt() };
        let r = p.range_of(k);
        for v in &mut p.data[r] {
            *v = uniform(rng, -bound, bound) as f32;
        }
    }
}
