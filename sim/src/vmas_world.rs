//! VMAS 1.5.2's world step, for `env.dynamics = "vmas"`: what the paper's experiments
//! ran ("a custom environment built on the VMAS simulator"). Each rule names the VMAS
//! source it follows (`vmas/simulator/core.py`, `vmas/simulator/dynamics/`), and the
//! arithmetic is written in VMAS's order, so that a float64 VMAS run and this one agree
//! to rounding (`tests/tests/vmas_traces.rs` compares them on VMAS's own traces).
//!
//! One env step under movements u:
//! 1. each agent's dynamics sets a force and torque once (`Holonomic.process_action`:
//!    F = u; `DiffDrive.process_action`: Δ = one RK4 step over Δt of
//!    (v cos θ, v sin θ, ω), F = m (Δ_xy - v_cur Δt) / Δt^2, τ = I (Δ_θ - ω_cur Δt) / Δt^2,
//!    I = m r^2 / 2);
//! 2. `World.step`: S = `substeps` sub-steps of Δt/S, each adding to the action forces
//!    the contact forces of every colliding pair at the sub-step's positions
//!    (`_get_constraint_forces`), then integrating every agent (`_integrate_state`):
//!    on sub-step 0 only v <- v (1 - c_d) and ω <- ω (1 - c_d); then v <- v + F/m Δt/S,
//!    p <- p + v Δt/S with each coordinate of the centre clamped to [-d/2, d/2] (the
//!    velocity kept), ω <- ω + τ/I Δt/S, θ <- θ + ω Δt/S.
//!
//! The safety filters predict an agent's own step with [`VmasWorld::predict`], the same
//! rule without contact forces (contacts need another agent's action, which a filter
//! does not know; a filter that keeps agents apart never meets one).

use crate::agent::{AgentKind, AgentState, Vec2};
use crate::config::EnvConfig;
use crate::dynamics::wrap_angle;
use crate::spawn::Target;

/// A force (N, world frame) and a torque (N m) on one agent over a step.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Wrench {
    /// Force, N.
    pub force: Vec2,
    /// Torque about the vertical axis, N m.
    pub torque: f64,
}

/// The constants of VMAS's `World` that one env's step needs.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct VmasWorld {
    /// `dt`, s.
    pub dt: f64,
    /// `substeps` S.
    pub substeps: u32,
    /// `drag` c_d: fraction of velocity lost once per step.
    pub drag: f64,
    /// Mass of every agent, kg.
    pub mass: f64,
    /// `x_semidim = y_semidim` = d/2: the bound of each coordinate of a centre, m.
    pub semidim: f64,
    /// `collision_force`, N per m of penetration.
    pub collision_force: f64,
    /// `contact_margin` k, m.
    pub contact_margin: f64,
    /// Whether agent pairs collide.
    pub agents_collide: bool,
    /// Whether agents collide with unacquired targets.
    pub targets_collide: bool,
}

impl VmasWorld {
    /// The world of `cfg` (`[env]`, `[env.agents]`, `[env.vmas]`).
    pub fn new(cfg: &EnvConfig) -> Self {
        let v = &cfg.vmas;
        VmasWorld {
            dt: cfg.dt,
            substeps: v.substeps,
            drag: cfg.agents.drag,
            mass: cfg.agents.mass,
            semidim: cfg.arena_size / 2.0,
            collision_force: v.collision_force,
            contact_margin: v.contact_margin,
            agents_collide: v.agents_collide,
            targets_collide: v.targets_collide,
        }
    }

    /// `World._sub_dt` = Δt / S, s.
    #[inline]
    pub fn sub_dt(&self) -> f64 {
        self.dt / self.substeps as f64
    }

    /// A sphere's moment of inertia m r^2 / 2 (`Sphere.moment_of_inertia`), kg m^2.
    #[inline]
    fn inertia(&self, radius: f64) -> f64 {
        (1.0 / 2.0) * self.mass * (radius * radius)
    }

    /// The force and torque agent `a`'s dynamics sets for one step under movement `u`
    /// (holonomic: force (N); differential drive: (v, ω) commanded). A non-finite `u` is
    /// taken as zero, as the env takes a non-finite action.
    pub fn action_wrench(&self, a: &AgentState, u: Vec2) -> Wrench {
        let u = if u.x.is_finite() && u.y.is_finite() { u } else { Vec2::zeros() };
        match a.kind {
            AgentKind::Holonomic => Wrench { force: u, torque: 0.0 },
            AgentKind::DiffDrive => {
                // `DiffDrive.runge_kutta`: k_i = f(state + Δt k_{i-1} / 2), f depends on θ only.
                let (v, w, dt) = (u.x, u.y, self.dt);
                let f = |theta: f64| {
                    let (s, c) = theta.sin_cos();
                    [v * c, v * s, w]
                };
                let k1 = f(a.heading);
                let k2 = f(a.heading + dt * k1[2] / 2.0);
                let k3 = f(a.heading + dt * k2[2] / 2.0);
                let k4 = f(a.heading + dt * k3[2]);
                let delta: [f64; 3] = std::array::from_fn(|i| (dt / 6.0) * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i]));
                let dt2 = dt * dt;
                let accel = Vec2::new((delta[0] - a.vel.x * dt) / dt2, (delta[1] - a.vel.y * dt) / dt2);
                let angular = (delta[2] - a.omega * dt) / dt2;
                Wrench { force: accel * self.mass, torque: self.inertia(a.radius) * angular }
            }
        }
    }

    /// The contact force on a sphere at `pa` from one at `pb`, their radii summing to
    /// `d_min` (`World._get_constraint_forces`): collision_force (p_a - p_b) / d times the
    /// softened penetration k ln(1 + e^((d_min - d) / k)), zero when d > d_min or
    /// d < 1e-6. The other sphere gets the opposite.
    #[inline]
    pub fn contact_force(&self, pa: Vec2, pb: Vec2, d_min: f64) -> Vec2 {
        let delta = pa - pb;
        let d = delta.norm();
        if d > d_min || d < 1e-6 {
            return Vec2::zeros();
        }
        let k = self.contact_margin;
        // torch.logaddexp(0, x) = max(0, x) + log1p(exp(-|x|)).
        let x = (d_min - d) / k;
        let penetration = (x.max(0.0) + (-x.abs()).exp().ln_1p()) * k;
        delta * self.collision_force / d * penetration
    }

    /// One sub-step of `_integrate_state` for agent `a` under the total `w` (sub-step
    /// `substep` of the step: drag on the first).
    #[inline]
    fn integrate(&self, a: &mut AgentState, w: Wrench, substep: u32) {
        let h = self.sub_dt();
        if substep == 0 {
            a.vel *= 1.0 - self.drag;
        }
        a.vel += w.force / self.mass * h;
        let p = a.pos + a.vel * h;
        a.pos = p.map(|x| x.clamp(-self.semidim, self.semidim));
        if a.kind == AgentKind::DiffDrive {
            if substep == 0 {
                a.omega *= 1.0 - self.drag;
            }
            a.omega += w.torque / self.inertia(a.radius) * h;
            a.heading += a.omega * h;
        }
    }

    /// Agent `a` after one step under its action's `w` alone, with no contact force (the
    /// filters' prediction); calls `at(k, p_k)` with the centre after each sub-step
    /// k = 1..=S. The heading of the result is wrapped to (-π, π].
    pub fn predict(&self, a: &AgentState, w: Wrench, mut at: impl FnMut(u32, Vec2)) -> AgentState {
        let mut next = a.clone();
        for s in 0..self.substeps {
            self.integrate(&mut next, w, s);
            at(s + 1, next.pos);
        }
        next.heading = wrap_angle(next.heading);
        next
    }

    /// One step of every agent of an env: `action[i]` is agent i's wrench from
    /// [`Self::action_wrench`]; `total` (as long as `agents`) is scratch space. Contacts
    /// with the unacquired `targets` (discs of `target_radius`, immovable) come first, in
    /// target order, then agent pairs (i, j), i < j: VMAS's order of `World.entities`
    /// (landmarks, then agents), so that forces add up in the same order.
    pub fn step(
        &self,
        agents: &mut [AgentState],
        action: &[Wrench],
        total: &mut [Wrench],
        targets: &[Target],
        target_radius: f64,
    ) {
        let n = agents.len();
        for s in 0..self.substeps {
            total.copy_from_slice(action);
            if self.targets_collide {
                for t in targets.iter().filter(|t| !t.acquired) {
                    for (a, w) in agents.iter().zip(total.iter_mut()) {
                        w.force += self.contact_force(a.pos, t.pos, a.radius + target_radius);
                    }
                }
            }
            if self.agents_collide {
                for i in 0..n {
                    for j in i + 1..n {
                        let (a, b) = (&agents[i], &agents[j]);
                        let f = self.contact_force(a.pos, b.pos, a.radius + b.radius);
                        total[i].force += f;
                        total[j].force -= f;
                    }
                }
            }
            for (a, w) in agents.iter_mut().zip(total.iter()) {
                self.integrate(a, *w, s);
            }
        }
        for a in agents.iter_mut() {
            a.heading = wrap_angle(a.heading);
        }
    }

    /// The most a differential-drive agent's centre can move in one step beyond where
    /// zero command would take it, m: the command's part of the displacement is
    /// Δ_xy (S + 1) / (2 S), and |Δ_xy| <= |v| Δt <= u_max Δt (RK4's Δ averages unit
    /// vectors).
    pub fn diff_drive_command_reach(&self, u_max: f64) -> f64 {
        let s = self.substeps as f64;
        u_max * self.dt * (s + 1.0) / (2.0 * s)
    }

    /// The most a holonomic agent's centre can move in one step beyond where zero force
    /// would take it, per unit of acceleration bound `a_max` (m/s^2): a_max Δt^2 (S + 1) / (2 S).
    pub fn holonomic_force_reach(&self, a_max: f64) -> f64 {
        let s = self.substeps as f64;
        a_max * self.dt * self.dt * (s + 1.0) / (2.0 * s)
    }

    /// A bound on how far a differential-drive agent moving at `speed` can still travel
    /// from its current centre when it commands (v, ω) = 0 from now on, m. Under zero
    /// command its sub-step velocities are v (1 - c_d - k/S), k = 1..=S, and the step
    /// ends at -c_d v: each step moves at most β |v| Δt, β = max(|1 - c_d - 1/S|, c_d),
    /// and the speed shrinks by c_d per step, so the sum is β |v| Δt / (1 - c_d).
    pub fn diff_drive_stopping_distance(&self, speed: f64) -> f64 {
        let s = self.substeps as f64;
        let beta = (1.0 - self.drag - 1.0 / s).abs().max(self.drag);
        beta * speed * self.dt / (1.0 - self.drag)
    }

    /// The highest speed a differential-drive agent reaches under commands |v| <= u_max:
    /// the step ends at Δ/Δt - c_d v, so speeds stay within u_max / (1 - c_d) from rest.
    pub fn diff_drive_max_speed(&self, u_max: f64) -> f64 {
        u_max / (1.0 - self.drag)
    }
}
