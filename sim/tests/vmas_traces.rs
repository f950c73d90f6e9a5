//! skein's sim under `env.dynamics = "vmas"` against VMAS 1.5.2 itself: the traces in
//! `vmas-traces/` were written by `vmas-traces/make_traces.py` driving VMAS (float64)
//! from set initial states with set actions; here the same states and actions go
//! through skein's `Env`, and every step's centres, velocities, headings, angular
//! velocities and (case `lidar`) lidar readings must match.
//!
//! Tolerance, per scene and step: 1e-5 plus what VMAS does to a difference of 1e-12 m
//! in the initial centres by then (`self_gap`, measured by the script against itself),
//! times [`AMPLIFIED`]. Contacts are stiff and switch on at d = r_i + r_j with a jump
//! (collision_force k ln 2 = 0.35 N), so a rounding-sized difference can decide whether
//! a sub-step touches, and from then on the gap grows as VMAS's own does. Without
//! contacts (cases holonomic, diff_drive, walls) the self gap stays at 1e-12 and the
//! bound is 1e-5 throughout.

use serde_json::Value;
use sim::config::{Dynamics, FilterKind};
use sim::env::{Env, Params};
use sim::seeding::{Stream, env_rng};
use sim::{AgentKind, AgentState, EnvConfig, Layout, StepOutput, Target, Vec2};
use std::collections::HashMap;
use std::path::PathBuf;

/// Every case the script writes.
const CASES: [&str; 5] = ["holonomic", "diff_drive", "walls", "contacts", "lidar"];
/// The base tolerance of the issue: positions, velocities and readings within 1e-5.
const TOL: f64 = 1e-5;
/// How many times VMAS's own gap from a 1e-12 m perturbation skein's gap may reach
/// beyond [`TOL`]. Measured (this test prints `ratio`): 4.7 at worst over the 5,050
/// scene steps of `contacts` (0.017 in `lidar`; 0 without contacts, where skein equals
/// VMAS to 1e-15 before the traces' float32 rounding). skein's own differences start at
/// rounding size (1e-16), below the 1e-12 probe, but a contact that switches on in one
/// run and not in the other turns either into the same O(collision_force k Δt^2) jump, so
/// the ratio is not bounded by 1e-16 / 1e-12; 10 is the measured worst with a factor 2.
const AMPLIFIED: f64 = 10.0;

/// One case's header and arrays (as f64, C order).
struct Trace {
    header: Value,
    arrays: HashMap<String, (Vec<usize>, Vec<f64>)>,
}

impl Trace {
    fn load(case: &str) -> Trace {
        let path = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/vmas-traces").join(format!("{case}.bin"));
        let bytes = std::fs::read(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
        let nl = bytes.iter().position(|&b| b == b'\n').expect("a JSON header line");
        let header: Value = serde_json::from_slice(&bytes[..nl]).expect("header is JSON");
        assert_eq!(header["format"], 1, "{case}: trace format");
        let mut at = nl + 1;
        let mut arrays = HashMap::new();
        for a in header["arrays"].as_array().expect("arrays") {
            let shape: Vec<usize> =
                a["shape"].as_array().unwrap().iter().map(|x| x.as_u64().unwrap() as usize).collect();
            let n: usize = shape.iter().product();
            let (width, f32s) = match a["dtype"].as_str().unwrap() {
                "f32" => (4, true),
                "f64" => (8, false),
                d => panic!("{case}: dtype {d}"),
            };
            let raw = &bytes[at..at + n * width];
            at += n * width;
            let data = raw
                .chunks_exact(width)
                .map(|c| {
                    if f32s {
                        f32::from_le_bytes(c.try_into().unwrap()) as f64
                    } else {
                        f64::from_le_bytes(c.try_into().unwrap())
                    }
                })
                .collect();
            arrays.insert(a["name"].as_str().unwrap().to_string(), (shape, data));
        }
        assert_eq!(at, bytes.len(), "{case}: trailing bytes");
        Trace { header, arrays }
    }

    fn array(&self, name: &str) -> &(Vec<usize>, Vec<f64>) {
        self.arrays.get(name).unwrap_or_else(|| panic!("array {name}"))
    }

    fn f(&self, key: &str) -> f64 {
        self.header["world"][key].as_f64().unwrap_or_else(|| panic!("world.{key}"))
    }

    fn kinds(&self) -> Vec<AgentKind> {
        self.header["agents"]
            .as_array()
            .unwrap()
            .iter()
            .map(|a| match a["kind"].as_str().unwrap() {
                "holonomic" => AgentKind::Holonomic,
                _ => AgentKind::DiffDrive,
            })
            .collect()
    }

    /// skein's config of the trace's world: VMAS dynamics, no filter, targets that are
    /// never acquired (VMAS's landmarks stay), episodes longer than the trace.
    fn config(&self) -> EnvConfig {
        let kinds = self.kinds();
        let n_targets = self.header["targets"].as_u64().unwrap() as u32;
        let mut c = EnvConfig::default();
        c.dynamics = Dynamics::Vmas;
        c.arena_size = 2.0 * self.f("semidim");
        c.dt = self.f("dt");
        c.max_steps = 10_000;
        c.vmas.substeps = self.f("substeps") as u32;
        c.vmas.collision_force = self.f("collision_force");
        c.vmas.contact_margin = self.f("contact_margin");
        c.vmas.agents_collide = self.header["agents_collide"].as_bool().unwrap();
        c.vmas.targets_collide = n_targets > 0;
        c.agents.drag = self.f("drag");
        c.agents.mass = self.header["mass"].as_f64().unwrap();
        c.agents.n_holonomic = kinds.iter().filter(|k| **k == AgentKind::Holonomic).count() as u32;
        c.agents.n_diff_drive = kinds.len() as u32 - c.agents.n_holonomic;
        c.agents.radius_holonomic = self.header["agents"][0]["radius"].as_f64().unwrap();
        c.agents.radius_diff_drive = c.agents.radius_holonomic;
        c.targets.n_targets = n_targets.max(1);
        c.targets.radius = self.header["target_radius"].as_f64().unwrap();
        c.targets.rho_cov = 1e-9;
        c.spawn.min_agent_gap = 1.0;
        let l = &self.header["lidar"];
        c.sensing.n_rays = l["n_rays"].as_u64().unwrap() as u32;
        c.sensing.range_holonomic = l["range_holonomic"].as_f64().unwrap();
        c.sensing.range_diff_drive = l["range_diff_drive"].as_f64().unwrap();
        c.safety.filter = FilterKind::Off;
        c.validate("env.").expect("the trace's world is a valid config");
        c
    }
}

/// The largest difference of one case, and its worst ratio to VMAS's own gap.
#[derive(Debug, Default)]
struct Worst {
    /// Largest |skein - VMAS| over centres, velocities, headings, angular velocities.
    state: f64,
    /// Largest |skein - VMAS| over lidar readings, m.
    lidar: f64,
    /// Largest (difference - TOL) / self_gap where the difference exceeds TOL.
    ratio: f64,
    /// Scene steps compared.
    compared: usize,
}

/// Replays every scene of `case` through skein; panics naming the first scene, step,
/// agent and quantity off by more than the tolerance.
fn replay(case: &str) -> Worst {
    let trace = Trace::load(case);
    let cfg = trace.config();
    let params = Params::new(&cfg);
    let lay = params.layout;
    let kinds = trace.kinds();
    let n = kinds.len();
    let (scenes, steps) =
        (trace.header["scenes"].as_u64().unwrap() as usize, trace.header["steps"].as_u64().unwrap() as usize);
    let (_, init) = trace.array("init_state");
    let (_, targets) = trace.array("targets");
    let (_, actions) = trace.array("actions");
    let (_, states) = trace.array("states");
    let (_, gap) = trace.array("self_gap");
    let lidar = trace.arrays.get("lidar").map(|(_, d)| d);
    let n_t = trace.header["targets"].as_u64().unwrap() as usize;
    let n_rays = cfg.sensing.n_rays as usize;
    let mut worst = Worst::default();
    for s in 0..scenes {
        let mut env = Env::new(&params, env_rng(1, s as u64, Stream::Spawn)).expect("spawn");
        let agents: Vec<AgentState> = (0..n)
            .map(|i| {
                let x = &init[(s * n + i) * 6..(s * n + i) * 6 + 6];
                let mut a = AgentState::at_rest(kinds[i], cfg.agents.radius_holonomic, Vec2::new(x[0], x[1]), 0.0);
                a.vel = Vec2::new(x[2], x[3]);
                if kinds[i] == AgentKind::DiffDrive {
                    a.heading = x[4];
                    a.omega = x[5];
                }
                a
            })
            .collect();
        let tg: Vec<Target> = if n_t == 0 {
            // No landmark in VMAS: one target far outside, seen by no ray, touching no one.
            vec![Target { pos: Vec2::new(1e6, 1e6), acquired: false }]
        } else {
            (0..n_t)
                .map(|t| Target {
                    pos: Vec2::new(targets[(s * n_t + t) * 2], targets[(s * n_t + t) * 2 + 1]),
                    acquired: false,
                })
                .collect()
        };
        env.set_scene(&agents, &tg).expect("scene fits");
        let mut out = StepOutput::new(Layout::new(&cfg, 1));
        env.observe(&params, &mut out.buffers());
        let mut act = vec![0.0f32; lay.actions_len()];
        for t in 0..=steps {
            if t > 0 {
                for i in 0..n {
                    let k = ((t - 1) * scenes + s) * n + i;
                    act[i * lay.act_dim] = actions[k * 2] as f32;
                    act[i * lay.act_dim + 1] = actions[k * 2 + 1] as f32;
                }
                env.step(&params, &act, &mut out.buffers()).expect("step");
                assert_eq!(out.done[0], 0, "{case} scene {s} step {t}: the episode must not end");
            }
            let g = gap[t * scenes + s];
            let tol = TOL + AMPLIFIED * g;
            let mut check = |what: &str, i: usize, ours: f64, theirs: f64| {
                let d = (ours - theirs).abs();
                assert!(
                    d <= tol,
                    "{case} scene {s} step {t} agent {i}: {what} skein {ours} VMAS {theirs} (|diff| {d:.3e} > tolerance {tol:.3e}, VMAS's own gap {g:.3e})"
                );
                if d > TOL {
                    worst.ratio = worst.ratio.max((d - TOL) / g);
                }
                d
            };
            for (i, a) in env.agents().iter().enumerate() {
                let x = &states[((t * scenes + s) * n + i) * 6..((t * scenes + s) * n + i) * 6 + 6];
                let mut d = check("x", i, a.pos.x, x[0]).max(check("y", i, a.pos.y, x[1]));
                d = d.max(check("vx", i, a.vel.x, x[2])).max(check("vy", i, a.vel.y, x[3]));
                if a.kind == AgentKind::DiffDrive {
                    // VMAS leaves θ unwrapped; skein keeps it in (-π, π].
                    let dth = sim::dynamics::wrap_angle(a.heading - x[4]);
                    d = d.max(check("heading (wrapped difference)", i, dth, 0.0));
                    d = d.max(check("angular velocity", i, a.omega, x[5]));
                }
                worst.state = worst.state.max(d);
                if let Some(lidar) = lidar {
                    let range = match a.kind {
                        AgentKind::Holonomic => cfg.sensing.range_holonomic,
                        AgentKind::DiffDrive => cfg.sensing.range_diff_drive,
                    };
                    let obs = &out.obs[i * lay.obs_dim..i * lay.obs_dim + n_rays];
                    for (k, o) in obs.iter().enumerate() {
                        let theirs = lidar[((t * scenes + s) * n + i) * n_rays + k];
                        let d = check(&format!("lidar ray {k}"), i, *o as f64 * range, theirs);
                        worst.lidar = worst.lidar.max(d);
                    }
                }
            }
            worst.compared += 1;
        }
    }
    println!("{case}: {worst:?}");
    worst
}

#[test]
fn holonomic_agents_move_as_in_vmas() {
    let w = replay("holonomic");
    assert!(w.state <= TOL && w.compared == 50 * 101);
}

#[test]
fn diff_drive_agents_move_as_in_vmas() {
    let w = replay("diff_drive");
    assert!(w.state <= TOL && w.compared == 50 * 101);
}

#[test]
fn walls_and_corners_clamp_as_in_vmas() {
    let w = replay("walls");
    assert!(w.state <= TOL && w.compared == 50 * 101);
}

#[test]
fn contacts_push_as_in_vmas() {
    replay("contacts");
}

#[test]
fn lidar_reads_as_in_vmas_with_targets_and_contacts() {
    replay("lidar");
}

/// The traces exercise what they are for: contacts happen in the contact cases, walls
/// are reached in the walls case, rays hit in the lidar case.
#[test]
fn the_traces_cover_contacts_walls_and_hits() {
    for case in CASES {
        let trace = Trace::load(case);
        let (shape, states) = trace.array("states");
        let (steps, scenes, n) = (shape[0], shape[1], shape[2]);
        let at = |t: usize, s: usize, i: usize| {
            Vec2::new(states[((t * scenes + s) * n + i) * 6], states[((t * scenes + s) * n + i) * 6 + 1])
        };
        let mut touching = 0;
        let mut on_wall = 0;
        for t in 0..steps {
            for s in 0..scenes {
                for i in 0..n {
                    if at(t, s, i).abs().max() >= trace.f("semidim") - 1e-9 {
                        on_wall += 1;
                    }
                    for j in i + 1..n {
                        if (at(t, s, i) - at(t, s, j)).norm() < 1.0 {
                            touching += 1;
                        }
                    }
                }
            }
        }
        match case {
            "contacts" | "lidar" => assert!(touching > 500, "{case}: {touching} touching pairs"),
            "walls" => assert!(on_wall > 2000, "{case}: {on_wall} agent steps on a wall"),
            _ => {}
        }
        if case == "lidar" {
            let (_, lidar) = trace.array("lidar");
            let hits = lidar.iter().filter(|r| **r < 1.4).count();
            assert!(hits > 5_000, "{hits} rays hit");
        }
    }
}
