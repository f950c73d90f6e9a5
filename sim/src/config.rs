//! The environment part of a skein config (`[env]` in TOML), with the paper's values
//! (Table 1 and ENVIRONMENT.md) as defaults, and its validation.
//!
//! Every field is SI (m, s, kg, rad). A field left out of a file takes the default
//! written in its doc comment; an unknown field is refused (`deny_unknown_fields`).

use serde::{Deserialize, Serialize};
use std::fmt;

/// One refused value: the field's path, the value found and the rule it breaks.
/// Displays as `env.sensing.n_rays = 0: must be >= 1`.
#[derive(Debug, Clone, PartialEq)]
pub struct ConfigError {
    /// Dotted path of the field, e.g. `env.sensing.n_rays`.
    pub path: String,
    /// The offending value as written.
    pub value: String,
    /// What the value must satisfy.
    pub rule: String,
}

impl fmt::Display for ConfigError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{} = {}: {}", self.path, self.value, self.rule)
    }
}

/// All refusals found in one config, in field order.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub struct ConfigErrors(pub Vec<ConfigError>);

impl fmt::Display for ConfigErrors {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        for (k, e) in self.0.iter().enumerate() {
            if k > 0 {
                writeln!(f)?;
            }
            write!(f, "{e}")?;
        }
        Ok(())
    }
}

/// The environment (`[env]`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EnvConfig {
    /// Side `d` of the square workspace centred on the origin, m. Default 10.
    pub arena_size: f64,
    /// Simulation step `Δt`, s. Default 0.1.
    pub dt: f64,
    /// Steps per episode before truncation. Default 100 (10 s).
    pub max_steps: u32,
    /// The equations of motion of both agent types and the walls: `"paper"` (the printed
    /// eq:holo_dynamics, the kinematic unicycle, walls at the disc's edge) or `"vmas"`
    /// (VMAS 1.5.2's `World.step`: drag once per step, `vmas.substeps` of semi-implicit
    /// Euler, `DiffDrive`'s force rule, contact forces, the centre clamped at d/2; see
    /// ENVIRONMENT.md, "VMAS semantics"). Default `"vmas"`, what the paper's experiments ran
    /// (departs from ENVIRONMENT.md's "our default follows the printed equation": the VMAS
    /// reproduction, tests/reproduction/paper-vmas/, matches the paper best). Also read under its former
    /// name `holonomic_integrator`, whose `"vmas"` covered holonomic agents only.
    #[serde(alias = "holonomic_integrator")]
    pub dynamics: Dynamics,
    /// VMAS's world constants, used under `dynamics = "vmas"` only.
    pub vmas: VmasConfig,
    /// The agents.
    pub agents: AgentsConfig,
    /// The targets.
    pub targets: TargetsConfig,
    /// Where agents and targets appear at every reset.
    pub spawn: SpawnConfig,
    /// The range sensor (lidar).
    pub sensing: SensingConfig,
    /// Messages and the communication graph.
    pub comm: CommConfig,
    /// The safety filters (paper Section 2.3).
    pub safety: SafetyConfig,
    /// The reward (paper Section 2.4).
    pub reward: RewardConfig,
}

/// The equations of motion (`env.dynamics`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Dynamics {
    /// As printed: holonomic p' = p + v Δt, v' = v + (u/m - c_d v) Δt; differential drive
    /// the kinematic unicycle under RK4 (`agents.rk4_substeps`); the centre kept within
    /// [-d/2 + r, d/2 - r], the outward velocity zeroed.
    Paper,
    /// VMAS's `World.step` (`sim::vmas_world`): forces from the actions (holonomic F = u;
    /// `DiffDrive` F = m (Δ - v Δt) / Δt^2 from one RK4 step Δ), drag v <- v (1 - c_d)
    /// once per step, then `vmas.substeps` of v <- v + F/m Δt/S, p <- p + v Δt/S with
    /// contact forces, the centre clamped per axis to [-d/2, d/2], the velocity kept.
    Vmas,
}

/// `[env.vmas]`: the constants of VMAS's `World` that the paper's Table 1 does not give
/// (used under `dynamics = "vmas"`; the defaults are VMAS's `discovery` scenario's).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct VmasConfig {
    /// `substeps` S of `World.step` per env step. Default 2 (`discovery`).
    pub substeps: u32,
    /// `collision_force`: contact stiffness, N per m of (softened) penetration. Default
    /// 500 (`discovery`; VMAS's `World` default is 100).
    pub collision_force: f64,
    /// `contact_margin` k: width of the softplus penetration k ln(1 + e^((d_min - d)/k)),
    /// m. Default 1e-3 (VMAS's `World` default).
    pub contact_margin: f64,
    /// Whether agents push each other apart on contact. Default true (`discovery`).
    pub agents_collide: bool,
    /// Whether unacquired targets push agents away on contact (targets never move).
    /// Default true (`discovery`). With ρ_cov > r_i + r_target an agent acquires a target
    /// before it can touch it, so this then changes nothing.
    pub targets_collide: bool,
}

impl Default for VmasConfig {
    fn default() -> Self {
        VmasConfig {
            substeps: 2,
            collision_force: 500.0,
            contact_margin: 1e-3,
            agents_collide: true,
            targets_collide: true,
        }
    }
}

/// `[env.agents]`: `n_h` holonomic agents (ids 0..n_h), then `n_d` differential-drive ones.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct AgentsConfig {
    /// `n_h`, holonomic agents (UAVs). Default 2.
    pub n_holonomic: u32,
    /// `n_d`, differential-drive agents (UGVs). Default 1.
    pub n_diff_drive: u32,
    /// `r_h`, radius of a holonomic agent, m. Default 0.5.
    pub radius_holonomic: f64,
    /// `r_d`, radius of a differential-drive agent, m. Default 0.5.
    pub radius_diff_drive: f64,
    /// `m`, mass of a holonomic agent, kg (under `dynamics = "vmas"` of every agent; a
    /// differential-drive agent's moment of inertia is then m r_d^2 / 2, VMAS's sphere).
    /// Default 1.
    pub mass: f64,
    /// `c_d`, linear drag coefficient, 1/s under `dynamics = "paper"` (holonomic agents
    /// only); under `"vmas"` the fraction of velocity (and angular velocity) lost once per
    /// step, by every agent, as VMAS's `World.drag`. Default 0.25.
    pub drag: f64,
    /// `u_max`: bound on each action component (force N, or v m/s and ω rad/s). Default 1.
    pub u_max: f64,
    /// RK4 substeps per step of the differential-drive pose (and of its filter's
    /// prediction). Default 5.
    pub rk4_substeps: u32,
    /// Velocity scale of holonomic agents in observations, m/s. Default 0.4, the top
    /// speed under `dynamics = "vmas"`, u_max Δt / (m c_d) (4 under `"paper"`).
    pub v_scale_holonomic: f64,
    /// Velocity scale of differential-drive agents in observations, m/s. Default 0.8, the
    /// top speed under `"vmas"`, u_max / (1 + c_d) (1, kinematic, under `"paper"`).
    pub v_scale_diff_drive: f64,
}

/// `[env.targets]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TargetsConfig {
    /// `n_t`, targets per episode. Default 3.
    pub n_targets: u32,
    /// Radius of a target disc, m (seen by the lidar). Default 0.25.
    pub radius: f64,
    /// `ρ_cov`, an agent within this distance of a target's centre covers it, m. Default 1.5.
    pub rho_cov: f64,
}

/// `[env.spawn]`: rejection sampling with minimum centre distances.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SpawnConfig {
    /// Minimum agent-agent centre distance, m. Default 3.0.
    pub min_agent_gap: f64,
    /// Minimum agent-target centre distance, m. Default 2.0 (ρ_cov + 0.5).
    pub min_agent_target_gap: f64,
    /// Minimum target-target centre distance, m. Default 1.0.
    pub min_target_gap: f64,
    /// Samples one reset may draw before it gives up with an error. Default 100000.
    pub max_attempts: u32,
}

/// `[env.sensing]`: `n_l` rays evenly over 360°, starting at angle 0 (world frame for
/// holonomic agents, relative to the heading for differential-drive ones).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SensingConfig {
    /// `n_l`, rays per agent. Default 16.
    pub n_rays: u32,
    /// `r_h^l`, max range of a holonomic agent's lidar, m. Default 3.0.
    pub range_holonomic: f64,
    /// `r_d^l`, max range of a differential-drive agent's lidar, m. Default 1.5.
    pub range_diff_drive: f64,
    /// Whether rays also hit other agents' discs. Default false (targets only).
    pub lidar_senses_agents: bool,
}

/// `[env.comm]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CommConfig {
    /// `d_c`, message length per agent. Default 16.
    pub comm_dim: u32,
    /// `r_c`, communication radius: edge (i, j) when |p_i - p_j| <= r_c, m. Default 4.5.
    pub comm_radius: f64,
    /// Whether an agent's last message c^{t-1} enters its observation (and through the
    /// GNN's node features its neighbours'). Default true (the paper). false keeps those
    /// observation entries at zero: the messages are still actions and still count in
    /// r_comm, but carry nothing, the ablation that tells what the channel is used for
    /// (tests/reproduction/paper/LOG.md, "R1 without the message channel").
    pub messages_in_observation: bool,
}

/// Which safety filter acts on the movement part of the action.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum FilterKind {
    /// The paper's one-step reachable-set check.
    Paper,
    /// skein's reciprocal braking-distance filter.
    Braking,
    /// No filter: the nominal action is executed.
    Off,
}

/// What an agent does when no candidate alpha is feasible.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum InfeasibleFallback {
    /// The control that cancels velocity fastest (holonomic: u = clip(-m v / Δt, u_max)
    /// per axis; differential drive: v = ω = 0).
    Brake,
    /// alpha = 0, as the paper's candidate set implies.
    Zero,
}

/// `[env.safety]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SafetyConfig {
    /// `"paper"`, `"braking"` or `"off"`. Default `"paper"`.
    pub filter: FilterKind,
    /// Candidate scales `A`, tried in order; strictly decreasing, each in [0, 1].
    /// Default [1.0, 0.8, 0.6, 0.4, 0.25, 0.1, 0.0].
    pub alphas: Vec<f64>,
    /// `v_max`, per-axis speed bound of a neighbour in the paper's reachable sets, m/s.
    /// Default 10.
    pub v_max: f64,
    /// `d_safe`, extra separation the filters keep, m. Default 0.05.
    pub d_safe: f64,
    /// `"brake"` or `"zero"`. Default `"brake"`.
    pub infeasible_fallback: InfeasibleFallback,
}

/// The reward ablation of the paper's eq:abl: which terms are on.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum RewardScheme {
    /// [dist]
    R1,
    /// [dist, goal]
    R2,
    /// [dist, goal, coll]
    R3,
    /// [dist, goal, coll, comm]
    R4,
}

impl RewardScheme {
    /// Which of the terms [dist, goal, coll, comm] the scheme switches on.
    pub fn mask(self) -> [bool; 4] {
        match self {
            RewardScheme::R1 => [true, false, false, false],
            RewardScheme::R2 => [true, true, false, false],
            RewardScheme::R3 => [true, true, true, false],
            RewardScheme::R4 => [true, true, true, true],
        }
    }
}

/// `[env.reward]`: r_i = w_dist r_dist + w_goal r_goal + w_coll r_coll + w_comm r_comm.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RewardConfig {
    /// `"R1"`..`"R4"`. Default `"R4"`.
    pub scheme: RewardScheme,
    /// `w_dist`. Default 1.
    pub w_dist: f64,
    /// `w_goal`. Default 1.
    pub w_goal: f64,
    /// `w_coll`. Default 1.
    pub w_coll: f64,
    /// `w_comm`. Default 0.1.
    pub w_comm: f64,
    /// `r_goal`, paid for each target an agent newly covers. Default 10.
    pub r_goal: f64,
    /// `r_coll`, paid for each other agent whose disc overlaps this one's. Default -8.
    pub r_coll: f64,
}

impl Default for EnvConfig {
    fn default() -> Self {
        EnvConfig {
            arena_size: 10.0,
            dt: 0.1,
            max_steps: 100,
            dynamics: Dynamics::Vmas,
            vmas: VmasConfig::default(),
            agents: AgentsConfig::default(),
            targets: TargetsConfig::default(),
            spawn: SpawnConfig::default(),
            sensing: SensingConfig::default(),
            comm: CommConfig::default(),
            safety: SafetyConfig::default(),
            reward: RewardConfig::default(),
        }
    }
}

impl Default for AgentsConfig {
    fn default() -> Self {
        AgentsConfig {
            n_holonomic: 2,
            n_diff_drive: 1,
            radius_holonomic: 0.5,
            radius_diff_drive: 0.5,
            mass: 1.0,
            drag: 0.25,
            u_max: 1.0,
            rk4_substeps: 5,
            v_scale_holonomic: 0.4,
            v_scale_diff_drive: 0.8,
        }
    }
}

impl Default for TargetsConfig {
    fn default() -> Self {
        TargetsConfig { n_targets: 3, radius: 0.25, rho_cov: 1.5 }
    }
}

impl Default for SpawnConfig {
    fn default() -> Self {
        SpawnConfig { min_agent_gap: 3.0, min_agent_target_gap: 2.0, min_target_gap: 1.0, max_attempts: 100_000 }
    }
}

impl Default for SensingConfig {
    fn default() -> Self {
        SensingConfig { n_rays: 16, range_holonomic: 3.0, range_diff_drive: 1.5, lidar_senses_agents: false }
    }
}

impl Default for CommConfig {
    fn default() -> Self {
        CommConfig { comm_dim: 16, comm_radius: 4.5, messages_in_observation: true }
    }
}

impl Default for SafetyConfig {
    fn default() -> Self {
        SafetyConfig {
            filter: FilterKind::Paper,
            alphas: vec![1.0, 0.8, 0.6, 0.4, 0.25, 0.1, 0.0],
            v_max: 10.0,
            d_safe: 0.05,
            infeasible_fallback: InfeasibleFallback::Brake,
        }
    }
}

impl Default for RewardConfig {
    fn default() -> Self {
        RewardConfig {
            scheme: RewardScheme::R4,
            w_dist: 1.0,
            w_goal: 1.0,
            w_coll: 1.0,
            w_comm: 0.1,
            r_goal: 10.0,
            r_coll: -8.0,
        }
    }
}

/// Most agents and targets one env may hold (the adjacency and the step's scratch
/// space are sized by them).
pub const MAX_AGENTS: u32 = 64;
/// Most targets one env may hold.
pub const MAX_TARGETS: u32 = 1024;
/// Most rays and message entries per agent.
pub const MAX_RAYS_OR_COMM: u32 = 4096;

/// Collects refusals with their paths (`prefix` + field), for every config section.
pub struct FieldChecker {
    prefix: &'static str,
    errors: Vec<ConfigError>,
}

impl FieldChecker {
    /// Field paths start with `prefix`, e.g. `"env."`.
    pub fn new(prefix: &'static str) -> Self {
        FieldChecker { prefix, errors: Vec::new() }
    }

    /// The refusals collected.
    pub fn into_errors(self) -> Vec<ConfigError> {
        self.errors
    }

    /// Refuses `field` = `value` for breaking `rule`.
    pub fn fail(&mut self, field: &str, value: impl fmt::Display, rule: impl Into<String>) {
        self.errors.push(ConfigError {
            path: format!("{}{}", self.prefix, field),
            value: value.to_string(),
            rule: rule.into(),
        });
    }
    /// A finite number > 0.
    pub fn positive(&mut self, field: &str, v: f64) {
        if !(v.is_finite() && v > 0.0) {
            self.fail(field, v, "must be a finite number > 0");
        }
    }
    /// A finite number >= 0.
    pub fn non_negative(&mut self, field: &str, v: f64) {
        if !(v.is_finite() && v >= 0.0) {
            self.fail(field, v, "must be a finite number >= 0");
        }
    }
    /// A finite number.
    pub fn finite(&mut self, field: &str, v: f64) {
        if !v.is_finite() {
            self.fail(field, v, "must be a finite number");
        }
    }
    /// A count within [min, max].
    pub fn count<T: PartialOrd + fmt::Display>(&mut self, field: &str, v: T, min: T, max: T) {
        if v < min {
            self.fail(field, v, format!("must be >= {min}"));
        } else if v > max {
            self.fail(field, v, format!("must be <= {max}"));
        }
    }
}

impl EnvConfig {
    /// Checks every value; `prefix` is prepended to field paths (`"env."` when the env
    /// config sits under `[env]`). Spawning is probed too: a config whose gaps cannot be
    /// met in the arena is refused here rather than failing at the first reset.
    pub fn validate(&self, prefix: &'static str) -> Result<(), ConfigErrors> {
        let mut c = FieldChecker::new(prefix);
        c.positive("arena_size", self.arena_size);
        c.positive("dt", self.dt);
        c.count("max_steps", self.max_steps, 1, u32::MAX);

        let a = &self.agents;
        c.count("agents.n_holonomic", a.n_holonomic, 0, MAX_AGENTS);
        c.count("agents.n_diff_drive", a.n_diff_drive, 0, MAX_AGENTS);
        let n_agents = a.n_holonomic.saturating_add(a.n_diff_drive);
        if n_agents == 0 {
            c.fail("agents", "n_holonomic + n_diff_drive = 0", "must be >= 1 agent in all");
        } else if n_agents > MAX_AGENTS {
            c.fail(
                "agents",
                format!("n_holonomic + n_diff_drive = {n_agents}"),
                format!("must be <= {MAX_AGENTS} agents in all"),
            );
        }
        c.positive("agents.radius_holonomic", a.radius_holonomic);
        c.positive("agents.radius_diff_drive", a.radius_diff_drive);
        c.positive("agents.mass", a.mass);
        c.non_negative("agents.drag", a.drag);
        c.positive("agents.u_max", a.u_max);
        c.count("agents.rk4_substeps", a.rk4_substeps, 1, 1000);
        c.positive("agents.v_scale_holonomic", a.v_scale_holonomic);
        c.positive("agents.v_scale_diff_drive", a.v_scale_diff_drive);
        let v = &self.vmas;
        c.count("vmas.substeps", v.substeps, 1, 1000);
        c.non_negative("vmas.collision_force", v.collision_force);
        c.positive("vmas.contact_margin", v.contact_margin);
        if self.dynamics == Dynamics::Vmas && a.drag.is_finite() && a.drag >= 1.0 {
            c.fail(
                "agents.drag",
                a.drag,
                "must be < 1 under dynamics = \"vmas\" (the fraction of velocity lost per step)",
            );
        } else if self.dynamics == Dynamics::Paper
            && a.drag.is_finite()
            && self.dt.is_finite()
            && a.drag * self.dt >= 1.0
        {
            c.fail(
                "agents.drag",
                a.drag,
                format!("must be < 1 / dt = {} so that drag never reverses a velocity", 1.0 / self.dt),
            );
        }

        let t = &self.targets;
        c.count("targets.n_targets", t.n_targets, 1, MAX_TARGETS);
        c.positive("targets.radius", t.radius);
        c.positive("targets.rho_cov", t.rho_cov);

        let s = &self.spawn;
        c.non_negative("spawn.min_agent_gap", s.min_agent_gap);
        c.non_negative("spawn.min_agent_target_gap", s.min_agent_target_gap);
        c.non_negative("spawn.min_target_gap", s.min_target_gap);
        c.count("spawn.max_attempts", s.max_attempts, 1, u32::MAX);

        let l = &self.sensing;
        c.count("sensing.n_rays", l.n_rays, 1, MAX_RAYS_OR_COMM);
        c.positive("sensing.range_holonomic", l.range_holonomic);
        c.positive("sensing.range_diff_drive", l.range_diff_drive);

        c.count("comm.comm_dim", self.comm.comm_dim, 1, MAX_RAYS_OR_COMM);
        c.non_negative("comm.comm_radius", self.comm.comm_radius);

        let f = &self.safety;
        if f.alphas.is_empty() {
            c.fail("safety.alphas", "[]", "must hold at least one scale");
        } else {
            let shown = format!("{:?}", f.alphas);
            if f.alphas.iter().any(|x| !(x.is_finite() && (0.0..=1.0).contains(x))) {
                c.fail("safety.alphas", &shown, "every scale must lie in [0, 1]");
            } else if f.alphas.windows(2).any(|w| w[0] <= w[1]) {
                c.fail("safety.alphas", &shown, "must be sorted strictly decreasing, e.g. [1.0, 0.5, 0.0]");
            }
        }
        c.non_negative("safety.v_max", f.v_max);
        c.non_negative("safety.d_safe", f.d_safe);

        let r = &self.reward;
        c.finite("reward.w_dist", r.w_dist);
        c.finite("reward.w_goal", r.w_goal);
        c.finite("reward.w_coll", r.w_coll);
        c.finite("reward.w_comm", r.w_comm);
        c.finite("reward.r_goal", r.r_goal);
        c.finite("reward.r_coll", r.r_coll);

        if !c.errors.is_empty() {
            return Err(ConfigErrors(c.errors));
        }

        if f.filter == FilterKind::Braking {
            self.check_braking(&mut c);
        }

        // Geometry: every body must fit in the arena, and the gaps must be satisfiable.
        let half = self.arena_size / 2.0;
        for (field, radius, present) in [
            ("agents.radius_holonomic", a.radius_holonomic, a.n_holonomic > 0),
            ("agents.radius_diff_drive", a.radius_diff_drive, a.n_diff_drive > 0),
            ("targets.radius", t.radius, true),
        ] {
            if present && radius >= half {
                c.fail(field, radius, format!("must be < arena_size / 2 = {half} so the body fits in the arena"));
            }
        }
        if c.errors.is_empty()
            && let Err(e) = crate::spawn::probe(self)
        {
            c.fail("spawn", "(the gaps above)", e.to_string());
        }
        if c.errors.is_empty() { Ok(()) } else { Err(ConfigErrors(c.errors)) }
    }

    /// Number of agents, `n_h + n_d`.
    pub fn n_agents(&self) -> usize {
        (self.agents.n_holonomic + self.agents.n_diff_drive) as usize
    }

    /// The largest r_i + r_j over the pairs of agents this config has, m (`None` with
    /// fewer than two agents).
    pub fn max_pair_radius(&self) -> Option<f64> {
        let a = &self.agents;
        let (h, d) = (a.n_holonomic, a.n_diff_drive);
        [
            (h >= 2, 2.0 * a.radius_holonomic),
            (h >= 1 && d >= 1, a.radius_holonomic + a.radius_diff_drive),
            (d >= 2, 2.0 * a.radius_diff_drive),
        ]
        .into_iter()
        .filter(|(present, _)| *present)
        .map(|(_, r)| r)
        .reduce(f64::max)
    }

    /// What the braking filter's guarantee needs of the geometry (ENVIRONMENT.md,
    /// "braking"): room within r_c to stop, a diff-drive step within half of it, and
    /// spawn gaps that start every pair with a non-negative braking margin.
    fn check_braking(&self, c: &mut FieldChecker) {
        let Some(pair) = self.max_pair_radius() else { return };
        let f = &self.safety;
        let room = self.comm.comm_radius - pair - f.d_safe;
        if room <= 0.0 {
            c.fail(
                "comm.comm_radius",
                self.comm.comm_radius,
                format!(
                    "the braking filter needs r_c > (r_i + r_j) + d_safe = {} (room to stop within range)",
                    pair + f.d_safe
                ),
            );
            return;
        }
        let filter = crate::env::Params::new(self).filter;
        let reach = crate::safety_filter::diff_drive_reach(&filter);
        if self.agents.n_diff_drive > 0 && reach > room / 2.0 {
            let what = match self.dynamics {
                Dynamics::Paper => "step u_max dt",
                Dynamics::Vmas => "step plus stopping distance at its top speed u_max / (1 - c_d)",
            };
            c.fail(
                "agents.u_max",
                self.agents.u_max,
                format!(
                    "the braking filter needs a diff-drive {what} = {reach} <= (r_c - (r_i + r_j) - d_safe) / 2 = {}",
                    room / 2.0
                ),
            );
        }
        // Contact forces are what no filter predicts: under "vmas" a target must be
        // acquired before an agent can touch it (one step moves a centre at most
        // max(v*, u_max / (1 - c_d)) Δt).
        if self.dynamics == Dynamics::Vmas && self.vmas.targets_collide {
            let a = &self.agents;
            let radius = [(a.n_holonomic > 0, a.radius_holonomic), (a.n_diff_drive > 0, a.radius_diff_drive)]
                .into_iter()
                .filter(|(present, _)| *present)
                .map(|(_, r)| r)
                .fold(0.0, f64::max);
            let speed = filter.speed_bound.max(filter.world.diff_drive_max_speed(a.u_max));
            let need = radius + self.targets.radius + speed * self.dt;
            if self.targets.rho_cov < need {
                c.fail(
                    "targets.rho_cov",
                    self.targets.rho_cov,
                    format!(
                        "the braking filter under dynamics = \"vmas\" with vmas.targets_collide needs rho_cov >= r + r_target + one step's reach = {need} (a target touched before it is acquired pushes the agent where no filter predicts); or set vmas.targets_collide = false"
                    ),
                );
            }
        }
        if self.spawn.min_agent_gap < pair + f.d_safe {
            c.fail(
                "spawn.min_agent_gap",
                self.spawn.min_agent_gap,
                format!(
                    "the braking filter needs agents to spawn at least (r_i + r_j) + d_safe = {} apart",
                    pair + f.d_safe
                ),
            );
        }
    }
}
