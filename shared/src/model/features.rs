//! Network inputs built from the simulator's buffers (LEARNING.md, "Node features and
//! edges"): node features, edge features of every (j -> i), the r_c mask with
//! self-loops, and the critic's per-agent input.

use candle_core::{DType, Device, Result, Tensor};
use sim::EnvConfig;

/// Edge features per edge: [p_i - p_j (2), |p_i - p_j| (1), v_i - v_j (2)].
pub const EDGE_DIM: usize = 5;
/// Agent types in the one-hot part of a node feature.
pub const N_TYPES: usize = 2;

/// The scales and sizes features are built with.
#[derive(Debug, Clone, PartialEq)]
pub struct Features {
    /// Agents per env.
    pub n_agents: usize,
    /// Observation stride of the sim (already zero-padded to the widest type).
    pub obs_dim: usize,
    /// r_c, m: positions in edge features are divided by it.
    pub comm_radius: f64,
    /// d / 2, m: positions in the critic's input are divided by it.
    pub half_arena: f64,
    /// Velocity scale per type [holonomic, diff drive], m/s.
    pub v_scale: [f64; N_TYPES],
}

/// One batch of graphs, as tensors.
#[derive(Debug, Clone)]
pub struct GraphBatch {
    /// [B, N, obs_dim + 2]: observation and one-hot type.
    pub nodes: Tensor,
    /// [B, N(i), N(j), 5]: features of edge j -> i (zero on self-loops and non-edges).
    pub edges: Tensor,
    /// [B, N(i), N(j)] u8: 1 where j sends to i, self-loops included.
    pub mask: Tensor,
    /// [B, N, obs_dim + 2 + 4]: node features, position / (d/2), velocity / v_scale.
    pub critic_in: Tensor,
}

/// One batch of graphs as plain arrays, in the shapes of `GraphBatch`.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct GraphArrays {
    /// [B, N, obs_dim + 2].
    pub nodes: Vec<f32>,
    /// [B, N(i), N(j), 5].
    pub edges: Vec<f32>,
    /// [B, N(i), N(j)].
    pub mask: Vec<u8>,
    /// [B, N, obs_dim + 2 + 4].
    pub critic_in: Vec<f32>,
}

impl Features {
    /// The feature shapes of an env config.
    pub fn new(cfg: &EnvConfig) -> Self {
        let lay = sim::Layout::new(cfg, 1);
        Features {
            n_agents: lay.n_agents,
            obs_dim: lay.obs_dim,
            comm_radius: cfg.comm.comm_radius.max(1e-9),
            half_arena: cfg.arena_size / 2.0,
            v_scale: [cfg.agents.v_scale_holonomic, cfg.agents.v_scale_diff_drive],
        }
    }

    /// Node feature width, obs_dim + 2.
    pub fn node_dim(&self) -> usize {
        self.obs_dim + N_TYPES
    }

    /// Critic input width, node_dim + 4.
    pub fn critic_dim(&self) -> usize {
        self.node_dim() + 4
    }

    /// Builds a batch of `b` graphs from buffers in the sim's layout (`obs`
    /// [b][N][obs_dim], `pos` and `vel` [b][N][2], `adjacency` [b][N][N], `agent_type`
    /// [b][N]) as tensors of `dtype` on `device`.
    #[allow(clippy::too_many_arguments)]
    pub fn build(
        &self,
        b: usize,
        obs: &[f32],
        pos: &[f32],
        vel: &[f32],
        adjacency: &[u8],
        agent_type: &[u8],
        dtype: DType,
        device: &Device,
    ) -> Result<GraphBatch> {
        let a = self.build_arrays(b, obs, pos, vel, adjacency, agent_type);
        let (n, nd, cd) = (self.n_agents, self.node_dim(), self.critic_dim());
        Ok(GraphBatch {
            nodes: Tensor::from_vec(a.nodes, (b, n, nd), device)?.to_dtype(dtype)?,
            edges: Tensor::from_vec(a.edges, (b, n, n, EDGE_DIM), device)?.to_dtype(dtype)?,
            mask: Tensor::from_vec(a.mask, (b, n, n), device)?,
            critic_in: Tensor::from_vec(a.critic_in, (b, n, cd), device)?.to_dtype(dtype)?,
        })
    }

    /// The arrays of `build`, without making tensors of them.
    pub fn build_arrays(
        &self,
        b: usize,
        obs: &[f32],
        pos: &[f32],
        vel: &[f32],
        adjacency: &[u8],
        agent_type: &[u8],
    ) -> GraphArrays {
        let mut out = GraphArrays::default();
        self.build_into(b, obs, pos, vel, adjacency, agent_type, &mut out);
        out
    }

    /// The arrays of `build` into `out`, whose vectors are reused (no allocation once
    /// they have held a batch this large).
    #[allow(clippy::too_many_arguments)]
    pub fn build_into(
        &self,
        b: usize,
        obs: &[f32],
        pos: &[f32],
        vel: &[f32],
        adjacency: &[u8],
        agent_type: &[u8],
        out: &mut GraphArrays,
    ) {
        let n = self.n_agents;
        let (nd, cd) = (self.node_dim(), self.critic_dim());
        let reset = |v: &mut Vec<f32>, len: usize| {
            v.clear();
            v.resize(len, 0.0);
        };
        reset(&mut out.nodes, b * n * nd);
        reset(&mut out.critic_in, b * n * cd);
        reset(&mut out.edges, b * n * n * EDGE_DIM);
        out.mask.clear();
        out.mask.resize(b * n * n, 0);
        let GraphArrays { nodes, edges, mask, critic_in: critic } = out;
        let rc = self.comm_radius as f32;
        for e in 0..b {
            for i in 0..n {
                let a = e * n + i;
                let ty = agent_type[a] as usize;
                let vs = self.v_scale[ty.min(N_TYPES - 1)] as f32;
                let node = &mut nodes[a * nd..(a + 1) * nd];
                node[..self.obs_dim].copy_from_slice(&obs[a * self.obs_dim..(a + 1) * self.obs_dim]);
                node[self.obs_dim + ty.min(N_TYPES - 1)] = 1.0;
                let c = &mut critic[a * cd..(a + 1) * cd];
                c[..nd].copy_from_slice(&nodes[a * nd..(a + 1) * nd]);
                let half = self.half_arena as f32;
                c[nd] = pos[2 * a] / half;
                c[nd + 1] = pos[2 * a + 1] / half;
                c[nd + 2] = vel[2 * a] / vs;
                c[nd + 3] = vel[2 * a + 1] / vs;
                for j in 0..n {
                    let ij = (e * n + i) * n + j;
                    if i == j {
                        mask[ij] = 1;
                        continue;
                    }
                    if adjacency[ij] == 0 {
                        continue;
                    }
                    mask[ij] = 1;
                    let bj = e * n + j;
                    let vs_j = self.v_scale[(agent_type[bj] as usize).min(N_TYPES - 1)] as f32;
                    let (dx, dy) = (pos[2 * a] - pos[2 * bj], pos[2 * a + 1] - pos[2 * bj + 1]);
                    let f = &mut edges[ij * EDGE_DIM..(ij + 1) * EDGE_DIM];
                    f[0] = dx / rc;
                    f[1] = dy / rc;
                    f[2] = (dx * dx + dy * dy).sqrt() / rc;
                    f[3] = vel[2 * a] / vs - vel[2 * bj] / vs_j;
                    f[4] = vel[2 * a + 1] / vs - vel[2 * bj + 1] / vs_j;
                }
            }
        }
    }
}
