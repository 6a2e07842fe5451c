//! Execution: from action chunks to safe joint commands at the servo rate.
//!
//! What it is for: the policy runs on its own thread ([`worker`]) and leaves chunks in a
//! lock-free [`crate::handoff::Mailbox`]; the control thread, every servo period, takes the
//! newest chunk, schedules it against its observation time and blends it with the plan in flight
//! ([`chunk`]), and turns the pose due now into commands through IK and the safety layer, under
//! the watchdogs of [`controller`]. [`artifact_source`] puts a model artifact, on the runtime's
//! [`Policy`](flowactor_runtime::Policy), behind the policy thread's [`ChunkSource`].
//!
//! What it must never do: let the control thread wait on the policy, publish anything that did
//! not pass [`crate::safety::SafetyLayer::limit`], or panic.

pub mod artifact_source;
pub mod chunk;
pub mod controller;
pub mod latency;
pub mod worker;

pub use artifact_source::{AdapterError, AdapterOptions, ArtifactPolicy, artifact_manifest, execution_choices};
pub use chunk::{ChunkError, Execution, HandAction, MAX_ENSEMBLE, MAX_HORIZON, Pose, Schedule, TimedChunk};
pub use controller::{
    ArmCommand, ControlInputs, ControlSettings, Controller, Enable, ExecutionChoices, GripperRule, HoldReason,
    HoldReasons, IkSeed, SecondPublishers, Status, gripper_openness, status_text,
};
pub use latency::{LatencyHistogram, LatencySummary};
pub use worker::{ChunkSource, Feed, FeedFactory, LocalFeed, PolicyError, PolicyWorker, WorkerSettings, WorkerStats};
