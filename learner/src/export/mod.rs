//! `skein export RUN [--out DIR]`: a trained run's actor as ONNX, one graph per agent
//! type of its team ([`graph`]), for one agent with up to K neighbours, and beside them
//! `policy.json`: what every input and output entry means (the observation layout,
//! units and scales, r_c), the skein version and the run, so that a user builds the
//! inputs from a robot's own sensors and radio with that file alone; and the run's
//! `config.toml` (its env and filter settings, for `skein deploy`).

pub mod graph;

use crate::eval::{PolicyChoice, load_policy};
use anyhow::Context;
use graph::{ActorShape, actor_model};
use prost::Message;
use serde::Serialize;
use shared::model::features::{EDGE_DIM, Features, N_TYPES};
use shared::model::tanh_normal::softplus_bias;
use std::path::{Path, PathBuf};

/// `skein export` options.
#[derive(Debug, Clone, clap::Args)]
pub struct ExportArgs {
    /// The run directory (its newest checkpoint) or a checkpoint directory.
    pub target: PathBuf,
    /// Where the files go (default: RUN/export).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Neighbour slots K of each graph (default: the team's size - 1, every other agent).
    #[arg(long, value_parser = clap::value_parser!(u64).range(1..=64))]
    pub neighbours: Option<u64>,
}

/// A range of entries and what they hold.
#[derive(Debug, Serialize)]
pub struct Entries {
    /// First entry and how many.
    pub start: usize,
    pub len: usize,
    /// What they are, with units and scale.
    pub meaning: String,
}

/// One exported graph.
#[derive(Debug, Serialize)]
pub struct GraphFile {
    /// Agent type: "holonomic" or "diff_drive".
    pub agent_type: String,
    /// The file, beside policy.json.
    pub file: String,
    /// The type's one-hot entry in the node features.
    pub type_entry: usize,
}

/// `policy.json`: how to feed and read the exported graphs.
#[derive(Debug, Serialize)]
pub struct PolicyDoc {
    pub skein_version: String,
    pub commit: String,
    pub run: String,
    pub checkpoint: String,
    pub iteration: u64,
    pub onnx_opset: i64,
    pub graphs: Vec<GraphFile>,
    /// r_c, m: a neighbour is an agent within it.
    pub comm_radius_m: f64,
    /// K: neighbour slots per graph; with more neighbours in range, keep the K nearest.
    pub neighbour_slots: usize,
    /// Inputs and outputs, name -> shape.
    pub inputs: Vec<(String, Vec<usize>)>,
    pub outputs: Vec<(String, Vec<usize>)>,
    /// The entries of a node feature vector (input `node`, and each row of
    /// `neighbour_nodes`), in order.
    pub node: Vec<Entries>,
    /// The entries of a row of `neighbour_edges` (neighbour j -> this agent i).
    pub edge: Vec<Entries>,
    /// The entries of `action`.
    pub action: Vec<Entries>,
    /// How `loc` and `scale` give a sampled action, for users who sample.
    pub sampling: String,
    /// The env settings the policy was trained under that the inputs depend on.
    pub env: serde_json::Value,
}

/// Runs `skein export`; the files written.
pub fn run(args: &ExportArgs) -> anyhow::Result<Vec<PathBuf>> {
    let loaded = load_policy(Some(&args.target), None, &[], PolicyChoice::Trained, "export")?;
    let (cfg, meta) = (&loaded.cfg, loaded.meta.as_ref().context("the run's checkpoint has no meta.json")?);
    let located = loaded.located.as_ref().context("no checkpoint located")?;
    let mappo = loaded.mappo.as_ref().context("the trained policy did not load")?;
    let features = Features::new(&cfg.env);
    let n = features.n_agents;
    let neighbours = args.neighbours.map_or(n.saturating_sub(1).max(1), |k| k as usize);
    let lay = sim::Layout::new(&cfg.env, 1);
    let m = &cfg.model;
    let shape = ActorShape {
        node_dim: features.node_dim(),
        edge_dim: EDGE_DIM,
        heads: m.gat_heads,
        hidden: m.gat_hidden,
        negative_slope: m.gat_negative_slope,
        act_dim: lay.act_dim,
        scale_bias: softplus_bias(m.scale_softplus_at_zero),
        scale_min: m.scale_min,
        neighbours,
    };
    let out = args.out.clone().unwrap_or_else(|| located.run_dir.join("export"));
    std::fs::create_dir_all(&out).with_context(|| format!("cannot create {}", out.display()))?;
    let run = located.run_dir.display().to_string();
    let meta_props = vec![
        ("skein_version".to_string(), env!("CARGO_PKG_VERSION").to_string()),
        ("run".to_string(), run.clone()),
        ("iteration".to_string(), meta.iteration.to_string()),
        ("policy_json".to_string(), "policy.json".to_string()),
    ];
    let mut graphs = Vec::new();
    let mut written = Vec::new();
    let types = [
        ("holonomic", "head_holonomic", cfg.env.agents.n_holonomic, 0),
        ("diff_drive", "head_diff_drive", cfg.env.agents.n_diff_drive, 1),
    ];
    for (name, head, count, type_entry) in types {
        if count == 0 {
            continue;
        }
        let doc = format!(
            "skein {} actor for {name} agents of run {run} (iteration {}): see policy.json",
            env!("CARGO_PKG_VERSION"),
            meta.iteration
        );
        let model = actor_model(&mappo.actor, &shape, head, m.head_hidden.len() + 1, &doc, &meta_props)?;
        let file = format!("{name}.onnx");
        let path = out.join(&file);
        write_atomically(&path, &model.encode_to_vec())?;
        written.push(path);
        graphs.push(GraphFile { agent_type: name.into(), file, type_entry: features.obs_dim + type_entry });
    }
    // The run's resolved config: what `skein deploy-agent` builds its safety filter and
    // the policy's layout from (and what a user reads the env's settings in).
    let path = out.join("config.toml");
    write_atomically(&path, meta.config_toml.as_bytes())?;
    written.push(path);
    let doc = policy_doc(cfg, &features, &lay, &shape, graphs, (&run, &located.checkpoint, meta.iteration));
    let path = out.join("policy.json");
    write_atomically(&path, serde_json::to_string_pretty(&doc)?.as_bytes())?;
    written.push(path);
    Ok(written)
}

/// Writes `bytes` to `path` through a temporary file beside it (a full disk leaves the
/// old file, or none, never half of one).
fn write_atomically(path: &Path, bytes: &[u8]) -> anyhow::Result<()> {
    let tmp = path.with_extension("tmp");
    std::fs::write(&tmp, bytes).with_context(|| format!("cannot write {}", tmp.display()))?;
    std::fs::rename(&tmp, path).with_context(|| format!("cannot rename {} to {}", tmp.display(), path.display()))
}

fn entries(start: &mut usize, len: usize, meaning: String) -> Entries {
    let e = Entries { start: *start, len, meaning };
    *start += len;
    e
}

/// What every entry of the inputs and outputs means, for `cfg`'s team.
fn policy_doc(
    cfg: &shared::config::Config,
    f: &Features,
    lay: &sim::Layout,
    s: &ActorShape,
    graphs: Vec<GraphFile>,
    (run, checkpoint, iteration): (&str, &Path, u64),
) -> PolicyDoc {
    let e = &cfg.env;
    let (nl, dc) = (lay.n_rays, lay.comm_dim);
    let mut at = 0;
    let mut node = vec![entries(
        &mut at,
        nl,
        format!(
            "lidar: {nl} rays at angles 2 pi k / {nl}, k = 0..{nl}, counter-clockwise from the agent's frame x axis \
             (the world x axis for holonomic agents, the heading for differential-drive ones); each the distance to \
             the nearest unacquired target{} along the ray, divided by the sensing range ({} m holonomic, {} m \
             differential drive): 1 where nothing is within range, 0 from inside one",
            if e.sensing.lidar_senses_agents { " or other agent" } else { "" },
            e.sensing.range_holonomic,
            e.sensing.range_diff_drive
        ),
    )];
    node.push(entries(
        &mut at,
        dc,
        if e.comm.messages_in_observation {
            "this agent's own message of the previous step (its last `message` output; zeros at the start)".into()
        } else {
            "zeros (the run trained without messages in the observation)".into()
        },
    ));
    node.push(entries(
        &mut at,
        2,
        format!(
            "velocity (world frame, m/s) divided by the type's scale: {} holonomic, {} differential drive",
            e.agents.v_scale_holonomic, e.agents.v_scale_diff_drive
        ),
    ));
    if lay.obs_dim > nl + dc + 2 {
        node.push(entries(
            &mut at,
            3,
            "differential drive: cos(heading), sin(heading), angular velocity (rad/s); zeros for holonomic agents"
                .into(),
        ));
    }
    node.push(entries(&mut at, N_TYPES, "agent type, one-hot: [holonomic, differential drive]".into()));
    debug_assert_eq!(at, f.node_dim());
    let mut at = 0;
    let rc = e.comm.comm_radius;
    let edge = vec![
        entries(&mut at, 2, format!("p_i - p_j (this agent's position minus the neighbour's, world frame, m) / r_c ({rc} m)")),
        entries(&mut at, 1, format!("|p_i - p_j| / r_c ({rc} m)")),
        entries(
            &mut at,
            2,
            "v_i / scale_i - v_j / scale_j: the two velocities (world frame), each divided by its type's velocity scale"
                .into(),
        ),
    ];
    let mut at = 0;
    let action = vec![
        entries(
            &mut at,
            2,
            format!(
                "movement in [-1, 1] per entry, times u_max ({}) by the env: a force (N) per world axis for holonomic \
                 agents; forward velocity (m/s) and turn rate (rad/s) for differential-drive ones; the safety filter \
                 ({:?}) then scales it down where it would be unsafe",
                e.agents.u_max, e.safety.filter
            ),
        ),
        entries(
            &mut at,
            dc,
            "message c^t in [-1, 1], sent to the agents within r_c (and fed back as next step's node entries)".into(),
        ),
    ];
    let k = s.neighbours;
    PolicyDoc {
        skein_version: env!("CARGO_PKG_VERSION").into(),
        commit: crate::run::run_dir::GIT_REVISION.into(),
        run: run.into(),
        checkpoint: checkpoint.display().to_string(),
        iteration,
        onnx_opset: graph::OPSET,
        graphs,
        comm_radius_m: rc,
        neighbour_slots: k,
        inputs: vec![
            ("node".into(), vec![f.node_dim()]),
            ("neighbour_nodes".into(), vec![k, f.node_dim()]),
            ("neighbour_edges".into(), vec![k, EDGE_DIM]),
            ("neighbour_mask".into(), vec![k]),
        ],
        outputs: vec![
            ("action".into(), vec![lay.act_dim]),
            ("message".into(), vec![dc]),
            ("loc".into(), vec![lay.act_dim]),
            ("scale".into(), vec![lay.act_dim]),
        ],
        node,
        edge,
        action,
        sampling: "a = tanh(loc + scale * n), n ~ N(0, 1) per entry; `action` is tanh(loc), the deterministic one. \
                   Empty neighbour slots: mask 0 (their features are ignored). A neighbour whose message was lost is \
                   out of range: mask 0."
            .into(),
        env: serde_json::json!({
            "n_holonomic": e.agents.n_holonomic,
            "n_diff_drive": e.agents.n_diff_drive,
            "n_rays": nl,
            "comm_dim": dc,
            "u_max": e.agents.u_max,
            "v_scale_holonomic": e.agents.v_scale_holonomic,
            "v_scale_diff_drive": e.agents.v_scale_diff_drive,
            "sensing_range_holonomic_m": e.sensing.range_holonomic,
            "sensing_range_diff_drive_m": e.sensing.range_diff_drive,
            "comm_radius_m": rc,
            "dt_s": e.dt,
            "dynamics": format!("{:?}", e.dynamics).to_lowercase(),
        }),
    }
}
