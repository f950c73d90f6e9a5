//! The frames of `skein deploy` over Zenoh, little-endian, each checked on arrival:
//! what a robot senses (world -> agent `sensor/<i>`), what it tells the agents within
//! r_c (agent -> agents `beacon/<i>`: the same content), and the movement its own
//! safety filter chose (agent -> world `command/<i>`).

use sim::safety_filter::FilterOutcome;
use sim::{AgentKind, AgentState, Vec2};

/// First bytes of every deploy frame ("SKDP").
pub const MAGIC: u32 = 0x534b_4450;
const KIND_OBSERVED: u8 = 1;
const KIND_COMMAND: u8 = 2;

/// An agent's observation row and state at step `step` of scene `scene`: its sensors'
/// reading (from the world), or what it sends the agents within r_c (a beacon).
#[derive(Debug, Clone, PartialEq)]
pub struct Observed {
    pub scene: u32,
    pub step: u32,
    pub agent: u32,
    /// The observation row (`obs_dim` values, the sim's layout: lidar, own last message,
    /// velocity / v_scale, and for differential drive cos θ, sin θ, ω).
    pub obs: Vec<f32>,
    /// Position, velocity, heading (world frame, m, m/s, rad): a robot's localisation.
    pub state: AgentState,
}

/// The action agent `agent` took at step `step` of scene `scene`: the policy's entries
/// (movement in [-1, 1], message) and its own filter's outcome (the movement executed).
#[derive(Debug, Clone, PartialEq)]
pub struct Command {
    pub scene: u32,
    pub step: u32,
    pub agent: u32,
    pub action: Vec<f32>,
    pub outcome: FilterOutcome,
}

struct Writer(Vec<u8>);

impl Writer {
    fn new(kind: u8, session: u64, scene: u32, step: u32, agent: u32) -> Self {
        let mut w = Writer(Vec::with_capacity(256));
        w.0.extend_from_slice(&MAGIC.to_le_bytes());
        w.0.push(kind);
        w.0.extend_from_slice(&session.to_le_bytes());
        for x in [scene, step, agent] {
            w.0.extend_from_slice(&x.to_le_bytes());
        }
        w
    }
    fn f64s(&mut self, xs: &[f64]) {
        for x in xs {
            self.0.extend_from_slice(&x.to_le_bytes());
        }
    }
    fn f32s(&mut self, xs: &[f32]) {
        self.0.extend_from_slice(&(xs.len() as u32).to_le_bytes());
        for x in xs {
            self.0.extend_from_slice(&x.to_le_bytes());
        }
    }
}

struct Reader<'a>(&'a [u8]);

impl Reader<'_> {
    fn take(&mut self, n: usize) -> Result<&[u8], String> {
        if self.0.len() < n {
            return Err(format!("a frame cut short ({} bytes missing)", n - self.0.len()));
        }
        let (a, b) = self.0.split_at(n);
        self.0 = b;
        Ok(a)
    }
    fn u32(&mut self) -> Result<u32, String> {
        Ok(u32::from_le_bytes(self.take(4)?.try_into().unwrap()))
    }
    fn f64(&mut self) -> Result<f64, String> {
        Ok(f64::from_le_bytes(self.take(8)?.try_into().unwrap()))
    }
    fn f32s(&mut self, expected: usize) -> Result<Vec<f32>, String> {
        let n = self.u32()? as usize;
        if n != expected {
            return Err(format!("{n} values where this team's layout has {expected}"));
        }
        let b = self.take(4 * n)?;
        Ok(b.chunks_exact(4).map(|c| f32::from_le_bytes(c.try_into().unwrap())).collect())
    }
}

/// Reads a frame's header: (scene, step, agent) of a frame of `kind` of `session`.
fn header(r: &mut Reader<'_>, kind: u8, session: u64) -> Result<(u32, u32, u32), String> {
    if r.u32()? != MAGIC {
        return Err("not a skein deploy frame (bad magic)".into());
    }
    let k = r.take(1)?[0];
    if k != kind {
        return Err(format!("a frame of kind {k} where kind {kind} was expected"));
    }
    let s = u64::from_le_bytes(r.take(8)?.try_into().unwrap());
    if s != session {
        return Err(format!("a frame of another deployment (session {s:016x}, this one {session:016x})"));
    }
    Ok((r.u32()?, r.u32()?, r.u32()?))
}

fn finish<T>(r: &Reader<'_>, t: T) -> Result<T, String> {
    if r.0.is_empty() { Ok(t) } else { Err(format!("{} bytes past the frame's end", r.0.len())) }
}

impl Observed {
    /// The frame of deployment `session`.
    pub fn encode(&self, session: u64) -> Vec<u8> {
        let mut w = Writer::new(KIND_OBSERVED, session, self.scene, self.step, self.agent);
        w.f32s(&self.obs);
        let s = &self.state;
        w.0.push(s.kind.code());
        w.f64s(&[s.radius, s.pos.x, s.pos.y, s.vel.x, s.vel.y, s.heading, s.speed, s.omega]);
        w.0
    }

    /// Reads a frame of deployment `session` for a team of `n_agents` whose rows hold
    /// `obs_dim` values; refuses anything else, saying what.
    pub fn decode(b: &[u8], session: u64, n_agents: usize, obs_dim: usize) -> Result<Self, String> {
        let mut r = Reader(b);
        let (scene, step, agent) = header(&mut r, KIND_OBSERVED, session)?;
        if agent as usize >= n_agents {
            return Err(format!("agent {agent} in a team of {n_agents}"));
        }
        let obs = r.f32s(obs_dim)?;
        let kind = match r.take(1)?[0] {
            0 => AgentKind::Holonomic,
            1 => AgentKind::DiffDrive,
            k => return Err(format!("agent kind {k} (0 holonomic, 1 differential drive)")),
        };
        let mut x = [0f64; 8];
        for v in &mut x {
            *v = r.f64()?;
        }
        if x.iter().any(|v| !v.is_finite()) || obs.iter().any(|v| !v.is_finite()) {
            return Err("a non-finite state or observation".into());
        }
        let state = AgentState {
            kind,
            radius: x[0],
            pos: Vec2::new(x[1], x[2]),
            vel: Vec2::new(x[3], x[4]),
            heading: x[5],
            speed: x[6],
            omega: x[7],
        };
        finish(&r, Observed { scene, step, agent, obs, state })
    }
}

impl Command {
    /// The frame of deployment `session`.
    pub fn encode(&self, session: u64) -> Vec<u8> {
        let mut w = Writer::new(KIND_COMMAND, session, self.scene, self.step, self.agent);
        w.f32s(&self.action);
        let o = &self.outcome;
        w.f64s(&[o.u.x, o.u.y, o.alpha]);
        w.0.push(o.infeasible as u8);
        w.0
    }

    /// Reads a frame of deployment `session` for a team of `n_agents` acting with
    /// `act_dim` entries each.
    pub fn decode(b: &[u8], session: u64, n_agents: usize, act_dim: usize) -> Result<Self, String> {
        let mut r = Reader(b);
        let (scene, step, agent) = header(&mut r, KIND_COMMAND, session)?;
        if agent as usize >= n_agents {
            return Err(format!("agent {agent} in a team of {n_agents}"));
        }
        let action = r.f32s(act_dim)?;
        let (ux, uy, alpha) = (r.f64()?, r.f64()?, r.f64()?);
        if ![ux, uy, alpha].iter().all(|v| v.is_finite()) || !(0.0..=1.0).contains(&alpha) {
            return Err(format!("a filtered movement ({ux}, {uy}) with alpha {alpha}"));
        }
        let infeasible = match r.take(1)?[0] {
            0 => false,
            1 => true,
            f => return Err(format!("infeasible flag {f}")),
        };
        finish(
            &r,
            Command { scene, step, agent, action, outcome: FilterOutcome { u: Vec2::new(ux, uy), alpha, infeasible } },
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn observed() -> Observed {
        let mut state = AgentState::at_rest(AgentKind::DiffDrive, 0.3, Vec2::new(1.5, -2.25), 0.7);
        state.vel = Vec2::new(0.1, -0.2);
        state.omega = 0.05;
        Observed { scene: 3, step: 41, agent: 2, obs: vec![0.5, -1.0, 0.25], state }
    }

    /// Frames come back as they went, bit for bit.
    #[test]
    fn frames_round_trip() {
        let o = observed();
        assert_eq!(Observed::decode(&o.encode(9), 9, 3, 3).unwrap(), o);
        let c = Command {
            scene: 1,
            step: 2,
            agent: 0,
            action: vec![0.1, -0.9, 0.3],
            outcome: FilterOutcome { u: Vec2::new(0.4, -0.25), alpha: 0.6, infeasible: false },
        };
        assert_eq!(Command::decode(&c.encode(9), 9, 3, 3).unwrap(), c);
    }

    /// Another deployment's, another layout's, a cut or a padded frame is refused,
    /// saying which.
    #[test]
    fn foreign_or_broken_frames_are_refused() {
        let b = observed().encode(9);
        assert!(Observed::decode(&b, 8, 3, 3).unwrap_err().contains("another deployment"));
        assert!(Observed::decode(&b, 9, 3, 4).unwrap_err().contains("4"));
        assert!(Observed::decode(&b, 9, 2, 3).unwrap_err().contains("agent 2 in a team of 2"));
        assert!(Observed::decode(&b[..b.len() - 1], 9, 3, 3).unwrap_err().contains("cut short"));
        let mut long = b.clone();
        long.push(0);
        assert!(Observed::decode(&long, 9, 3, 3).unwrap_err().contains("past the frame's end"));
        assert!(Command::decode(&b, 9, 3, 3).unwrap_err().contains("kind"));
    }
}
