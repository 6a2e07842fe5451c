//! flowactor-runtime: what runs on the robot.
//!
//! This crate loads a model artifact and executes the 3D FlowMatch Actor policy with every buffer
//! planned at load time. It also owns everything that training and inference must compute
//! identically, so that a policy sees at deployment exactly the preprocessing it was trained with:
//!
//! - [`geometry`]: depth to world points, lifting point maps to the token grid, rotation
//!   representations (quaternion xyzw, matrix, 6D) and workspace normalisation;
//! - [`policy`]: [`Policy::load`] an artifact and [`Policy::step`] observations into action chunks,
//!   on the native static plan (`native`: no allocation per step) or on tract;
//! - [`artifact`]: the model artifact (manifest and ONNX graphs), verified; tract runs it as the
//!   reference executor;
//! - [`config`]: the typed robot, policy and training configurations read from `configs/`;
//! - [`language`]: the fallback instruction features (training and the robot compute the same);
//! - `episode` (cargo feature `episodes`): the recorded-episode store the bridge writes and training reads;
//! - [`reference_cases`]: where the official 3DFA reference cases are (tests and diagnostics);
//! - [`report`]: an error and its causes as one line, each cause once (what the tools print).
//!
//! It must never depend on a training framework (Burn) or a transport (Zenoh, iceoryx2): the
//! `export` and `bridge` crates depend on it, never the reverse.
//!
//! Panics: functions here return errors for anything a file, a sensor or a user can get wrong
//! (wrong buffer size, invalid depth, degenerate rotation, impossible configuration). A panic is a
//! bug in flowactor.

pub mod alloc_counter;
pub mod artifact;
pub mod config;
#[cfg(feature = "episodes")]
pub mod episode;
pub mod geometry;
pub mod language;
pub(crate) mod native;
pub mod policy;
pub mod reference_cases;
pub mod report;
pub mod rng;
pub mod stats;

pub use native::{
    GraphRunError, KERNEL_ENV, KernelError, KernelKind, PlanError, StaticGraph, UnknownPrecision, WeightPrecision,
};
pub use policy::{
    ActionChunk, CameraFrame, CameraName, Depth, Engine, EngineFailure, FOREIGN_NAME_BYTES, ForeignName, LoadError,
    NodeTime, Observation, Policy, RuntimeOptions, StepError, StepReport,
};
