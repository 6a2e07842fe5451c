//! The tract executor: parses, checks and runs the artifact's ONNX graphs. It is the reference
//! the runtime's own plan is compared against, and what `flowactor-export check` runs. Every run
//! allocates (tract has no CPU arena): never use it inside the control loop's hot path.

use std::path::Path;

use tract_onnx::pb::ModelProto;
use tract_onnx::prelude::*;
use tract_onnx::tract_hir::prelude::tract_ndarray;

use super::{ArtifactError, DType, GraphSpec, Manifest, TensorSpec};

/// Checks that the graph's own inputs and outputs are exactly the ones `spec` declares.
pub(crate) fn check_declared(path: &Path, bytes: &[u8], spec: &GraphSpec) -> Result<(), ArtifactError> {
    let err = |reason: String| ArtifactError::Graph { path: path.to_path_buf(), reason };
    let proto: ModelProto = prost::Message::decode(bytes).map_err(|e| err(format!("not an ONNX model: {e}")))?;
    let graph = proto.graph.ok_or_else(|| err("ONNX model has no graph".into()))?;
    let declared = |list: &[tract_onnx::pb::ValueInfoProto]| -> Vec<(String, Vec<usize>)> {
        list.iter()
            .map(|v| {
                let dims = match v.r#type.as_ref().and_then(|t| t.value.as_ref()) {
                    Some(tract_onnx::pb::type_proto::Value::TensorType(t)) => t
                        .shape
                        .as_ref()
                        .map(|s| {
                            s.dim
                                .iter()
                                .map(|d| match d.value {
                                    Some(tract_onnx::pb::tensor_shape_proto::dimension::Value::DimValue(x)) => {
                                        x as usize
                                    }
                                    _ => 0,
                                })
                                .collect()
                        })
                        .unwrap_or_default(),
                    _ => Vec::new(),
                };
                (v.name.clone(), dims)
            })
            .collect()
    };
    let initializers: std::collections::HashSet<&str> = graph.initializer.iter().map(|t| t.name.as_str()).collect();
    let graph_inputs: Vec<(String, Vec<usize>)> =
        declared(&graph.input).into_iter().filter(|(n, _)| !initializers.contains(n.as_str())).collect();
    for (kind, ours, theirs) in
        [("input", &spec.inputs, graph_inputs), ("output", &spec.outputs, declared(&graph.output))]
    {
        if ours.len() != theirs.len() {
            return Err(err(format!("the graph has {} {kind}s, the manifest declares {}", theirs.len(), ours.len())));
        }
        for (m, (name, dims)) in ours.iter().zip(&theirs) {
            if &m.name != name {
                return Err(err(format!("{kind} `{name}` of the graph is `{}` in the manifest", m.name)));
            }
            if &m.shape != dims {
                return Err(err(format!(
                    "{kind} `{name}` has shape {dims:?} in the graph, {:?} in the manifest",
                    m.shape
                )));
            }
        }
    }
    Ok(())
}

/// `typed` moved onto the NVIDIA GPU by tract-cuda: device copies at the graph's edges are part of
/// the transform, so inputs and outputs stay host tensors.
#[cfg(feature = "cuda")]
fn on_gpu(mut typed: TypedModel) -> Result<TypedModel, String> {
    use tract_onnx::tract_core::transform::ModelTransform;
    // Probe the driver first: without one, cudarc panics where this returns an error.
    tract_cuda::utils::ensure_cuda_runtime_dependencies("the cuda engine needs an NVIDIA driver and GPU")
        .map_err(|e| format!("tract-cuda: {e:#}"))?;
    tract_cuda::CudaTransform.transform(&mut typed).map_err(|e| format!("tract-cuda: {e:#}"))?;
    typed.into_optimized().map_err(|e| format!("tract-cuda: {e:#}"))
}

/// Without the `cuda` feature there is no GPU engine to move `typed` to.
#[cfg(not(feature = "cuda"))]
fn on_gpu(_typed: TypedModel) -> Result<TypedModel, String> {
    Err("the cuda engine needs flowactor-runtime built with the `cuda` cargo feature".into())
}

/// One graph, optimised by tract for its declared shapes.
#[derive(Debug)]
pub struct TractGraph {
    plan: std::sync::Arc<TypedRunnableModel>,
    inputs: Vec<TensorSpec>,
    outputs: Vec<TensorSpec>,
}

/// Named f32 tensors on the host.
pub type Tensors = Vec<(String, Vec<f32>)>;

impl TractGraph {
    /// Parses `bytes` with tract, fixes the input shapes from `spec` and optimises.
    pub fn new(path: &Path, bytes: &[u8], spec: &GraphSpec) -> Result<Self, ArtifactError> {
        Self::new_on(path, bytes, spec, false)
    }

    /// As [`Self::new`], on an NVIDIA GPU through tract-cuda when `cuda` (which needs the `cuda`
    /// cargo feature: without it, asking for the GPU is an error naming the feature).
    pub fn new_on(path: &Path, bytes: &[u8], spec: &GraphSpec, cuda: bool) -> Result<Self, ArtifactError> {
        let err = |e: TractError| ArtifactError::Graph { path: path.to_path_buf(), reason: format!("tract: {e:#}") };
        let mut model = tract_onnx::onnx().model_for_read(&mut &bytes[..]).map_err(err)?;
        for (i, t) in spec.inputs.iter().enumerate() {
            let fact = match t.dtype {
                DType::F32 => f32::fact(&t.shape).into(),
                DType::I64 => i64::fact(&t.shape).into(),
            };
            model = model.with_input_fact(i, fact).map_err(err)?;
        }
        let typed = model.into_optimized().map_err(err)?;
        let typed = if cuda {
            on_gpu(typed).map_err(|reason| ArtifactError::Graph { path: path.to_path_buf(), reason })?
        } else {
            typed
        };
        let plan = typed.into_runnable().map_err(err)?;
        Ok(Self { plan, inputs: spec.inputs.clone(), outputs: spec.outputs.clone() })
    }

    /// Runs the graph on named inputs (any order), returning every output by name.
    pub fn run(&self, inputs: &[(&str, &[f32])]) -> Result<Tensors, String> {
        let mut values = TVec::new();
        for spec in &self.inputs {
            let data = inputs
                .iter()
                .find(|(n, _)| *n == spec.name)
                .map(|(_, d)| *d)
                .ok_or_else(|| format!("missing input `{}`", spec.name))?;
            if data.len() != spec.len() {
                return Err(format!(
                    "input `{}` has {} values, shape {:?} needs {}",
                    spec.name,
                    data.len(),
                    spec.shape,
                    spec.len()
                ));
            }
            let arr =
                tract_ndarray::ArrayD::from_shape_vec(spec.shape.clone(), data.to_vec()).map_err(|e| e.to_string())?;
            values.push(Tensor::from(arr).into());
        }
        let out = self.plan.run(values).map_err(|e| format!("{e:#}"))?;
        out.iter()
            .zip(&self.outputs)
            .map(|(v, spec)| {
                let view = v.to_plain_array_view::<f32>().map_err(|e| format!("output `{}`: {e}", spec.name))?;
                Ok((spec.name.clone(), view.iter().copied().collect()))
            })
            .collect()
    }
}

/// Both graphs of an artifact on tract, with the reference Euler loop.
#[derive(Debug)]
pub struct TractPolicy {
    pub manifest: Manifest,
    pub encoder: TractGraph,
    pub denoiser: TractGraph,
}

/// What one reference rollout produced.
#[derive(Debug, Clone)]
pub struct Rollout {
    /// Encoder outputs by name.
    pub cache: Tensors,
    /// Denoiser output of the first step: velocity (T, nhand, 9) and openness logit (T, nhand, 1).
    pub first_velocity: Vec<f32>,
    pub first_open_logit: Vec<f32>,
    /// (T, nhand, 8): xyz metres, quaternion xyzw, openness.
    pub trajectory: Vec<f32>,
}

impl TractPolicy {
    pub fn new(artifact: &super::Artifact) -> Result<Self, ArtifactError> {
        let g = &artifact.manifest.graphs;
        Ok(Self {
            manifest: artifact.manifest.clone(),
            encoder: TractGraph::new(&artifact.dir.join(&g.encoder.file), &artifact.encoder, &g.encoder)?,
            denoiser: TractGraph::new(&artifact.dir.join(&g.denoiser.file), &artifact.denoiser, &g.denoiser)?,
        })
    }

    /// Encoder once, then the Euler loop from `noise` (T, nhand, 9) over the denoiser graph.
    pub fn rollout(
        &self,
        rgb: &[f32],
        scene_xyz: &[f32],
        text: &[f32],
        proprio: &[f32],
        noise: &[f32],
    ) -> Result<Rollout, String> {
        let cache =
            self.encoder.run(&[("rgb", rgb), ("scene_xyz", scene_xyz), ("text", text), ("proprio", proprio)])?;
        self.denoise(cache, noise)
    }

    /// The Euler loop from `noise` over the denoiser graph on the encoder outputs `cache` (another
    /// engine's, for example, to compare two denoisers on one density-biased sample).
    pub fn denoise(&self, cache: Tensors, noise: &[f32]) -> Result<Rollout, String> {
        let m = &self.manifest;
        let steps = m.denoising_steps;
        let mut x = noise.to_vec();
        let mut first = None;
        let mut logits = Vec::new();
        for k in 0..steps {
            let t_now = (steps - k) as f32 / steps as f32;
            let t_next = (steps - k - 1) as f32 / steps as f32;
            let t = [t_now];
            let mut inputs: Vec<(&str, &[f32])> = vec![("x_t", &x), ("t", &t)];
            for (name, v) in &cache {
                if self.denoiser.inputs.iter().any(|i| &i.name == name) {
                    inputs.push((name, v));
                }
            }
            let out = self.denoiser.run(&inputs)?;
            let get = |n: &str| {
                out.iter().find(|(name, _)| name == n).map(|(_, v)| v.clone()).ok_or(format!("no output {n}"))
            };
            let v = get("velocity")?;
            logits = get("open_logit")?;
            if first.is_none() {
                first = Some((v.clone(), logits.clone()));
            }
            let dt = t_now - t_next;
            x.iter_mut().zip(&v).for_each(|(a, b)| *a -= dt * b);
        }
        let (first_velocity, first_open_logit) = first.ok_or("no denoising step")?;
        let mut trajectory = Vec::with_capacity(x.len() / 9 * 8);
        for (state, logit) in x.chunks(9).zip(&logits) {
            trajectory.extend_from_slice(&m.workspace.pose(state, *logit).map_err(|e| e.to_string())?);
        }
        Ok(Rollout { cache, first_velocity, first_open_logit, trajectory })
    }
}
