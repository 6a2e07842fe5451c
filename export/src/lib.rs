//! flowactor-export: the 3D FlowMatch Actor model in Burn, its training, the import of official
//! PyTorch checkpoints, and the tracing of the model to ONNX model artifacts.
//!
//! Not built yet: this crate is the room the model (issue 3), training (issue 4) and ONNX tracing
//! (issue 5) move into. It already depends on `flowactor-runtime` only, so that the
//! preprocessing it trains with is the geometry core the robot runs (`flowactor_runtime::geometry`)
//! and its configuration types are the ones the runtime reads (`flowactor_runtime::config`).
//! It must never be a dependency of the runtime or the bridge.
