//! flowactor-export: the 3D FlowMatch Actor model in Burn, the import of official PyTorch
//! checkpoints, its training, and its tracing to ONNX model artifacts.
//!
//! - [`cli`]: the command-line spellings of the binaries' enumerated options;
//! - [`model`]: every 3DFA component in Burn, one file each, driven by the policy config;
//! - [`import`]: official `.pth` checkpoints read without Python into the Burn model;
//! - [`language`]: instruction features (precomputed CLIP features, or a deterministic fallback);
//! - [`data`]: 3DFA zarr rows and flowactor episodes as training samples and batches;
//! - [`train`]: rectified-flow training (loss, AdamW with global-norm clipping, checkpoints, resume).
//!
//! It depends on `flowactor-runtime` only, so the preprocessing it trains with is the geometry
//! core the robot runs and its configuration types are the ones the runtime reads. It must never
//! be a dependency of the runtime or the bridge. Runs on Burn's `flex` CPU backend by default.

pub mod cli;
pub mod data;
pub mod import;
pub mod language;
pub mod model;
pub mod onnx;
pub mod train;

/// The Burn device called `name`: `cpu` (the flex backend), or `cuda` / `wgpu` when built with
/// that cargo feature.
pub fn device(name: &str) -> Result<burn::tensor::Device, String> {
    match name {
        "cpu" | "flex" => Ok(burn::tensor::Device::flex()),
        #[cfg(feature = "cuda")]
        "cuda" => Ok(burn::tensor::Device::cuda(0)),
        #[cfg(feature = "wgpu")]
        "wgpu" => Ok(burn::tensor::Device::wgpu(burn::tensor::DeviceKind::DefaultDevice)),
        other => Err(format!(
            "device `{other}` is not available: this build has `cpu`{}{}",
            if cfg!(feature = "cuda") { ", `cuda`" } else { " (rebuild with --features cuda for `cuda`)" },
            if cfg!(feature = "wgpu") { ", `wgpu`" } else { " (--features wgpu for `wgpu`)" },
        )),
    }
}
