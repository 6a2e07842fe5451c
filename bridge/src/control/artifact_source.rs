//! The adapter that plugs a model artifact into the bridge's [`ChunkSource`] trait.
//!
//! What it is for: `flowactor run`, `eval` and `demo`. The artifact runs on the runtime's [`Policy`] (the
//! native static plan by default, tract on request), which does the preprocessing training did
//! (RGB to planar floats, depth to world points, lifting to the token grid). The bridge's
//! [`RobotObservation`] already holds each camera as the runtime's calibrated [`CameraFrame`];
//! the adapter picks the artifact's cameras from it in the artifact's order and adds
//! proprioception from the observation's history (xyz, quaternion xyzw, openness, oldest first)
//! and the instruction's features (from a file the user gives, else the artifact's table, else
//! the fallback features). The trajectory becomes a [`TimedChunk`] whose step `i` is due
//! `(i + 1) * chunk_step` after the observation.
//!
//! What it must never do: panic on an observation (a mismatch is a [`PolicyError`], which the
//! control loop counts and holds on), or hand out a chunk with a different arm count.

use std::path::Path;

use crate::clock::{Nanos, ms_to_nanos};
use crate::control::{
    ChunkSource, Execution, ExecutionChoices, GripperRule, HandAction, MAX_HORIZON, PolicyError, TimedChunk,
};
use crate::observation::{MAX_ARMS, MAX_CAMERAS, RobotObservation};
use flowactor_runtime::artifact::{ExecutionSpec, GripperSpec, Manifest};
use flowactor_runtime::config::robot::RobotConfig;
use flowactor_runtime::geometry::{DepthRange, InvalidDepth};
use flowactor_runtime::language::{FALLBACK_TOKENS, InstructionBank, fallback_features};
use flowactor_runtime::policy::{ActionChunk, CameraFrame, Engine, Observation, Policy, RuntimeOptions};
use flowactor_runtime::{KernelKind, WeightPrecision};

/// Why an artifact cannot drive this robot.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum AdapterError {
    #[error("{}: {source}", .artifact.display())]
    Load {
        artifact: std::path::PathBuf,
        #[source]
        source: flowactor_runtime::LoadError,
    },
    #[error("{}: {reason}", .artifact.display())]
    Mismatch { artifact: std::path::PathBuf, reason: String },
}

/// One policy camera, resolved against the robot file.
#[derive(Debug, Clone)]
struct Camera {
    name: String,
    /// Index in the robot file (and in the observation's frames).
    robot_index: usize,
}

/// The manifest of the artifact at `dir`, verified as the runtime opens it.
pub fn artifact_manifest(dir: &Path) -> Result<Manifest, AdapterError> {
    flowactor_runtime::artifact::Artifact::open(dir)
        .map(|a| a.manifest)
        .map_err(|e| AdapterError::Load { artifact: dir.to_path_buf(), source: e.into() })
}

/// The scheduled chunk step (training's, over the pace) and the controller's choices that an
/// artifact's `execution` stands for (the IK seed and the velocity limit are the controller's own
/// defaults).
pub fn execution_choices(spec: &ExecutionSpec) -> (Nanos, ExecutionChoices) {
    let mut choices = ExecutionChoices::basic(ms_to_nanos(spec.blend_ms));
    choices.ik_continuity = spec.ik_continuity;
    choices.execution =
        if spec.ensemble <= 1 { Execution::Blend } else { Execution::Ensemble { chunks: spec.ensemble } };
    choices.gripper = match spec.gripper {
        GripperSpec::Continuous => GripperRule::Continuous,
        GripperSpec::Threshold { close_below, open_above } => GripperRule::Threshold { close_below, open_above },
    };
    (ms_to_nanos(spec.chunk_step_ms / spec.pace), choices)
}

/// The (text_tokens, dim) features of `instruction`: from the `file` the user gives, else the
/// artifact's `table`, else the fallback features (when the encoder takes their token count).
fn instruction_features(
    table: Option<&InstructionBank>,
    file: Option<&Path>,
    instruction: &str,
    text_tokens: usize,
    dim: usize,
) -> Result<Vec<f32>, String> {
    let take = |bank: &InstructionBank, from: &str| -> Result<Vec<f32>, String> {
        let (lt, f) = bank.get(instruction).map_err(|e| format!("{from}: {e}"))?;
        if lt != text_tokens {
            return Err(format!("{from}: `{instruction}` has {lt} tokens; the encoder takes {text_tokens}"));
        }
        Ok(f.to_vec())
    };
    match (file, table) {
        (Some(path), _) => {
            let bank = InstructionBank::load(path, dim).map_err(|e| e.to_string())?;
            take(&bank, &format!("--instruction-features {}", path.display()))
        }
        (None, Some(table)) => take(table, "the artifact's instruction table"),
        (None, None) if text_tokens == FALLBACK_TOKENS => Ok(fallback_features(instruction, dim)),
        (None, None) => Err(format!(
            "the encoder takes {text_tokens} instruction tokens and the artifact carries no instruction table; \
             give the instruction's features with --instruction-features FILE (docs/ARTIFACT.md), or export \
             the artifact with --instructions"
        )),
    }
}

/// How the adapter loads the artifact.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AdapterOptions {
    pub engine: Engine,
    /// Native plan threads, the policy thread included (0: all cores).
    pub threads: usize,
    pub seed: u64,
    /// Time between the policy's trajectory steps (training's `trajectory_interval / fps`).
    pub chunk_step: Nanos,
    /// Pin the native plan's workers to their own cores (`RuntimeOptions::pin_workers`).
    pub pin_workers: bool,
    /// The native plan's kernels (`None`: `FLOWACTOR_KERNEL` when set, else the best this CPU runs).
    pub kernel: Option<KernelKind>,
    /// How the native plan stores its weights (`RuntimeOptions::weights`).
    pub weights: WeightPrecision,
}

/// A model artifact behind the bridge's [`ChunkSource`] trait.
#[derive(Debug)]
pub struct ArtifactPolicy {
    policy: Policy,
    chunk: ActionChunk,
    cameras: Vec<Camera>,
    text: Vec<f32>,
    chunk_step: Nanos,
    nhist: usize,
    nhand: usize,
    proprio: Vec<f32>,
}

impl ArtifactPolicy {
    /// Loads the artifact at `dir` for `robot`, conditioned on `instruction` (the artifact's
    /// features of it, or the fallback features when it carries none).
    pub fn open(dir: &Path, robot: &RobotConfig, instruction: &str, o: AdapterOptions) -> Result<Self, AdapterError> {
        Self::open_with_features(dir, robot, instruction, None, o)
    }

    /// [`ArtifactPolicy::open`], the instruction's features taken from `features` (an
    /// [`InstructionBank`] file) when given.
    pub fn open_with_features(
        dir: &Path,
        robot: &RobotConfig,
        instruction: &str,
        features: Option<&Path>,
        o: AdapterOptions,
    ) -> Result<Self, AdapterError> {
        let mismatch = |reason: String| AdapterError::Mismatch { artifact: dir.to_path_buf(), reason };
        if o.chunk_step == 0 {
            return Err(mismatch("the chunk step must be positive".into()));
        }
        let manifest = flowactor_runtime::artifact::Artifact::open(dir)
            .map_err(|e| AdapterError::Load { artifact: dir.to_path_buf(), source: e.into() })?
            .manifest;
        let mut cameras = Vec::new();
        let (mut near, mut far) = (f64::INFINITY, 0.0f64);
        for name in &manifest.cameras {
            let robot_index = robot.cameras.iter().position(|c| &c.name == name).ok_or_else(|| {
                mismatch(format!("camera `{name}` of the policy is not in the robot file `{}`", robot.name))
            })?;
            let cfg = &robot.cameras[robot_index];
            if cfg.mount != "world" && !robot.arms.iter().any(|a| a.name == cfg.mount) {
                return Err(mismatch(format!("camera `{name}` is mounted on `{}`, which is not an arm", cfg.mount)));
            }
            (near, far) = (near.min(cfg.depth.near), far.max(cfg.depth.far));
            cameras.push(Camera { name: name.clone(), robot_index });
        }
        if manifest.nhand != robot.arms.len() || manifest.nhand > MAX_ARMS {
            return Err(mismatch(format!(
                "the policy has {} hands, the robot file {} arms",
                manifest.nhand,
                robot.arms.len()
            )));
        }
        if manifest.horizon > MAX_HORIZON || cameras.len() > MAX_CAMERAS {
            return Err(mismatch(format!(
                "horizon {} / {} cameras exceed the bridge's {MAX_HORIZON} / {MAX_CAMERAS}",
                manifest.horizon,
                cameras.len()
            )));
        }
        // As training on flowactor episodes: the cameras' depth range, invalid pixels at the far plane.
        let depth_range = DepthRange::new(near as f32, far as f32)
            .map_err(|e| mismatch(format!("depth range of the policy's cameras: {e}")))?;
        let threads =
            if o.threads == 0 { std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1) } else { o.threads };
        let options = RuntimeOptions {
            engine: o.engine,
            threads,
            seed: o.seed,
            fallback_to_tract: false,
            depth_range,
            invalid_depth: InvalidDepth::FarPlane,
            pin_workers: o.pin_workers,
            kernel: o.kernel,
            weights: o.weights,
        };
        let policy =
            Policy::load(dir, options).map_err(|source| AdapterError::Load { artifact: dir.to_path_buf(), source })?;
        let m = policy.manifest();
        let text = instruction_features(policy.instructions(), features, instruction, m.text_tokens, m.policy.text_dim)
            .map_err(mismatch)?;
        Ok(Self {
            chunk: ActionChunk::for_policy(&policy),
            text,
            nhist: m.nhist,
            nhand: m.nhand,
            proprio: vec![0.0; m.nhist * m.nhand * 8],
            policy,
            cameras,
            chunk_step: o.chunk_step,
        })
    }

    /// Proprioception entries the policy takes (`history_len` of the observation must equal it).
    pub fn nhist(&self) -> usize {
        self.nhist
    }

    /// Which engine runs the encoder and the denoiser.
    pub fn engines(&self) -> [&'static str; 2] {
        self.policy.engines()
    }
}

impl ChunkSource for ArtifactPolicy {
    fn step(&mut self, obs: &RobotObservation<'_>) -> Result<TimedChunk, PolicyError> {
        if obs.history.len() != self.nhist {
            return Err(PolicyError::new(format_args!(
                "observation has {} history entries, the policy takes {}",
                obs.history.len(),
                self.nhist
            )));
        }
        let mut at = 0;
        for entry in &obs.history {
            for hand in entry.hands.iter().take(self.nhand) {
                let a = HandAction::from_hand_pose(hand);
                let values = a.position.iter().chain(&a.rotation_xyzw).chain(std::iter::once(&a.gripper_openness));
                for v in values {
                    if let Some(p) = self.proprio.get_mut(at) {
                        *p = *v as f32;
                    }
                    at += 1;
                }
            }
        }
        let mut frames: heapless::Vec<CameraFrame<'_>, MAX_CAMERAS> = heapless::Vec::new();
        for cam in &self.cameras {
            let f = obs
                .frames
                .get(cam.robot_index)
                .ok_or_else(|| PolicyError::new(format_args!("no frame of `{}`", cam.name)))?;
            frames.push(*f).map_err(|_| PolicyError::new(format_args!("more than {MAX_CAMERAS} cameras")))?;
        }
        let robs = Observation { cameras: &frames, proprioception: &self.proprio, instruction: &self.text };
        self.policy.step(&robs, &mut self.chunk).map_err(PolicyError::new)?;
        let mut actions = heapless::Vec::new();
        for t in 0..self.chunk.horizon() {
            let mut a = [HandAction { position: [0.0; 3], rotation_xyzw: [0.0, 0.0, 0.0, 1.0], gripper_openness: 0.0 };
                MAX_ARMS];
            for (hand, out) in a.iter_mut().enumerate().take(self.nhand) {
                let v = self.chunk.pose(t, hand);
                out.position = [v[0], v[1], v[2]].map(f64::from);
                out.rotation_xyzw = [v[3], v[4], v[5], v[6]].map(f64::from);
                out.gripper_openness = f64::from(v[7]);
            }
            actions
                .push(a)
                .map_err(|_| PolicyError::new(format_args!("trajectory longer than {MAX_HORIZON} steps")))?;
        }
        Ok(TimedChunk { observation_time: obs.time, step: self.chunk_step, hands: self.nhand, actions })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The pace shortens the scheduled step and nothing else: 100 ms at 1.25 is 80 ms.
    #[test]
    fn the_pace_divides_the_chunk_step() {
        let trained = ExecutionSpec { chunk_step_ms: 100.0, ..ExecutionSpec::default() };
        let (step, choices) = execution_choices(&trained);
        assert_eq!(step, ms_to_nanos(100.0));
        let (faster, same) = execution_choices(&ExecutionSpec { pace: 1.25, ..trained });
        assert_eq!(faster, ms_to_nanos(80.0));
        assert_eq!(same, choices);
    }
}
