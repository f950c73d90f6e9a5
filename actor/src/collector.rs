//! The collector, the same in a worker process and in the learner's (`--workers 0`):
//! steps a VecEnv of a range of envs with the policy (TanhNormal samples through the
//! safety filter) and writes one rollout chunk per call, in place.

use crate::episode_stats::EpisodeStats;
use crate::sampler::Sampler;
use shared::config::Config;
use shared::model::Features;
use shared::model::dense::kernels::{simd, tanh};
use shared::model::dense::tanh_normal::log_probs_into;
use shared::model::dense::{BlockedPolicyWork, PolicyInput, PolicyRef};
use shared::model::features::GraphArrays;
use shared::rollout::{ChunkLayout, Section};
use sim::{AgentKind, SimError, StepBuffers, StepOutput, VecEnv};
use std::ops::Range;

/// Why collection failed.
#[derive(Debug, thiserror::Error)]
pub enum CollectError {
    /// The simulator refused (config, spawn).
    #[error(transparent)]
    Sim(#[from] SimError),
    /// The policy was built for another team or action size.
    #[error("the policy acts for {got} action entries per agent, the envs take {expected}")]
    ActDim { got: usize, expected: usize },
    /// The caller's chunk buffer has the wrong size.
    #[error("chunk buffer holds {got} values, the layout needs {expected}")]
    ChunkSize { got: usize, expected: usize },
}

/// The evolving state of a collector.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct CollectorSnapshot {
    /// Every env.
    pub envs: Vec<sim::env::EnvSnapshot>,
    /// Every env's sampling stream.
    pub sampler: Vec<rand_pcg::Pcg64>,
}

impl CollectorSnapshot {
    /// Envs `start..start + n` of a snapshot of envs `0..` (and their streams), if it
    /// holds them.
    pub fn slice(&self, start: usize, n: usize) -> Option<CollectorSnapshot> {
        let r = start..start.checked_add(n)?;
        Some(CollectorSnapshot { envs: self.envs.get(r.clone())?.to_vec(), sampler: self.sampler.get(r)?.to_vec() })
    }

    /// The snapshot of envs `0..n_envs` from parts `(env_start, part)` that cover them
    /// exactly once each, in any order; otherwise which envs are missing or doubled.
    pub fn join(mut parts: Vec<(usize, CollectorSnapshot)>, n_envs: usize) -> Result<CollectorSnapshot, String> {
        parts.sort_by_key(|(start, _)| *start);
        let mut out = CollectorSnapshot { envs: Vec::with_capacity(n_envs), sampler: Vec::with_capacity(n_envs) };
        for (start, part) in parts {
            if start != out.envs.len() || part.envs.len() != part.sampler.len() {
                return Err(format!(
                    "envs from {start} do not follow envs 0..{} (a gap or an overlap)",
                    out.envs.len()
                ));
            }
            out.envs.extend(part.envs);
            out.sampler.extend(part.sampler);
        }
        if out.envs.len() != n_envs {
            return Err(format!("envs 0..{} of {n_envs}", out.envs.len()));
        }
        Ok(out)
    }
}

/// A batch of envs and everything needed to act in them.
pub struct Collector {
    envs: VecEnv,
    out: StepOutput,
    features: Features,
    sampler: Sampler,
    kinds: Vec<AgentKind>,
    actions: Vec<f32>,
    noise: Vec<f32>,
    graph: GraphArrays,
    work: BlockedPolicyWork,
    /// Frames per policy forward (`train.inference_block`).
    block: usize,
    layout: ChunkLayout,
    bytes_copied: u64,
}

/// The chunk's slots one step writes: state t + 1, reward t, final states t.
struct Next<'a> {
    obs: &'a mut [f32],
    pos: &'a mut [f32],
    vel: &'a mut [f32],
    reward: &'a mut [f32],
    final_obs: &'a mut [f32],
    final_pos: &'a mut [f32],
    final_vel: &'a mut [f32],
}

impl Collector {
    /// The envs with global indices `envs` of a run of `cfg`, collecting chunks of
    /// `n_steps` steps.
    pub fn new(cfg: &Config, envs: Range<u64>, n_steps: usize) -> Result<Self, CollectError> {
        let seed = cfg.train.seed;
        let vec_env = VecEnv::with_env_range(&cfg.env, seed, envs.clone())?;
        let lay = vec_env.layout();
        let mut out = StepOutput::new(lay);
        vec_env.observe(out.buffers())?;
        let kinds = vec_env.env(0).agents().iter().map(|a| a.kind).collect();
        Ok(Collector {
            features: Features::new(&cfg.env),
            sampler: Sampler::new(seed, envs),
            kinds,
            actions: vec![0.0; lay.actions_len()],
            noise: vec![0.0; lay.actions_len()],
            graph: GraphArrays::default(),
            work: BlockedPolicyWork::default(),
            block: cfg.train.inference_block,
            layout: ChunkLayout {
                n_steps,
                n_envs: lay.n_envs,
                n_agents: lay.n_agents,
                obs_dim: lay.obs_dim,
                act_dim: lay.act_dim,
            },
            envs: vec_env,
            out,
            bytes_copied: 0,
        })
    }

    /// Everything that evolves while collecting (envs, sampling streams), for checkpoints.
    pub fn snapshot(&self) -> CollectorSnapshot {
        CollectorSnapshot { envs: self.envs.snapshot(), sampler: self.sampler.states().to_vec() }
    }

    /// Continues from a snapshot of a collector of the same config and env range.
    pub fn restore(&mut self, s: CollectorSnapshot) -> Result<(), CollectError> {
        self.envs.restore(s.envs)?;
        self.sampler.restore(s.sampler).map_err(|e| CollectError::Sim(SimError::Snapshot(e)))?;
        self.envs.observe(self.out.buffers())?;
        Ok(())
    }

    /// The layout of the chunks this collector writes.
    pub fn chunk_layout(&self) -> ChunkLayout {
        self.layout
    }

    /// The envs.
    pub fn envs(&self) -> &VecEnv {
        &self.envs
    }

    /// Agent kinds in id order.
    pub fn kinds(&self) -> &[AgentKind] {
        &self.kinds
    }

    /// Bytes written into chunks from other buffers so far: the u8 adjacency and done
    /// flags converted to f32. Everything else the sim and the policy write in place.
    pub fn bytes_copied(&self) -> u64 {
        self.bytes_copied
    }

    /// Runs `n_steps` steps with `policy` and writes them into `chunk` (the layout of
    /// [`Collector::chunk_layout`]): the sim observes and steps straight into the
    /// chunk's state, reward and final-state sections, the policy's samples go straight
    /// into z and log π. Returns the episodes that finished meanwhile.
    pub fn collect(&mut self, policy: PolicyRef<'_>, chunk: &mut [f32]) -> Result<EpisodeStats, CollectError> {
        self.collect_with(policy, chunk, |_, _| {})
    }

    /// [`Collector::collect`], calling `on_step(t, envs)` after every step (a monitor's
    /// live view).
    pub fn collect_with(
        &mut self,
        policy: PolicyRef<'_>,
        chunk: &mut [f32],
        mut on_step: impl FnMut(usize, &VecEnv),
    ) -> Result<EpisodeStats, CollectError> {
        let l = self.layout;
        if chunk.len() != l.len() {
            return Err(CollectError::ChunkSize { got: chunk.len(), expected: l.len() });
        }
        if policy.net.act_dim() != l.act_dim {
            return Err(CollectError::ActDim { got: policy.net.act_dim(), expected: l.act_dim });
        }
        let (so, sp, sa) = (l.per_step(Section::Obs), l.per_step(Section::Pos), l.per_step(Section::Adjacency));
        let (sz, sl, sf) = (l.per_step(Section::Z), l.per_step(Section::LogProb), l.per_step(Section::Terminated));
        let mut stats = EpisodeStats::default();
        let [obs, pos, vel, adj, z, logp, reward, term, trunc, f_obs, f_pos, f_vel] = l.sections_mut(chunk);
        self.observe_first(&mut obs[..so], &mut pos[..sp], &mut vel[..sp], &mut adj[..sa])?;
        for t in 0..l.n_steps {
            let (fr, fp) = (t * so..(t + 1) * so, t * sp..(t + 1) * sp);
            self.sample_into(
                policy,
                (&obs[fr.clone()], &pos[fp.clone()], &vel[fp.clone()]),
                &mut z[t * sz..(t + 1) * sz],
                &mut logp[t * sl..(t + 1) * sl],
            );
            // The step writes state t + 1, reward t and final states t in place.
            self.step_into(Next {
                obs: &mut obs[(t + 1) * so..(t + 2) * so],
                pos: &mut pos[(t + 1) * sp..(t + 2) * sp],
                vel: &mut vel[(t + 1) * sp..(t + 2) * sp],
                reward: &mut reward[t * sl..(t + 1) * sl],
                final_obs: &mut f_obs[fr],
                final_pos: &mut f_pos[fp.clone()],
                final_vel: &mut f_vel[fp],
            })?;
            on_step(t, &self.envs);
            self.flags_into(
                &mut adj[(t + 1) * sa..(t + 2) * sa],
                &mut term[t * sf..(t + 1) * sf],
                &mut trunc[t * sf..(t + 1) * sf],
                &mut stats,
            );
        }
        Ok(stats)
    }

    /// State 0 of a chunk, observed into its first slots (observing is a pure function
    /// of the envs), and its adjacency converted from u8.
    fn observe_first(
        &mut self,
        obs: &mut [f32],
        pos: &mut [f32],
        vel: &mut [f32],
        adj: &mut [f32],
    ) -> Result<(), CollectError> {
        let o = &mut self.out;
        let bufs = StepBuffers {
            obs,
            pos,
            vel,
            agent_type: &mut o.agent_type,
            adjacency: &mut o.adjacency,
            reward: &mut o.reward,
            reward_terms: &mut o.reward_terms,
            done: &mut o.done,
            terminated: &mut o.terminated,
            truncated: &mut o.truncated,
            final_obs: &mut o.final_obs,
            final_pos: &mut o.final_pos,
            final_vel: &mut o.final_vel,
            alpha: &mut o.alpha,
            infeasible: &mut o.infeasible,
        };
        self.envs.observe(bufs)?;
        for (d, s) in adj.iter_mut().zip(&self.out.adjacency) {
            *d = *s as f32;
        }
        self.bytes_copied += (adj.len() * 4) as u64;
        Ok(())
    }

    /// The policy on state (obs, pos, vel) of every env: z = loc + scale ε and its
    /// log-probability, straight into the chunk's `z` and `logp` of this step; the
    /// actions a = tanh(z) into `self.actions`.
    fn sample_into(&mut self, policy: PolicyRef<'_>, state: (&[f32], &[f32], &[f32]), z: &mut [f32], logp: &mut [f32]) {
        let l = self.layout;
        let (e, n, a) = (l.n_envs, l.n_agents, l.act_dim);
        let (ot, pt, vt) = state;
        let o = &self.out;
        self.features.build_into(e, ot, pt, vt, &o.adjacency, &o.agent_type, &mut self.graph);
        let g = &self.graph;
        let input = PolicyInput { frames: e, nodes: &g.nodes, edges: &g.edges, mask: &g.mask };
        policy.net.forward_blocked(policy.params, &input, self.block, &mut self.work);
        self.sampler.fill_normal(&mut self.noise, n * a);
        let (loc, scale) = (&self.work.loc, &self.work.scale);
        let (noise, actions) = (&self.noise, &mut self.actions);
        simd(
            #[inline(always)]
            || {
                for (k, zv) in z.iter_mut().enumerate() {
                    *zv = loc[k] + scale[k] * noise[k];
                    actions[k] = tanh(*zv);
                }
                log_probs_into(loc, scale, z, a, &mut logp[..e * n]);
            },
        );
    }

    /// One step of every env under `self.actions`, writing the next state, the reward
    /// and the final states (zeroed first: only envs whose episode ended write them)
    /// into the chunk's slots `next`.
    fn step_into(&mut self, next: Next<'_>) -> Result<(), CollectError> {
        next.final_obs.fill(0.0);
        next.final_pos.fill(0.0);
        next.final_vel.fill(0.0);
        let o = &mut self.out;
        let bufs = StepBuffers {
            obs: next.obs,
            pos: next.pos,
            vel: next.vel,
            agent_type: &mut o.agent_type,
            adjacency: &mut o.adjacency,
            reward: next.reward,
            reward_terms: &mut o.reward_terms,
            done: &mut o.done,
            terminated: &mut o.terminated,
            truncated: &mut o.truncated,
            final_obs: next.final_obs,
            final_pos: next.final_pos,
            final_vel: next.final_vel,
            alpha: &mut o.alpha,
            infeasible: &mut o.infeasible,
        };
        self.envs.step(&self.actions, bufs)?;
        Ok(())
    }

    /// After a step: the next state's adjacency and this step's terminated / truncated
    /// flags converted into the chunk, and the episodes that ended added to `stats`.
    fn flags_into(&mut self, adj: &mut [f32], term: &mut [f32], trunc: &mut [f32], stats: &mut EpisodeStats) {
        let o = &self.out;
        for (d, s) in adj.iter_mut().zip(&o.adjacency) {
            *d = *s as f32;
        }
        for env in 0..self.layout.n_envs {
            term[env] = o.terminated[env] as f32;
            trunc[env] = o.truncated[env] as f32;
            if o.done[env] == 1 {
                stats.add(self.envs.last_episode(env), &self.kinds);
            }
        }
        self.bytes_copied += ((adj.len() + term.len() + trunc.len()) * 4) as u64;
    }
}
