//! Instruction features: what CLIP's text model gives (`last_hidden_state`, (Lt, 512)), taken as
//! an input because the CLIP text model cannot run here.
//!
//! - [`InstructionBank::load`]: a safetensors file whose tensor names are the instructions and
//!   whose values are their (Lt, 512) features, precomputed wherever CLIP can run.
//! - [`fallback_features`] (defined in the runtime, which computes it on the robot too): for users without CLIP, a deterministic stand-in per instruction:
//!   `FALLBACK_TOKENS` tokens of unit-variance noise from a generator seeded by a hash of the
//!   normalised instruction (lower case, whitespace collapsed), each token normalised to zero mean
//!   and unit variance like CLIP's final LayerNorm output. It carries no meaning, only identity:
//!   a policy trained with it distinguishes tasks by their instruction string and nothing more,
//!   and it must be used at both training and deployment.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

pub use flowactor_runtime::language::{FALLBACK_TOKENS, fallback_features, normalize};

#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum LanguageError {
    #[error("{}: cannot read instruction features: {reason}", .path.display())]
    Read { path: PathBuf, reason: String },
    #[error("{}: instruction `{instruction}` has shape {shape:?}, expected (Lt, {dim})", .path.display())]
    Shape { path: PathBuf, instruction: String, shape: Vec<usize>, dim: usize },
    #[error("no features for instruction `{0}`")]
    Unknown(String),
}

/// Precomputed features by instruction.
#[derive(Debug, Clone, Default)]
pub struct InstructionBank {
    features: HashMap<String, (usize, Vec<f32>)>,
    dim: usize,
}

impl InstructionBank {
    /// Reads a safetensors file of (Lt, dim) f32 tensors named by instruction.
    pub fn load(path: impl AsRef<Path>, dim: usize) -> Result<Self, LanguageError> {
        let path = path.as_ref();
        let err = |reason: String| LanguageError::Read { path: path.to_path_buf(), reason };
        let bytes = std::fs::read(path).map_err(|e| err(e.to_string()))?;
        let st = safetensors::SafeTensors::deserialize(&bytes).map_err(|e| err(e.to_string()))?;
        let mut features = HashMap::new();
        for (name, view) in st.tensors() {
            let shape = view.shape().to_vec();
            if shape.len() != 2 || shape[1] != dim || shape[0] == 0 || view.dtype() != safetensors::Dtype::F32 {
                return Err(LanguageError::Shape { path: path.to_path_buf(), instruction: name, shape, dim });
            }
            let values = view.data().chunks_exact(4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])).collect();
            features.insert(normalize(&name), (shape[0], values));
        }
        Ok(Self { features, dim })
    }

    /// Features (Lt, dim) of `instruction`, if the bank has it.
    pub fn get(&self, instruction: &str) -> Result<(usize, &[f32]), LanguageError> {
        self.features
            .get(&normalize(instruction))
            .map(|(lt, v)| (*lt, v.as_slice()))
            .ok_or_else(|| LanguageError::Unknown(instruction.to_string()))
    }

    /// Width of the features.
    pub fn dim(&self) -> usize {
        self.dim
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fallback_is_deterministic_normalised_and_distinct() {
        let a = fallback_features("Pick up the  cube", 512);
        assert_eq!(a, fallback_features("pick up the cube", 512));
        assert_ne!(a, fallback_features("insert the peg", 512));
        assert_eq!(a.len(), FALLBACK_TOKENS * 512);
        for token in a.chunks(512) {
            let mean: f32 = token.iter().sum::<f32>() / 512.0;
            let var: f32 = token.iter().map(|x| (x - mean).powi(2)).sum::<f32>() / 512.0;
            assert!(mean.abs() < 1e-4 && (var - 1.0).abs() < 1e-3);
        }
    }
}
