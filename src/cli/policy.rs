//! How `run` and `eval` execute a model artifact: the controller's choices over the artifact's
//! `execution`, and how the runtime loads it.
//!
//! What it is for: the flags both commands share, and their validation into the bridge's
//! [`ExecutionChoices`] and [`AdapterOptions`]. What it must never do: accept a value the
//! controller or the runtime would refuse later, mid-run.

use anyhow::{Result, anyhow, bail};
use clap::Args;
use flowactor_bridge::clock::Nanos;
use flowactor_bridge::control::{AdapterOptions, ExecutionChoices, MAX_ENSEMBLE, execution_choices};
use flowactor_runtime::artifact::ExecutionSpec;

use super::values::{EngineFlag, GripperFlag, IkSeedFlag, KernelFlag, VelocityLimitFlag, WeightsFlag};

/// How the controller executes chunks (`run`, `eval`); each left out keeps the artifact's
/// `execution` (an oracle: the defaults).
#[derive(Debug, Args)]
pub struct ExecutionArgs {
    /// Time between the policy's trajectory steps (training's trajectory_interval / fps).
    #[arg(long)]
    pub chunk_step_ms: Option<f64>,
    /// Schedule the chunk's poses this many times faster than training's step (1: as trained).
    #[arg(long)]
    pub pace: Option<f64>,
    /// How long a new chunk takes to blend in.
    #[arg(long)]
    pub blend_ms: Option<f64>,
    /// IK warm start (default: previous-command).
    #[arg(long, value_enum)]
    pub ik_seed: Option<IkSeedFlag>,
    /// IK continuity: weight of the joint distance from the warm start against the pose error
    /// (0: the exact solution; near the wrist singularity a small change of orientation then
    /// swings forearm_roll and wrist_rotate).
    #[arg(long)]
    pub ik_continuity: Option<f64>,
    /// How a step too fast for a joint is shortened (default: uniform).
    #[arg(long, value_enum)]
    pub velocity_limit: Option<VelocityLimitFlag>,
    /// How chunks combine: `blend` (newest wins, blended in) or `ensemble:N` (mean of the newest N).
    #[arg(long, value_parser = parse_execution)]
    pub execution: Option<usize>,
    /// Gripper command from the predicted openness.
    #[arg(long, value_enum)]
    pub gripper: Option<GripperFlag>,
}

/// `blend` or `ensemble:N`, as the number of chunks averaged (blend: 1).
fn parse_execution(v: &str) -> Result<usize, String> {
    match v.split_once(':') {
        None if v == "blend" => Ok(1),
        Some(("ensemble", n)) => match n.parse::<usize>() {
            Ok(chunks) if (1..=MAX_ENSEMBLE).contains(&chunks) => Ok(chunks),
            _ => Err(format!("`{v}`: N must be 1..={MAX_ENSEMBLE}")),
        },
        _ => Err(format!("`{v}`: expected blend or ensemble:N")),
    }
}

impl ExecutionArgs {
    /// The artifact's `spec` with these flags over it: the chunk step and the controller's choices.
    pub fn resolve(&self, spec: &ExecutionSpec) -> Result<(Nanos, ExecutionChoices)> {
        let mut spec = *spec;
        if let Some(v) = self.chunk_step_ms {
            spec.chunk_step_ms = v;
        }
        if let Some(v) = self.pace {
            spec.pace = v;
        }
        if let Some(v) = self.blend_ms {
            spec.blend_ms = v;
        }
        if let Some(chunks) = self.execution {
            spec.ensemble = chunks;
        }
        if let Some(g) = self.gripper {
            spec.gripper = g.into();
        }
        spec.validate().map_err(|(key, reason)| anyhow!("--{}: {reason}", key.replace('_', "-")))?;
        let (chunk_step, mut choices) = execution_choices(&spec);
        if let Some(v) = self.ik_seed {
            choices.ik_seed = v.into();
        }
        if let Some(v) = self.ik_continuity {
            if !(v.is_finite() && v >= 0.0) {
                bail!("--ik-continuity {v}: expected a finite weight, 0 or more");
            }
            choices.ik_continuity = v;
        }
        if let Some(v) = self.velocity_limit {
            choices.velocity_limit = v.into();
        }
        Ok((chunk_step, choices))
    }
}

/// How a command runs a model artifact (`run`, `eval`).
#[derive(Debug, Args)]
pub struct PolicyArgs {
    #[command(flatten)]
    pub execution: ExecutionArgs,
    /// Seed of the denoising noise.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Executor of the artifact's graphs.
    #[arg(long, value_enum, default_value_t = EngineFlag::Native)]
    pub engine: EngineFlag,
    /// Threads of the native plan (0: all cores).
    #[arg(long, default_value_t = 0)]
    pub threads: usize,
    /// Pin the native plan's worker threads, one allowed core each after the first (Linux).
    #[arg(long)]
    pub pin_workers: bool,
    /// The native plan's kernels (default: the FLOWACTOR_KERNEL environment variable, else the
    /// best this CPU runs). A kind this CPU cannot run is refused at load.
    #[arg(long, value_enum)]
    pub kernel: Option<KernelFlag>,
    /// How the native plan stores its weights: f32, f16 (half the memory), int8 (the 1x1
    /// convolutions in 8-bit integers: a ResNet trunk's bulk, about twice as fast on AVX2) or
    /// int8-winograd (the Winograd 3x3 products too: faster again, for more trajectory error);
    /// docs/BENCHMARKS.md gives their speed and trajectory error.
    #[arg(long, value_enum, default_value_t = WeightsFlag::F32)]
    pub weights: WeightsFlag,
}

impl PolicyArgs {
    /// How the bridge's adapter loads the artifact, its chunks `chunk_step` apart.
    pub fn adapter_options(&self, chunk_step: Nanos) -> AdapterOptions {
        AdapterOptions {
            engine: self.engine.into(),
            threads: self.threads,
            seed: self.seed,
            chunk_step,
            pin_workers: self.pin_workers,
            kernel: self.kernel.map(Into::into),
            weights: self.weights.into(),
        }
    }
}
