//! Equations of motion under `dynamics = "paper"`: the holonomic point mass
//! (eq:holo_dynamics), the unicycle under RK4, and the walls; the brake of both rules
//! (`dynamics = "vmas"` steps through `crate::vmas_world`).

use crate::agent::Vec2;
use crate::config::Dynamics;
use std::f64::consts::PI;

/// Constants of the holonomic model.
#[derive(Debug, Clone, Copy)]
pub struct HolonomicModel {
    /// Mass `m`, kg.
    pub mass: f64,
    /// Drag `c_d`, 1/s.
    pub drag: f64,
    /// Step `Δt`, s.
    pub dt: f64,
    /// Which equations of motion (the brake's gain depends on them).
    pub dynamics: Dynamics,
}

impl HolonomicModel {
    /// One step of eq:holo_dynamics under force `u` (N): returns (p', v') with
    /// p' = p + v Δt; v' = v + (u/m - c_d v) Δt (before the walls).
    /// A non-finite force (NaN, infinity) is taken as zero, as the env takes a non-finite
    /// action (and counts it); a finite `u` is used as given (the env clips it to u_max).
    #[inline]
    pub fn step(&self, p: Vec2, v: Vec2, u: Vec2) -> (Vec2, Vec2) {
        let u = if u.x.is_finite() && u.y.is_finite() { u } else { Vec2::zeros() };
        (p + v * self.dt, v + (u / self.mass - v * self.drag) * self.dt)
    }

    /// The force within [-u_max, u_max] per axis that cancels velocity fastest: exactly
    /// v' = 0 where that is reachable, else full force against each axis. (ENVIRONMENT.md
    /// writes clip(-m v / Δt); this form also cancels the drag term, so a brake that is
    /// not saturated stops the agent exactly.)
    #[inline]
    pub fn brake(&self, v: Vec2, u_max: f64) -> Vec2 {
        // "vmas": v' = v (1 - c_d) + u/m Δt over the S sub-steps together.
        let gain = match self.dynamics {
            Dynamics::Paper => self.mass * (1.0 / self.dt - self.drag),
            Dynamics::Vmas => self.mass * (1.0 - self.drag) / self.dt,
        };
        (-v * gain).map(|x| x.clamp(-u_max, u_max))
    }
}

/// Wraps an angle to (-π, π].
#[inline]
pub fn wrap_angle(a: f64) -> f64 {
    let mut a = a % (2.0 * PI);
    if a <= -PI {
        a += 2.0 * PI;
    } else if a > PI {
        a -= 2.0 * PI;
    }
    a
}

/// Integrates the unicycle p_dot = v (cos θ, sin θ), θ_dot = ω with (v, ω) held, by
/// `substeps` classical RK4 steps over `dt`. Calls `at(k, p_k)` with the position after
/// each substep k = 1..=substeps and returns (p', θ') with θ' wrapped.
///
/// RK4 on this system needs cos/sin at θ, θ + hω/2 and θ + hω per substep; they are
/// advanced by rotation so that one substep costs no trigonometric call.
#[inline]
pub fn unicycle_rk4(
    p: Vec2,
    theta: f64,
    v: f64,
    omega: f64,
    dt: f64,
    substeps: u32,
    mut at: impl FnMut(u32, Vec2),
) -> (Vec2, f64) {
    let h = dt / substeps as f64;
    let (s_half, c_half) = (0.5 * h * omega).sin_cos();
    let (mut s, mut c) = theta.sin_cos();
    let mut q = p;
    for k in 1..=substeps {
        // k1 at θ, k2 = k3 at θ + hω/2, k4 at θ + hω.
        let (cm, sm) = (c * c_half - s * s_half, s * c_half + c * s_half);
        let (ce, se) = (cm * c_half - sm * s_half, sm * c_half + cm * s_half);
        q += Vec2::new(c + 4.0 * cm + ce, s + 4.0 * sm + se) * (h * v / 6.0);
        (c, s) = (ce, se);
        at(k, q);
    }
    (q, wrap_angle(theta + omega * dt))
}

/// Keeps a centre within [-half + r, half - r]^2 and zeroes the velocity component that
/// points out of the square where it touches a wall (touching includes resting on it). Returns whether it clamped.
#[inline]
pub fn clamp_to_walls(p: &mut Vec2, v: &mut Vec2, half: f64, radius: f64) -> bool {
    let lim = half - radius;
    let mut hit = false;
    for a in 0..2 {
        if p[a] >= lim {
            p[a] = lim;
            v[a] = v[a].min(0.0);
            hit = true;
        } else if p[a] <= -lim {
            p[a] = -lim;
            v[a] = v[a].max(0.0);
            hit = true;
        }
    }
    hit
}
