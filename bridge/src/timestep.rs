//! The recorder's sampler: the newest of every input, paired and checked against the robot file,
//! taken as one stored timestep at a time.
//!
//! What it is for: one conversion from the drivers' messages to the episode store's rows, whatever
//! brings the messages: `record` feeds it from its Zenoh (or iceoryx2) subscriptions on the wall
//! clock, `import` from a bag's messages on the bag's clock. Per camera it keeps the two newest
//! colour and depth images and pairs the two of one capture (the same stamp, or closer than half
//! the colour stream's period: a colour image whose depth image has not come yet waits for it);
//! a frame that does not match the robot file is skipped and counted. [`Sampler::take`] gives a
//! [`Timestep`] when every input is present and none is stale by the robot file's thresholds:
//! each arm's joints and forward-kinematics pose, each leader's command when teleoperated
//! ([`crate::teleop`]), each camera's frame with its intrinsics (the newest `CameraInfo` of the
//! robot file's size, else the file's) and extrinsics (a wrist camera's through its arm's pose).
//!
//! What it must never do: block, read a clock (the caller says when `now` is), or hand out a frame
//! whose images do not match the robot file.

use flowactor_runtime::config::robot::RobotConfig;
use flowactor_runtime::episode::{EpisodeError, EpisodeFrame, EpisodeWriter};
use half::f16;
use nalgebra::Matrix4;

use crate::clock::{Nanos, ms_to_nanos};
use crate::codecs::{CameraInfo, Image, JointState};
use crate::kinematics::{ArmKinematics, KinematicsError};
use crate::observation::{ArmSample, ReceivedFrame, arm_sample_from_joint_state};
use crate::store_layout::{JOINTS_PER_ARM, LayoutError, ee_row, hwc_to_chw};
use crate::teleop::{LeaderCommand, follower_command};
use crate::transport::robot_io::{ImageError, frame_from_images, stamp_ns};

/// A robot file the sampler cannot take, or a pose the store cannot hold.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum SampleError {
    #[error(transparent)]
    Kinematics(#[from] KinematicsError),
    #[error("robot file: {field}: {reason}")]
    Robot { field: String, reason: String },
    #[error(transparent)]
    Layout(#[from] LayoutError),
}

/// One timestep as the sampler took it; [`StepWriter`] stores it.
#[derive(Debug, Clone)]
pub(crate) struct Timestep {
    frames: Vec<ReceivedFrame>,
    intrinsics: Vec<f32>,
    extrinsics: Vec<f32>,
    joints: Vec<f32>,
    ee_pose: Vec<f32>,
    gripper_command: Vec<f32>,
    ee_command: Vec<f32>,
}

/// A received image and when it arrived.
type Arrived = Option<(Image, Nanos)>;

/// One camera's newest inputs.
struct CameraState {
    color_newest: Arrived,
    /// The colour and depth images before the newest: one stream's image of a capture can
    /// arrive before the other's, and then the other's newest pairs with this one's previous.
    color_previous: Arrived,
    depth_newest: Arrived,
    depth_previous: Arrived,
    k: [f32; 9],
    newest: Option<ReceivedFrame>,
    /// Arm index for a wrist camera.
    mount_arm: Option<usize>,
    camera_to_mount: Matrix4<f64>,
    /// Frames skipped as not matching the robot file, and why the newest was.
    bad: u64,
    last_bad: Option<String>,
}

impl CameraState {
    fn skip(&mut self, why: String) {
        self.bad += 1;
        self.last_bad = Some(why);
    }
}

/// What input a tick waited for (the first one missing or stale).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Waiting {
    Arm(usize),
    Leader(usize),
    Camera(usize),
}

impl Waiting {
    /// The input's topic, for a report.
    pub(crate) fn describe(self, robot: &RobotConfig) -> String {
        match self {
            Waiting::Arm(i) => {
                format!("arm `{}`'s joint states ({})", robot.arms[i].name, robot.arms[i].topics.joint_states)
            }
            Waiting::Leader(i) => format!(
                "arm `{}`'s leader ({})",
                robot.arms[i].name,
                robot.arms[i].leader.as_ref().map_or("", |l| l.joint_states.as_str())
            ),
            Waiting::Camera(i) => format!(
                "camera `{}`'s colour and depth ({}, {})",
                robot.cameras[i].name, robot.cameras[i].topics.color, robot.cameras[i].topics.depth
            ),
        }
    }
}

/// The newest inputs of every arm, leader and camera.
pub(crate) struct Sampler {
    robot: RobotConfig,
    kinematics: Vec<ArmKinematics>,
    samples: Vec<Option<ArmSample>>,
    /// Empty unless teleoperated.
    commands: Vec<Option<LeaderCommand>>,
    cameras: Vec<CameraState>,
    stale_camera: Nanos,
    stale_joints: Nanos,
}

impl Sampler {
    /// For `robot`'s arms and cameras; `teleoperated` takes every arm's leader too.
    pub(crate) fn new(robot: &RobotConfig, teleoperated: bool) -> Result<Self, SampleError> {
        let kinematics = robot.arms.iter().map(|a| ArmKinematics::new(a, &robot.safety)).collect::<Result<_, _>>()?;
        let mut cameras = Vec::with_capacity(robot.cameras.len());
        for c in &robot.cameras {
            let mount_arm = if c.mount == "world" {
                None
            } else {
                Some(robot.arms.iter().position(|a| a.name == c.mount).ok_or_else(|| SampleError::Robot {
                    field: format!("cameras.{}.mount", c.name),
                    reason: format!("`{}` is neither `world` nor an arm", c.mount),
                })?)
            };
            let k = c.k();
            cameras.push(CameraState {
                color_newest: None,
                color_previous: None,
                depth_newest: None,
                depth_previous: None,
                k: std::array::from_fn(|i| k[(i / 3, i % 3)]),
                newest: None,
                mount_arm,
                camera_to_mount: c.camera_to_mount.matrix(),
                bad: 0,
                last_bad: None,
            });
        }
        Ok(Self {
            kinematics,
            samples: vec![None; robot.arms.len()],
            commands: vec![None; if teleoperated { robot.arms.len() } else { 0 }],
            cameras,
            stale_camera: ms_to_nanos(robot.safety.stale_camera_ms),
            stale_joints: ms_to_nanos(robot.safety.stale_joint_state_ms),
            robot: robot.clone(),
        })
    }

    /// An arm's joint state. A malformed one is skipped: the previous one ages and trips staleness.
    pub(crate) fn joint_state(&mut self, arm: usize, msg: &JointState, received: Nanos) {
        if let (Some(cfg), Some(slot)) = (self.robot.arms.get(arm), self.samples.get_mut(arm))
            && let Ok(s) = arm_sample_from_joint_state(msg, cfg, received)
        {
            *slot = Some(s);
        }
    }

    /// An arm's leader's joint state (ignored unless teleoperated); malformed ones as above.
    pub(crate) fn leader_state(&mut self, arm: usize, msg: &JointState, received: Nanos) {
        if let (Some(cfg), Some(slot)) = (self.robot.arms.get(arm), self.commands.get_mut(arm))
            && let Ok(c) = follower_command(msg, cfg, received)
        {
            *slot = Some(c);
        }
    }

    /// A camera's colour image; pairs it when its capture's depth image is here.
    pub(crate) fn color(&mut self, cam: usize, image: Image, received: Nanos) {
        let Some(c) = self.cameras.get_mut(cam) else { return };
        c.color_previous = c.color_newest.replace((image, received));
        self.pair(cam);
    }

    /// A camera's depth image; pairs it when its capture's colour image is here.
    pub(crate) fn depth(&mut self, cam: usize, image: Image, received: Nanos) {
        let Some(c) = self.cameras.get_mut(cam) else { return };
        c.depth_previous = c.depth_newest.replace((image, received));
        self.pair(cam);
    }

    /// Of the two newest colour and the two newest depth images, the pair captured closest
    /// together (the newer on a tie), if it is one capture's.
    fn pair(&mut self, cam: usize) {
        let (Some(cfg), Some(c)) = (self.robot.cameras.get(cam), self.cameras.get_mut(cam)) else { return };
        let index = u16::try_from(cam).unwrap_or(u16::MAX);
        let mut pair = None;
        for col in [&c.color_newest, &c.color_previous].into_iter().flatten() {
            for d in [&c.depth_newest, &c.depth_previous].into_iter().flatten() {
                let gap = stamp_ns(&col.0.header).abs_diff(stamp_ns(&d.0.header));
                if pair.is_none_or(|(g, _, _)| gap < g) {
                    pair = Some((gap, col, d));
                }
            }
        }
        // Only a pair of one capture: the same stamp, or closer than half the colour stream's
        // period (then no other depth image can be closer). A colour image whose depth image
        // has not come yet waits for it rather than pair with the previous capture's.
        let colour_period = match (&c.color_newest, &c.color_previous) {
            (Some(n), Some(p)) => Some(stamp_ns(&n.0.header).abs_diff(stamp_ns(&p.0.header))),
            _ => None,
        };
        let same_capture = |gap: u64| gap == 0 || colour_period.is_some_and(|t| 2 * gap <= t);
        let Some((gap, (col, rc), (d, rd))) = pair else { return };
        if !same_capture(gap) {
            return;
        }
        let stamp = stamp_ns(&col.header);
        if c.newest.as_ref().is_some_and(|f| f.stamp == stamp) {
            return;
        }
        let made = frame_from_images(index, cfg, col, d, (*rc).min(*rd));
        match made {
            // The store keeps frames at the robot file's size, which its intrinsics are for.
            Ok(f) if (f.width, f.height) != (cfg.width, cfg.height) => c.skip(format!(
                "cameras.{}: the driver publishes {}x{} images, the robot file says {}x{} (set width, height and \
                 intrinsics to what the camera publishes)",
                cfg.name, f.width, f.height, cfg.width, cfg.height
            )),
            Ok(f) => c.newest = Some(f),
            // One mismatching image is skipped (and counted): the camera ages, the episode goes
            // on and keeps every frame it has.
            Err(ImageError { camera, what, reason }) => {
                c.skip(format!("cameras.{camera}: {what} image does not match the robot file: {reason}"))
            }
        }
    }

    /// A camera's frame from iceoryx2 (colour and depth of one capture already).
    pub(crate) fn frame(&mut self, cam: usize, mut f: ReceivedFrame) {
        let (Some(cfg), Some(c)) = (self.robot.cameras.get(cam), self.cameras.get_mut(cam)) else { return };
        // The writer converts either depth encoding; the size must be the robot file's.
        if (f.width, f.height) != (cfg.width, cfg.height) {
            c.skip(format!(
                "cameras.{}: iceoryx2 frame {}x{} does not match the robot file's {}x{}",
                cfg.name, f.width, f.height, cfg.width, cfg.height
            ));
        } else {
            f.camera = u16::try_from(cam).unwrap_or(u16::MAX);
            c.newest = Some(f);
        }
    }

    /// A camera's `CameraInfo`: its K is taken when its size is the robot file's.
    pub(crate) fn info(&mut self, cam: usize, msg: &CameraInfo) {
        let (Some(cfg), Some(c)) = (self.robot.cameras.get(cam), self.cameras.get_mut(cam)) else { return };
        if msg.width == cfg.width && msg.height == cfg.height && msg.k.iter().all(|x| x.is_finite()) {
            c.k = msg.k.map(|x| x as f32);
        }
    }

    /// Camera frames skipped as not matching the robot file.
    pub(crate) fn bad_frames(&self) -> u64 {
        self.cameras.iter().map(|c| c.bad).sum()
    }

    /// Why the newest skipped frame was skipped.
    pub(crate) fn last_bad_frame(&self) -> Option<String> {
        self.cameras.iter().rev().find_map(|c| c.last_bad.clone())
    }

    /// The timestep at `now`, or the first input it waits for (missing or stale).
    pub(crate) fn take(&self, now: Nanos) -> Result<Result<Timestep, Waiting>, SampleError> {
        let fresh = |received: Nanos, limit: Nanos| now.saturating_sub(received) <= limit;
        if let Some(i) = self.samples.iter().position(|s| !s.is_some_and(|s| fresh(s.received, self.stale_joints))) {
            return Ok(Err(Waiting::Arm(i)));
        }
        if let Some(i) = self.commands.iter().position(|c| !c.is_some_and(|c| fresh(c.received, self.stale_joints))) {
            return Ok(Err(Waiting::Leader(i)));
        }
        if let Some(i) =
            self.cameras.iter().position(|c| !c.newest.as_ref().is_some_and(|f| fresh(f.received, self.stale_camera)))
        {
            return Ok(Err(Waiting::Camera(i)));
        }
        let n = self.samples.len();
        let mut poses = Vec::with_capacity(n);
        let mut joints = Vec::with_capacity(n * JOINTS_PER_ARM);
        let mut ee_pose = Vec::with_capacity(n * 8);
        let mut gripper_command = vec![f32::NAN; n];
        let mut ee_command = vec![f32::NAN; n * 8];
        for (i, (c, k)) in self.commands.iter().zip(&self.kinematics).enumerate() {
            let Some(c) = c else { continue };
            gripper_command[i] = c.openness as f32;
            let mut row = Vec::with_capacity(8);
            ee_row(&k.forward(&c.joints), c.openness, &mut row)?;
            ee_command[i * 8..i * 8 + 8].copy_from_slice(&row);
        }
        for (s, k) in self.samples.iter().zip(&self.kinematics) {
            // Checked above: every arm is present.
            let Some(s) = s else { continue };
            let pose = k.forward(&s.joints);
            joints.extend(s.joints.iter().map(|&x| x as f32));
            joints.push(s.gripper_joint as f32);
            ee_row(&pose, s.gripper_openness, &mut ee_pose)?;
            poses.push(pose);
        }
        let mut frames = Vec::with_capacity(self.cameras.len());
        let mut intrinsics = Vec::with_capacity(self.cameras.len() * 9);
        let mut extrinsics = Vec::with_capacity(self.cameras.len() * 16);
        for c in &self.cameras {
            let Some(f) = &c.newest else { continue };
            frames.push(f.clone());
            intrinsics.extend(c.k);
            let e = match c.mount_arm.and_then(|a| poses.get(a)) {
                Some(tool) => tool * c.camera_to_mount,
                None => c.camera_to_mount,
            };
            // Row-major, as the store's (4, 4) arrays.
            extrinsics.extend((0..16).map(|i| e[(i / 4, i % 4)] as f32));
        }
        Ok(Ok(Timestep { frames, intrinsics, extrinsics, joints, ee_pose, gripper_command, ee_command }))
    }
}

/// Stores timesteps in the store's layout, reusing its image buffers.
pub(crate) struct StepWriter {
    rgb: Vec<u8>,
    depth: Vec<f16>,
    pixels: usize,
}

impl StepWriter {
    pub(crate) fn new(writer: &EpisodeWriter) -> Self {
        let l = writer.layout();
        let pixels = l.image_size[0] * l.image_size[1];
        Self { rgb: vec![0u8; l.cameras.len() * 3 * pixels], depth: vec![f16::ZERO; l.cameras.len() * pixels], pixels }
    }

    /// Appends `step` to `writer`'s open episode.
    pub(crate) fn write(&mut self, writer: &mut EpisodeWriter, step: &Timestep) -> Result<(), EpisodeError> {
        let p = self.pixels;
        for (c, f) in step.frames.iter().enumerate() {
            hwc_to_chw(&f.rgb, &mut self.rgb[c * 3 * p..(c + 1) * 3 * p]);
            f.depth.to_f16_metres(&mut self.depth[c * p..(c + 1) * p]);
        }
        writer.push(&EpisodeFrame {
            rgb: &self.rgb,
            depth: &self.depth,
            intrinsics: &step.intrinsics,
            extrinsics: &step.extrinsics,
            joints: &step.joints,
            ee_pose: &step.ee_pose,
            gripper_command: &step.gripper_command,
            ee_command: &step.ee_command,
        })
    }
}
