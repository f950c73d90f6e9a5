//! The in-process collector: steps a VecEnv with the policy (TanhNormal samples through
//! the safety filter) and writes one rollout chunk per call.

use crate::episode_stats::EpisodeStats;
use crate::sampler::Sampler;
use shared::config::Config;
use shared::model::Features;
use shared::model::dense::tanh_normal::log_prob;
use shared::model::dense::{BlockedPolicyWork, PolicyInput, PolicyRef};
use shared::model::features::GraphArrays;
use shared::rollout::{ChunkLayout, Section};
use sim::{AgentKind, SimError, StepOutput, VecEnv};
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
    layout: ChunkLayout,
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
            layout: ChunkLayout {
                n_steps,
                n_envs: lay.n_envs,
                n_agents: lay.n_agents,
                obs_dim: lay.obs_dim,
                act_dim: lay.act_dim,
            },
            envs: vec_env,
            out,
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

    fn write_state(&self, chunk: &mut [f32], t: usize) {
        let l = &self.layout;
        chunk[l.step_range(Section::Obs, t)].copy_from_slice(&self.out.obs);
        chunk[l.step_range(Section::Pos, t)].copy_from_slice(&self.out.pos);
        chunk[l.step_range(Section::Vel, t)].copy_from_slice(&self.out.vel);
        for (d, s) in chunk[l.step_range(Section::Adjacency, t)].iter_mut().zip(&self.out.adjacency) {
            *d = *s as f32;
        }
    }

    /// Runs `n_steps` steps with `policy` and writes them into `chunk` (the layout of
    /// [`Collector::chunk_layout`]). Returns the episodes that finished meanwhile.
    pub fn collect(&mut self, policy: PolicyRef<'_>, chunk: &mut [f32]) -> Result<EpisodeStats, CollectError> {
        let l = self.layout;
        if chunk.len() != l.len() {
            return Err(CollectError::ChunkSize { got: chunk.len(), expected: l.len() });
        }
        if policy.net.act_dim() != l.act_dim {
            return Err(CollectError::ActDim { got: policy.net.act_dim(), expected: l.act_dim });
        }
        let (e, n, a) = (l.n_envs, l.n_agents, l.act_dim);
        let mut stats = EpisodeStats::default();
        for t in 0..l.n_steps {
            self.write_state(chunk, t);
            let o = &self.out;
            self.features.build_into(e, &o.obs, &o.pos, &o.vel, &o.adjacency, &o.agent_type, &mut self.graph);
            let g = &self.graph;
            let input = PolicyInput { frames: e, nodes: &g.nodes, edges: &g.edges, mask: &g.mask };
            policy.net.forward_blocked(policy.params, &input, &mut self.work);
            self.sampler.fill_normal(&mut self.noise, n * a);
            // z = loc + scale ε and its log-probability, straight into the chunk.
            let (loc, scale) = (&self.work.loc, &self.work.scale);
            let zr = l.step_range(Section::Z, t);
            let z = &mut chunk[zr.clone()];
            for (k, zv) in z.iter_mut().enumerate() {
                *zv = loc[k] + scale[k] * self.noise[k];
                self.actions[k] = zv.tanh();
            }
            let lr = l.step_range(Section::LogProb, t);
            for q in 0..e * n {
                let s = q * a..(q + 1) * a;
                chunk[lr.start + q] =
                    log_prob(&loc[s.clone()], &scale[s.clone()], &chunk[zr.start + s.start..zr.start + s.end]);
            }
            self.envs.step(&self.actions, self.out.buffers())?;
            let o = &self.out;
            chunk[l.step_range(Section::Reward, t)].copy_from_slice(&o.reward);
            for (d, s) in chunk[l.step_range(Section::Terminated, t)].iter_mut().zip(&o.terminated) {
                *d = *s as f32;
            }
            for (d, s) in chunk[l.step_range(Section::Truncated, t)].iter_mut().zip(&o.truncated) {
                *d = *s as f32;
            }
            let (fo, fp, fv) = (
                l.step_range(Section::FinalObs, t),
                l.step_range(Section::FinalPos, t),
                l.step_range(Section::FinalVel, t),
            );
            let od = n * l.obs_dim;
            for env in 0..e {
                let done = o.done[env] == 1;
                let dst = &mut chunk[fo.start + env * od..fo.start + (env + 1) * od];
                if done {
                    dst.copy_from_slice(&o.final_obs[env * od..(env + 1) * od])
                } else {
                    dst.fill(0.0)
                }
                let dst = &mut chunk[fp.start + env * 2 * n..fp.start + (env + 1) * 2 * n];
                if done {
                    dst.copy_from_slice(&o.final_pos[env * 2 * n..(env + 1) * 2 * n])
                } else {
                    dst.fill(0.0)
                }
                let dst = &mut chunk[fv.start + env * 2 * n..fv.start + (env + 1) * 2 * n];
                if done {
                    dst.copy_from_slice(&o.final_vel[env * 2 * n..(env + 1) * 2 * n])
                } else {
                    dst.fill(0.0)
                }
                if done {
                    stats.add(self.envs.last_episode(env), &self.kinds);
                }
            }
        }
        self.write_state(chunk, l.n_steps);
        Ok(stats)
    }
}
