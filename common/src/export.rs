//! A trained policy for use elsewhere: as an ONNX graph (`onnxruntime` and every ONNX runtime
//! run it) and as a safetensors file named like a Stable-Baselines3 / PyTorch state dict.
//!
//! Both give the **deterministic action in the task's units**: the observation scaling is
//! already folded into the first layer of `policy.npz` (the learner folds it when it saves), the
//! output is `tanh` of the last layer (of its mean half, for a Gaussian SAC policy) mapped from
//! `[-1, 1]` to `[action_low, action_high]` as [`EnvSpec::scale_action`] does. So for an
//! observation `s`, `action = low + (tanh(μθ(s)) + 1) / 2 · (high − low)`, the action
//! `awet eval` takes.
//!
//! # ONNX
//! IR version 8, the default domain at opset 17 ([`ONNX_OPSET`]). One input `observation`
//! (`float32 [batch, obs_dim]`), one output `action` (`float32 [batch, act_dim]`); the graph is
//! `Gemm` (`layer{i}.weight` `[in, out]`, `layer{i}.bias`) and `Relu` per hidden layer, then
//! `Gemm`, `Tanh`, `Mul` by `action_half_range` and `Add` of `action_mid`. The model's
//! metadata holds the task, its Gymnasium id and the action bounds.
//!
//! # safetensors
//! float32 tensors named as the `actor` entries of the Stable-Baselines3 policy's state dict,
//! weights `[out, in]` as PyTorch's `nn.Linear` holds them: for TD3 and DDPG (`mu` is
//! `Linear, ReLU, …, Linear, Tanh`) `actor.mu.{2k}.weight` and `.bias`; for SAC
//! `actor.latent_pi.{2k}.*`, `actor.mu.*` and `actor.log_std.*`. The metadata (`__metadata__`)
//! holds the task, the action bounds, the layer layout and the action formula.

use prost::Message;

use crate::mlp::{Dense, Head, MlpPolicy};
use crate::tasks::EnvSpec;

/// The ONNX opset of the default domain the exported graph uses.
pub const ONNX_OPSET: i64 = 17;
/// The ONNX IR version written (the one that goes with opset 17).
pub const ONNX_IR_VERSION: i64 = 8;
/// `format` in both files' metadata.
pub const FORMAT: &str = "awet-policy/1";

/// The error for a policy that does not fit the task it is exported for.
#[derive(Debug, Clone, thiserror::Error)]
#[error("the policy maps {policy_obs} observations to {policy_act} actions; {task} has {task_obs} and {task_act}")]
pub struct ShapeMismatch {
    pub task: String,
    pub policy_obs: usize,
    pub policy_act: usize,
    pub task_obs: usize,
    pub task_act: usize,
}

fn check(policy: &MlpPolicy, spec: &EnvSpec) -> Result<(), ShapeMismatch> {
    if (policy.obs_dim(), policy.act_dim()) == (spec.obs_dim, spec.act_dim()) {
        return Ok(());
    }
    Err(ShapeMismatch {
        task: spec.task.to_string(),
        policy_obs: policy.obs_dim(),
        policy_act: policy.act_dim(),
        task_obs: spec.obs_dim,
        task_act: spec.act_dim(),
    })
}

/// The layers that give the deterministic action's pre-`tanh` value: all of them, with a
/// Gaussian policy's last layer cut to its mean half.
fn deterministic_layers(policy: &MlpPolicy) -> Vec<Dense> {
    let mut layers = policy.layers.clone();
    if let (true, Some(last)) = (policy.head.is_stochastic(), layers.last_mut()) {
        *last = columns(last, 0..policy.act_dim());
    }
    layers
}

/// The columns `range` of a dense layer.
fn columns(l: &Dense, range: std::ops::Range<usize>) -> Dense {
    let weight = (0..l.input).flat_map(|i| l.weight[i * l.output + range.start..i * l.output + range.end].iter().copied()).collect();
    Dense { input: l.input, output: range.len(), weight, bias: l.bias[range.clone()].to_vec() }
}

/// `(mid, half range)` of each action component: `action = mid + half · tanh(…)`.
fn action_affine(spec: &EnvSpec) -> (Vec<f32>, Vec<f32>) {
    let mid = spec.action_low.iter().zip(&spec.action_high).map(|(lo, hi)| ((lo + hi) / 2.0) as f32).collect();
    let half = spec.action_low.iter().zip(&spec.action_high).map(|(lo, hi)| ((hi - lo) / 2.0) as f32).collect();
    (mid, half)
}

fn metadata(spec: &EnvSpec) -> Vec<(String, String)> {
    let json = |v: &[f64]| serde_json::to_string(v).unwrap_or_default();
    vec![
        ("format".into(), FORMAT.into()),
        ("task".into(), spec.task.to_string()),
        ("gymnasium_id".into(), spec.task.gymnasium_id().into()),
        ("action_low".into(), json(&spec.action_low)),
        ("action_high".into(), json(&spec.action_high)),
        ("observation_scaling".into(), "folded into the first layer: the input is the raw observation".into()),
        ("action".into(), "low + (tanh(mu(observation)) + 1) / 2 * (high - low)".into()),
    ]
}

/// The policy as a serialized ONNX model (see the module doc).
pub fn onnx(policy: &MlpPolicy, spec: &EnvSpec) -> Result<Vec<u8>, ShapeMismatch> {
    check(policy, spec)?;
    let layers = deterministic_layers(policy);
    let mut nodes = Vec::new();
    let mut initializers = Vec::new();
    let mut x = "observation".to_owned();
    for (i, l) in layers.iter().enumerate() {
        let (w, b) = (format!("layer{i}.weight"), format!("layer{i}.bias"));
        initializers.push(onnx_proto::tensor(&w, &[l.input, l.output], &l.weight));
        initializers.push(onnx_proto::tensor(&b, &[l.output], &l.bias));
        let y = format!("layer{i}.out");
        nodes.push(onnx_proto::node("Gemm", &[&x, &w, &b], &y));
        x = y;
        if i + 1 < layers.len() {
            let y = format!("layer{i}.relu");
            nodes.push(onnx_proto::node("Relu", &[&x], &y));
            x = y;
        }
    }
    let (mid, half) = action_affine(spec);
    let act = spec.act_dim();
    initializers.push(onnx_proto::tensor("action_half_range", &[act], &half));
    initializers.push(onnx_proto::tensor("action_mid", &[act], &mid));
    nodes.push(onnx_proto::node("Tanh", &[&x], "normalized_action"));
    nodes.push(onnx_proto::node("Mul", &["normalized_action", "action_half_range"], "scaled_action"));
    nodes.push(onnx_proto::node("Add", &["scaled_action", "action_mid"], "action"));
    let graph = onnx_proto::GraphProto {
        node: nodes,
        name: format!("awet_{}_policy", spec.task),
        initializer: initializers,
        input: vec![onnx_proto::value_info("observation", spec.obs_dim)],
        output: vec![onnx_proto::value_info("action", act)],
    };
    let model = onnx_proto::ModelProto {
        ir_version: ONNX_IR_VERSION,
        producer_name: "awet".into(),
        producer_version: env!("CARGO_PKG_VERSION").into(),
        doc_string: format!("AWET policy for {} ({}): observation -> action in the task's units", spec.task, spec.task.gymnasium_id()),
        graph: Some(graph),
        opset_import: vec![onnx_proto::OperatorSetIdProto { domain: String::new(), version: ONNX_OPSET }],
        metadata_props: metadata(spec).into_iter().map(|(key, value)| onnx_proto::StringStringEntryProto { key, value }).collect(),
    };
    Ok(model.encode_to_vec())
}

/// The policy as a safetensors file (see the module doc).
pub fn safetensors(policy: &MlpPolicy, spec: &EnvSpec) -> Result<Vec<u8>, ShapeMismatch> {
    check(policy, spec)?;
    let n = policy.layers.len();
    // (name, PyTorch shape [out, in] or [out], values)
    let mut tensors: Vec<(String, Vec<usize>, Vec<f32>)> = Vec::new();
    let mut push = |name: String, l: &Dense| {
        let transposed = (0..l.output).flat_map(|o| (0..l.input).map(move |i| l.weight[i * l.output + o])).collect();
        tensors.push((format!("{name}.weight"), vec![l.output, l.input], transposed));
        tensors.push((format!("{name}.bias"), vec![l.output], l.bias.clone()));
    };
    let mut layout = Vec::new();
    for (k, l) in policy.layers.iter().enumerate() {
        let last = k + 1 == n;
        match (policy.head.is_stochastic(), last) {
            (false, _) => push(format!("actor.mu.{}", 2 * k), l),
            (true, false) => push(format!("actor.latent_pi.{}", 2 * k), l),
            (true, true) => {
                let act = policy.act_dim();
                push("actor.mu".into(), &columns(l, 0..act));
                push("actor.log_std".into(), &columns(l, act..2 * act));
            }
        }
        layout.push(format!("Linear({}, {})", l.input, l.output));
        layout.push(if last { "Tanh".into() } else { "ReLU".into() });
    }
    let mut meta = metadata(spec);
    meta.push(("layout".into(), layout.join(", ")));
    let form = match policy.head {
        Head::Deterministic => "deterministic",
        Head::TanhGaussian => "sac",
        // SB3's SAC reads `log_std` as log σ; this head's log σ is −6 + 6·sigmoid of it.
        Head::Gaussian => "gaussian (log σ = -6 + 6 sigmoid(log_std), a = clip(tanh(mu) + σ ε, -1, 1))",
    };
    meta.push(("policy".into(), form.into()));
    let bytes: Vec<(String, Vec<usize>, Vec<u8>)> =
        tensors.into_iter().map(|(name, shape, v)| (name, shape, v.iter().flat_map(|x| x.to_le_bytes()).collect())).collect();
    let views = bytes.iter().map(|(name, shape, data)| {
        let view = safetensors::tensor::TensorView::new(safetensors::Dtype::F32, shape.clone(), data).expect("the shape matches the data");
        (name.clone(), view)
    });
    Ok(safetensors::serialize(views, Some(meta.into_iter().collect())).expect("float32 tensors serialize"))
}

/// The subset of `onnx.proto` (onnx/onnx, proto2) the exported graph uses, with its field
/// numbers; prost writes what any protobuf reader of `onnx.proto` reads.
mod onnx_proto {
    #[derive(Clone, PartialEq, prost::Message)]
    pub struct ModelProto {
        #[prost(int64, tag = "1")]
        pub ir_version: i64,
        #[prost(message, repeated, tag = "8")]
        pub opset_import: Vec<OperatorSetIdProto>,
        #[prost(string, tag = "2")]
        pub producer_name: String,
        #[prost(string, tag = "3")]
        pub producer_version: String,
        #[prost(string, tag = "6")]
        pub doc_string: String,
        #[prost(message, optional, tag = "7")]
        pub graph: Option<GraphProto>,
        #[prost(message, repeated, tag = "14")]
        pub metadata_props: Vec<StringStringEntryProto>,
    }

    #[derive(Clone, PartialEq, prost::Message)]
    pub struct OperatorSetIdProto {
        #[prost(string, tag = "1")]
        pub domain: String,
        #[prost(int64, tag = "2")]
        pub version: i64,
    }

    #[derive(Clone, PartialEq, prost::Message)]
    pub struct StringStringEntryProto {
        #[prost(string, tag = "1")]
        pub key: String,
        #[prost(string, tag = "2")]
        pub value: String,
    }

    #[derive(Clone, PartialEq, prost::Message)]
    pub struct GraphProto {
        #[prost(message, repeated, tag = "1")]
        pub node: Vec<NodeProto>,
        #[prost(string, tag = "2")]
        pub name: String,
        #[prost(message, repeated, tag = "5")]
        pub initializer: Vec<TensorProto>,
        #[prost(message, repeated, tag = "11")]
        pub input: Vec<ValueInfoProto>,
        #[prost(message, repeated, tag = "12")]
        pub output: Vec<ValueInfoProto>,
    }

    #[derive(Clone, PartialEq, prost::Message)]
    pub struct NodeProto {
        #[prost(string, repeated, tag = "1")]
        pub input: Vec<String>,
        #[prost(string, repeated, tag = "2")]
        pub output: Vec<String>,
        #[prost(string, tag = "3")]
        pub name: String,
        #[prost(string, tag = "4")]
        pub op_type: String,
    }

    #[derive(Clone, PartialEq, prost::Message)]
    pub struct TensorProto {
        #[prost(int64, repeated, tag = "1")]
        pub dims: Vec<i64>,
        /// `TensorProto.DataType`: 1 is FLOAT.
        #[prost(int32, tag = "2")]
        pub data_type: i32,
        #[prost(string, tag = "8")]
        pub name: String,
        /// Little-endian values, row-major.
        #[prost(bytes = "vec", tag = "9")]
        pub raw_data: Vec<u8>,
    }

    #[derive(Clone, PartialEq, prost::Message)]
    pub struct ValueInfoProto {
        #[prost(string, tag = "1")]
        pub name: String,
        #[prost(message, optional, tag = "2")]
        pub r#type: Option<TypeProto>,
    }

    #[derive(Clone, PartialEq, prost::Message)]
    pub struct TypeProto {
        #[prost(message, optional, tag = "1")]
        pub tensor_type: Option<TensorType>,
    }

    #[derive(Clone, PartialEq, prost::Message)]
    pub struct TensorType {
        #[prost(int32, tag = "1")]
        pub elem_type: i32,
        #[prost(message, optional, tag = "2")]
        pub shape: Option<TensorShapeProto>,
    }

    #[derive(Clone, PartialEq, prost::Message)]
    pub struct TensorShapeProto {
        #[prost(message, repeated, tag = "1")]
        pub dim: Vec<Dimension>,
    }

    /// `TensorShapeProto.Dimension`: a size (`dim_value`) or a named one (`dim_param`).
    #[derive(Clone, PartialEq, prost::Message)]
    pub struct Dimension {
        #[prost(int64, optional, tag = "1")]
        pub dim_value: Option<i64>,
        #[prost(string, optional, tag = "2")]
        pub dim_param: Option<String>,
    }

    const FLOAT: i32 = 1;

    pub fn tensor(name: &str, dims: &[usize], values: &[f32]) -> TensorProto {
        TensorProto {
            dims: dims.iter().map(|&d| d as i64).collect(),
            data_type: FLOAT,
            name: name.into(),
            raw_data: values.iter().flat_map(|v| v.to_le_bytes()).collect(),
        }
    }

    pub fn node(op: &str, inputs: &[&str], output: &str) -> NodeProto {
        NodeProto {
            input: inputs.iter().map(|s| (*s).to_owned()).collect(),
            output: vec![output.into()],
            name: output.into(),
            op_type: op.into(),
        }
    }

    /// A `float32 [batch, size]` graph input or output.
    pub fn value_info(name: &str, size: usize) -> ValueInfoProto {
        let batch = Dimension { dim_value: None, dim_param: Some("batch".into()) };
        let size = Dimension { dim_value: Some(size as i64), dim_param: None };
        ValueInfoProto {
            name: name.into(),
            r#type: Some(TypeProto {
                tensor_type: Some(TensorType { elem_type: FLOAT, shape: Some(TensorShapeProto { dim: vec![batch, size] }) }),
            }),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::tasks::TaskName;

    fn spec() -> EnvSpec {
        EnvSpec { task: TaskName::Pendulum, obs_dim: 2, action_low: vec![-2.0, 0.0], action_high: vec![2.0, 1.0], success_distance: 0.1 }
    }

    /// The ONNX model decodes back to the graph described: its nodes in order, the weights'
    /// bytes, the input and output names; a policy of the wrong shape is refused.
    #[test]
    fn onnx_graph_holds_the_layers() {
        let p = MlpPolicy::from_layers(vec![
            (vec![2, 3], vec![1.0, 2.0, 3.0, 4.0, 5.0, 6.0], vec![0.1, 0.2, 0.3]),
            (vec![3, 2], vec![1.0, -1.0, 0.5, 0.5, 0.0, 2.0], vec![0.0, -0.5]),
        ]);
        let bytes = onnx(&p, &spec()).expect("export");
        let m = onnx_proto::ModelProto::decode(bytes.as_slice()).expect("decode");
        assert_eq!((m.ir_version, m.opset_import[0].version), (ONNX_IR_VERSION, ONNX_OPSET));
        let g = m.graph.expect("graph");
        let ops: Vec<_> = g.node.iter().map(|n| n.op_type.as_str()).collect();
        assert_eq!(ops, ["Gemm", "Relu", "Gemm", "Tanh", "Mul", "Add"]);
        assert_eq!(g.node.last().map(|n| n.output[0].as_str()), Some("action"));
        assert_eq!((g.input[0].name.as_str(), g.output[0].name.as_str()), ("observation", "action"));
        let w0 = g.initializer.iter().find(|t| t.name == "layer0.weight").expect("layer0.weight");
        assert_eq!(w0.dims, [2, 3]);
        assert_eq!(w0.raw_data[4..8], 2.0f32.to_le_bytes());
        let half = g.initializer.iter().find(|t| t.name == "action_half_range").expect("half");
        assert_eq!(half.raw_data, [2.0f32, 0.5].iter().flat_map(|v| v.to_le_bytes()).collect::<Vec<_>>());
        let wrong = MlpPolicy::from_layers(vec![(vec![3, 2], vec![0.0; 6], vec![0.0; 2])]);
        assert!(onnx(&wrong, &spec()).is_err() && safetensors(&wrong, &spec()).is_err());
    }

    /// The safetensors file holds PyTorch-shaped (`[out, in]`) weights under SB3's names, and a
    /// Gaussian policy's last layer split into `mu` and `log_std`.
    #[test]
    fn safetensors_names_and_transposes() {
        let det = MlpPolicy::from_layers(vec![(vec![2, 2], vec![1.0, 2.0, 3.0, 4.0], vec![0.5, -0.5])]);
        let bytes = safetensors(&det, &spec()).expect("export");
        let st = safetensors::SafeTensors::deserialize(&bytes).expect("read");
        let w = st.tensor("actor.mu.0.weight").expect("weight");
        assert_eq!(w.shape(), [2, 2]);
        let vals: Vec<f32> = w.data().chunks(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect();
        assert_eq!(vals, [1.0, 3.0, 2.0, 4.0], "row o holds the weights into output o");
        let sac = MlpPolicy::from_layers(vec![
            (vec![2, 3], vec![0.0; 6], vec![0.0; 3]),
            (vec![3, 4], (0..12).map(|v| v as f32).collect(), vec![1.0, 2.0, 3.0, 4.0]),
        ])
        .with_head(Head::TanhGaussian);
        let bytes = safetensors(&sac, &spec()).expect("export");
        let st = safetensors::SafeTensors::deserialize(&bytes).expect("read");
        let mut names = st.names();
        names.sort();
        assert_eq!(
            names,
            ["actor.latent_pi.0.bias", "actor.latent_pi.0.weight", "actor.log_std.bias", "actor.log_std.weight", "actor.mu.bias", "actor.mu.weight"]
        );
        let b = st.tensor("actor.log_std.bias").expect("bias");
        assert_eq!(b.data(), [3.0f32, 4.0].iter().flat_map(|v| v.to_le_bytes()).collect::<Vec<_>>());
    }
}
