//! MAPPO as LEARNING.md writes it, top to bottom: values of the collected states, GAE,
//! then `epochs` passes of shuffled minibatches with the clipped surrogate, the value
//! MSE and the (optional) entropy bonus, separate Adam optimisers for actor and critic,
//! each with global gradient-norm clipping.

use crate::adam::{Adam, clip_factor};
use crate::gae::{GaeInputs, GaeShape, gae};
use candle_core::{DType, Device, Result, Tensor};
use candle_nn::{VarBuilder, VarMap};
use rand::Rng;
use rand_pcg::Pcg64;
use shared::config::Config;
use shared::model::tanh_normal::log_prob;
use shared::model::{Critic, Features, GraphBatch, Policy};
use shared::rollout::{Chunk, Section};
use sim::seeding::{Stream, env_rng, fill_normal, uniform};

/// The learner's networks and optimisers.
pub struct Mappo {
    cfg: Config,
    /// The policy (shared by all agents).
    pub policy: Policy,
    /// The critic.
    pub critic: Critic,
    /// The policy's parameters.
    pub actor_vars: VarMap,
    /// The critic's parameters.
    pub critic_vars: VarMap,
    /// Adam of the actor.
    pub actor_opt: Adam,
    /// Adam of the critic.
    pub critic_opt: Adam,
    features: Features,
    n_holonomic: usize,
    /// Shuffling and the entropy estimate's fresh samples.
    pub rng: Pcg64,
    device: Device,
}

/// A prepared batch: every tensor has the frames on dim 0.
pub struct Batch {
    /// Network inputs of the states actions were chosen in.
    pub graph: GraphBatch,
    /// Pre-tanh actions [F, N, A].
    pub z: Tensor,
    /// Behaviour log-probabilities [F, N].
    pub logp_old: Tensor,
    /// Advantages [F, N].
    pub advantages: Tensor,
    /// GAE returns (value targets) [F, N].
    pub returns: Tensor,
    /// Frames in the batch.
    pub frames: usize,
    /// V(s_t) at collection, [F * N] (for explained variance).
    pub values: Vec<f32>,
    /// The returns, [F * N].
    pub returns_vec: Vec<f32>,
}

/// What one minibatch step measured.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct StepStats {
    /// Clipped surrogate loss (to minimise).
    pub policy_loss: f64,
    /// Mean squared error of the values.
    pub value_loss: f64,
    /// Monte-Carlo entropy estimate -log π(a) per type [holonomic, diff drive].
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

/// One chunk's share of a batch, before concatenation.
struct ChunkPart {
    graph: GraphBatch,
    z: Tensor,
    logp: Tensor,
    adv: Vec<f32>,
    ret: Vec<f32>,
}

fn u8_of(v: &[f32]) -> Vec<u8> {
    v.iter().map(|&x| (x != 0.0) as u8).collect()
}

fn mean_of(t: &Tensor) -> Result<f64> {
    t.mean_all()?.to_dtype(DType::F64)?.to_scalar::<f64>()
}

impl Mappo {
    /// Fresh networks initialised from `cfg.train.seed` and their optimisers.
    pub fn new(cfg: &Config) -> Result<Self> {
        let device = Device::Cpu;
        let features = Features::new(&cfg.env);
        let lay = sim::Layout::new(&cfg.env, 1);
        let (n_h, n_d) = (cfg.env.agents.n_holonomic as usize, cfg.env.agents.n_diff_drive as usize);
        let actor_vars = VarMap::new();
        let critic_vars = VarMap::new();
        let policy = Policy::new(
            &cfg.model,
            &features,
            n_h,
            n_d,
            lay.act_dim,
            VarBuilder::from_varmap(&actor_vars, DType::F32, &device),
        )?;
        let critic = Critic::new(&cfg.model, &features, VarBuilder::from_varmap(&critic_vars, DType::F32, &device))?;
        let mut init_rng = env_rng(cfg.train.seed, u64::MAX, Stream::Policy);
        for vm in [&actor_vars, &critic_vars] {
            reinit(vm, &mut init_rng)?;
        }
        let m = &cfg.mappo;
        let actor_opt = Adam::new(sorted_vars(&actor_vars), m.lr, m.adam_eps)?;
        let critic_opt = Adam::new(sorted_vars(&critic_vars), m.lr, m.adam_eps)?;
        Ok(Mappo {
            cfg: cfg.clone(),
            policy,
            critic,
            actor_vars,
            critic_vars,
            actor_opt,
            critic_opt,
            features,
            n_holonomic: n_h,
            rng: env_rng(cfg.train.seed, u64::MAX - 1, Stream::Policy),
            device,
        })
    }

    /// Parameters of the policy and of the critic.
    pub fn parameter_counts(&self) -> (usize, usize) {
        let count = |vm: &VarMap| vm.all_vars().iter().map(|v| v.elem_count()).sum();
        (count(&self.actor_vars), count(&self.critic_vars))
    }

    fn graph_of(&self, frames: usize, obs: &[f32], pos: &[f32], vel: &[f32], adj: &[u8]) -> Result<GraphBatch> {
        let n = self.features.n_agents;
        let types: Vec<u8> = (0..frames * n).map(|k| ((k % n) >= self.n_holonomic) as u8).collect();
        self.features.build(frames, obs, pos, vel, adj, &types, DType::F32, &self.device)
    }

    /// Values, GAE and the training tensors of a batch made of `chunks`.
    pub fn prepare(&self, chunks: &[Chunk<'_>]) -> Result<Batch> {
        let m = &self.cfg.mappo;
        let mut parts: Vec<ChunkPart> = Vec::new();
        let mut frames = 0;
        let (mut all_values, mut all_returns) = (Vec::new(), Vec::new());
        for c in chunks {
            let l = c.layout;
            let (t_n, e, n) = (l.n_steps, l.n_envs, l.n_agents);
            let states = (t_n + 1) * e;
            let g = self.graph_of(
                states,
                c.section(Section::Obs),
                c.section(Section::Pos),
                c.section(Section::Vel),
                &u8_of(c.section(Section::Adjacency)),
            )?;
            let v_states = self.critic.forward(&g.critic_in)?.detach().flatten_all()?.to_vec1::<f32>()?;
            let fin = self.graph_of(
                t_n * e,
                c.section(Section::FinalObs),
                c.section(Section::FinalPos),
                c.section(Section::FinalVel),
                &vec![0u8; t_n * e * n * n],
            )?;
            let v_final = self.critic.forward(&fin.critic_in)?.detach().flatten_all()?.to_vec1::<f32>()?;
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
            let f = t_n * e;
            let train_graph = GraphBatch {
                nodes: g.nodes.narrow(0, 0, f)?,
                edges: g.edges.narrow(0, 0, f)?,
                mask: g.mask.narrow(0, 0, f)?,
                critic_in: g.critic_in.narrow(0, 0, f)?,
            };
            let z = Tensor::from_slice(c.section(Section::Z), (f, n, l.act_dim), &self.device)?;
            let logp = Tensor::from_slice(c.section(Section::LogProb), (f, n), &self.device)?;
            all_values.extend_from_slice(values);
            all_returns.extend_from_slice(&ret);
            parts.push(ChunkPart { graph: train_graph, z, logp, adv, ret });
            frames += f;
        }
        let n = self.features.n_agents;
        let cat = |pick: &dyn Fn(&ChunkPart) -> Tensor| Tensor::cat(&parts.iter().map(pick).collect::<Vec<_>>(), 0);
        let adv: Vec<f32> = parts.iter().flat_map(|p| p.adv.iter().copied()).collect();
        let ret: Vec<f32> = parts.iter().flat_map(|p| p.ret.iter().copied()).collect();
        Ok(Batch {
            graph: GraphBatch {
                nodes: cat(&|p| p.graph.nodes.clone())?,
                edges: cat(&|p| p.graph.edges.clone())?,
                mask: cat(&|p| p.graph.mask.clone())?,
                critic_in: cat(&|p| p.graph.critic_in.clone())?,
            },
            z: cat(&|p| p.z.clone())?,
            logp_old: cat(&|p| p.logp.clone())?,
            advantages: Tensor::from_vec(adv, (frames, n), &self.device)?,
            returns: Tensor::from_vec(ret, (frames, n), &self.device)?,
            frames,
            values: all_values,
            returns_vec: all_returns,
        })
    }

    /// One gradient step on the frames `idx` of `batch`.
    pub fn minibatch_step(&mut self, batch: &Batch, idx: &Tensor) -> Result<StepStats> {
        let m = self.cfg.mappo.clone();
        let pick = |t: &Tensor| t.index_select(idx, 0);
        let g = GraphBatch {
            nodes: pick(&batch.graph.nodes)?,
            edges: pick(&batch.graph.edges)?,
            mask: pick(&batch.graph.mask)?,
            critic_in: pick(&batch.graph.critic_in)?,
        };
        let (z, logp_old, mut adv, ret) =
            (pick(&batch.z)?, pick(&batch.logp_old)?, pick(&batch.advantages)?, pick(&batch.returns)?);
        if m.normalize_advantage {
            let mean = adv.mean_all()?;
            let std = adv.broadcast_sub(&mean)?.sqr()?.mean_all()?.sqrt()?;
            adv = adv.broadcast_sub(&mean)?.broadcast_div(&(std + 1e-8)?)?;
        }
        // Clipped surrogate.
        let (loc, scale) = self.policy.forward(&g)?;
        let logp = log_prob(&loc, &scale, &z)?;
        let ratio = (&logp - &logp_old)?.exp()?;
        let surr1 = (&ratio * &adv)?;
        let surr2 = (ratio.clamp(1.0 - m.clip_epsilon, 1.0 + m.clip_epsilon)? * &adv)?;
        let policy_loss = surr1.minimum(&surr2)?.mean_all()?.neg()?;
        // Entropy estimate: -log π of one fresh (reparameterised) sample per agent.
        let mut noise = vec![0f32; loc.elem_count()];
        fill_normal(&mut self.rng, &mut noise);
        let fresh = (&loc + (&scale * Tensor::from_vec(noise, loc.shape(), &self.device)?)?)?;
        let neg_logp = log_prob(&loc, &scale, &fresh)?.neg()?; // [M, N]
        let entropy = neg_logp.mean_all()?;
        // Values.
        let values = self.critic.forward(&g.critic_in)?;
        let value_loss = (&values - &ret)?.sqr()?.mean_all()?;
        let mut loss = (&policy_loss + (&value_loss * m.critic_coef)?)?;
        if m.entropy_coef > 0.0 {
            loss = (loss - (&entropy * m.entropy_coef)?)?;
        }
        let grads = loss.backward()?;
        let norms = [self.actor_opt.grad_norm(&grads)?, self.critic_opt.grad_norm(&grads)?];
        self.actor_opt.step(&grads, clip_factor(norms[0], m.max_grad_norm))?;
        self.critic_opt.step(&grads, clip_factor(norms[1], m.max_grad_norm))?;

        let n_h = self.n_holonomic;
        let n = neg_logp.dim(1)?;
        let ent_type = |start: usize, count: usize| -> Result<f64> {
            if count == 0 { Ok(f64::NAN) } else { mean_of(&neg_logp.narrow(1, start, count)?.detach()) }
        };
        let dev = (&ratio - 1.0)?.abs()?;
        Ok(StepStats {
            policy_loss: mean_of(&policy_loss)?,
            value_loss: mean_of(&value_loss)?,
            entropy: [ent_type(0, n_h)?, ent_type(n_h, n - n_h)?],
            approx_kl: mean_of(&(&logp_old - &logp)?)?,
            clip_fraction: mean_of(&dev.gt(m.clip_epsilon)?.to_dtype(DType::F32)?)?,
            ratio_mean: mean_of(&ratio)?,
            grad_norm: norms,
        })
    }

    /// `epochs` passes over the batch in shuffled minibatches; returns the mean of every
    /// step's stats and the first step's stats.
    pub fn update(&mut self, batch: &Batch) -> Result<(StepStats, StepStats)> {
        let m = self.cfg.mappo.clone();
        let mb = m.minibatch_size.min(batch.frames);
        let per_epoch = batch.frames / mb;
        let mut order: Vec<u32> = (0..batch.frames as u32).collect();
        let mut sum = StepStats::default();
        let mut first = None;
        let mut steps = 0.0;
        for _ in 0..m.epochs {
            // Fisher-Yates with the learner's own stream.
            for k in (1..order.len()).rev() {
                let j = (self.rng.next_u64() % (k as u64 + 1)) as usize;
                order.swap(k, j);
            }
            for b in 0..per_epoch {
                let idx = Tensor::from_slice(&order[b * mb..(b + 1) * mb], mb, &self.device)?;
                let s = self.minibatch_step(batch, &idx)?;
                first.get_or_insert(s);
                sum.policy_loss += s.policy_loss;
                sum.value_loss += s.value_loss;
                for k in 0..2 {
                    sum.entropy[k] += s.entropy[k];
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
            entropy: [sum.entropy[0] / steps, sum.entropy[1] / steps],
            approx_kl: sum.approx_kl / steps,
            clip_fraction: sum.clip_fraction / steps,
            ratio_mean: sum.ratio_mean / steps,
            grad_norm: [sum.grad_norm[0] / steps, sum.grad_norm[1] / steps],
        };
        Ok((mean, first.unwrap_or_default()))
    }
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

/// The variables of a VarMap in name order (a stable order for optimisers and files).
pub fn sorted_vars(vm: &VarMap) -> Vec<candle_core::Var> {
    let data = vm.data().lock().expect("varmap lock");
    let mut named: Vec<_> = data.iter().map(|(k, v)| (k.clone(), v.clone())).collect();
    named.sort_by(|a, b| a.0.cmp(&b.0));
    named.into_iter().map(|(_, v)| v).collect()
}

/// Re-draws every weight from our own seeded stream (candle's initialisers draw from a
/// global RNG): weights uniform in ±1/sqrt(fan_in) as torch's Linear, biases 0,
/// attention vectors ±1/sqrt(width).
fn reinit(vm: &VarMap, rng: &mut Pcg64) -> Result<()> {
    let data = vm.data().lock().expect("varmap lock");
    let mut names: Vec<_> = data.keys().cloned().collect();
    names.sort();
    for name in names {
        let var = &data[&name];
        let dims = var.dims().to_vec();
        let fan_in = *dims.last().unwrap_or(&1) as f64;
        let bound = if name.ends_with("bias") { 0.0 } else { 1.0 / fan_in.sqrt() };
        let vals: Vec<f32> = (0..var.elem_count()).map(|_| uniform(rng, -bound, bound) as f32).collect();
        var.set(&Tensor::from_vec(vals, dims, &Device::Cpu)?)?;
    }
    Ok(())
}
