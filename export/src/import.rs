//! Official 3DFA PyTorch checkpoints: read, convert, and check against the model being built.
//!
//! A released checkpoint is `torch.save({"weight": {"module.<key>": tensor}, ...})` with f32, f16
//! or bf16 tensors. [`Checkpoint::from_pth`] reads it with `pytorch-reader` (no Python), strips
//! `module.`, and converts every floating tensor to f32. The model then takes each tensor it
//! needs by key through `Vars`; a missing key or a shape mismatch is an error naming the key and
//! both shapes. Keys the official model builds but never runs are accepted and ignored
//! ([`is_ignored`]); any other unused key is an error, since it means the checkpoint and the
//! policy configuration describe different models.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use half::{bf16, f16};
use pytorch_reader::{DType, PytorchReader};

/// Why a checkpoint could not become a model.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum ImportError {
    #[error("{}: cannot read the checkpoint: {reason}", .path.display())]
    Read { path: PathBuf, reason: String },
    #[error("checkpoint has no tensor `{key}` (the model needs shape {expected:?})")]
    MissingKey { key: String, expected: Vec<usize> },
    #[error("checkpoint tensor `{key}` has shape {found:?}, the model needs {expected:?}")]
    Shape { key: String, expected: Vec<usize>, found: Vec<usize> },
    #[error("checkpoint tensor `{key}` has dtype {found}, the model needs a floating-point tensor (f32, f16, bf16)")]
    Dtype { key: String, found: String },
    #[error(
        "checkpoint tensor `{key}` is not used by a model with this configuration (first of {count} unexpected keys); check the policy config"
    )]
    UnexpectedKey { key: String, count: usize },
    #[error("checkpoint tensor `{key}` holds a non-finite value")]
    NonFinite { key: String },
}

#[derive(Debug, Clone)]
struct Entry {
    shape: Vec<usize>,
    dtype: DType,
    /// f32 values for floating tensors; None for integer ones.
    values: Option<Vec<f32>>,
}

/// A checkpoint's tensors by key (without the `module.` prefix), floating ones as f32.
#[derive(Debug, Clone, Default)]
pub struct Checkpoint {
    entries: HashMap<String, Entry>,
}

impl Checkpoint {
    /// Reads an official `.pth` (weights under the top-level key `weight`, or a bare state dict).
    pub fn from_pth(path: impl AsRef<Path>) -> Result<Self, ImportError> {
        let path = path.as_ref();
        let read_err = |reason: String| ImportError::Read { path: path.to_path_buf(), reason };
        let reader = PytorchReader::with_top_level_key(path, "weight")
            .or_else(|_| PytorchReader::new(path))
            .map_err(|e| read_err(e.to_string()))?;
        if reader.is_empty() {
            return Err(read_err("it holds no tensors".into()));
        }
        let mut entries = HashMap::new();
        for (name, tensor) in reader.tensors() {
            let key = name.strip_prefix("module.").unwrap_or(name).to_string();
            let bytes = tensor.read().map_err(|e| read_err(format!("tensor `{name}`: {e}")))?;
            let values = match tensor.dtype() {
                DType::F32 => {
                    Some(bytes.chunks_exact(4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])).collect())
                }
                DType::F16 => Some(bytes.chunks_exact(2).map(|b| f16::from_le_bytes([b[0], b[1]]).to_f32()).collect()),
                DType::BF16 => {
                    Some(bytes.chunks_exact(2).map(|b| bf16::from_le_bytes([b[0], b[1]]).to_f32()).collect())
                }
                DType::F64 => Some(
                    bytes
                        .chunks_exact(8)
                        .map(|b| f64::from_le_bytes([b[0], b[1], b[2], b[3], b[4], b[5], b[6], b[7]]) as f32)
                        .collect(),
                ),
                _ => None,
            };
            entries.insert(key, Entry { shape: tensor.shape().to_vec(), dtype: tensor.dtype(), values });
        }
        Ok(Self { entries })
    }

    /// Adds or replaces an f32 tensor (for building test checkpoints and converters).
    pub fn insert_f32(&mut self, key: impl Into<String>, shape: Vec<usize>, values: Vec<f32>) {
        self.entries.insert(key.into(), Entry { shape, dtype: DType::F32, values: Some(values) });
    }

    /// Adds or replaces an integer tensor (its values are not kept).
    pub fn insert_i64(&mut self, key: impl Into<String>, shape: Vec<usize>) {
        self.entries.insert(key.into(), Entry { shape, dtype: DType::I64, values: None });
    }

    /// Renames a tensor; false if `from` does not exist.
    pub fn rename(&mut self, from: &str, to: impl Into<String>) -> bool {
        match self.entries.remove(from) {
            Some(e) => {
                self.entries.insert(to.into(), e);
                true
            }
            None => false,
        }
    }

    /// Removes a tensor; false if it does not exist.
    pub fn remove(&mut self, key: &str) -> bool {
        self.entries.remove(key).is_some()
    }

    /// Shape of a tensor.
    pub fn shape(&self, key: &str) -> Option<&[usize]> {
        self.entries.get(key).map(|e| e.shape.as_slice())
    }

    /// The f32 values of a floating tensor.
    pub fn values(&self, key: &str) -> Option<&[f32]> {
        self.entries.get(key).and_then(|e| e.values.as_deref())
    }

    /// All keys.
    pub fn keys(&self) -> impl Iterator<Item = &String> {
        self.entries.keys()
    }

    /// Number of tensors.
    pub fn len(&self) -> usize {
        self.entries.len()
    }

    /// Whether the checkpoint holds no tensor.
    pub fn is_empty(&self) -> bool {
        self.entries.is_empty()
    }

    pub(crate) fn take_f32(&self, key: &str, expected: &[usize]) -> Result<Vec<f32>, ImportError> {
        let e = self
            .entries
            .get(key)
            .ok_or_else(|| ImportError::MissingKey { key: key.to_string(), expected: expected.to_vec() })?;
        // A 0-d or 1-element scalar and its 1-d form are the same values.
        if e.shape != expected {
            return Err(ImportError::Shape {
                key: key.to_string(),
                expected: expected.to_vec(),
                found: e.shape.clone(),
            });
        }
        let values = e
            .values
            .clone()
            .ok_or_else(|| ImportError::Dtype { key: key.to_string(), found: format!("{:?}", e.dtype) })?;
        if values.iter().any(|v| !v.is_finite()) {
            return Err(ImportError::NonFinite { key: key.to_string() });
        }
        Ok(values)
    }
}

/// Keys the official model builds but never runs: accepted in a checkpoint and ignored.
pub fn is_ignored(key: &str) -> bool {
    const PREFIXES: [&str; 12] = [
        "encoder.backbone.attnpool.",
        "encoder.text_encoder.",
        "encoder.rgb2d_proj.",
        "encoder.camera_ids.",
        // FPN levels the truncated forward (output res3) never reaches or discards.
        "encoder.feature_pyramid.inner_blocks.0.",
        "encoder.feature_pyramid.inner_blocks.1.",
        "encoder.feature_pyramid.layer_blocks.0.",
        "encoder.feature_pyramid.layer_blocks.1.",
        "encoder.feature_pyramid.layer_blocks.3.",
        "encoder.feature_pyramid.layer_blocks.4.",
        // The head's hand embedding is built for every nhand but added only for two arms: a
        // two-arm model reads it, a single-arm checkpoint carries it unused.
        "prediction_head.hand_embed.",
        // Optimiser state and EMA weights of a full training checkpoint live beside `weight`.
        "ema.",
    ];
    PREFIXES.iter().any(|p| key.starts_with(p)) || key.ends_with(".num_batches_tracked")
}

/// Fails on the first checkpoint key that is neither used by the model nor ignorable.
pub(crate) fn check_unused(unused: &[String]) -> Result<(), ImportError> {
    let unexpected: Vec<&String> = unused.iter().filter(|k| !is_ignored(k)).collect();
    match unexpected.first() {
        Some(k) => Err(ImportError::UnexpectedKey { key: (*k).clone(), count: unexpected.len() }),
        None => Ok(()),
    }
}
