//! The batched buffers a step writes: a struct of arrays, each indexed
//! `[env][agent][feature]` (row-major, feature fastest), owned by the caller so that the
//! actor can hand in slices of shared memory.

use crate::config::EnvConfig;

/// Number of reward terms: [dist, goal, coll, comm].
pub const N_TERMS: usize = 4;

/// The reward terms of the paper's eq:reward, in the order of every `[_; N_TERMS]` array
/// and of the last axis of the `reward_terms` buffer.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RewardTerm {
    /// r_dist: progress towards the nearest open target.
    Dist,
    /// r_goal: reaching a target.
    Goal,
    /// r_coll: a collision.
    Coll,
    /// r_comm: communication orthogonality.
    Comm,
}

impl RewardTerm {
    /// Every term, in array order.
    pub const ALL: [RewardTerm; N_TERMS] = [RewardTerm::Dist, RewardTerm::Goal, RewardTerm::Coll, RewardTerm::Comm];

    /// Its index in a `[_; N_TERMS]` array.
    pub const fn index(self) -> usize {
        self as usize
    }
}

/// The shapes of every buffer of a batch of envs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Layout {
    /// Envs in the batch.
    pub n_envs: usize,
    /// Agents per env, `n_h + n_d`.
    pub n_agents: usize,
    /// Observation stride per agent: the widest agent type's observation
    /// (n_l + d_c + 2 holonomic, + 3 with a differential-drive agent); narrower
    /// observations are zero-padded.
    pub obs_dim: usize,
    /// Action entries per agent: 2 movement + d_c message.
    pub act_dim: usize,
    /// `d_c`.
    pub comm_dim: usize,
    /// `n_l`.
    pub n_rays: usize,
}

impl Layout {
    /// The layout of `n_envs` envs of `cfg`.
    pub fn new(cfg: &EnvConfig, n_envs: usize) -> Self {
        let n_rays = cfg.sensing.n_rays as usize;
        let comm_dim = cfg.comm.comm_dim as usize;
        let extra = if cfg.agents.n_diff_drive > 0 { 5 } else { 2 };
        Layout {
            n_envs,
            n_agents: cfg.n_agents(),
            obs_dim: n_rays + comm_dim + extra,
            act_dim: 2 + comm_dim,
            comm_dim,
            n_rays,
        }
    }

    /// The same layout for `n_envs` envs.
    pub fn with_envs(self, n_envs: usize) -> Self {
        Layout { n_envs, ..self }
    }

    /// Length of the actions slice, `[env][agent][act_dim]`.
    pub fn actions_len(&self) -> usize {
        self.n_envs * self.n_agents * self.act_dim
    }
}

/// A buffer whose length does not match the layout.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("buffer `{name}` holds {got} values, the layout needs {expected} ({shape})")]
pub struct LayoutError {
    pub name: &'static str,
    pub got: usize,
    pub expected: usize,
    pub shape: &'static str,
}

macro_rules! step_buffers {
    (|$l:ident| $( $(#[$doc:meta])* $name:ident : $t:ty = $shape:literal, $len:expr ;)*) => {
        /// Where one step writes, for a batch of envs. After `step`, `obs`, `pos`, `vel`,
        /// `agent_type` and `adjacency` describe the state the next actions are chosen
        /// in (the new episode's first state where an env was reset); the other fields
        /// describe the transition just taken.
        pub struct StepBuffers<'a> {
            $( $(#[$doc])* pub $name: &'a mut [$t], )*
        }

        /// Owned buffers of one layout, for callers without shared memory.
        #[derive(Debug, Clone)]
        pub struct StepOutput {
            /// The shapes.
            pub layout: Layout,
            $( $(#[$doc])* pub $name: Vec<$t>, )*
        }

        impl StepOutput {
            /// Zeroed buffers for `layout`.
            pub fn new(layout: Layout) -> Self {
                let $l = &layout;
                StepOutput { layout, $( $name: vec![<$t>::default(); $len], )* }
            }

            /// Borrows every buffer.
            pub fn buffers(&mut self) -> StepBuffers<'_> {
                StepBuffers { $( $name: &mut self.$name, )* }
            }
        }

        impl<'a> StepBuffers<'a> {
            /// Checks every buffer's length against `layout`.
            pub fn check(&self, layout: &Layout) -> Result<(), LayoutError> {
                let $l = layout;
                $(
                    if self.$name.len() != $len {
                        return Err(LayoutError { name: stringify!($name), got: self.$name.len(), expected: $len, shape: $shape });
                    }
                )*
                Ok(())
            }

            /// Splits into envs [0, k) and [k, n) of `layout`.
            pub fn split_at_env(self, k: usize, layout: &Layout) -> (StepBuffers<'a>, StepBuffers<'a>) {
                let one = layout.with_envs(1);
                let $l = &one;
                $( let $name = self.$name.split_at_mut(k * ($len)); )*
                (StepBuffers { $( $name: $name.0, )* }, StepBuffers { $( $name: $name.1, )* })
            }

            /// The buffers of env `e` alone.
            pub fn env(&mut self, e: usize, layout: &Layout) -> StepBuffers<'_> {
                let one = layout.with_envs(1);
                let $l = &one;
                StepBuffers { $( $name: { let n = $len; &mut self.$name[e * n..(e + 1) * n] }, )* }
            }
        }
    };
}

step_buffers! {
    |l|
    /// Observations o_i (ENVIRONMENT.md), `[env][agent][obs_dim]`: lidar range/max
    /// (n_l), own last message (d_c), velocity / v_scale (2), and for differential
    /// drive cos θ, sin θ, ω (rad/s); zero-padded to `obs_dim`.
    obs: f32 = "[env][agent][obs_dim]", l.n_envs * l.n_agents * l.obs_dim;
    /// World positions p_i, m, `[env][agent][2]`.
    pos: f32 = "[env][agent][2]", l.n_envs * l.n_agents * 2;
    /// World-frame velocities, m/s, `[env][agent][2]`.
    vel: f32 = "[env][agent][2]", l.n_envs * l.n_agents * 2;
    /// Agent type, 0 holonomic, 1 differential drive, `[env][agent]`.
    agent_type: u8 = "[env][agent]", l.n_envs * l.n_agents;
    /// 1 where |p_i - p_j| <= r_c and i != j, `[env][agent i][agent j]`.
    adjacency: u8 = "[env][agent][agent]", l.n_envs * l.n_agents * l.n_agents;
    /// Reward r_i of the step, `[env][agent]`.
    reward: f32 = "[env][agent]", l.n_envs * l.n_agents;
    /// Reward terms [dist, goal, coll, comm] as they enter r_i (weighted, masked by the
    /// scheme; they sum to `reward`), `[env][agent][4]`.
    reward_terms: f32 = "[env][agent][4]", l.n_envs * l.n_agents * N_TERMS;
    /// 1 where the episode ended in this step (terminated or truncated), `[env]`.
    done: u8 = "[env]", l.n_envs;
    /// 1 where every target was acquired in this step, `[env]`.
    terminated: u8 = "[env]", l.n_envs;
    /// 1 where max_steps was reached with targets left, `[env]`.
    truncated: u8 = "[env]", l.n_envs;
    /// The observation before the reset, where `done`; untouched elsewhere.
    final_obs: f32 = "[env][agent][obs_dim]", l.n_envs * l.n_agents * l.obs_dim;
    /// Positions before the reset, where `done`, m.
    final_pos: f32 = "[env][agent][2]", l.n_envs * l.n_agents * 2;
    /// Velocities before the reset, where `done`, m/s.
    final_vel: f32 = "[env][agent][2]", l.n_envs * l.n_agents * 2;
    /// The safety filter's executed alpha, `[env][agent]` (1 with no intervention, 0
    /// where the fallback was used).
    alpha: f32 = "[env][agent]", l.n_envs * l.n_agents;
    /// 1 where no alpha was feasible and the fallback was applied, `[env][agent]`.
    infeasible: u8 = "[env][agent]", l.n_envs * l.n_agents;
}
