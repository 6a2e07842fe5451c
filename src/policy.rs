//! The adapter that plugs a model artifact into the bridge's [`Policy`] trait.
//!
//! What it is for: `flowactor run`. Today the artifact runs on the runtime's tract reference
//! executor ([`TractPolicy::rollout`]); when the runtime's own `Policy` lands, only
//! [`ArtifactPolicy::step`]'s call to the executor changes. Around that call the adapter does
//! what docs/ARTIFACT.md ("What the runtime does around the graphs") and training do with a
//! recorded frame: RGB to [0, 1] in the manifest's camera order; depth unprojected with the
//! camera's calibration (a wrist camera's pose composed with the arm's forward kinematics) and
//! the robot file's depth range, invalid pixels to the far plane (as training on flowactor
//! episodes); the point map lifted to the stride-8 token grid; proprioception from the
//! observation's history (xyz, quaternion xyzw, openness, oldest first); the instruction's
//! fallback features; seeded Gaussian noise. The trajectory becomes an [`ActionChunk`] whose step
//! `i` is due `(i + 1) * chunk_step` after the observation.
//!
//! What it must never do: panic on an observation (a mismatch is a [`PolicyError`], which the
//! control loop counts and holds on), or hand out a chunk with a different arm count.

use std::path::Path;

use flowactor_bridge::clock::Nanos;
use flowactor_bridge::control::{ActionChunk, HandAction, MAX_HORIZON, Policy, PolicyError};
use flowactor_bridge::observation::{MAX_ARMS, Observation};
use flowactor_runtime::artifact::Artifact;
use flowactor_runtime::artifact::tract::TractPolicy;
use flowactor_runtime::config::policy::TOKEN_STRIDE;
use flowactor_runtime::config::robot::{DepthEncoding, RobotConfig};
use flowactor_runtime::geometry::{DepthImage, DepthRange, InvalidDepth, lift_point_map, unproject};
use flowactor_runtime::language::{FALLBACK_TOKENS, fallback_features};
use nalgebra::Matrix4;

/// Why an artifact cannot drive this robot.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum AdapterError {
    #[error(transparent)]
    Artifact(#[from] flowactor_runtime::artifact::ArtifactError),
    #[error("{}: {reason}", .artifact.display())]
    Mismatch { artifact: std::path::PathBuf, reason: String },
}

/// One manifest camera, resolved against the robot file.
#[derive(Debug, Clone)]
struct Camera {
    /// Index in the robot file (and in the observation's frames).
    robot_index: usize,
    /// Arm index for a wrist camera.
    mount_arm: Option<usize>,
    camera_to_mount: Matrix4<f64>,
    cfg: flowactor_runtime::config::robot::CameraConfig,
    range: DepthRange,
}

/// A model artifact behind the bridge's [`Policy`] trait.
#[derive(Debug)]
pub struct ArtifactPolicy {
    executor: TractPolicy,
    cameras: Vec<Camera>,
    text: Vec<f32>,
    chunk_step: Nanos,
    seed: u64,
    // Buffers reused between steps.
    rgb: Vec<f32>,
    depth_f32: Vec<f32>,
    depth_u16: Vec<u16>,
    points: Vec<f32>,
    scene_xyz: Vec<f32>,
    proprio: Vec<f32>,
    noise: Vec<f32>,
}

impl ArtifactPolicy {
    /// Opens the artifact at `dir` for `robot`, conditioned on `instruction`; chunk steps are
    /// `chunk_step` apart (the training data's `trajectory_interval / fps`).
    pub fn open(
        dir: &Path,
        robot: &RobotConfig,
        instruction: &str,
        chunk_step: Nanos,
        seed: u64,
    ) -> Result<Self, AdapterError> {
        let artifact = Artifact::open(dir)?;
        let m = &artifact.manifest;
        let mismatch = |reason: String| AdapterError::Mismatch { artifact: dir.to_path_buf(), reason };
        if m.nhand != robot.arms.len() || m.nhand > MAX_ARMS {
            return Err(mismatch(format!(
                "the policy has {} hands, the robot file {} arms",
                m.nhand,
                robot.arms.len()
            )));
        }
        if m.horizon > MAX_HORIZON || m.horizon == 0 {
            return Err(mismatch(format!("horizon {} is outside 1..={MAX_HORIZON}", m.horizon)));
        }
        if m.text_tokens != FALLBACK_TOKENS {
            return Err(mismatch(format!(
                "the encoder takes {} instruction tokens; the fallback instruction features have {FALLBACK_TOKENS} \
                 (export the artifact with --text-tokens {FALLBACK_TOKENS})",
                m.text_tokens
            )));
        }
        if chunk_step == 0 {
            return Err(mismatch("the chunk step must be positive".into()));
        }
        let [h, w] = m.image_size;
        let mut cameras = Vec::new();
        for name in &m.cameras {
            let robot_index = robot.cameras.iter().position(|c| &c.name == name).ok_or_else(|| {
                mismatch(format!("camera `{name}` of the policy is not in the robot file `{}`", robot.name))
            })?;
            let cfg = robot.cameras[robot_index].clone();
            if (cfg.height as usize, cfg.width as usize) != (h, w) {
                return Err(mismatch(format!(
                    "camera `{name}` is {}x{} in the robot file, the policy takes {w}x{h}",
                    cfg.width, cfg.height
                )));
            }
            let mount_arm = if cfg.mount == "world" {
                None
            } else {
                Some(robot.arms.iter().position(|a| a.name == cfg.mount).ok_or_else(|| {
                    mismatch(format!("camera `{name}` is mounted on `{}`, which is not an arm", cfg.mount))
                })?)
            };
            let range = DepthRange::new(cfg.depth.near as f32, cfg.depth.far as f32)
                .map_err(|e| mismatch(format!("camera `{name}` depth range: {e}")))?;
            cameras.push(Camera { robot_index, mount_arm, camera_to_mount: cfg.camera_to_mount.matrix(), cfg, range });
        }
        let tokens = (h / TOKEN_STRIDE) * (w / TOKEN_STRIDE);
        let n = cameras.len();
        let executor = TractPolicy::new(&artifact)?;
        let m = &executor.manifest;
        Ok(Self {
            text: fallback_features(instruction, m.policy.text_dim),
            rgb: vec![0.0; n * 3 * h * w],
            depth_f32: vec![0.0; h * w],
            depth_u16: vec![0; h * w],
            points: vec![0.0; 3 * h * w],
            scene_xyz: vec![0.0; n * tokens * 3],
            proprio: vec![0.0; m.nhist * m.nhand * 8],
            noise: vec![0.0; m.horizon * m.nhand * 9],
            executor,
            cameras,
            chunk_step,
            seed,
        })
    }

    /// Proprioception entries the policy takes (`history_len` of the observation must equal it).
    pub fn nhist(&self) -> usize {
        self.executor.manifest.nhist
    }

    fn inputs(&mut self, obs: &Observation<'_>) -> Result<(), String> {
        let m = &self.executor.manifest;
        let [h, w] = m.image_size;
        let (pixels, tokens) = (h * w, (h / TOKEN_STRIDE) * (w / TOKEN_STRIDE));
        for (ci, cam) in self.cameras.iter().enumerate() {
            let f = obs.frames.get(cam.robot_index).ok_or_else(|| format!("no frame of camera `{}`", cam.cfg.name))?;
            if (f.height as usize, f.width as usize) != (h, w) || f.rgb.len() != pixels * 3 {
                return Err(format!(
                    "camera `{}`: frame is {}x{}, the policy takes {w}x{h}",
                    cam.cfg.name, f.width, f.height
                ));
            }
            let rgb = &mut self.rgb[ci * 3 * pixels..(ci + 1) * 3 * pixels];
            for (p, px) in f.rgb.chunks_exact(3).enumerate() {
                for c in 0..3 {
                    rgb[c * pixels + p] = f32::from(px[c]) / 255.0;
                }
            }
            let depth = match f.depth_encoding {
                DepthEncoding::U16Millimetres => {
                    for (d, b) in self.depth_u16.iter_mut().zip(f.depth.chunks_exact(2)) {
                        *d = u16::from_le_bytes([b[0], b[1]]);
                    }
                    DepthImage::U16Millimetres(&self.depth_u16)
                }
                DepthEncoding::F32Metres => {
                    for (d, b) in self.depth_f32.iter_mut().zip(f.depth.chunks_exact(4)) {
                        *d = f32::from_le_bytes([b[0], b[1], b[2], b[3]]);
                    }
                    DepthImage::F32Metres(&self.depth_f32)
                }
            };
            let camera_to_world = match cam.mount_arm {
                Some(a) => {
                    let hand =
                        obs.hands.get(a).ok_or_else(|| format!("no pose of the arm carrying `{}`", cam.cfg.name))?;
                    hand.pose * cam.camera_to_mount
                }
                None => cam.camera_to_mount,
            };
            let pinhole = cam.cfg.pinhole(&camera_to_world).map_err(|e| format!("camera `{}`: {e}", cam.cfg.name))?;
            unproject(&pinhole, depth, cam.range, InvalidDepth::FarPlane, &mut self.points)
                .map_err(|e| format!("camera `{}`: {e}", cam.cfg.name))?;
            lift_point_map(
                &self.points,
                h,
                w,
                TOKEN_STRIDE,
                &mut self.scene_xyz[ci * tokens * 3..(ci + 1) * tokens * 3],
            )
            .map_err(|e| format!("camera `{}`: {e}", cam.cfg.name))?;
        }
        if obs.history.len() != m.nhist {
            return Err(format!("observation has {} history entries, the policy takes {}", obs.history.len(), m.nhist));
        }
        let mut at = 0;
        for entry in &obs.history {
            for hand in entry.hands.iter().take(m.nhand) {
                let a = HandAction::from_hand_pose(hand);
                let values = a.position.iter().chain(&a.rotation_xyzw).chain(std::iter::once(&a.gripper_openness));
                for v in values {
                    self.proprio[at] = *v as f32;
                    at += 1;
                }
            }
        }
        // SplitMix64 + Box-Muller, a fresh stream per step: reproducible for a given seed.
        self.seed = self.seed.wrapping_add(1);
        let mut state = self.seed.wrapping_mul(0x2545_f491_4f6c_dd1d);
        let mut uniform = || {
            state = state.wrapping_add(0x9e37_79b9_7f4a_7c15);
            let mut z = state;
            z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
            z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
            ((z ^ (z >> 31)) >> 40) as f32 / (1u64 << 24) as f32
        };
        for x in &mut self.noise {
            let (u1, u2) = (uniform().max(1e-7), uniform());
            *x = (-2.0 * u1.ln()).sqrt() * (std::f32::consts::TAU * u2).cos();
        }
        Ok(())
    }
}

impl Policy for ArtifactPolicy {
    fn step(&mut self, obs: &Observation<'_>) -> Result<ActionChunk, PolicyError> {
        self.inputs(obs).map_err(PolicyError)?;
        // The one executor call: the runtime's own `Policy` replaces it when it lands.
        let rollout = self
            .executor
            .rollout(&self.rgb, &self.scene_xyz, &self.text, &self.proprio, &self.noise)
            .map_err(PolicyError)?;
        let nhand = self.executor.manifest.nhand;
        let mut actions = heapless::Vec::new();
        for step in rollout.trajectory.chunks_exact(nhand * 8) {
            let mut a = [HandAction { position: [0.0; 3], rotation_xyzw: [0.0, 0.0, 0.0, 1.0], gripper_openness: 0.0 };
                MAX_ARMS];
            for (hand, v) in a.iter_mut().zip(step.chunks_exact(8)) {
                hand.position = [v[0], v[1], v[2]].map(f64::from);
                hand.rotation_xyzw = [v[3], v[4], v[5], v[6]].map(f64::from);
                hand.gripper_openness = f64::from(v[7]);
            }
            actions.push(a).map_err(|_| PolicyError(format!("trajectory longer than {MAX_HORIZON} steps")))?;
        }
        Ok(ActionChunk { observation_time: obs.time, step: self.chunk_step, hands: nhand, actions })
    }
}
