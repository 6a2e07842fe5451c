//! A model artifact's weights read back under the checkpoint keys the model is built from: the
//! inverse of [`super::emit`]'s layout, so a deployed policy can be fine-tuned from its artifact
//! alone (training's `init`), and a user can check what an artifact holds.
//!
//! Each float initializer of the two graphs is either a parameter or one of the constants the
//! tracer derives from the configuration (rotary and time frequencies, the baked workspace,
//! the time-index embedding, `scalar_`/`const_` values), which are left out because the model
//! recomputes them. A parameter maps back exactly: an embedding table loses the unit axes it was
//! traced with for broadcasting; a matrix-product weight (`[in, out]` in the graph) is transposed to
//! PyTorch's `[out, in]`; the `in_proj_{q,k,v}` parts, which the encoder and denoiser graphs
//! share out between them, are packed into `in_proj_weight` and `in_proj_bias` again; a
//! convolution with BatchNorm folded in (the CLIP trunk) gets an identity BatchNorm, which
//! folds back to the same weights. This must never guess: a part missing, a tensor that two
//! graphs hold with different values, or data that is not f32 is an error naming the tensor.

use std::collections::{BTreeMap, HashMap, HashSet};

use burn::tensor::Device;
use flowactor_runtime::artifact::Artifact;
use flowactor_runtime::config::PolicyConfig;
use prost::Message;
use tract_onnx::pb;

use super::graph::FLOAT;
use super::{DENOISER_SCOPE, ExportError};
use crate::model::clip_rn50::BN_EPS;

/// A tensor read from a graph: its shape and f32 values.
type Tensor = (Vec<usize>, Vec<f32>);
use crate::import::Checkpoint;
use crate::model::FlowMatchActor;

/// Leaves the tracer computes from the configuration, not parameters.
const DERIVED: [&str; 4] = ["frequencies", "time_index_embedding", "workspace_min", "workspace_half_span"];

fn bad(artifact: &Artifact, reason: String) -> ExportError {
    ExportError::Manifest(format!("{}: the artifact's weights: {reason}", artifact.dir.display()))
}

/// The model `artifact` holds, built for `cfg` (normally the manifest's own policy; a training
/// file's policy must describe the same tensors, or the error names the first that differs).
pub fn model_from_artifact(
    artifact: &Artifact,
    cfg: &PolicyConfig,
    device: &Device,
) -> Result<FlowMatchActor, ExportError> {
    let mut checkpoint = checkpoint_from_artifact(artifact)?;
    let w = &artifact.manifest.workspace;
    checkpoint.insert_f32("workspace_normalizer", vec![2, 3], [w.min, w.max].concat());
    Ok(FlowMatchActor::from_checkpoint(cfg, checkpoint, device)?)
}

/// Fields of a policy configuration a fine-tune may change without changing what the weights
/// mean: the name, regularisation, and how the trajectory is sampled (the weights do not depend
/// on the horizon or the number of Euler steps).
const FREE_TO_CHANGE: [&str; 4] = ["name", "dropout", "denoising_steps", "horizon"];

/// The fields (dotted paths) where `wanted` describes a different function than the artifact's
/// own policy `trained`, apart from [`FREE_TO_CHANGE`]; empty when the weights mean the same.
pub fn policy_differences(trained: &PolicyConfig, wanted: &PolicyConfig) -> Vec<String> {
    fn walk(path: &str, a: &toml::Value, b: &toml::Value, out: &mut Vec<String>) {
        match (a, b) {
            (toml::Value::Table(x), toml::Value::Table(y)) => {
                let keys: std::collections::BTreeSet<&String> = x.keys().chain(y.keys()).collect();
                for k in keys {
                    let p = if path.is_empty() { k.clone() } else { format!("{path}.{k}") };
                    match (x.get(k), y.get(k)) {
                        (Some(a), Some(b)) => walk(&p, a, b, out),
                        _ => out.push(p),
                    }
                }
            }
            _ if a != b => out.push(format!("{path} ({a} in the artifact, {b} here)")),
            _ => {}
        }
    }
    let (Ok(a), Ok(b)) = (toml::Value::try_from(trained), toml::Value::try_from(wanted)) else {
        return vec!["the configuration cannot be compared".into()];
    };
    let mut out = Vec::new();
    walk("", &a, &b, &mut out);
    out.retain(|p| !FREE_TO_CHANGE.iter().any(|f| p == f || p.starts_with(&format!("{f} "))));
    out
}

/// The parameters of `artifact` under the model's checkpoint keys (the workspace bounds, which
/// the manifest holds, excepted).
pub fn checkpoint_from_artifact(artifact: &Artifact) -> Result<Checkpoint, ExportError> {
    let mut tensors: BTreeMap<String, Tensor> = BTreeMap::new();
    let denoiser_scope = format!("{DENOISER_SCOPE}/");
    for (file, bytes, scope) in
        [("encoder.onnx", &artifact.encoder, ""), ("denoiser.onnx", &artifact.denoiser, denoiser_scope.as_str())]
    {
        let model = pb::ModelProto::decode(bytes.as_slice()).map_err(|e| bad(artifact, format!("{file}: {e}")))?;
        let graph = model.graph.ok_or_else(|| bad(artifact, format!("{file} has no graph")))?;
        // Initializers a MatMul takes as its right operand hold [in, out] weights.
        let matmul_rhs: HashSet<&str> = graph
            .node
            .iter()
            .filter(|n| n.op_type == "MatMul")
            .filter_map(|n| n.input.get(1))
            .map(String::as_str)
            .collect();
        for init in &graph.initializer {
            let leaf = init.name.rsplit('/').next().unwrap_or(&init.name);
            if init.data_type != FLOAT
                || leaf.starts_with("scalar_")
                || leaf.starts_with("const_")
                || DERIVED.contains(&leaf)
            {
                continue;
            }
            let path = init.name.strip_prefix(scope).unwrap_or(&init.name);
            let mut shape: Vec<usize> = init.dims.iter().map(|&d| d as usize).collect();
            let mut values = f32_values(init).map_err(|e| bad(artifact, format!("{file}: `{}`: {e}", init.name)))?;
            if matmul_rhs.contains(init.name.as_str()) && shape.len() == 2 {
                values = transpose(&values, shape[0], shape[1]);
                shape.swap(0, 1);
            }
            let key = path.replace('/', ".");
            if key.ends_with("_embed.weight") {
                // An embedding table ([n, C] in the model) is traced with broadcasting unit axes.
                while shape.len() > 2 && shape[0] == 1 {
                    shape.remove(0);
                }
            }
            match tensors.get(&key) {
                Some(seen) if *seen != (shape.clone(), values.clone()) => {
                    return Err(bad(artifact, format!("`{key}` differs between the two graphs")));
                }
                Some(_) => {}
                None => {
                    tensors.insert(key, (shape, values));
                }
            }
        }
    }
    let mut checkpoint = Checkpoint::default();
    pack_in_projections(artifact, &mut tensors)?;
    for (key, (shape, values)) in tensors {
        match batch_norm_of(&key) {
            Some(bn) if shape.len() == 1 && key.ends_with(".bias") => {
                // The folded bias is the BatchNorm's shift; the convolution itself has none.
                let c = shape[0];
                checkpoint.insert_f32(format!("{bn}.weight"), vec![c], vec![1.0; c]);
                checkpoint.insert_f32(format!("{bn}.bias"), vec![c], values);
                checkpoint.insert_f32(format!("{bn}.running_mean"), vec![c], vec![0.0; c]);
                // The fold computes 1 / sqrt(var + eps) in f64: 1 to within f32 rounding here.
                checkpoint.insert_f32(format!("{bn}.running_var"), vec![c], vec![(1.0 - BN_EPS) as f32; c]);
            }
            _ => checkpoint.insert_f32(key, shape, values),
        }
    }
    Ok(checkpoint)
}

/// The BatchNorm folded into the CLIP trunk's convolution `key` names (`...convK.bias` ->
/// `...bnK`, `...downsample.0.bias` -> `...downsample.1`), if it is one.
fn batch_norm_of(key: &str) -> Option<String> {
    let module = key.strip_suffix(".bias").or_else(|| key.strip_suffix(".weight"))?;
    if !module.starts_with("encoder.backbone.") {
        return None;
    }
    if let Some(base) = module.strip_suffix(".downsample.0") {
        return Some(format!("{base}.downsample.1"));
    }
    let (base, last) = module.rsplit_once('.')?;
    let k = last.strip_prefix("conv")?;
    Some(format!("{base}.bn{k}"))
}

/// Packs `<a>.in_proj_{q,k,v}_{weight,bias}` into `<a>.in_proj_weight` ([3C, C], rows q, k, v)
/// and `<a>.in_proj_bias` ([3C]).
fn pack_in_projections(artifact: &Artifact, tensors: &mut BTreeMap<String, Tensor>) -> Result<(), ExportError> {
    let mut parts: HashMap<String, [Option<Tensor>; 6]> = HashMap::new();
    let keys: Vec<String> = tensors.keys().filter(|k| k.contains(".in_proj_")).cloned().collect();
    for key in keys {
        let Some((base, leaf)) = key.rsplit_once(".in_proj_") else { continue };
        let slot = match leaf {
            "q_weight" => 0,
            "k_weight" => 1,
            "v_weight" => 2,
            "q_bias" => 3,
            "k_bias" => 4,
            "v_bias" => 5,
            _ => return Err(bad(artifact, format!("`{key}` is no part of a packed in-projection"))),
        };
        let t = tensors.remove(&key).ok_or_else(|| bad(artifact, format!("`{key}` vanished")))?;
        parts.entry(base.to_string()).or_default()[slot] = Some(t);
    }
    for (base, slots) in parts {
        let missing =
            |what: &str| bad(artifact, format!("`{base}.in_proj_{what}` is missing (the graphs hold its other parts)"));
        let [q, k, v, qb, kb, vb] = slots;
        let (q, k, v) = (
            q.ok_or_else(|| missing("q_weight"))?,
            k.ok_or_else(|| missing("k_weight"))?,
            v.ok_or_else(|| missing("v_weight"))?,
        );
        let c = q.0[1];
        if [&q, &k, &v].iter().any(|t| t.0 != [c, c]) {
            return Err(bad(artifact, format!("`{base}`'s q, k and v projections are not all {c}x{c}")));
        }
        // Each part was transposed to [out, in] above; stacking them gives the packed rows.
        let w: Vec<f32> = [q.1, k.1, v.1].concat();
        tensors.insert(format!("{base}.in_proj_weight"), (vec![3 * c, c], w));
        match (qb, kb, vb) {
            (Some(a), Some(b), Some(d)) => {
                tensors.insert(format!("{base}.in_proj_bias"), (vec![3 * c], [a.1, b.1, d.1].concat()));
            }
            (None, None, None) => {}
            _ => return Err(bad(artifact, format!("`{base}` has biases on some of q, k and v only"))),
        }
    }
    Ok(())
}

fn f32_values(t: &pb::TensorProto) -> Result<Vec<f32>, String> {
    let n: usize = t.dims.iter().map(|&d| d as usize).product();
    let values: Vec<f32> = if !t.raw_data.is_empty() {
        t.raw_data.chunks_exact(4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])).collect()
    } else {
        t.float_data.clone()
    };
    if values.len() != n {
        return Err(format!("{} values for shape {:?}", values.len(), t.dims));
    }
    Ok(values)
}

fn transpose(v: &[f32], rows: usize, cols: usize) -> Vec<f32> {
    (0..cols).flat_map(|c| (0..rows).map(move |r| v[r * cols + c])).collect()
}
