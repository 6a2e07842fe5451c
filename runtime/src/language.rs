//! Instruction features: what CLIP's text model gives (`last_hidden_state`, (Lt, 512)), taken as
//! an input because the CLIP text model cannot run here. Training (`flowactor-export`) and the
//! robot (`flowactor run`) must read them the same way, so both live here.
//!
//! [`InstructionBank`]: a safetensors file whose tensor names are the instructions and whose
//! values are their (Lt, dim) f32 features, precomputed wherever CLIP can run (docs/ARTIFACT.md
//! says how). Training reads one; an artifact carries the one it was trained with.
//!
//! [`fallback_features`]: `FALLBACK_TOKENS` tokens of unit-variance noise from a generator seeded
//! by a hash of the normalised instruction (lower case, whitespace collapsed), each token
//! normalised to zero mean and unit variance like CLIP's final LayerNorm output. It carries no
//! meaning, only identity: a policy trained with it distinguishes tasks by their instruction
//! string and nothing more, and it must be used at both training and deployment.
//!
//! This module never loads a language model.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// Tokens of a fallback instruction.
pub const FALLBACK_TOKENS: usize = 8;

/// The instruction as features are keyed: whitespace collapsed, lower case.
///
/// ```
/// assert_eq!(flowactor_runtime::language::normalize("  Transfer   the CUBE "), "transfer the cube");
/// ```
pub fn normalize(instruction: &str) -> String {
    instruction.split_whitespace().collect::<Vec<_>>().join(" ").to_lowercase()
}

/// The deterministic fallback features (FALLBACK_TOKENS, dim) of `instruction`.
pub fn fallback_features(instruction: &str, dim: usize) -> Vec<f32> {
    // FNV-1a of the normalised text seeds the stream; Box-Muller makes it Gaussian.
    let seed = normalize(instruction)
        .bytes()
        .fold(0xcbf2_9ce4_8422_2325u64, |h, b| (h ^ u64::from(b)).wrapping_mul(0x100_0000_01b3));
    let mut rng = crate::rng::Rng::new(seed);
    let mut next = move || rng.unit();
    let mut out = Vec::with_capacity(FALLBACK_TOKENS * dim);
    for _ in 0..FALLBACK_TOKENS {
        let token: Vec<f64> = (0..dim)
            .map(|_| {
                let (u1, u2) = (next().max(f64::MIN_POSITIVE), next());
                (-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos()
            })
            .collect();
        let mean = token.iter().sum::<f64>() / dim as f64;
        let var = token.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / dim as f64;
        out.extend(token.iter().map(|x| ((x - mean) / (var + 1e-5).sqrt()) as f32));
    }
    out
}

#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum LanguageError {
    #[error("{}: cannot read instruction features: {reason}", .path.display())]
    Read { path: PathBuf, reason: String },
    #[error("{}: instruction `{instruction}` has shape {shape:?}, expected (Lt, {dim}) f32", .path.display())]
    Shape { path: PathBuf, instruction: String, shape: Vec<usize>, dim: usize },
    #[error("no features for instruction `{instruction}`; the table has: {}", .known.join("; "))]
    Unknown { instruction: String, known: Vec<String> },
}

/// Precomputed features by instruction (keyed by [`normalize`]d text).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct InstructionBank {
    features: BTreeMap<String, (usize, Vec<f32>)>,
    dim: usize,
}

impl InstructionBank {
    /// Reads a safetensors file of (Lt, dim) f32 tensors named by instruction.
    pub fn load(path: impl AsRef<Path>, dim: usize) -> Result<Self, LanguageError> {
        let path = path.as_ref();
        let bytes =
            std::fs::read(path).map_err(|e| LanguageError::Read { path: path.to_path_buf(), reason: e.to_string() })?;
        Self::from_bytes(&bytes, dim, path)
    }

    /// Parses safetensors `bytes` (`path` names them in errors).
    pub fn from_bytes(bytes: &[u8], dim: usize, path: &Path) -> Result<Self, LanguageError> {
        let st = safetensors::SafeTensors::deserialize(bytes)
            .map_err(|e| LanguageError::Read { path: path.to_path_buf(), reason: e.to_string() })?;
        let mut features = BTreeMap::new();
        for (name, view) in st.tensors() {
            let shape = view.shape().to_vec();
            if shape.len() != 2 || shape[1] != dim || shape[0] == 0 || view.dtype() != safetensors::Dtype::F32 {
                return Err(LanguageError::Shape { path: path.to_path_buf(), instruction: name, shape, dim });
            }
            let values: Vec<f32> =
                view.data().chunks_exact(4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])).collect();
            if values.iter().any(|v| !v.is_finite()) {
                return Err(LanguageError::Read {
                    path: path.to_path_buf(),
                    reason: format!("instruction `{name}` has a value that is not finite"),
                });
            }
            features.insert(normalize(&name), (shape[0], values));
        }
        if features.is_empty() {
            return Err(LanguageError::Read { path: path.to_path_buf(), reason: "no instructions in the file".into() });
        }
        Ok(Self { features, dim })
    }

    /// The file's bytes: safetensors, one (Lt, dim) f32 tensor per instruction.
    pub fn to_bytes(&self) -> Result<Vec<u8>, LanguageError> {
        let raw: Vec<(String, Vec<usize>, Vec<u8>)> = self
            .features
            .iter()
            .map(|(name, (lt, v))| {
                (name.clone(), vec![*lt, self.dim], v.iter().flat_map(|x| x.to_le_bytes()).collect())
            })
            .collect();
        let views = raw
            .iter()
            .map(|(name, shape, data)| {
                safetensors::tensor::TensorView::new(safetensors::Dtype::F32, shape.clone(), data)
                    .map(|view| (name.clone(), view))
            })
            .collect::<Result<Vec<_>, _>>()
            .map_err(|e| LanguageError::Read { path: PathBuf::from("<instruction table>"), reason: e.to_string() })?;
        safetensors::serialize(views, None)
            .map_err(|e| LanguageError::Read { path: PathBuf::from("<instruction table>"), reason: e.to_string() })
    }

    /// A bank of the given (instruction, Lt, features) entries.
    pub fn from_entries(dim: usize, entries: impl IntoIterator<Item = (String, usize, Vec<f32>)>) -> Self {
        let features = entries.into_iter().map(|(name, lt, v)| (normalize(&name), (lt, v))).collect();
        Self { features, dim }
    }

    /// Features (Lt, dim) of `instruction`; an unknown one is refused with the table's names.
    pub fn get(&self, instruction: &str) -> Result<(usize, &[f32]), LanguageError> {
        self.features.get(&normalize(instruction)).map(|(lt, v)| (*lt, v.as_slice())).ok_or_else(|| {
            LanguageError::Unknown {
                instruction: instruction.to_string(),
                known: self.names().map(String::from).collect(),
            }
        })
    }

    /// The instructions, normalised, in order.
    pub fn names(&self) -> impl Iterator<Item = &str> {
        self.features.keys().map(String::as_str)
    }

    /// The token counts of the entries, each once, in order.
    pub fn token_counts(&self) -> Vec<usize> {
        let mut lts: Vec<usize> = self.features.values().map(|(lt, _)| *lt).collect();
        lts.sort_unstable();
        lts.dedup();
        lts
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
    fn a_bank_round_trips_and_refuses_an_unknown_instruction_with_the_names() {
        let bank = InstructionBank::from_entries(
            4,
            [("Pick up the  CUBE".to_string(), 2, vec![1.0; 8]), ("insert the peg".to_string(), 2, vec![-1.0; 8])],
        );
        let bytes = bank.to_bytes().unwrap();
        let back = InstructionBank::from_bytes(&bytes, 4, Path::new("t.safetensors")).unwrap();
        assert_eq!(back, bank);
        assert_eq!(back.get("pick up the cube").unwrap(), (2, &[1.0f32; 8][..]));
        let e = back.get("open the drawer").unwrap_err().to_string();
        assert!(e.contains("open the drawer") && e.contains("insert the peg; pick up the cube"), "{e}");
        let e = InstructionBank::from_bytes(&bytes, 5, Path::new("t.safetensors")).unwrap_err().to_string();
        assert!(e.contains("t.safetensors") && e.contains("(Lt, 5)"), "{e}");
        assert_eq!(back.token_counts(), vec![2]);
    }
}
