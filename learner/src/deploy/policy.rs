//! One robot's controller: the exported policy of its type (read back from the ONNX
//! graph's constants into skein's own dense network) and the safety filter, acting on
//! its own observation and the beacons it heard.
//!
//! The products run through `DensePolicy::forward_blocked`, as `skein eval`'s do, on a
//! one-frame graph of the team where only this agent's neighbours are present: an
//! agent's result does not depend on the other rows or on how many frames a block
//! holds, so a deployed team acts as `skein eval` does, bit for bit (tested). An ONNX
//! runtime on the robot gives the same actions to 1e-5 (`tests/tests/export.rs`).

use super::wire::Observed;
use anyhow::{Context, bail, ensure};
use prost::Message;
use shared::config::Config;
use shared::model::Features;
use shared::model::dense::kernels::tanh;
use shared::model::dense::params::FlatParams;
use shared::model::dense::{BlockedPolicyWork, DensePolicy, PolicyInput, build_policy};
use shared::model::features::GraphArrays;
use sim::safety_filter::{FilterOutcome, filter_action, path_len};
use sim::{AgentKind, AgentState, Vec2};
use std::path::Path;
use tract_onnx::pb;

/// The export's config (`config.toml`, with `sets` applied: the settings a user
/// changes on the robots, such as `env.safety.filter`).
pub fn export_config(dir: &Path, sets: &[String]) -> anyhow::Result<Config> {
    let path = dir.join("config.toml");
    let text = std::fs::read_to_string(&path).with_context(|| {
        format!("cannot read {} (an export's directory, written by `skein export RUN`)", path.display())
    })?;
    let cfg = Config::from_run_toml_with(&text, &path.display().to_string(), sets)?;
    check_against_policy(dir, &cfg)?;
    Ok(cfg)
}

/// Refuses a config whose team or input scaling is not the trained policy's, as
/// `policy.json` records them (an edited config.toml, or a `--set` that changes what
/// the inputs mean).
fn check_against_policy(dir: &Path, cfg: &Config) -> anyhow::Result<()> {
    let path = dir.join("policy.json");
    let text = std::fs::read_to_string(&path).with_context(|| format!("cannot read {}", path.display()))?;
    let doc: serde_json::Value = serde_json::from_str(&text)
        .with_context(|| format!("{}: not the JSON `skein export` writes", path.display()))?;
    let env = doc.get("env").with_context(|| format!("{}: no \"env\" entry", path.display()))?;
    let e = &cfg.env;
    let lay = sim::Layout::new(e, 1);
    let ours = [
        ("n_holonomic", f64::from(e.agents.n_holonomic)),
        ("n_diff_drive", f64::from(e.agents.n_diff_drive)),
        ("n_rays", lay.n_rays as f64),
        ("comm_dim", lay.comm_dim as f64),
        ("v_scale_holonomic", e.agents.v_scale_holonomic),
        ("v_scale_diff_drive", e.agents.v_scale_diff_drive),
        ("sensing_range_holonomic_m", e.sensing.range_holonomic),
        ("sensing_range_diff_drive_m", e.sensing.range_diff_drive),
        ("comm_radius_m", e.comm.comm_radius),
    ];
    for (key, v) in ours {
        let trained = env.get(key).and_then(|x| x.as_f64());
        ensure!(
            trained == Some(v),
            "{key} = {v} in {} (with --set), but the policy was trained with {} (policy.json): the inputs would mean \
             something else",
            dir.join("config.toml").display(),
            trained.map_or("none recorded".to_string(), |t| t.to_string())
        );
    }
    Ok(())
}

/// Float constants by name: (dims, values).
type Constants = std::collections::BTreeMap<String, (Vec<usize>, Vec<f32>)>;

/// The float constants of an ONNX model.
fn initializers(model: &pb::ModelProto) -> anyhow::Result<Constants> {
    let graph = model.graph.as_ref().context("the ONNX model has no graph")?;
    let mut out = Constants::new();
    for t in &graph.initializer {
        if t.data_type != pb::tensor_proto::DataType::Float as i32 {
            continue;
        }
        let values = if !t.float_data.is_empty() {
            t.float_data.clone()
        } else {
            t.raw_data.chunks_exact(4).map(|c| f32::from_le_bytes(c.try_into().unwrap())).collect()
        };
        out.insert(t.name.clone(), (t.dims.iter().map(|&d| d as usize).collect(), values));
    }
    Ok(out)
}

/// The actor's parameters for agents of `kind`, read from the export's ONNX graph of
/// that type into the layout of `cfg`'s policy (the other type's head stays zero: no
/// agent of this process uses it).
fn read_actor(dir: &Path, kind: AgentKind, cfg: &Config) -> anyhow::Result<(FlatParams, DensePolicy)> {
    let (name, head) = match kind {
        AgentKind::Holonomic => ("holonomic", "head_holonomic."),
        AgentKind::DiffDrive => ("diff_drive", "head_diff_drive."),
    };
    let path = dir.join(format!("{name}.onnx"));
    let bytes = std::fs::read(&path).with_context(|| format!("cannot read {}", path.display()))?;
    let model = pb::ModelProto::decode(bytes.as_slice())
        .map_err(|e| anyhow::anyhow!("{}: not an ONNX model ({e})", path.display()))?;
    let inits = initializers(&model)?;
    let (mut p, net) = build_policy(cfg)?;
    p.data.fill(0.0);
    for k in 0..p.names().len() {
        let pname = p.names()[k].clone();
        if !(pname.starts_with("gat.") || pname.starts_with(head)) {
            continue;
        }
        let shape = p.shape_of(k).to_vec();
        let range = p.range_of(k);
        // Linear weights are stored transposed ([in, out]) as `<name>_t`.
        let (key, transposed) =
            if pname.ends_with(".weight") { (format!("{pname}_t"), true) } else { (pname.clone(), false) };
        let Some((dims, v)) = inits.get(&key) else {
            bail!(
                "{}: no constant {key} (the run's config.toml beside it has a parameter {pname}): not this export's graph",
                path.display()
            );
        };
        let want: Vec<usize> = if transposed { shape.iter().rev().copied().collect() } else { shape.clone() };
        ensure!(
            dims == &want && v.len() == range.len(),
            "{}: constant {key} has shape {dims:?}, the config's policy needs {want:?}",
            path.display()
        );
        let dst = &mut p.data[range];
        if transposed {
            let (out, inp) = (shape[0], shape[1]);
            for o in 0..out {
                for i in 0..inp {
                    dst[o * inp + i] = v[i * out + o];
                }
            }
        } else {
            dst.copy_from_slice(v);
        }
    }
    Ok((p, net))
}

/// An agent's controller: policy, filter, and the buffers of one step.
pub struct Controller {
    /// This agent's index in the team.
    pub id: usize,
    params: FlatParams,
    net: DensePolicy,
    features: Features,
    env: sim::env::Params,
    block: usize,
    kinds: Vec<AgentKind>,
    // One frame of the team: observations, positions, velocities, adjacency, types.
    obs: Vec<f32>,
    pos: Vec<f32>,
    vel: Vec<f32>,
    adjacency: Vec<u8>,
    agent_type: Vec<u8>,
    agents: Vec<AgentState>,
    graph: GraphArrays,
    work: BlockedPolicyWork,
    path: Vec<Vec2>,
}

impl Controller {
    /// Agent `id`'s controller from the export in `dir` with the config `cfg`.
    pub fn load(dir: &Path, cfg: &Config, id: usize) -> anyhow::Result<Self> {
        let env = sim::env::Params::new(&cfg.env);
        let n = env.layout.n_agents;
        ensure!(id < n, "--agent {id}: the team has agents 0 to {}", n - 1);
        let kinds: Vec<AgentKind> = (0..n)
            .map(|i| if i < cfg.env.agents.n_holonomic as usize { AgentKind::Holonomic } else { AgentKind::DiffDrive })
            .collect();
        let (params, net) = read_actor(dir, kinds[id], cfg)?;
        let obs_dim = env.layout.obs_dim;
        let rest = AgentState::at_rest(AgentKind::Holonomic, 0.0, Vec2::zeros(), 0.0);
        Ok(Controller {
            id,
            params,
            net,
            features: Features::new(&cfg.env),
            block: cfg.train.inference_block,
            path: vec![Vec2::zeros(); path_len(&env.filter)],
            obs: vec![0.0; n * obs_dim],
            pos: vec![0.0; 2 * n],
            vel: vec![0.0; 2 * n],
            adjacency: vec![0; n * n],
            agent_type: kinds.iter().map(|k| k.code()).collect(),
            agents: vec![rest; n],
            kinds,
            env,
            graph: GraphArrays::default(),
            work: BlockedPolicyWork::default(),
        })
    }

    /// Agents in the team.
    pub fn n_agents(&self) -> usize {
        self.kinds.len()
    }

    /// The team's layout: (obs_dim, act_dim).
    pub fn dims(&self) -> (usize, usize) {
        (self.env.layout.obs_dim, self.env.layout.act_dim)
    }

    /// Whether `other` is within r_c of `me` (the sim's rule: |p_i - p_j|^2 <= r_c^2).
    pub fn in_range(&self, me: &AgentState, other: &AgentState) -> bool {
        let r = self.env.cfg.comm.comm_radius;
        (me.pos - other.pos).norm_squared() <= r * r
    }

    /// The action of this agent, `own` being its sensors' reading and `heard` the
    /// beacons of the same step it received in time (those beyond r_c are left out
    /// here; one not heard is out of range): the policy's entries (deterministic,
    /// tanh(loc)) and what the safety filter makes of the movement.
    pub fn act(&mut self, own: &Observed, heard: &[Observed]) -> anyhow::Result<(Vec<f32>, FilterOutcome, usize)> {
        let (n, i) = (self.n_agents(), self.id);
        let (od, ad) = self.dims();
        ensure!(own.state.kind == self.kinds[i], "agent {i}'s sensors report a {:?} body", own.state.kind);
        self.obs.fill(0.0);
        self.pos.fill(0.0);
        self.vel.fill(0.0);
        self.adjacency.fill(0);
        let mut mask = 0u64;
        let put = |c: &mut Self, o: &Observed| {
            let j = o.agent as usize;
            c.obs[j * od..(j + 1) * od].copy_from_slice(&o.obs);
            c.pos[2 * j] = o.state.pos.x as f32;
            c.pos[2 * j + 1] = o.state.pos.y as f32;
            c.vel[2 * j] = o.state.vel.x as f32;
            c.vel[2 * j + 1] = o.state.vel.y as f32;
            c.agents[j] = o.state.clone();
        };
        put(self, own);
        for o in heard {
            let j = o.agent as usize;
            if j == i || o.state.kind != self.kinds[j] || !self.in_range(&own.state, &o.state) {
                continue;
            }
            put(self, o);
            self.adjacency[i * n + j] = 1;
            self.adjacency[j * n + i] = 1;
            mask |= 1 << j;
        }
        let f = &self.features;
        f.build_into(1, &self.obs, &self.pos, &self.vel, &self.adjacency, &self.agent_type, &mut self.graph);
        let input =
            PolicyInput { frames: 1, nodes: &self.graph.nodes, edges: &self.graph.edges, mask: &self.graph.mask };
        self.net.forward_blocked(&self.params.data, &input, self.block, &mut self.work);
        let action: Vec<f32> = self.work.loc[i * ad..(i + 1) * ad].iter().map(|&m| tanh(m)).collect();
        // As the env's step: a non-finite entry makes the whole action zero.
        let valid = action.iter().all(|x| x.is_finite());
        let entry = |k: usize| if valid { action[k] as f64 } else { 0.0 };
        let u = Vec2::new(entry(0), entry(1)) * self.env.cfg.agents.u_max;
        let outcome = filter_action(&self.env.filter, &self.agents, i, mask, u, &mut self.path);
        Ok((action, outcome, mask.count_ones() as usize))
    }
}
