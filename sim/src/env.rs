//! One environment: the step of ENVIRONMENT.md (filter, integrate, cover, reward,
//! observe, reset), writing into one env's slice of the batched buffers.

use crate::agent::{AgentKind, AgentState, Vec2};
use crate::config::Dynamics;
use crate::config::EnvConfig;
use crate::dynamics::{HolonomicModel, clamp_to_walls, unicycle_rk4};
use crate::layout::{Layout, N_TERMS, RewardTerm, StepBuffers};
use crate::lidar::RayFan;
use crate::metrics::EpisodeMetrics;
use crate::safety_filter::{FilterOutcome, FilterParams, bits, braking_speed_bound, filter_action, path_len};
use crate::spawn::{SpawnError, Target, agent_roster, spawn};
use crate::vmas_world::{VmasWorld, Wrench};
use rand_pcg::Pcg64;

/// What every env of a batch shares: the config and what is derived from it once.
#[derive(Debug, Clone)]
pub struct Params {
    /// The validated config.
    pub cfg: EnvConfig,
    /// Buffer shapes of one env.
    pub layout: Layout,
    /// The filter's constants.
    pub filter: FilterParams,
    /// Ray directions.
    pub fan: RayFan,
    /// Weight of each term times the scheme's mask: [dist, goal, coll, comm].
    pub term_weights: [f64; N_TERMS],
}

impl Params {
    /// Derives the constants of `cfg` (which must be valid).
    pub fn new(cfg: &EnvConfig) -> Self {
        let mask = cfg.reward.scheme.mask();
        let r = &cfg.reward;
        let w = [r.w_dist, r.w_goal, r.w_coll, r.w_comm];
        Params {
            cfg: cfg.clone(),
            layout: Layout::new(cfg, 1),
            filter: FilterParams {
                kind: cfg.safety.filter,
                alphas: cfg.safety.alphas.clone(),
                v_max: cfg.safety.v_max,
                d_safe: cfg.safety.d_safe,
                u_max: cfg.agents.u_max,
                fallback: cfg.safety.infeasible_fallback,
                holo: HolonomicModel {
                    mass: cfg.agents.mass,
                    drag: cfg.agents.drag,
                    dt: cfg.dt,
                    dynamics: cfg.dynamics,
                },
                world: VmasWorld::new(cfg),
                substeps: cfg.agents.rk4_substeps,
                wall_half: cfg.arena_size / 2.0,
                speed_bound: match cfg.safety.filter {
                    crate::config::FilterKind::Braking => cfg.max_pair_radius().map_or(f64::INFINITY, |r| {
                        braking_speed_bound(
                            cfg.comm.comm_radius,
                            r,
                            cfg.safety.d_safe,
                            cfg.agents.u_max,
                            cfg.agents.mass,
                            cfg.dt,
                        )
                    }),
                    _ => f64::INFINITY,
                },
            },
            fan: RayFan::new(cfg.sensing.n_rays as usize).vmas(cfg.dynamics == Dynamics::Vmas),
            term_weights: std::array::from_fn(|k| if mask[k] { w[k] } else { 0.0 }),
        }
    }
}

/// Space a step reuses, sized at construction so that stepping never allocates.
#[derive(Debug, Clone)]
struct Scratch {
    /// Substep positions of one prediction.
    path: Vec<Vec2>,
    /// Under "vmas": each agent's action wrench, and the sub-step's totals.
    action_wrench: Vec<Wrench>,
    total_wrench: Vec<Wrench>,
    /// Neighbours within r_c of each agent at the start of the step (bit j = agent j).
    neighbours: Vec<u64>,
    /// The filter's decision per agent.
    outcome: Vec<FilterOutcome>,
    /// D^{t-1}: distance to the nearest target unacquired at the start of the step.
    d_prev: Vec<f64>,
    /// Which targets were unacquired at the start of the step.
    open_at_start: Vec<bool>,
    /// Raw reward terms per agent before weights.
    raw: Vec<[f64; N_TERMS]>,
    /// Whether each agent's action of this step is finite.
    valid: Vec<bool>,
}

/// Everything that evolves in an env (for checkpoints): restoring it continues the run
/// exactly where it was.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct EnvSnapshot {
    pub agents: Vec<AgentState>,
    pub targets: Vec<Target>,
    pub messages: Vec<f32>,
    pub t: u32,
    pub rng: Pcg64,
    pub episode: EpisodeMetrics,
    pub last_episode: EpisodeMetrics,
    pub episodes_done: u64,
}

/// A hand-built scene that does not fit the config.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("scene does not fit the config: {0}")]
pub struct SceneError(pub String);

/// One environment.
#[derive(Debug, Clone)]
pub struct Env {
    pub(crate) agents: Vec<AgentState>,
    pub(crate) targets: Vec<Target>,
    /// Last messages c_i^{t-1}, `[agent][d_c]`, zero at t = 0.
    pub(crate) messages: Vec<f32>,
    /// Steps taken in the current episode.
    pub(crate) t: u32,
    pub(crate) rng: Pcg64,
    pub(crate) episode: EpisodeMetrics,
    pub(crate) last_episode: EpisodeMetrics,
    pub(crate) episodes_done: u64,
    scratch: Scratch,
}

impl Env {
    /// A freshly spawned env drawing from `rng`.
    pub fn new(params: &Params, rng: Pcg64) -> Result<Self, SpawnError> {
        let cfg = &params.cfg;
        let n = cfg.n_agents();
        let n_t = cfg.targets.n_targets as usize;
        let mut env = Env {
            agents: agent_roster(cfg),
            targets: vec![Target { pos: Vec2::zeros(), acquired: false }; n_t],
            messages: vec![0.0; n * params.layout.comm_dim],
            t: 0,
            rng,
            episode: EpisodeMetrics::new(n, n_t),
            last_episode: EpisodeMetrics::new(n, n_t),
            episodes_done: 0,
            scratch: Scratch {
                path: vec![Vec2::zeros(); path_len(&params.filter)],
                action_wrench: vec![Wrench::default(); n],
                total_wrench: vec![Wrench::default(); n],
                neighbours: vec![0; n],
                outcome: vec![FilterOutcome { u: Vec2::zeros(), alpha: 1.0, infeasible: false }; n],
                d_prev: vec![0.0; n],
                open_at_start: vec![false; n_t],
                raw: vec![[0.0; N_TERMS]; n],
                valid: vec![true; n],
            },
        };
        env.reset(params)?;
        Ok(env)
    }

    /// Starts a new episode: spawn, zero messages, zero metrics.
    pub fn reset(&mut self, params: &Params) -> Result<(), SpawnError> {
        spawn(&params.cfg, &mut self.rng, &mut self.agents, &mut self.targets)?;
        self.messages.fill(0.0);
        self.t = 0;
        self.episode.clear();
        Ok(())
    }

    /// Neighbour masks within r_c from the current positions.
    fn neighbour_masks(&self, r_c: f64, out: &mut [u64]) {
        out.fill(0);
        let r2 = r_c * r_c;
        for i in 0..self.agents.len() {
            for j in i + 1..self.agents.len() {
                if (self.agents[i].pos - self.agents[j].pos).norm_squared() <= r2 {
                    out[i] |= 1 << j;
                    out[j] |= 1 << i;
                }
            }
        }
    }

    /// Distance from `p` to the nearest target flagged in `open`, if any.
    fn nearest_target(&self, p: Vec2, open: &[bool]) -> Option<f64> {
        self.targets
            .iter()
            .zip(open)
            .filter(|(_, o)| **o)
            .map(|(t, _)| (t.pos - p).norm_squared())
            .min_by(f64::total_cmp)
            .map(f64::sqrt)
    }

    /// One step under `actions` (`[agent][2 + d_c]`, each entry in [-1, 1], larger ones
    /// clipped; movement is scaled by u_max), writing into `out` (one env's buffers). An
    /// agent's action with a non-finite entry (NaN, infinity) is replaced by zero, movement
    /// and message, and counted in its episode's `invalid_actions`.
    ///
    /// The phases, in order: check the actions, filter them (all agents decide on the
    /// pre-step state), integrate, pass the messages, then the reward terms (coverage,
    /// distance, collisions, communication), the weighted rewards and metrics, and the end
    /// of an episode (auto-reset) or the next observation.
    pub fn step(&mut self, params: &Params, actions: &[f32], out: &mut StepBuffers<'_>) -> Result<(), SpawnError> {
        self.check_actions(params, actions);
        self.filter_actions(params, actions);
        self.advance(params, actions, out)
    }

    /// [`Self::step`] where the agents filtered their movements themselves
    /// (`skein deploy`: each robot runs its own safety filter on what it hears):
    /// `commands[i]` is agent i's filter outcome (the movement executed, its alpha), in
    /// place of this env's filter; `actions` still gives the messages (and the validity
    /// counts). `commands` holds one outcome per agent.
    pub fn step_commanded(
        &mut self,
        params: &Params,
        actions: &[f32],
        commands: &[FilterOutcome],
        out: &mut StepBuffers<'_>,
    ) -> Result<(), SpawnError> {
        self.check_actions(params, actions);
        self.scratch.outcome.copy_from_slice(commands);
        self.advance(params, actions, out)
    }

    /// The phases after the filter: integrate, messages, rewards, metrics, the end of an
    /// episode or the next observation.
    fn advance(&mut self, params: &Params, actions: &[f32], out: &mut StepBuffers<'_>) -> Result<(), SpawnError> {
        self.remember_target_distances();
        self.integrate(params);
        self.pass_messages(params, actions);
        self.t += 1;
        self.scratch.raw.fill([0.0; N_TERMS]);
        self.cover_targets(params);
        self.distance_terms();
        self.collision_terms(params);
        self.comm_terms(params);
        self.write_rewards(params, out);
        self.finish_step(params, out)
    }

    /// Marks each agent's action valid when every entry is finite; counts the others.
    fn check_actions(&mut self, params: &Params, actions: &[f32]) {
        let act_dim = params.layout.act_dim;
        for i in 0..self.agents.len() {
            let valid = actions[i * act_dim..(i + 1) * act_dim].iter().all(|x| x.is_finite());
            self.scratch.valid[i] = valid;
            self.episode.invalid_actions[i] += u32::from(!valid);
        }
    }

    /// The safety filter on the pre-step state of every agent (all decide at once).
    fn filter_actions(&mut self, params: &Params, actions: &[f32]) {
        let cfg = &params.cfg;
        let act_dim = params.layout.act_dim;
        let mut neighbours = std::mem::take(&mut self.scratch.neighbours);
        self.neighbour_masks(cfg.comm.comm_radius, &mut neighbours);
        for i in 0..self.agents.len() {
            let entry = |k| action_entry(&self.scratch.valid, actions, act_dim, i, k) as f64;
            let u = Vec2::new(entry(0), entry(1)) * cfg.agents.u_max;
            self.scratch.outcome[i] =
                filter_action(&params.filter, &self.agents, i, neighbours[i], u, &mut self.scratch.path);
        }
        self.scratch.neighbours = neighbours;
    }

    /// D^{t-1} over the targets unacquired at the start of the step.
    fn remember_target_distances(&mut self) {
        for (o, t) in self.scratch.open_at_start.iter_mut().zip(&self.targets) {
            *o = !t.acquired;
        }
        for i in 0..self.agents.len() {
            self.scratch.d_prev[i] =
                self.nearest_target(self.agents[i].pos, &self.scratch.open_at_start).unwrap_or(0.0);
        }
    }

    /// Moves every agent under its filtered action: under "paper" each on its own, then
    /// clamped to the walls; under "vmas" all together through VMAS's world step.
    fn integrate(&mut self, params: &Params) {
        if params.cfg.dynamics == Dynamics::Vmas {
            return self.integrate_vmas(params);
        }
        let cfg = &params.cfg;
        let half = cfg.arena_size / 2.0;
        for (a, o) in self.agents.iter_mut().zip(&self.scratch.outcome) {
            match a.kind {
                AgentKind::Holonomic => {
                    let (p, v) = params.filter.holo.step(a.pos, a.vel, o.u);
                    a.pos = p;
                    a.vel = v;
                }
                AgentKind::DiffDrive => {
                    let (p, theta) =
                        unicycle_rk4(a.pos, a.heading, o.u.x, o.u.y, cfg.dt, cfg.agents.rk4_substeps, |_, _| {});
                    a.pos = p;
                    a.heading = theta;
                    a.speed = o.u.x;
                    a.omega = o.u.y;
                    let (s, c) = theta.sin_cos();
                    a.vel = Vec2::new(c, s) * o.u.x;
                }
            }
            clamp_to_walls(&mut a.pos, &mut a.vel, half, a.radius);
        }
    }

    /// VMAS's step ([`VmasWorld`]): forces from the filtered actions, then the sub-steps
    /// with contacts. A differential-drive agent's `speed` records its commanded v; its
    /// `vel` and `omega` are VMAS's state.
    fn integrate_vmas(&mut self, params: &Params) {
        let world = &params.filter.world;
        for ((a, o), w) in self.agents.iter_mut().zip(&self.scratch.outcome).zip(&mut self.scratch.action_wrench) {
            *w = world.action_wrench(a, o.u);
            if a.kind == AgentKind::DiffDrive {
                a.speed = o.u.x;
            }
        }
        world.step(
            &mut self.agents,
            &self.scratch.action_wrench,
            &mut self.scratch.total_wrench,
            &self.targets,
            params.cfg.targets.radius,
        );
    }

    /// Messages c^t pass through the filter untouched.
    fn pass_messages(&mut self, params: &Params, actions: &[f32]) {
        let (dc, act_dim) = (params.layout.comm_dim, params.layout.act_dim);
        for i in 0..self.agents.len() {
            for (k, m) in self.messages[i * dc..(i + 1) * dc].iter_mut().enumerate() {
                *m = action_entry(&self.scratch.valid, actions, act_dim, i, 2 + k);
            }
        }
    }

    /// Coverage: every agent within ρ_cov of an open target gets r_goal; it is acquired.
    fn cover_targets(&mut self, params: &Params) {
        let cfg = &params.cfg;
        let raw = &mut self.scratch.raw;
        let rho2 = cfg.targets.rho_cov * cfg.targets.rho_cov;
        for (g, target) in self.targets.iter_mut().enumerate() {
            if target.acquired {
                continue;
            }
            for (i, a) in self.agents.iter().enumerate() {
                if (a.pos - target.pos).norm_squared() <= rho2 {
                    raw[i][RewardTerm::Goal.index()] += cfg.reward.r_goal;
                    if !target.acquired {
                        target.acquired = true;
                        self.episode.targets_acquired += 1;
                        self.episode.target_step[g] = Some(self.t);
                        self.episode.target_agent[g] = Some(i as u32);
                        self.episode.targets_per_agent[i] += 1;
                    }
                }
            }
        }
    }

    /// r_dist = D^{t-1} - D^t over the same target set.
    fn distance_terms(&mut self) {
        for i in 0..self.agents.len() {
            let now = self.nearest_target(self.agents[i].pos, &self.scratch.open_at_start);
            self.scratch.raw[i][RewardTerm::Dist.index()] = now.map_or(0.0, |d| self.scratch.d_prev[i] - d);
        }
    }

    /// Collisions at the end of the step: r_coll for both agents of every overlapping pair.
    fn collision_terms(&mut self, params: &Params) {
        let r_coll = params.cfg.reward.r_coll;
        let raw = &mut self.scratch.raw;
        let n = self.agents.len();
        let mut overlapping = 0u64;
        for i in 0..n {
            for j in i + 1..n {
                let (a, b) = (&self.agents[i], &self.agents[j]);
                let d = (a.pos - b.pos).norm();
                self.episode.min_pair_distance = self.episode.min_pair_distance.min(d);
                if d < a.radius + b.radius {
                    raw[i][RewardTerm::Coll.index()] += r_coll;
                    raw[j][RewardTerm::Coll.index()] += r_coll;
                    self.episode.collisions += 1;
                    overlapping |= (1 << i) | (1 << j);
                }
            }
        }
        for i in bits(overlapping) {
            self.episode.collisions_per_agent[i] += 1;
        }
    }

    /// r_comm = Σ_{j≠i} (1 - cos²(c_i, c_j)); a message of norm < 1e-6 is orthogonal to all.
    fn comm_terms(&mut self, params: &Params) {
        let dc = params.layout.comm_dim;
        let raw = &mut self.scratch.raw;
        let n = self.agents.len();
        for i in 0..n {
            let ci = &self.messages[i * dc..(i + 1) * dc];
            let ni = dot(ci, ci);
            for j in i + 1..n {
                let cj = &self.messages[j * dc..(j + 1) * dc];
                let nj = dot(cj, cj);
                let term = if ni < 1e-12 || nj < 1e-12 {
                    1.0
                } else {
                    let d = dot(ci, cj);
                    1.0 - (d * d / (ni * nj)).min(1.0)
                };
                raw[i][RewardTerm::Comm.index()] += term;
                raw[j][RewardTerm::Comm.index()] += term;
            }
        }
    }

    /// The weighted terms r_i = Σ_k w_k r_k, the filter's outcome, and their metrics.
    fn write_rewards(&mut self, params: &Params, out: &mut StepBuffers<'_>) {
        let w = params.term_weights;
        let raw = &self.scratch.raw;
        for i in 0..self.agents.len() {
            let mut total = 0.0;
            for k in 0..N_TERMS {
                let v = w[k] * raw[i][k];
                out.reward_terms[i * N_TERMS + k] = v as f32;
                self.episode.returns_per_term[i][k] += v;
                total += v;
            }
            out.reward[i] = total as f32;
            self.episode.returns[i] += total;
            let o = &self.scratch.outcome[i];
            out.alpha[i] = o.alpha as f32;
            out.infeasible[i] = o.infeasible as u8;
            self.episode.interventions[i] += (o.alpha < 1.0) as u32;
            self.episode.infeasible[i] += o.infeasible as u32;
        }
        self.episode.length = self.t;
    }

    /// Termination (every target acquired) and truncation (t = T); the observation after
    /// the step; at an episode's end its final state and metrics, then the reset and the
    /// new episode's first observation.
    fn finish_step(&mut self, params: &Params, out: &mut StepBuffers<'_>) -> Result<(), SpawnError> {
        let terminated = self.targets.iter().all(|t| t.acquired);
        let truncated = !terminated && self.t >= params.cfg.max_steps;
        out.terminated[0] = terminated as u8;
        out.truncated[0] = truncated as u8;
        out.done[0] = (terminated || truncated) as u8;
        self.observe(params, out);
        if terminated || truncated {
            out.final_obs.copy_from_slice(out.obs);
            out.final_pos.copy_from_slice(out.pos);
            out.final_vel.copy_from_slice(out.vel);
            self.episode.terminated = terminated;
            self.episode.truncated = truncated;
            self.last_episode.copy_from(&self.episode);
            self.episodes_done += 1;
            self.reset(params)?;
            self.observe(params, out);
        }
        Ok(())
    }

    /// Writes observations, positions, velocities, types and adjacency of the current
    /// state into `out`.
    pub fn observe(&self, params: &Params, out: &mut StepBuffers<'_>) {
        let cfg = &params.cfg;
        let lay = &params.layout;
        let (n, dc, nl) = (self.agents.len(), lay.comm_dim, lay.n_rays);
        let r2 = cfg.comm.comm_radius * cfg.comm.comm_radius;
        let t_r = cfg.targets.radius;
        for (i, a) in self.agents.iter().enumerate() {
            out.pos[2 * i] = a.pos.x as f32;
            out.pos[2 * i + 1] = a.pos.y as f32;
            out.vel[2 * i] = a.vel.x as f32;
            out.vel[2 * i + 1] = a.vel.y as f32;
            out.agent_type[i] = a.kind.code();
            for (j, b) in self.agents.iter().enumerate() {
                out.adjacency[i * n + j] = (j != i && (a.pos - b.pos).norm_squared() <= r2) as u8;
            }

            let o = &mut out.obs[i * lay.obs_dim..(i + 1) * lay.obs_dim];
            let (frame, range, v_scale) = match a.kind {
                AgentKind::Holonomic => ((1.0, 0.0), cfg.sensing.range_holonomic, cfg.agents.v_scale_holonomic),
                AgentKind::DiffDrive => {
                    let (s, c) = a.heading.sin_cos();
                    ((c, s), cfg.sensing.range_diff_drive, cfg.agents.v_scale_diff_drive)
                }
            };
            let targets = self.targets.iter().filter(|t| !t.acquired).map(|t| (t.pos, t_r));
            if cfg.sensing.lidar_senses_agents {
                let others = self.agents.iter().enumerate().filter(|(j, _)| *j != i).map(|(_, b)| (b.pos, b.radius));
                params.fan.cast(a.pos, frame, range, targets.chain(others), &mut o[..nl]);
            } else {
                params.fan.cast(a.pos, frame, range, targets, &mut o[..nl]);
            }
            if cfg.comm.messages_in_observation {
                o[nl..nl + dc].copy_from_slice(&self.messages[i * dc..(i + 1) * dc]);
            } else {
                o[nl..nl + dc].fill(0.0);
            }
            let rest = &mut o[nl + dc..];
            rest[0] = (a.vel.x / v_scale) as f32;
            rest[1] = (a.vel.y / v_scale) as f32;
            match a.kind {
                AgentKind::Holonomic => rest[2..].fill(0.0),
                AgentKind::DiffDrive => {
                    // The lidar frame is (cos θ, sin θ): computed once above.
                    rest[2] = frame.0 as f32;
                    rest[3] = frame.1 as f32;
                    rest[4] = a.omega as f32;
                }
            }
        }
    }

    /// Replaces the current state with a hand-built scene (tests, evaluation of set
    /// situations): same agent count, kinds and radii as the config, same target count.
    /// The episode restarts at t = 0 with zero messages and metrics.
    pub fn set_scene(&mut self, agents: &[AgentState], targets: &[Target]) -> Result<(), SceneError> {
        if agents.len() != self.agents.len() || targets.len() != self.targets.len() {
            return Err(SceneError(format!(
                "the scene has {} agents and {} targets, the config {} and {}",
                agents.len(),
                targets.len(),
                self.agents.len(),
                self.targets.len()
            )));
        }
        for (i, (a, b)) in agents.iter().zip(&self.agents).enumerate() {
            if a.kind != b.kind || a.radius != b.radius {
                return Err(SceneError(format!(
                    "agent {i} is {:?} of radius {}, the config has {:?} of radius {}",
                    a.kind, a.radius, b.kind, b.radius
                )));
            }
        }
        self.agents.clone_from_slice(agents);
        self.targets.copy_from_slice(targets);
        self.messages.fill(0.0);
        self.t = 0;
        self.episode.clear();
        Ok(())
    }

    /// The evolving state, for checkpoints.
    pub fn snapshot(&self) -> EnvSnapshot {
        EnvSnapshot {
            agents: self.agents.clone(),
            targets: self.targets.clone(),
            messages: self.messages.clone(),
            t: self.t,
            rng: self.rng.clone(),
            episode: self.episode.clone(),
            last_episode: self.last_episode.clone(),
            episodes_done: self.episodes_done,
        }
    }

    /// Puts a snapshot back; it must come from an env of the same config.
    pub fn restore(&mut self, s: EnvSnapshot) -> Result<(), SceneError> {
        let fits = s.messages.len() == self.messages.len()
            && s.episode.returns.len() == self.agents.len()
            && s.episode.target_step.len() == self.targets.len()
            && s.last_episode.returns.len() == self.agents.len()
            && s.last_episode.target_step.len() == self.targets.len();
        self.set_scene(&s.agents, &s.targets)?;
        if !fits {
            return Err(SceneError("the snapshot's messages or metrics do not match the config".into()));
        }
        self.messages = s.messages;
        self.t = s.t;
        self.rng = s.rng;
        let (mut episode, mut last) = (s.episode, s.last_episode);
        // Snapshots of skein before `invalid_actions` carry none: zero per agent.
        episode.invalid_actions.resize(self.agents.len(), 0);
        last.invalid_actions.resize(self.agents.len(), 0);
        self.episode = episode;
        self.last_episode = last;
        self.episodes_done = s.episodes_done;
        Ok(())
    }

    /// Steps taken in the current episode.
    pub fn t(&self) -> u32 {
        self.t
    }

    /// Last messages c^{t-1}, `[agent][d_c]`.
    pub fn messages(&self) -> &[f32] {
        &self.messages
    }

    /// Metrics of the running episode.
    pub fn episode(&self) -> &EpisodeMetrics {
        &self.episode
    }

    /// Metrics of the last finished episode.
    pub fn last_episode(&self) -> &EpisodeMetrics {
        &self.last_episode
    }

    /// The agents' current states.
    pub fn agents(&self) -> &[AgentState] {
        &self.agents
    }

    /// The targets (acquired ones flagged).
    pub fn targets(&self) -> &[Target] {
        &self.targets
    }
}

#[inline]
fn dot(a: &[f32], b: &[f32]) -> f64 {
    a.iter().zip(b).map(|(x, y)| (*x as f64) * (*y as f64)).sum()
}

/// Entry `k` of agent `i`'s action, clipped to [-1, 1]; 0 for an invalid (non-finite) one.
fn action_entry(valid: &[bool], actions: &[f32], act_dim: usize, i: usize, k: usize) -> f32 {
    if valid[i] { actions[i * act_dim + k].clamp(-1.0, 1.0) } else { 0.0 }
}
