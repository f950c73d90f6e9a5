//! `skein export` checked outside skein: the exported ONNX graphs, run by tract (pure
//! Rust) here and by onnxruntime (Python, `tests/export/check_onnx.py`, with
//! `onnx.checker`), agree with skein's own forward to 1e-5 on 10,000 random and 10,000
//! recorded agent inputs of a trained heterogeneous team, masked and zero-neighbour
//! cases included, with as many neighbour slots as the team needs and with more.

mod common;
use common::*;
use learner::eval::{PolicyChoice, load_policy};
use shared::config::Precision;
use shared::model::dense::policy::{PolicyInput, PolicyWork};
use shared::model::features::{EDGE_DIM, Features, GraphArrays};
use std::path::{Path, PathBuf};
use std::process::Command;
use tract_onnx::prelude::*;

/// Agreement asked for, absolute, on every output entry.
const TOL: f32 = 1e-5;

/// A small deterministic stream (xorshift64*) for the random inputs.
struct Stream(u64);

impl Stream {
    fn next(&mut self) -> f32 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        let u = (self.0.wrapping_mul(0x2545_F491_4F6C_DD1D) >> 40) as f32 / (1u64 << 24) as f32;
        2.0 * u - 1.0
    }
}

/// Agent inputs for one graph: each row an agent's node, its K neighbour slots (nodes,
/// edges, mask) and skein's loc and scale for it.
#[derive(Default)]
struct Cases {
    node: Vec<f32>,
    nn: Vec<f32>,
    ne: Vec<f32>,
    nm: Vec<f32>,
    loc: Vec<f32>,
    scale: Vec<f32>,
    rows: usize,
}

/// The agents of type rows `start..start + count` of every frame of `g` as single-agent
/// inputs with `k` slots (the other agents in order, empty slots after them filled with
/// noise that the mask must hide), with skein's outputs for them.
#[allow(clippy::too_many_arguments)]
fn cases_of(
    g: &GraphArrays,
    frames: usize,
    n: usize,
    f: &Features,
    (start, count): (usize, usize),
    k: usize,
    work: &PolicyWork,
    a: usize,
    noise: &mut Stream,
    out: &mut Cases,
) {
    let nd = f.node_dim();
    for fr in 0..frames {
        for i in start..start + count {
            let row = fr * n + i;
            out.node.extend_from_slice(&g.nodes[row * nd..(row + 1) * nd]);
            let mut used = 0;
            for j in (0..n).filter(|&j| j != i) {
                let bj = fr * n + j;
                let ij = (fr * n + i) * n + j;
                out.nn.extend_from_slice(&g.nodes[bj * nd..(bj + 1) * nd]);
                out.ne.extend_from_slice(&g.edges[ij * EDGE_DIM..(ij + 1) * EDGE_DIM]);
                out.nm.push(g.mask[ij] as f32);
                used += 1;
            }
            for _ in used..k {
                out.nn.extend((0..nd).map(|_| 5.0 * noise.next()));
                out.ne.extend((0..EDGE_DIM).map(|_| 5.0 * noise.next()));
                out.nm.push(0.0);
            }
            out.loc.extend_from_slice(&work.loc[row * a..(row + 1) * a]);
            out.scale.extend_from_slice(&work.scale[row * a..(row + 1) * a]);
            out.rows += 1;
        }
    }
}

/// `frames` random graphs of `n` agents (a random mask, self-loops set with zero edge
/// features; some agents with no neighbour at all).
fn random_graphs(frames: usize, n: usize, f: &Features, s: &mut Stream) -> GraphArrays {
    let nd = f.node_dim();
    let mut g = GraphArrays {
        nodes: (0..frames * n * nd).map(|_| 2.0 * s.next()).collect(),
        edges: (0..frames * n * n * EDGE_DIM).map(|_| 1.5 * s.next()).collect(),
        mask: (0..frames * n * n).map(|_| (s.next() > 0.0) as u8).collect(),
        critic_in: Vec::new(),
    };
    for fr in 0..frames {
        for i in 0..n {
            // The self-loop: always there, its edge features zero (as the features are built).
            let ii = (fr * n + i) * n + i;
            g.mask[ii] = 1;
            g.edges[ii * EDGE_DIM..(ii + 1) * EDGE_DIM].fill(0.0);
            if fr % 7 == 0 {
                // An agent alone: no neighbour in range.
                for j in (0..n).filter(|&j| j != i) {
                    g.mask[(fr * n + i) * n + j] = 0;
                }
            }
        }
    }
    g
}

/// Graphs recorded along a rollout of the trained policy (deterministic actions) in
/// `envs` envs for `steps` steps.
fn recorded_graphs(
    cfg: &shared::config::Config,
    mappo: &learner::algo::mappo::Mappo,
    envs: usize,
    steps: usize,
) -> GraphArrays {
    let f = Features::new(&cfg.env);
    let mut venv = sim::VecEnv::new(&cfg.env, envs, 77).expect("envs");
    let lay = venv.layout();
    let mut out = sim::StepOutput::new(lay);
    venv.observe(out.buffers()).expect("observe");
    let policy = mappo.policy();
    let net = policy.net.clone().with_precision(Precision::F32);
    let mut all = GraphArrays::default();
    let mut work = PolicyWork::default();
    for _ in 0..steps {
        let g = f.build_arrays(envs, &out.obs, &out.pos, &out.vel, &out.adjacency, &out.agent_type);
        let x = PolicyInput { frames: envs, nodes: &g.nodes, edges: &g.edges, mask: &g.mask };
        net.forward(policy.params, &x, &mut work);
        let actions: Vec<f32> = work.loc.iter().map(|l| l.tanh()).collect();
        all.nodes.extend_from_slice(&g.nodes);
        all.edges.extend_from_slice(&g.edges);
        all.mask.extend_from_slice(&g.mask);
        venv.step(&actions, out.buffers()).expect("step");
    }
    all
}

/// Runs `model` on every case: the largest difference of its action, loc and scale from
/// skein's (its message must be the action's message entries).
fn tract_worst(model: &std::sync::Arc<TypedRunnableModel>, c: &Cases, k: usize, nd: usize, a: usize) -> f32 {
    let mut worst = 0f32;
    for r in 0..c.rows {
        let inputs: TVec<TValue> = tvec![
            Tensor::from_shape(&[nd], &c.node[r * nd..(r + 1) * nd]).unwrap().into(),
            Tensor::from_shape(&[k, nd], &c.nn[r * k * nd..(r + 1) * k * nd]).unwrap().into(),
            Tensor::from_shape(&[k, EDGE_DIM], &c.ne[r * k * EDGE_DIM..(r + 1) * k * EDGE_DIM]).unwrap().into(),
            Tensor::from_shape(&[k], &c.nm[r * k..(r + 1) * k]).unwrap().into(),
        ];
        let out = model.run(inputs).expect("tract runs the export");
        let view = |i: usize| out[i].to_plain_array_view::<f32>().unwrap().iter().copied().collect::<Vec<f32>>();
        let (action, message, loc, scale) = (view(0), view(1), view(2), view(3));
        for q in 0..a {
            let want_loc = c.loc[r * a + q];
            worst = worst
                .max((loc[q] - want_loc).abs())
                .max((scale[q] - c.scale[r * a + q]).abs())
                .max((action[q] - want_loc.tanh()).abs());
        }
        assert_eq!(message, action[2..].to_vec(), "message = the action's message entries");
    }
    worst
}

fn write_f32(path: &Path, v: &[f32]) {
    std::fs::write(path, bytemuck::cast_slice::<f32, u8>(v)).unwrap();
}

/// Where onnxruntime's check runs: `SKEIN_ONNX_PYTHON`, else `python3`, if it has onnx and
/// onnxruntime (CI installs them; a run there without them fails).
fn onnx_python() -> Option<PathBuf> {
    let py = std::env::var_os("SKEIN_ONNX_PYTHON").map_or_else(|| PathBuf::from("python3"), PathBuf::from);
    let ok =
        Command::new(&py).args(["-c", "import onnx, onnxruntime, numpy"]).output().is_ok_and(|o| o.status.success());
    if !ok {
        assert!(std::env::var_os("CI").is_none(), "CI must run the onnxruntime check: no onnx/onnxruntime in {py:?}");
        eprintln!("SKIPPED the onnxruntime check: {py:?} has no onnx, onnxruntime and numpy (set SKEIN_ONNX_PYTHON)");
        return None;
    }
    Some(py)
}

#[test]
fn the_exported_graphs_agree_with_skeins_forward_in_tract_and_onnxruntime() {
    let run = scratch("export-run");
    let args = [
        "--workers",
        "0",
        "--iterations",
        "2",
        "--set",
        "env.agents.n_holonomic=2",
        "--set",
        "env.agents.n_diff_drive=1",
        "--set",
        "train.precision=f32",
    ];
    let (ok, err) = finish(start_train(&run, &args));
    assert!(ok, "{err}");
    let loaded = load_policy(Some(&run), None, &[], PolicyChoice::Trained, "test").unwrap();
    let (cfg, mappo) = (&loaded.cfg, loaded.mappo.as_ref().unwrap());
    let f = Features::new(&cfg.env);
    let (n, nd, a) = (f.n_agents, f.node_dim(), 2 + cfg.env.comm.comm_dim as usize);
    let policy = mappo.policy();
    let net = policy.net.clone().with_precision(Precision::F32);
    let mut stream = Stream(0x5eed);
    // 10,000 agent inputs of each kind: 3,334 frames of 3 agents.
    let frames = 3334;
    let random = random_graphs(frames, n, &f, &mut stream);
    let recorded = recorded_graphs(cfg, mappo, 46, 73);
    let py = onnx_python();
    for k in [n - 1, n + 1] {
        let out_dir = run.join(format!("export-k{k}"));
        let o = skein()
            .args(["export", run.to_str().unwrap(), "--out", out_dir.to_str().unwrap(), "--neighbours", &k.to_string()])
            .output()
            .unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        let doc: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(out_dir.join("policy.json")).unwrap()).unwrap();
        assert_eq!(doc["neighbour_slots"], k);
        assert_eq!(doc["comm_radius_m"], cfg.env.comm.comm_radius);
        let node_len: u64 = doc["node"].as_array().unwrap().iter().map(|e| e["len"].as_u64().unwrap()).sum();
        assert_eq!(node_len as usize, nd, "policy.json covers every node entry");
        for (kind, range) in [
            ("holonomic", policy.net.type_rows(sim::AgentKind::Holonomic)),
            ("diff_drive", policy.net.type_rows(sim::AgentKind::DiffDrive)),
        ] {
            let path = out_dir.join(format!("{kind}.onnx"));
            let model = tract_onnx::onnx()
                .model_for_path(&path)
                .and_then(|m| m.into_optimized())
                .and_then(|m| m.into_runnable())
                .unwrap_or_else(|e| panic!("tract cannot load {}: {e:#}", path.display()));
            let mut cases = Cases::default();
            for (g, fr) in [(&random, frames), (&recorded, recorded.mask.len() / (n * n))] {
                let mut work = PolicyWork::default();
                let x = PolicyInput { frames: fr, nodes: &g.nodes, edges: &g.edges, mask: &g.mask };
                net.forward(policy.params, &x, &mut work);
                cases_of(g, fr, n, &f, range, k, &work, a, &mut stream, &mut cases);
            }
            assert!(cases.rows >= range.1 * (frames + 46 * 73), "{kind}: {} cases", cases.rows);
            assert!(cases.nm.contains(&0.0) && cases.nm.contains(&1.0), "masked and present slots both");
            let worst = tract_worst(&model, &cases, k, nd, a);
            assert!(worst <= TOL, "{kind}, K = {k}: tract differs from skein's forward by {worst:e}");
            if let Some(py) = &py {
                let data = out_dir.join(format!("{kind}-cases"));
                std::fs::create_dir_all(&data).unwrap();
                for (name, v) in [
                    ("node", &cases.node),
                    ("neighbour_nodes", &cases.nn),
                    ("neighbour_edges", &cases.ne),
                    ("neighbour_mask", &cases.nm),
                    ("loc", &cases.loc),
                    ("scale", &cases.scale),
                ] {
                    write_f32(&data.join(format!("{name}.f32")), v);
                }
                let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("export/check_onnx.py");
                let o = Command::new(py)
                    .arg(&script)
                    .arg(&path)
                    .arg(&data)
                    .args([cases.rows.to_string(), TOL.to_string()])
                    .output()
                    .unwrap();
                let text = format!("{}{}", String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr));
                assert!(o.status.success(), "{kind}, K = {k}, onnxruntime: {text}");
                assert!(text.contains("onnx.checker: ok"), "{text}");
            }
        }
    }
}

/// A bad export target is refused naming it; nothing is written.
#[test]
fn export_of_something_that_is_not_a_run_is_refused() {
    let dir = scratch("export-bad");
    let o = skein().args(["export", dir.to_str().unwrap()]).output().unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success(), "{err}");
    assert!(err.contains(dir.to_str().unwrap()), "{err}");
    assert!(!dir.join("export").exists());
    let o = skein().args(["export", dir.to_str().unwrap(), "--neighbours", "0"]).output().unwrap();
    assert_eq!(o.status.code(), Some(2), "{}", String::from_utf8_lossy(&o.stderr));
}
