//! Where a module's tensors come from: a seeded random initialisation (training from scratch) or
//! an official checkpoint (import). Every component builds itself through [`Vars`], prefixing
//! names the way the official module tree does (`encoder.vl_attention.attn_layers.0...`), so the
//! Burn module tree mirrors the checkpoint keys by construction and there is one constructor per
//! component, not one for training and another for import.
//!
//! Shapes given here are PyTorch's (`Linear` weights `[out, in]`); [`Vars::linear`] transposes
//! into Burn's `[in, out]` layout.

use std::cell::RefCell;
use std::collections::HashSet;
use std::rc::Rc;

use burn::module::Param;
use burn::nn::{LayerNorm, LayerNormConfig, Linear};
use burn::tensor::{Device, Distribution, Tensor, TensorData};

use crate::import::{Checkpoint, ImportError};

/// How a freshly initialised tensor is filled (PyTorch's defaults for each layer kind).
#[derive(Debug, Clone, Copy)]
pub(crate) enum Init {
    Zeros,
    Ones,
    /// U(-bound, bound).
    Uniform(f64),
    /// N(0, std^2).
    Normal(f64),
}

enum Source {
    Random,
    Checkpoint { checkpoint: Checkpoint, used: HashSet<String> },
}

struct State {
    source: Source,
}

/// A handle on the tensor source at one position of the module tree.
#[derive(Clone)]
pub struct Vars {
    state: Rc<RefCell<State>>,
    prefix: String,
    device: Device,
}

impl std::fmt::Debug for Vars {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "Vars({})", self.prefix)
    }
}

impl Vars {
    /// Random initialisation on `device` (seed the device first for reproducibility).
    pub fn random(device: &Device) -> Self {
        Self {
            state: Rc::new(RefCell::new(State { source: Source::Random })),
            prefix: String::new(),
            device: device.clone(),
        }
    }

    /// Tensors taken from `checkpoint` (keys without the `module.` prefix).
    pub fn checkpoint(checkpoint: Checkpoint, device: &Device) -> Self {
        let source = Source::Checkpoint { checkpoint, used: HashSet::new() };
        Self { state: Rc::new(RefCell::new(State { source })), prefix: String::new(), device: device.clone() }
    }

    /// The same source one level down the module tree.
    pub(crate) fn pp(&self, name: impl std::fmt::Display) -> Self {
        let prefix = if self.prefix.is_empty() { name.to_string() } else { format!("{}.{name}", self.prefix) };
        Self { state: self.state.clone(), prefix, device: self.device.clone() }
    }

    /// Whether tensors come from a checkpoint.
    pub(crate) fn is_checkpoint(&self) -> bool {
        matches!(self.state.borrow().source, Source::Checkpoint { .. })
    }

    pub(crate) fn device(&self) -> &Device {
        &self.device
    }

    fn key(&self, name: &str) -> String {
        if self.prefix.is_empty() { name.to_string() } else { format!("{}.{name}", self.prefix) }
    }

    /// A tensor of PyTorch shape `shape`.
    pub(crate) fn tensor<const D: usize>(
        &self,
        name: &str,
        shape: [usize; D],
        init: Init,
    ) -> Result<Tensor<D>, ImportError> {
        let key = self.key(name);
        let mut state = self.state.borrow_mut();
        match &mut state.source {
            Source::Random => Ok(match init {
                Init::Zeros => Tensor::zeros(shape, &self.device),
                Init::Ones => Tensor::ones(shape, &self.device),
                Init::Uniform(b) => Tensor::random(shape, Distribution::Uniform(-b, b), &self.device),
                Init::Normal(s) => Tensor::random(shape, Distribution::Normal(0.0, s), &self.device),
            }),
            Source::Checkpoint { checkpoint, used } => {
                let data = checkpoint.take_f32(&key, &shape)?;
                used.insert(key);
                Ok(Tensor::from_data(TensorData::new(data, shape), &self.device))
            }
        }
    }

    /// A trainable parameter.
    pub(crate) fn param<const D: usize>(
        &self,
        name: &str,
        shape: [usize; D],
        init: Init,
    ) -> Result<Param<Tensor<D>>, ImportError> {
        Ok(Param::from_tensor(self.tensor(name, shape, init)?))
    }

    /// A parameter that training never updates (frozen trunk, buffers).
    pub(crate) fn frozen<const D: usize>(
        &self,
        name: &str,
        shape: [usize; D],
        init: Init,
    ) -> Result<Param<Tensor<D>>, ImportError> {
        Ok(Param::from_tensor(self.tensor(name, shape, init)?).set_require_grad(false))
    }

    /// A linear layer from `<weight>` `[d_out, d_in]` and `<bias>` `[d_out]`, PyTorch's default
    /// initialisation unless `weight_init` says otherwise.
    pub(crate) fn linear_named(
        &self,
        weight: &str,
        bias: &str,
        d_in: usize,
        d_out: usize,
        weight_init: Option<Init>,
        bias_init: Option<Init>,
    ) -> Result<Linear, ImportError> {
        let default = Init::Uniform(1.0 / (d_in as f64).sqrt());
        let w = self.tensor(weight, [d_out, d_in], weight_init.unwrap_or(default))?.transpose();
        let b = self.tensor(bias, [d_out], bias_init.unwrap_or(default))?;
        Ok(Linear { weight: Param::from_tensor(w), bias: Some(Param::from_tensor(b)) })
    }

    /// `nn.Linear(d_in, d_out)` at this position (`weight`, `bias`).
    pub(crate) fn linear(&self, d_in: usize, d_out: usize) -> Result<Linear, ImportError> {
        self.linear_named("weight", "bias", d_in, d_out, None, None)
    }

    /// `nn.Linear` with Xavier-uniform weights and zero bias init (3DFA's FFN layers).
    pub(crate) fn linear_xavier(&self, d_in: usize, d_out: usize) -> Result<Linear, ImportError> {
        let bound = (6.0 / (d_in + d_out) as f64).sqrt();
        self.linear_named("weight", "bias", d_in, d_out, Some(Init::Uniform(bound)), Some(Init::Zeros))
    }

    /// `nn.Linear` initialised to zero (AdaLN modulation: starts as the identity).
    pub(crate) fn linear_zeros(&self, d_in: usize, d_out: usize) -> Result<Linear, ImportError> {
        self.linear_named("weight", "bias", d_in, d_out, Some(Init::Zeros), Some(Init::Zeros))
    }

    /// `nn.LayerNorm(dim)` (eps 1e-5) at this position.
    pub(crate) fn layer_norm(&self, dim: usize) -> Result<LayerNorm, ImportError> {
        let mut ln = LayerNormConfig::new(dim).init(&self.device);
        ln.gamma = self.param("weight", [dim], Init::Ones)?;
        ln.beta = Some(self.param("bias", [dim], Init::Zeros)?);
        Ok(ln)
    }

    /// Checkpoint keys not taken by any module, for the caller to accept or reject. Empty for a
    /// random initialisation.
    pub(crate) fn unused_keys(&self) -> Vec<String> {
        let state = self.state.borrow();
        match &state.source {
            Source::Random => Vec::new(),
            Source::Checkpoint { checkpoint, used } => {
                let mut keys: Vec<String> = checkpoint.keys().filter(|k| !used.contains(*k)).cloned().collect();
                keys.sort();
                keys
            }
        }
    }
}
