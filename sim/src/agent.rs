//! One agent's state (the paper's eq:agent_state).

use nalgebra::Vector2;
use serde::{Deserialize, Serialize};

/// A 2-D vector in metres (positions) or m/s (velocities), world frame.
pub type Vec2 = Vector2<f64>;

/// An agent's dynamic model.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum AgentKind {
    /// A UAV: point mass with drag, force control [f_x, f_y].
    Holonomic,
    /// A UGV: kinematic unicycle, control [v, ω].
    DiffDrive,
}

impl AgentKind {
    /// Both types, in the order of every per-type array (`[holonomic, diff drive]`): the
    /// policy's heads, entropies, per-type returns.
    pub const ALL: [AgentKind; 2] = [AgentKind::Holonomic, AgentKind::DiffDrive];

    /// Its index in a per-type array.
    pub const fn index(self) -> usize {
        self as usize
    }

    /// The code written into the `agent_type` buffer: 0 holonomic, 1 differential drive.
    pub fn code(self) -> u8 {
        match self {
            AgentKind::Holonomic => 0,
            AgentKind::DiffDrive => 1,
        }
    }
}

/// State of one agent. Holonomic: x = [p, v]; differential drive: x = [p, θ, v, ω].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AgentState {
    /// Dynamic model.
    pub kind: AgentKind,
    /// Body radius `r_h` or `r_d`, m.
    pub radius: f64,
    /// Position `p`, m.
    pub pos: Vec2,
    /// World-frame velocity, m/s (differential drive: v (cos θ, sin θ)).
    pub vel: Vec2,
    /// Heading θ in (-π, π], rad (0 for holonomic agents).
    pub heading: f64,
    /// Differential drive: linear speed v held over the last step, m/s.
    pub speed: f64,
    /// Differential drive: angular speed ω held over the last step, rad/s.
    pub omega: f64,
}

impl AgentState {
    /// An agent at rest at `pos` with heading `heading`.
    pub fn at_rest(kind: AgentKind, radius: f64, pos: Vec2, heading: f64) -> Self {
        AgentState { kind, radius, pos, vel: Vec2::zeros(), heading, speed: 0.0, omega: 0.0 }
    }
}
