//! flowactor-export: the 3D FlowMatch Actor model in Burn, the import of official PyTorch
//! checkpoints, and (next) its training and tracing to ONNX model artifacts.
//!
//! - [`model`]: every 3DFA component in Burn, one file each, driven by the policy config;
//! - [`import`]: official `.pth` checkpoints read without Python into the Burn model;
//! - [`language`]: instruction features (precomputed CLIP features, or a deterministic fallback).
//!
//! It depends on `flowactor-runtime` only, so the preprocessing it trains with is the geometry
//! core the robot runs and its configuration types are the ones the runtime reads. It must never
//! be a dependency of the runtime or the bridge. Runs on Burn's `flex` CPU backend by default.

pub mod import;
pub mod language;
pub mod model;
