//! RobotObservation assembly: what the policy sees at one step.
//!
//! What it is for: collecting, on the policy thread, the newest frame of every camera and the
//! newest joint state of every arm, adding the end-effector poses from forward kinematics and a
//! fixed-capacity proprioception history, and deciding whether they may be used together: every
//! input present, none stale (bridge time, see [`crate::clock`]), all captured within the
//! alignment tolerance of each other (source stamps), every joint finite. Each camera's frame is
//! handed out once as the runtime's [`CameraFrame`]: its pixels borrowed as they arrived (depth
//! decoded once, on arrival, into [`DepthPixels`]), its intrinsics (the driver's for the frame's
//! size, else the robot file's) and its pose in the world (the configured one, composed with the
//! carrying arm's forward kinematics of this observation for a wrist camera).
//!
//! Timing rules:
//! - staleness: `now - received` against the robot file's `stale_camera_ms` and
//!   `stale_joint_state_ms`;
//! - alignment: the spread (max - min) of the capture stamps of all frames and joint states must be
//!   at most the tolerance;
//! - the observation's time is the oldest `received` of its inputs (bridge time): the control
//!   loop schedules the resulting chunk against it, so a late chunk starts part-way in.
//! - history: one entry (all arms' tool poses and gripper openness) per `history_period`, taken
//!   when a joint state arrives; until the ring is full the oldest entry is repeated, as 3DFA does
//!   at the start of an episode.
//!
//! What it must never do: hand out a stale, misaligned or non-finite observation (each refusal is
//! a [`NotReady`] naming the input), grow without bound (history is a `heapless::HistoryBuf`), or
//! panic on a malformed joint state from the network.

use flowactor_runtime::config::robot::{DepthEncoding, GripperConfig, RobotConfig};
use flowactor_runtime::policy::{CameraFrame, Depth};
use half::f16;
use heapless::HistoryBuf;
use nalgebra::Matrix4;

use crate::clock::{MS, Nanos};
use crate::codecs::JointState;
use crate::kinematics::{ArmKinematics, JOINT_COUNT, Joints, KinematicsError};

/// Arms the bridge drives at most (Mobile ALOHA: two).
pub const MAX_ARMS: usize = 2;
/// Cameras one observation holds at most.
pub const MAX_CAMERAS: usize = 4;
/// Proprioception history entries kept at most.
pub const MAX_HISTORY: usize = 16;

/// One arm's measured state.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ArmSample {
    pub joints: Joints,
    /// Gripper motor angle (radians), comparable with commands.
    pub gripper_joint: f64,
    /// 0 closed, 1 open, from the left finger position (ALOHA's normalisation).
    pub gripper_openness: f64,
    /// Capture stamp from the driver (nanoseconds, the source's clock).
    pub stamp: Nanos,
    /// When the bridge received it (bridge time).
    pub received: Nanos,
}

/// One RGB-D frame, whatever transport brought it.
#[derive(Debug, Clone, PartialEq)]
pub struct ReceivedFrame {
    /// Index into the robot file's camera list.
    pub camera: u16,
    pub sequence: u64,
    /// Capture stamp (nanoseconds, the source's clock).
    pub stamp: Nanos,
    /// When the bridge received it (bridge time).
    pub received: Nanos,
    pub width: u32,
    pub height: u32,
    /// `width * height * 3` bytes, rgb8.
    pub rgb: Vec<u8>,
    /// `width * height` pixels, as the camera measures them.
    pub depth: DepthPixels,
    /// The camera matrix for this frame's size, row-major, from the driver's camera info when
    /// one of the same size arrived; `None`: the robot file's intrinsics (then the frame must be
    /// the robot file's size).
    pub intrinsics: Option<[[f64; 3]; 3]>,
}

/// Depth pixels as the camera measures them, decoded once from the wire's little-endian bytes.
#[derive(Debug, Clone, PartialEq)]
pub enum DepthPixels {
    U16Millimetres(Vec<u16>),
    F32Metres(Vec<f32>),
}

impl Default for DepthPixels {
    fn default() -> Self {
        Self::U16Millimetres(Vec::new())
    }
}

impl DepthPixels {
    pub fn encoding(&self) -> DepthEncoding {
        match self {
            Self::U16Millimetres(_) => DepthEncoding::U16Millimetres,
            Self::F32Metres(_) => DepthEncoding::F32Metres,
        }
    }

    /// Pixels held.
    pub fn pixels(&self) -> usize {
        match self {
            Self::U16Millimetres(v) => v.len(),
            Self::F32Metres(v) => v.len(),
        }
    }

    /// Bytes the pixels take on the wire.
    pub fn byte_len(&self) -> usize {
        self.pixels() * self.bytes_per_pixel()
    }

    /// Bytes per pixel on the wire.
    pub fn bytes_per_pixel(&self) -> usize {
        match self {
            Self::U16Millimetres(_) => 2,
            Self::F32Metres(_) => 4,
        }
    }

    /// The runtime's borrowed view of these pixels.
    pub fn as_depth(&self) -> Depth<'_> {
        match self {
            Self::U16Millimetres(v) => Depth::U16Millimetres(v),
            Self::F32Metres(v) => Depth::F32Metres(v),
        }
    }

    /// Replaces the pixels with little-endian `rows` in `encoding` (each row whole pixels),
    /// reusing the buffer when the encoding stays.
    pub fn set_from_le_rows<'b>(&mut self, encoding: DepthEncoding, rows: impl Iterator<Item = &'b [u8]>) {
        if self.encoding() != encoding {
            *self = match encoding {
                DepthEncoding::U16Millimetres => Self::U16Millimetres(Vec::new()),
                DepthEncoding::F32Metres => Self::F32Metres(Vec::new()),
            };
        }
        match self {
            Self::U16Millimetres(v) => {
                v.clear();
                for row in rows {
                    v.extend(row.chunks_exact(2).map(|b| u16::from_le_bytes([b[0], b[1]])));
                }
            }
            Self::F32Metres(v) => {
                v.clear();
                for row in rows {
                    v.extend(row.chunks_exact(4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])));
                }
            }
        }
    }

    /// The pixels from little-endian `bytes` in `encoding`.
    pub fn from_le_bytes(encoding: DepthEncoding, bytes: &[u8]) -> Self {
        let mut d = Self::default();
        d.set_from_le_rows(encoding, std::iter::once(bytes));
        d
    }

    /// Writes the pixels as little-endian bytes into `out` ([`Self::byte_len`] of them).
    pub fn write_le(&self, out: &mut [std::mem::MaybeUninit<u8>]) {
        match self {
            Self::U16Millimetres(v) => {
                for (o, d) in out.chunks_exact_mut(2).zip(v) {
                    o.write_copy_of_slice(&d.to_le_bytes());
                }
            }
            Self::F32Metres(v) => {
                for (o, d) in out.chunks_exact_mut(4).zip(v) {
                    o.write_copy_of_slice(&d.to_le_bytes());
                }
            }
        }
    }

    /// Metres as f16 (the episode store's depth), into `out` (one per pixel).
    pub fn to_f16_metres(&self, out: &mut [f16]) {
        match self {
            Self::U16Millimetres(v) => {
                for (o, d) in out.iter_mut().zip(v) {
                    *o = f16::from_f32(f32::from(*d) * 1e-3);
                }
            }
            Self::F32Metres(v) => {
                for (o, d) in out.iter_mut().zip(v) {
                    *o = f16::from_f32(*d);
                }
            }
        }
    }
}

/// A tool pose in the world frame and the gripper's openness.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HandPose {
    pub pose: Matrix4<f64>,
    pub gripper_openness: f64,
}

impl Default for HandPose {
    fn default() -> Self {
        Self { pose: Matrix4::identity(), gripper_openness: 0.0 }
    }
}

/// One proprioception history entry.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct HistoryEntry {
    /// Bridge time of the joint state that completed it.
    pub time: Nanos,
    /// Arms in robot-file order; entries past the arm count are unused.
    pub hands: [HandPose; MAX_ARMS],
}

/// Timing settings of the assembler.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ObservationSettings {
    pub stale_camera: Nanos,
    pub stale_joint_state: Nanos,
    /// Largest spread of capture stamps in one observation.
    pub alignment_tolerance: Nanos,
    /// History entries per observation (the policy's `nhist`), 1..=[`MAX_HISTORY`].
    pub history_len: usize,
    /// Time between history entries.
    pub history_period: Nanos,
}

impl ObservationSettings {
    /// Staleness from the robot file; alignment and history as given (the robot file has no keys
    /// for them yet).
    pub fn from_robot(robot: &RobotConfig, alignment_tolerance: Nanos, history_len: usize) -> Self {
        Self {
            stale_camera: crate::clock::ms_to_nanos(robot.safety.stale_camera_ms),
            stale_joint_state: crate::clock::ms_to_nanos(robot.safety.stale_joint_state_ms),
            alignment_tolerance,
            history_len,
            history_period: crate::clock::ms_to_nanos(1000.0 / robot.rates.policy_hz),
        }
    }
}

/// The assembler cannot be built, or an input cannot be accepted.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum ObservationError {
    #[error("observation: {what} is {got}, at most {max} are supported")]
    TooMany { what: &'static str, got: usize, max: usize },
    #[error("observation: history_len {0} must be in 1..={MAX_HISTORY}")]
    HistoryLen(usize),
    #[error("observation: no camera with index {0}")]
    NoSuchCamera(u16),
    #[error("observation: no arm with index {0}")]
    NoSuchArm(usize),
    #[error(transparent)]
    Kinematics(#[from] KinematicsError),
    #[error("arm `{arm}`: joint state has no position for `{joint}` ({reason})")]
    MissingJoint { arm: String, joint: String, reason: &'static str },
    #[error("camera `{camera}` is mounted on `{mount}`, which is not an arm")]
    UnknownMount { camera: String, mount: String },
}

/// Why no observation can be assembled now.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum NotReady {
    #[error("camera `{camera}`: no frame yet")]
    MissingCamera { camera: String },
    #[error("camera `{camera}`: newest frame is {age_ms:.1} ms old (limit {limit_ms:.1} ms)")]
    StaleCamera { camera: String, age_ms: f64, limit_ms: f64 },
    #[error("arm `{arm}`: no joint state yet")]
    MissingJointState { arm: String },
    #[error("arm `{arm}`: newest joint state is {age_ms:.1} ms old (limit {limit_ms:.1} ms)")]
    StaleJointState { arm: String, age_ms: f64, limit_ms: f64 },
    #[error("arm `{arm}`: joint state contains a non-finite number")]
    NonFiniteJointState { arm: String },
    #[error("inputs captured {spread_ms:.1} ms apart (tolerance {tolerance_ms:.1} ms)")]
    Misaligned { spread_ms: f64, tolerance_ms: f64 },
    #[error(
        "camera `{camera}`: {width}x{height} frames and no camera info of that size yet (the robot file's intrinsics are for {expected_width}x{expected_height})"
    )]
    NoCameraInfo { camera: String, width: u32, height: u32, expected_width: u32, expected_height: u32 },
}

/// The robot's inputs at one step, checked present, fresh, aligned and finite: what a
/// [`ChunkSource`](crate::control::ChunkSource) steps on (the runtime's `Observation` is what the
/// policy's graphs take).
#[derive(Debug)]
pub struct RobotObservation<'a> {
    /// The oldest `received` of the inputs (bridge time): chunks are scheduled against it.
    pub time: Nanos,
    /// Newest frame per camera, robot-file order, as the runtime's policy takes it: calibrated
    /// (intrinsics for the frame's size, the camera's pose in the world at this observation).
    pub frames: heapless::Vec<CameraFrame<'a>, MAX_CAMERAS>,
    /// Newest joint state per arm, robot-file order.
    pub arms: heapless::Vec<ArmSample, MAX_ARMS>,
    /// Tool pose per arm from FK of `arms`.
    pub hands: heapless::Vec<HandPose, MAX_ARMS>,
    /// `history_len` entries, oldest first; the last is at most one period old.
    pub history: heapless::Vec<HistoryEntry, MAX_HISTORY>,
}

fn age_ms(now: Nanos, then: Nanos) -> f64 {
    now.saturating_sub(then) as f64 / MS as f64
}

/// Keeps the newest inputs and assembles observations from them.
#[derive(Debug)]
pub struct ObservationAssembler {
    settings: ObservationSettings,
    camera_names: Vec<String>,
    /// Each camera's size in the robot file, the size its intrinsics are for.
    camera_sizes: Vec<(u32, u32)>,
    /// Each camera's intrinsics in the robot file (for its size there), row-major.
    camera_intrinsics: Vec<[[f32; 3]; 3]>,
    /// Each camera's mount: the arm carrying it (`None`: the world) and its pose on the mount.
    camera_mounts: Vec<(Option<usize>, Matrix4<f64>)>,
    arm_names: Vec<String>,
    kinematics: Vec<ArmKinematics>,
    frames: Vec<Option<ReceivedFrame>>,
    arms: Vec<Option<ArmSample>>,
    history: HistoryBuf<HistoryEntry, MAX_HISTORY>,
    last_history: Option<Nanos>,
}

impl ObservationAssembler {
    pub fn new(robot: &RobotConfig, settings: ObservationSettings) -> Result<Self, ObservationError> {
        if robot.cameras.len() > MAX_CAMERAS {
            return Err(ObservationError::TooMany { what: "cameras", got: robot.cameras.len(), max: MAX_CAMERAS });
        }
        if robot.arms.len() > MAX_ARMS {
            return Err(ObservationError::TooMany { what: "arms", got: robot.arms.len(), max: MAX_ARMS });
        }
        if !(1..=MAX_HISTORY).contains(&settings.history_len) {
            return Err(ObservationError::HistoryLen(settings.history_len));
        }
        let kinematics =
            robot.arms.iter().map(|a| ArmKinematics::new(a, &robot.safety)).collect::<Result<Vec<_>, _>>()?;
        let mut camera_mounts = Vec::with_capacity(robot.cameras.len());
        for c in &robot.cameras {
            let arm =
                if c.mount == "world" {
                    None
                } else {
                    Some(robot.arms.iter().position(|a| a.name == c.mount).ok_or_else(|| {
                        ObservationError::UnknownMount { camera: c.name.clone(), mount: c.mount.clone() }
                    })?)
                };
            camera_mounts.push((arm, c.camera_to_mount.matrix()));
        }
        Ok(Self {
            settings,
            camera_names: robot.cameras.iter().map(|c| c.name.clone()).collect(),
            camera_sizes: robot.cameras.iter().map(|c| (c.width, c.height)).collect(),
            camera_intrinsics: robot
                .cameras
                .iter()
                .map(|c| {
                    let k = c.k();
                    std::array::from_fn(|r| std::array::from_fn(|col| k[(r, col)]))
                })
                .collect(),
            camera_mounts,
            arm_names: robot.arms.iter().map(|a| a.name.clone()).collect(),
            kinematics,
            frames: vec![None; robot.cameras.len()],
            arms: vec![None; robot.arms.len()],
            history: HistoryBuf::new(),
            last_history: None,
        })
    }

    /// Replaces camera `frame.camera`'s newest frame; returns the old one so its buffers can be reused.
    pub fn push_frame(&mut self, frame: ReceivedFrame) -> Result<Option<ReceivedFrame>, ObservationError> {
        let slot =
            self.frames.get_mut(usize::from(frame.camera)).ok_or(ObservationError::NoSuchCamera(frame.camera))?;
        Ok(slot.replace(frame))
    }

    /// Replaces arm `arm`'s newest joint state, and takes a history entry when one is due.
    pub fn push_arm(&mut self, arm: usize, sample: ArmSample) -> Result<(), ObservationError> {
        *self.arms.get_mut(arm).ok_or(ObservationError::NoSuchArm(arm))? = Some(sample);
        let due = self.last_history.is_none_or(|t| sample.received.saturating_sub(t) >= self.settings.history_period);
        if due && let Some(entry) = self.current_entry(sample.received) {
            self.history.write(entry);
            self.last_history = Some(sample.received);
        }
        Ok(())
    }

    /// Every arm's tool pose now, if every arm has a finite joint state.
    fn current_entry(&self, time: Nanos) -> Option<HistoryEntry> {
        let mut entry = HistoryEntry { time, ..HistoryEntry::default() };
        for (i, (s, k)) in self.arms.iter().zip(&self.kinematics).enumerate() {
            let s = s.as_ref()?;
            if !is_finite(s) {
                return None;
            }
            entry.hands[i] = HandPose { pose: k.forward(&s.joints), gripper_openness: s.gripper_openness };
        }
        Some(entry)
    }

    /// The observation at `now`, or why there is none.
    pub fn assemble(&self, now: Nanos) -> Result<RobotObservation<'_>, NotReady> {
        let st = &self.settings;
        let mut obs = RobotObservation {
            time: now,
            frames: heapless::Vec::new(),
            arms: heapless::Vec::new(),
            hands: heapless::Vec::new(),
            history: heapless::Vec::new(),
        };
        let (mut lo, mut hi) = (Nanos::MAX, Nanos::MIN);
        let mut frames: heapless::Vec<&ReceivedFrame, MAX_CAMERAS> = heapless::Vec::new();
        for ((f, name), size) in self.frames.iter().zip(&self.camera_names).zip(&self.camera_sizes) {
            let f = f.as_ref().ok_or_else(|| NotReady::MissingCamera { camera: name.clone() })?;
            // A frame of another size is usable only with the driver's camera info of that size,
            // which may arrive after the first frames: the arms wait for it rather than the
            // policy failing on a frame it cannot project.
            if (f.width, f.height) != *size && f.intrinsics.is_none() {
                return Err(NotReady::NoCameraInfo {
                    camera: name.clone(),
                    width: f.width,
                    height: f.height,
                    expected_width: size.0,
                    expected_height: size.1,
                });
            }
            if now.saturating_sub(f.received) > st.stale_camera {
                return Err(NotReady::StaleCamera {
                    camera: name.clone(),
                    age_ms: age_ms(now, f.received),
                    limit_ms: st.stale_camera as f64 / MS as f64,
                });
            }
            (lo, hi) = (lo.min(f.stamp), hi.max(f.stamp));
            obs.time = obs.time.min(f.received);
            // Capacity was checked in `new`.
            let _ = frames.push(f);
        }
        for ((s, name), k) in self.arms.iter().zip(&self.arm_names).zip(&self.kinematics) {
            let s = s.as_ref().ok_or_else(|| NotReady::MissingJointState { arm: name.clone() })?;
            if now.saturating_sub(s.received) > st.stale_joint_state {
                return Err(NotReady::StaleJointState {
                    arm: name.clone(),
                    age_ms: age_ms(now, s.received),
                    limit_ms: st.stale_joint_state as f64 / MS as f64,
                });
            }
            if !is_finite(s) {
                return Err(NotReady::NonFiniteJointState { arm: name.clone() });
            }
            (lo, hi) = (lo.min(s.stamp), hi.max(s.stamp));
            obs.time = obs.time.min(s.received);
            let _ = obs.arms.push(*s);
            let _ = obs.hands.push(HandPose { pose: k.forward(&s.joints), gripper_openness: s.gripper_openness });
        }
        if hi > lo && hi - lo > st.alignment_tolerance {
            return Err(NotReady::Misaligned {
                spread_ms: (hi - lo) as f64 / MS as f64,
                tolerance_ms: st.alignment_tolerance as f64 / MS as f64,
            });
        }
        for (i, f) in frames.iter().enumerate() {
            let (mount, camera_to_mount) = &self.camera_mounts[i];
            // A wrist camera moves with its arm: its pose from this observation's kinematics.
            let pose = match mount.and_then(|a| obs.hands.get(a)) {
                Some(hand) => hand.pose * camera_to_mount,
                None => *camera_to_mount,
            };
            let _ = obs.frames.push(CameraFrame {
                name: &self.camera_names[i],
                width: f.width as usize,
                height: f.height as usize,
                rgb: &f.rgb,
                depth: f.depth.as_depth(),
                intrinsics: f.intrinsics.map_or(self.camera_intrinsics[i], |k| k.map(|row| row.map(|v| v as f32))),
                camera_to_world: std::array::from_fn(|r| std::array::from_fn(|c| pose[(r, c)] as f32)),
            });
        }
        // The newest entry comes from the current joint states, so history never lags them.
        let mut newest = HistoryEntry { time: obs.time, ..HistoryEntry::default() };
        for (i, h) in obs.hands.iter().enumerate() {
            newest.hands[i] = *h;
        }
        let past: heapless::Vec<HistoryEntry, MAX_HISTORY> = self.history.oldest_ordered().copied().collect();
        let want_past = st.history_len - 1;
        // Entries older than the newest, skipping one taken at (almost) the same instant.
        let usable = past.iter().filter(|e| newest.time.saturating_sub(e.time) >= st.history_period / 2);
        let mut chosen: heapless::Vec<HistoryEntry, MAX_HISTORY> = heapless::Vec::new();
        for e in usable.rev().take(want_past) {
            let _ = chosen.push(*e);
        }
        chosen.reverse();
        let pad = chosen.first().copied().unwrap_or(newest);
        for _ in chosen.len()..want_past {
            let _ = obs.history.push(pad);
        }
        for e in chosen {
            let _ = obs.history.push(e);
        }
        let _ = obs.history.push(newest);
        Ok(obs)
    }
}

fn is_finite(s: &ArmSample) -> bool {
    s.joints.iter().all(|x| x.is_finite()) && s.gripper_joint.is_finite() && s.gripper_openness.is_finite()
}

/// Names of the vx300s gripper entries in ALOHA joint states.
const GRIPPER_JOINT: &str = "gripper";
const LEFT_FINGER: &str = "left_finger";

/// Reads an Interbotix joint state: the configured arm joints by name (or, if the message has no
/// names, in driver order: six arm joints, `gripper`, `left_finger`), the gripper motor angle and
/// the openness from the left finger position.
pub fn arm_sample_from_joint_state(
    msg: &JointState,
    arm: &flowactor_runtime::config::robot::ArmConfig,
    received: Nanos,
) -> Result<ArmSample, ObservationError> {
    let missing =
        |joint: &str, reason| ObservationError::MissingJoint { arm: arm.name.clone(), joint: joint.to_owned(), reason };
    let index = |name: &str, fallback: usize| -> Result<usize, ObservationError> {
        let i = if msg.name.is_empty() {
            fallback
        } else {
            msg.name.iter().position(|n| n == name).ok_or_else(|| missing(name, "not in `name`"))?
        };
        if i < msg.position.len() { Ok(i) } else { Err(missing(name, "`position` too short")) }
    };
    let mut joints = Joints::zeros();
    for (k, j) in arm.joints.iter().enumerate().take(JOINT_COUNT) {
        joints[k] = msg.position[index(&j.name, k)?];
    }
    let gripper_joint = msg.position[index(GRIPPER_JOINT, JOINT_COUNT)?];
    let finger = msg.position[index(LEFT_FINGER, JOINT_COUNT + 1)?];
    let stamp = msg.header.stamp;
    let stamp = (i64::from(stamp.sec) * 1_000_000_000 + i64::from(stamp.nanosec)).max(0) as Nanos;
    Ok(ArmSample { joints, gripper_joint, gripper_openness: openness(&arm.gripper, finger), stamp, received })
}

/// ALOHA's gripper position normalisation, unclamped (a finger past its calibrated range reads
/// slightly outside [0, 1], which the policy saw in training too).
pub fn openness(g: &GripperConfig, finger_position: f64) -> f64 {
    (finger_position - g.position_close) / (g.position_open - g.position_close)
}
