//! The trained actor of one agent type as an ONNX graph for one agent (opset 13): its own
//! node features, up to K neighbours' node features and edge features, and a mask in;
//! the deterministic action tanh(μ), its message entries, and the TanhNormal's loc and
//! scale out. The same computation as the batched policy (`shared::model::policy`):
//! GATv2 over the agent and its neighbours (the self-loop always present, its edge
//! features zero), ELU, the type's MLP head, scale = max(softplus(x + b), min).
//!
//! Written with the ONNX protobuf types of `tract-onnx` (`tract_onnx::pb`, prost): the
//! crate that also runs the graph in the tests, so skein carries no protobuf schema of
//! its own.

use anyhow::{Context, bail};
use shared::model::dense::params::FlatParams;
use tract_onnx::pb;

/// ONNX IR version written (onnx 1.10+ and every onnxruntime since 1.10 read it).
const IR_VERSION: i64 = 8;
/// The default-domain operator set.
pub const OPSET: i64 = 13;

/// What the graph is built from: the actor's parameters and its shapes.
pub struct ActorShape {
    /// Node feature width F (obs_dim + 2).
    pub node_dim: usize,
    /// Edge feature width (5).
    pub edge_dim: usize,
    /// Attention heads and their width.
    pub heads: usize,
    pub hidden: usize,
    /// LeakyReLU slope of the attention.
    pub negative_slope: f64,
    /// Action entries A (2 + d_c).
    pub act_dim: usize,
    /// Softplus bias and floor of the scale.
    pub scale_bias: f64,
    pub scale_min: f64,
    /// Neighbour slots K.
    pub neighbours: usize,
}

/// A graph under construction: nodes, constants, and fresh value names.
struct Builder {
    nodes: Vec<pb::NodeProto>,
    inits: Vec<pb::TensorProto>,
    next: usize,
}

fn attr_int(name: &str, i: i64) -> pb::AttributeProto {
    pb::AttributeProto {
        name: name.into(),
        r#type: pb::attribute_proto::AttributeType::Int as i32,
        i,
        ..Default::default()
    }
}

fn attr_float(name: &str, f: f32) -> pb::AttributeProto {
    pb::AttributeProto {
        name: name.into(),
        r#type: pb::attribute_proto::AttributeType::Float as i32,
        f,
        ..Default::default()
    }
}

/// A float tensor's type of `dims`.
pub fn float_value(name: &str, dims: &[usize], doc: &str) -> pb::ValueInfoProto {
    let dim = dims
        .iter()
        .map(|&d| pb::tensor_shape_proto::Dimension {
            value: Some(pb::tensor_shape_proto::dimension::Value::DimValue(d as i64)),
            ..Default::default()
        })
        .collect();
    pb::ValueInfoProto {
        name: name.into(),
        r#type: Some(pb::TypeProto {
            value: Some(pb::type_proto::Value::TensorType(pb::type_proto::Tensor {
                elem_type: pb::tensor_proto::DataType::Float as i32,
                shape: Some(pb::TensorShapeProto { dim }),
            })),
            ..Default::default()
        }),
        doc_string: doc.into(),
    }
}

impl Builder {
    fn fresh(&mut self, what: &str) -> String {
        self.next += 1;
        format!("{what}_{}", self.next)
    }

    /// A node `op` of `inputs` with `attrs`; its one output's name.
    fn op(&mut self, op: &str, inputs: &[&str], attrs: Vec<pb::AttributeProto>) -> String {
        let out = self.fresh(&op.to_lowercase());
        self.op_into(op, inputs, attrs, &out);
        out
    }

    /// The same, writing to `out`.
    fn op_into(&mut self, op: &str, inputs: &[&str], attrs: Vec<pb::AttributeProto>, out: &str) {
        self.nodes.push(pb::NodeProto {
            input: inputs.iter().map(|s| s.to_string()).collect(),
            output: vec![out.to_string()],
            name: format!("{op}_{}", self.nodes.len()),
            op_type: op.into(),
            attribute: attrs,
            ..Default::default()
        });
    }

    /// A float constant of `dims`.
    fn floats(&mut self, name: &str, dims: &[usize], v: Vec<f32>) -> String {
        debug_assert_eq!(dims.iter().product::<usize>(), v.len());
        self.inits.push(pb::TensorProto {
            dims: dims.iter().map(|&d| d as i64).collect(),
            data_type: pb::tensor_proto::DataType::Float as i32,
            float_data: v,
            name: name.into(),
            ..Default::default()
        });
        name.into()
    }

    /// An int64 constant (shapes, axes, slice bounds).
    fn ints(&mut self, what: &str, v: &[i64]) -> String {
        let name = self.fresh(what);
        self.inits.push(pb::TensorProto {
            dims: vec![v.len() as i64],
            data_type: pb::tensor_proto::DataType::Int64 as i32,
            int64_data: v.to_vec(),
            name: name.clone(),
            ..Default::default()
        });
        name
    }

    /// x W^T (+ b) for `x` [rows, in], with the layer `name` of `params` (`.weight` [out,
    /// in], `.bias` [out] where `bias`).
    fn linear(&mut self, x: &str, params: &FlatParams, name: &str, bias: bool) -> anyhow::Result<String> {
        let (w, shape) = param(params, &format!("{name}.weight"))?;
        let [out, inp] = shape[..] else { bail!("{name}.weight has shape {shape:?}, not [out, in]") };
        let mut wt = vec![0f32; inp * out];
        for o in 0..out {
            for i in 0..inp {
                wt[i * out + o] = w[o * inp + i];
            }
        }
        let wt = self.floats(&format!("{name}.weight_t"), &[inp, out], wt);
        if !bias {
            return Ok(self.op("MatMul", &[x, &wt], vec![]));
        }
        let (b, _) = param(params, &format!("{name}.bias"))?;
        let b = self.floats(&format!("{name}.bias"), &[out], b.to_vec());
        Ok(self.op("Gemm", &[x, &wt, &b], vec![]))
    }
}

/// The values and shape of parameter `name`.
fn param<'a>(p: &'a FlatParams, name: &str) -> anyhow::Result<(&'a [f32], Vec<usize>)> {
    let k = p.names().iter().position(|n| n == name).with_context(|| format!("the actor has no parameter {name}"))?;
    Ok((&p.data[p.range_of(k)], p.shape_of(k).to_vec()))
}

/// The ONNX model of the actor `params` for agents whose head is `head`
/// (`head_holonomic` or `head_diff_drive`), with `layers` layers; `doc` and `meta`
/// (key, value) go into the model.
pub fn actor_model(
    params: &FlatParams,
    s: &ActorShape,
    head: &str,
    layers: usize,
    doc: &str,
    meta: &[(String, String)],
) -> anyhow::Result<pb::ModelProto> {
    let mut b = Builder { nodes: Vec::new(), inits: Vec::new(), next: 0 };
    let (k, width, a) = (s.neighbours + 1, s.heads * s.hidden, s.act_dim);
    // The agent first, then its neighbour slots; the self-loop's edge features are zero
    // and it is always present.
    let ax0 = b.ints("axes0", &[0]);
    let own = b.op("Unsqueeze", &["node", &ax0], vec![]);
    let x = b.op("Concat", &[&own, "neighbour_nodes"], vec![attr_int("axis", 0)]);
    let self_edge = b.floats("self_edge", &[1, s.edge_dim], vec![0.0; s.edge_dim]);
    let e = b.op("Concat", &[&self_edge, "neighbour_edges"], vec![attr_int("axis", 0)]);
    let self_mask = b.floats("self_mask", &[1], vec![1.0]);
    let m = b.op("Concat", &[&self_mask, "neighbour_mask"], vec![attr_int("axis", 0)]);
    // GATv2: s_j = W_s x_j + W_t x_i + W_e e_ji, e_j = a^T LeakyReLU(s_j) per head.
    let src = b.linear(&x, params, "gat.w_s", true)?; // [k, width]
    let tgt = b.linear(&own, params, "gat.w_t", true)?; // [1, width]
    let edge = b.linear(&e, params, "gat.w_e", false)?;
    let st = b.op("Add", &[&src, &tgt], vec![]);
    let sum = b.op("Add", &[&st, &edge], vec![]);
    let leaky = b.op("LeakyRelu", &[&sum], vec![attr_float("alpha", s.negative_slope as f32)]);
    let by_head = b.ints("shape_heads", &[k as i64, s.heads as i64, s.hidden as i64]);
    let l3 = b.op("Reshape", &[&leaky, &by_head], vec![]);
    let (att, att_shape) = param(params, "gat.att")?;
    anyhow::ensure!(att_shape == [s.heads, s.hidden], "gat.att has shape {att_shape:?}");
    let att = b.floats("gat.att", &[s.heads, s.hidden], att.to_vec());
    let la = b.op("Mul", &[&l3, &att], vec![]);
    let ax2 = b.ints("axes2", &[2]);
    let logits = b.op("ReduceSum", &[&la, &ax2], vec![attr_int("keepdims", 0)]); // [k, heads]
    // α = softmax over the present ones (the masked get -inf).
    let ax1 = b.ints("axes1", &[1]);
    let m2 = b.op("Unsqueeze", &[&m, &ax1], vec![]);
    let half = b.floats("half", &[], vec![0.5]);
    let present = b.op("Greater", &[&m2, &half], vec![]);
    let neg_inf = b.floats("neg_inf", &[], vec![f32::NEG_INFINITY]);
    let masked = b.op("Where", &[&present, &logits, &neg_inf], vec![]);
    let alpha = b.op("Softmax", &[&masked], vec![attr_int("axis", 0)]);
    // h = Σ_j α_j W_s x_j + b, heads concatenated.
    let a3 = b.op("Unsqueeze", &[&alpha, &ax2], vec![]); // [k, heads, 1]
    let src3 = b.op("Reshape", &[&src, &by_head], vec![]);
    let weighted = b.op("Mul", &[&a3, &src3], vec![]);
    let h = b.op("ReduceSum", &[&weighted, &ax0], vec![attr_int("keepdims", 0)]); // [heads, hidden]
    let flat = b.ints("shape_row", &[1, width as i64]);
    let h = b.op("Reshape", &[&h, &flat], vec![]);
    let (gb, _) = param(params, "gat.bias")?;
    let gb = b.floats("gat.bias", &[width], gb.to_vec());
    let h = b.op("Add", &[&h, &gb], vec![]);
    let mut y = b.op("Elu", &[&h], vec![attr_float("alpha", 1.0)]);
    // The type's head: ELU between its layers, none after the last.
    for l in 0..layers {
        y = b.linear(&y, params, &format!("{head}.l{l}"), true)?;
        if l + 1 < layers {
            y = b.op("Elu", &[&y], vec![attr_float("alpha", 1.0)]);
        }
    }
    let row = b.ints("shape_out", &[2 * a as i64]);
    let out = b.op("Reshape", &[&y, &row], vec![]);
    let (z, za, z2a) = (b.ints("at0", &[0]), b.ints("at_a", &[a as i64]), b.ints("at_2a", &[2 * a as i64]));
    b.op_into("Slice", &[&out, &z, &za, &ax0], vec![], "loc");
    let pre = b.op("Slice", &[&out, &za, &z2a, &ax0], vec![]);
    // scale = max(softplus(x + bias), min), softplus as relu(x) + ln(1 + e^-|x|).
    let bias = b.floats("scale_bias", &[], vec![s.scale_bias as f32]);
    let xb = b.op("Add", &[&pre, &bias], vec![]);
    let relu = b.op("Relu", &[&xb], vec![]);
    let abs = b.op("Abs", &[&xb], vec![]);
    let neg = b.op("Neg", &[&abs], vec![]);
    let exp = b.op("Exp", &[&neg], vec![]);
    let one = b.floats("one", &[], vec![1.0]);
    let onep = b.op("Add", &[&exp, &one], vec![]);
    let log = b.op("Log", &[&onep], vec![]);
    let sp = b.op("Add", &[&relu, &log], vec![]);
    let min = b.floats("scale_min", &[], vec![s.scale_min as f32]);
    b.op_into("Max", &[&sp, &min], vec![], "scale");
    b.op_into("Tanh", &["loc"], vec![], "action");
    let (two, end) = (b.ints("at2", &[2]), b.ints("at_end", &[a as i64]));
    b.op_into("Slice", &["action", &two, &end, &ax0], vec![], "message");
    let (f, kk) = (s.node_dim, s.neighbours);
    let graph = pb::GraphProto {
        node: b.nodes,
        name: format!("skein_actor_{head}"),
        initializer: b.inits,
        doc_string: doc.into(),
        input: vec![
            float_value("node", &[f], "this agent's node features (policy.json: node)"),
            float_value("neighbour_nodes", &[kk, f], "each neighbour slot's node features (zeros where empty)"),
            float_value("neighbour_edges", &[kk, s.edge_dim], "edge features of neighbour j -> this agent"),
            float_value("neighbour_mask", &[kk], "1 where the slot holds a neighbour within r_c, else 0"),
        ],
        output: vec![
            float_value("action", &[a], "tanh(loc): the deterministic action, movement then message"),
            float_value("message", &[a - 2], "the message entries of the action"),
            float_value("loc", &[a], "the TanhNormal's loc (pre-tanh mean)"),
            float_value("scale", &[a], "the TanhNormal's scale"),
        ],
        ..Default::default()
    };
    Ok(pb::ModelProto {
        ir_version: IR_VERSION,
        opset_import: vec![pb::OperatorSetIdProto { domain: String::new(), version: OPSET }],
        producer_name: "skein".into(),
        producer_version: env!("CARGO_PKG_VERSION").into(),
        doc_string: doc.into(),
        graph: Some(graph),
        metadata_props: meta
            .iter()
            .map(|(k, v)| pb::StringStringEntryProto { key: k.clone(), value: v.clone() })
            .collect(),
        ..Default::default()
    })
}
