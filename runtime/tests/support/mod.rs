//! Helpers shared by the runtime's integration tests.
#![allow(dead_code)]
#![allow(clippy::unwrap_used)] // tests unwrap: a failure is the report

use std::path::PathBuf;

/// The official reference case `name` (a folder of shared/fixtures/3dfa-reference).
pub fn reference_case(name: &str) -> PathBuf {
    let p = flowactor_runtime::reference_cases::dir_of_crate(env!("CARGO_MANIFEST_DIR"))
        .join(name)
        .join("case.safetensors");
    assert!(p.exists(), "reference fixture {} is missing: set FLOWACTOR_SHARED to the shared/ folder", p.display());
    p
}

/// An f32 tensor of a safetensors file, with its shape.
pub fn tensor_f32(st: &safetensors::SafeTensors<'_>, name: &str) -> (Vec<f32>, Vec<usize>) {
    let t = st.tensor(name).unwrap_or_else(|e| panic!("tensor {name}: {e}"));
    assert_eq!(t.dtype(), safetensors::Dtype::F32, "tensor {name} is not f32");
    let data = t.data().chunks_exact(4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])).collect();
    (data, t.shape().to_vec())
}

/// Relative L2 error |a - b| / |b|.
pub fn rel_l2(a: &[f32], b: &[f32]) -> f64 {
    assert_eq!(a.len(), b.len());
    let num: f64 = a.iter().zip(b).map(|(x, y)| f64::from(x - y).powi(2)).sum();
    let den: f64 = b.iter().map(|y| f64::from(*y).powi(2)).sum();
    (num / den).sqrt()
}
