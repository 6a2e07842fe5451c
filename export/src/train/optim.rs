//! The optimiser of the official recipe, written out because Burn's pieces differ from it:
//!
//! - gradient clipping by the **global** norm over all parameters (`torch.nn.utils.clip_grad_norm_`:
//!   `g <- g * min(1, max_norm / (|g|_2 + 1e-6))`), where Burn's clipping is per tensor;
//! - AdamW (torch semantics: decoupled decay `p <- p (1 - lr wd)`, bias-corrected moments,
//!   `eps` outside the square root) with weight decay on weight matrices only, never on biases,
//!   norm parameters or 1-D tensors;
//! - constant or cosine learning rate with linear warm-up.
//!
//! State is keyed by the parameter's module path (stable across processes, unlike Burn's
//! parameter ids), saved as safetensors next to the weights; a resumed run continues with the
//! same moments bit for bit. Frozen parameters (CLIP trunk, buffers, workspace bounds) have no
//! gradient and are never touched.

use std::collections::BTreeMap;
use std::path::Path;

use burn::module::{Module, ModuleMapper, ModuleVisitor, Param};
use burn::tensor::{Gradients, Tensor, TensorData};
use flowactor_runtime::config::train::{OptimizerConfig, Schedule};

use super::TrainError;

/// A parameter's gradient, flattened (rank-erased so all live in one map).
struct Grad {
    flat: Tensor<1>,
    rank: usize,
}

/// Collects every trainable parameter's gradient by module path.
struct Collect<'a> {
    grads: &'a Gradients,
    path: Vec<String>,
    out: BTreeMap<String, Grad>,
}

impl ModuleVisitor for Collect<'_> {
    fn enter_module(&mut self, name: &str, _container_type: &str) {
        self.path.push(name.to_string());
    }

    fn exit_module(&mut self, _name: &str, _container_type: &str) {
        self.path.pop();
    }

    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        if !param.is_require_grad() {
            return;
        }
        if let Some(g) = param.val().grad(self.grads) {
            let n = g.shape().num_elements();
            self.out.insert(self.path.join("."), Grad { flat: g.reshape([n]), rank: D });
        }
    }
}

/// Adam moments of one parameter (flattened).
#[derive(Clone)]
struct Moments {
    m: Tensor<1>,
    v: Tensor<1>,
}

/// AdamW with global-norm clipping; see the module docs.
pub struct AdamW {
    cfg: OptimizerConfig,
    eps: f64,
    /// Steps taken (the bias-correction exponent).
    pub(crate) step: u64,
    state: BTreeMap<String, Moments>,
}

impl std::fmt::Debug for AdamW {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "AdamW(step {}, {} parameters)", self.step, self.state.len())
    }
}

/// What one optimiser step saw.
#[derive(Debug, Clone, Copy)]
pub struct StepInfo {
    /// Global gradient norm before clipping.
    pub grad_norm: f32,
    pub lr: f64,
}

impl AdamW {
    pub fn new(cfg: &OptimizerConfig) -> Self {
        // torch.optim.AdamW's default epsilon (Burn's is 1e-5).
        Self { cfg: cfg.clone(), eps: 1e-8, step: 0, state: BTreeMap::new() }
    }

    /// Learning rate at step `step` (0-based) of `total`.
    pub fn lr_at(&self, step: usize, total: usize) -> f64 {
        let base = self.cfg.learning_rate;
        let warm = self.cfg.warmup_steps;
        if step < warm {
            return base * (step + 1) as f64 / warm as f64;
        }
        match self.cfg.schedule {
            Schedule::Constant => base,
            Schedule::Cosine => {
                let span = total.saturating_sub(warm).max(1) as f64;
                let p = ((step - warm) as f64 / span).min(1.0);
                base * 0.5 * (1.0 + (std::f64::consts::PI * p).cos())
            }
        }
    }

    /// One step: clip `grads` by their global norm and update `model`'s trainable parameters.
    pub fn step<M: Module>(&mut self, model: M, grads: &Gradients, lr: f64) -> Result<(M, StepInfo), TrainError> {
        let mut collect = Collect { grads, path: Vec::new(), out: BTreeMap::new() };
        model.visit(&mut collect);
        let mut grads = collect.out;
        if grads.is_empty() {
            return Err(TrainError::Internal("no parameter received a gradient".into()));
        }
        let squares: Vec<Tensor<1>> = grads.values().map(|g| g.flat.clone().powf_scalar(2.0).sum()).collect();
        let total = Tensor::cat(squares, 0).sum().sqrt();
        let grad_norm = total
            .into_data()
            .try_to_vec::<f32>()
            .map_err(|e| TrainError::Internal(format!("reading the gradient norm: {e:?}")))?
            .first()
            .copied()
            .unwrap_or(0.0);
        if !grad_norm.is_finite() {
            return Err(TrainError::Diverged { step: self.step as usize, what: format!("gradient norm {grad_norm}") });
        }
        let coef = (self.cfg.grad_clip_norm / (f64::from(grad_norm) + 1e-6)).min(1.0);
        if coef < 1.0 {
            for g in grads.values_mut() {
                g.flat = g.flat.clone() * coef;
            }
        }
        self.step += 1;
        let t = self.step as i32;
        let [b1, b2] = self.cfg.betas;
        let mut mapper = Update {
            grads,
            state: &mut self.state,
            path: Vec::new(),
            lr,
            b1,
            b2,
            bias1: 1.0 - b1.powi(t),
            bias2: 1.0 - b2.powi(t),
            eps: self.eps,
            wd: self.cfg.weight_decay,
        };
        let model = model.map(&mut mapper);
        Ok((model, StepInfo { grad_norm, lr }))
    }

    /// Saves the moments and step count to `path` (safetensors).
    pub fn save(&self, path: &Path) -> Result<(), TrainError> {
        let mut tensors: Vec<(String, Vec<u8>, usize)> = Vec::new();
        for (name, m) in &self.state {
            for (kind, t) in [("m", &m.m), ("v", &m.v)] {
                let v = t
                    .clone()
                    .into_data()
                    .try_to_vec::<f32>()
                    .map_err(|e| TrainError::Internal(format!("optimizer state {name}: {e:?}")))?;
                let n = v.len();
                tensors.push((format!("{kind}:{name}"), v.iter().flat_map(|x| x.to_le_bytes()).collect(), n));
            }
        }
        let views: Vec<(String, safetensors::tensor::TensorView<'_>)> = tensors
            .iter()
            .map(|(k, bytes, n)| {
                safetensors::tensor::TensorView::new(safetensors::Dtype::F32, vec![*n], bytes)
                    .map(|v| (k.clone(), v))
                    .map_err(|e| TrainError::Internal(format!("optimizer state {k}: {e}")))
            })
            .collect::<Result<_, _>>()?;
        let mut meta = std::collections::HashMap::new();
        meta.insert("step".to_string(), self.step.to_string());
        safetensors::serialize_to_file(views, Some(meta), path)
            .map_err(|e| TrainError::Checkpoint { path: path.to_path_buf(), reason: e.to_string() })
    }

    /// Loads what [`AdamW::save`] wrote, with tensors on `device`.
    pub fn load(&mut self, path: &Path, device: &burn::tensor::Device) -> Result<(), TrainError> {
        let err = |reason: String| TrainError::Checkpoint { path: path.to_path_buf(), reason };
        let bytes = std::fs::read(path).map_err(|e| err(e.to_string()))?;
        let (_, meta) = safetensors::SafeTensors::read_metadata(&bytes).map_err(|e| err(e.to_string()))?;
        let step = meta
            .metadata()
            .as_ref()
            .and_then(|m| m.get("step"))
            .and_then(|s| s.parse::<u64>().ok())
            .ok_or_else(|| err("no `step` in the metadata".into()))?;
        let st = safetensors::SafeTensors::deserialize(&bytes).map_err(|e| err(e.to_string()))?;
        let mut state: BTreeMap<String, Moments> = BTreeMap::new();
        let read = |key: &str| -> Result<Tensor<1>, TrainError> {
            let view = st.tensor(key).map_err(|e| err(format!("{key}: {e}")))?;
            let v: Vec<f32> =
                view.data().chunks_exact(4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])).collect();
            let n = v.len();
            Ok(Tensor::from_data(TensorData::new(v, [n]), device))
        };
        for name in st.names() {
            if let Some(p) = name.strip_prefix("m:") {
                let m = read(name)?;
                let v = read(&format!("v:{p}"))?;
                state.insert(p.to_string(), Moments { m, v });
            }
        }
        self.step = step;
        self.state = state;
        Ok(())
    }
}

struct Update<'a> {
    grads: BTreeMap<String, Grad>,
    state: &'a mut BTreeMap<String, Moments>,
    path: Vec<String>,
    lr: f64,
    b1: f64,
    b2: f64,
    bias1: f64,
    bias2: f64,
    eps: f64,
    wd: f64,
}

impl ModuleMapper for Update<'_> {
    fn enter_module(&mut self, name: &str, _container_type: &str) {
        self.path.push(name.to_string());
    }

    fn exit_module(&mut self, _name: &str, _container_type: &str) {
        self.path.pop();
    }

    fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
        let path = self.path.join(".");
        let Some(grad) = self.grads.remove(&path) else {
            return param;
        };
        let (id, tensor, mapper) = param.consume();
        let shape = tensor.dims();
        let n = grad.flat.shape().num_elements();
        let w = tensor.inner().reshape([n]);
        let g = grad.flat;
        let (m, v) = match self.state.remove(&path) {
            Some(s) => {
                (s.m * self.b1 + g.clone() * (1.0 - self.b1), s.v * self.b2 + g.powf_scalar(2.0) * (1.0 - self.b2))
            }
            None => (g.clone() * (1.0 - self.b1), g.powf_scalar(2.0) * (1.0 - self.b2)),
        };
        // Weight matrices decay; biases, norm parameters and other 1-D tensors do not.
        let decays = grad.rank >= 2 && !path.contains("norm");
        let w = if decays && self.wd > 0.0 { w * (1.0 - self.lr * self.wd) } else { w };
        let denom = (v.clone() / self.bias2).sqrt() + self.eps;
        let w = w - (m.clone() / denom) * (self.lr / self.bias1);
        self.state.insert(path, Moments { m, v });
        let updated = w.reshape(shape).autodiff().require_grad();
        Param::from_mapped_value(id, updated, mapper)
    }
}
