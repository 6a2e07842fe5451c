//! The robot file: cameras, arms, transport topics, rates and safety thresholds.
//!
//! One frame, called `world`, is the robot's base frame: the policy's positions, the camera
//! extrinsics of fixed cameras and the arm base poses are all expressed in it. Wrist cameras are
//! mounted on an arm: their extrinsics are then relative to that arm's tool frame (a hand-eye
//! calibration) and the bridge composes them with forward kinematics at each frame.
//! See `configs/aloha-sim.toml` for a commented example.

use nalgebra::{Matrix3, Matrix4};
use serde::Deserialize;

use super::{Invalid, Validate, at_least, bounded, fraction, non_negative, ordered, positive, unique_names};
use crate::geometry::{GeometryError, PinholeCamera};

/// A whole robot: what the bridge connects to and what the safety layer enforces.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RobotConfig {
    /// A name for logs and recordings.
    pub name: String,
    /// The robot is a simulator (sim/): `replay` may publish into it.
    #[serde(default)]
    pub simulated: bool,
    pub rates: Rates,
    pub cameras: Vec<CameraConfig>,
    pub arms: Vec<ArmConfig>,
    pub transport: TransportConfig,
    pub safety: SafetyConfig,
}

/// Loop rates.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Rates {
    /// Joint commands sent to the drivers per second (ALOHA: 50).
    pub control_hz: f64,
    /// Policy invocations per second at most (each yields a chunk of `horizon` poses).
    pub policy_hz: f64,
}

/// A rigid transform: `p_parent = rotation * p_child + translation`.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Pose {
    /// Metres.
    pub translation: [f64; 3],
    /// Rotation matrix, row by row; must be orthonormal with determinant +1.
    pub rotation: [[f64; 3]; 3],
}

impl Pose {
    /// The 4x4 homogeneous matrix.
    pub fn matrix(&self) -> Matrix4<f64> {
        let r = &self.rotation;
        let t = &self.translation;
        Matrix4::new(
            r[0][0], r[0][1], r[0][2], t[0], r[1][0], r[1][1], r[1][2], t[1], r[2][0], r[2][1], r[2][2], t[2], 0.0,
            0.0, 0.0, 1.0,
        )
    }

    fn validate(&self, key: &str) -> Result<(), Invalid> {
        if self.translation.iter().chain(self.rotation.iter().flatten()).any(|x| !x.is_finite()) {
            return Err(Invalid::new(key, "contains a non-finite number"));
        }
        let r = Matrix3::from_fn(|i, j| self.rotation[i][j]);
        let err = (r.transpose() * r - Matrix3::identity()).abs().max();
        if err > 1e-4 {
            return Err(Invalid::new(
                format!("{key}.rotation"),
                format!("is not orthonormal (|R^T R - I| = {err:.2e}, tolerance 1e-4)"),
            ));
        }
        let det = r.determinant();
        if (det - 1.0).abs() > 1e-4 {
            return Err(Invalid::new(
                format!("{key}.rotation"),
                format!("has determinant {det:.4}, a reflection, not a rotation"),
            ));
        }
        Ok(())
    }
}

/// Pinhole intrinsics for the image as the camera publishes it, in pixels, with the 3DFA pixel
/// convention (integer pixel coordinates: the centre of the top-left pixel is (0, 0)).
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Intrinsics {
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
}

/// How a camera's depth image is encoded on the wire.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum DepthEncoding {
    /// `32FC1`, metres.
    F32Metres,
    /// `16UC1`, millimetres (RealSense).
    U16Millimetres,
}

/// Depth handling for one camera.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DepthConfig {
    pub encoding: DepthEncoding,
    /// Depths at or below this are invalid (metres; 0 rejects "no return").
    pub near: f64,
    /// The far plane: depths beyond it are invalid (metres).
    pub far: f64,
}

/// Topics a camera publishes (ROS 2 names; the bridge maps them to Zenoh key expressions).
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CameraTopics {
    pub color: String,
    pub depth: String,
    pub info: String,
}

/// One RGB-D camera.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CameraConfig {
    /// The name the policy's camera list refers to.
    pub name: String,
    pub width: u32,
    pub height: u32,
    pub intrinsics: Intrinsics,
    /// `world` for a fixed camera, or the name of an arm for a wrist camera.
    pub mount: String,
    /// Camera-to-mount pose (OpenCV camera axes: x right, y down, z forward). For `mount =
    /// "world"` this is the camera-to-world extrinsics 3DFA uses.
    pub camera_to_mount: Pose,
    pub depth: DepthConfig,
    pub topics: CameraTopics,
}

impl CameraConfig {
    /// The intrinsics matrix `K`.
    pub fn k(&self) -> Matrix3<f32> {
        let i = &self.intrinsics;
        Matrix3::new(i.fx as f32, 0.0, i.cx as f32, 0.0, i.fy as f32, i.cy as f32, 0.0, 0.0, 1.0)
    }

    /// The same camera streaming at `width` x `height` (a driver's lower resolution through the
    /// same lens): focal lengths scale with the image, and the principal point keeps its place
    /// under 3DFA's convention that the centre of the top-left pixel is (0, 0).
    pub fn resized(&self, width: u32, height: u32) -> CameraConfig {
        let (sx, sy) = (f64::from(width) / f64::from(self.width), f64::from(height) / f64::from(self.height));
        let i = &self.intrinsics;
        let intrinsics =
            Intrinsics { fx: i.fx * sx, fy: i.fy * sy, cx: (i.cx + 0.5) * sx - 0.5, cy: (i.cy + 0.5) * sy - 0.5 };
        CameraConfig { width, height, intrinsics, ..self.clone() }
    }

    /// The unprojection camera for a given camera-to-world pose (the configured one for a fixed
    /// camera; FK composed with the mount for a wrist camera).
    pub fn pinhole(&self, camera_to_world: &Matrix4<f64>) -> Result<PinholeCamera, GeometryError> {
        PinholeCamera::new(self.width as usize, self.height as usize, &self.k(), &camera_to_world.cast::<f32>())
    }
}

/// Arm kinematic models flowactor knows (product-of-exponentials descriptions in the bridge).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ArmModel {
    /// ViperX 300 S, the ALOHA follower arm: 6 joints.
    Vx300s,
}

impl ArmModel {
    /// Number of arm joints (the gripper excluded).
    pub fn joint_count(self) -> usize {
        match self {
            ArmModel::Vx300s => 6,
        }
    }
}

/// Limits of one arm joint.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct JointConfig {
    pub name: String,
    /// Radians.
    pub lower: f64,
    /// Radians.
    pub upper: f64,
    /// Radians per second.
    pub max_velocity: f64,
    /// Largest change of the commanded velocity (radians per second squared); none: unlimited
    /// (the ALOHA servos run with profile acceleration 0, so this layer is the only limit there is).
    #[serde(default)]
    pub max_acceleration: Option<f64>,
}

/// The gripper's normalisation: 0 = closed, 1 = open, as ALOHA's constants define it.
#[derive(Debug, Clone, Copy, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GripperConfig {
    /// Left-finger position when open and closed (metres, `joint_states.position[7]`).
    pub position_open: f64,
    pub position_close: f64,
    /// Gripper motor angle when open and closed (radians, what `joint_single` commands take).
    pub joint_open: f64,
    pub joint_close: f64,
}

/// Topics of one arm's driver.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ArmTopics {
    pub joint_states: String,
    pub joint_group: String,
    pub joint_single: String,
}

/// The leader arm a teleoperator moves and this follower mirrors (ALOHA's teleoperation: the
/// six arm joints one to one, the gripper through the leader's and the follower's normalisation).
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LeaderConfig {
    /// The leader driver's joint states (ALOHA 2: `/leader_left/joint_states`).
    pub joint_states: String,
    /// The leader's gripper motor angle when open and closed (radians, `position[6]`): Mobile
    /// ALOHA's wx250s -0.8 / -1.65, ALOHA 2's 0.8298 / -0.0552, the original ALOHA's 0.3083 /
    /// -0.6842 (docs/ROBOT.md).
    pub gripper_joint_open: f64,
    pub gripper_joint_close: f64,
}

/// One arm.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ArmConfig {
    /// `left` or `right`: the policy's hand order is the order of this list.
    pub name: String,
    pub model: ArmModel,
    /// The arm's base frame in the world frame.
    pub base_to_world: Pose,
    /// Translation from the model's end-effector frame (vx300s: `ee_gripper_link`) to the tool
    /// point the policy's poses describe, in the end-effector frame (metres).
    pub tool_offset: [f64; 3],
    /// Arm joints in driver order (waist ... wrist_rotate).
    pub joints: Vec<JointConfig>,
    pub gripper: GripperConfig,
    pub topics: ArmTopics,
    /// The leader arm that commands this follower when teleoperating: `record` then stores the
    /// command it gave (none: the recording's commands are unknown, NaN).
    #[serde(default)]
    pub leader: Option<LeaderConfig>,
}

/// Zenoh session settings.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ZenohConfig {
    /// `peer` (embedded, no router needed) or `client`.
    pub mode: ZenohMode,
    /// Endpoints to connect to, e.g. `tcp/127.0.0.1:7447` (an rmw_zenoh router).
    pub connect: Vec<String>,
    /// Endpoints to listen on.
    pub listen: Vec<String>,
    /// Multicast scouting (off unless the network is yours).
    pub multicast_scouting: bool,
    /// Zenoh's shared memory with peers on this host that have it (an rmw_zenoh driver with
    /// shared memory on, zenoh-python): a message of 3 KiB or more, a camera image, then passes
    /// as a reference into a shared segment instead of bytes over the socket; peers elsewhere
    /// still get bytes. Off unless the file says `true`: Zenoh locks every segment it maps into
    /// memory, so the process needs a memory-lock limit above its peers' pools (the session
    /// refuses to open with less, docs/PROTOCOL.md).
    #[serde(default)]
    pub shared_memory: bool,
    /// A Zenoh configuration file (JSON5, the format rmw_zenoh's `ZENOH_SESSION_CONFIG_URI` takes)
    /// the session starts from: TLS, authentication and access control live there
    /// (docs/PROTOCOL.md, configs/zenoh/). Relative to the robot file. The robot file's `mode`
    /// and `multicast_scouting` always apply; its `connect` and `listen` replace the file's when
    /// not empty.
    #[serde(default)]
    pub config: Option<std::path::PathBuf>,
}

/// Zenoh session mode.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ZenohMode {
    Peer,
    Client,
}

/// How ROS 2 topic names become Zenoh key expressions.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum KeyStyle {
    /// rmw_zenoh: `<domain>/<topic>/<dds type>/<type hash>`, CDR payload with attachment.
    RmwZenoh,
    /// zenoh-bridge-ros2dds: the topic name without its leading slash.
    Ros2dds,
}

/// Transport settings.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TransportConfig {
    pub key_style: KeyStyle,
    /// ROS 2 domain id (rmw_zenoh key prefix).
    pub ros_domain_id: u32,
    pub zenoh: ZenohConfig,
    /// Take camera frames from iceoryx2 shared memory when the driver runs on the same host.
    pub shared_memory_frames: bool,
}

/// What the safety layer enforces before anything reaches an arm.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SafetyConfig {
    /// A camera frame older than this (milliseconds) stops new policy steps.
    pub stale_camera_ms: f64,
    /// A joint state older than this (milliseconds) holds the arms.
    pub stale_joint_state_ms: f64,
    /// Without a heartbeat from the policy side for this long (milliseconds), the arms hold.
    pub heartbeat_timeout_ms: f64,
    /// The operator's enable is a dead-man switch: a `true` enables motion for this long
    /// (milliseconds) after it arrives; the operator's publisher refreshes it (20 Hz or faster
    /// for the default).
    #[serde(default = "default_enable_timeout_ms")]
    pub enable_timeout_ms: f64,
    /// The arms hold when a measured joint trails the last command by more than this (radians):
    /// a collision, a blocked joint or a servo that stopped following.
    #[serde(default = "default_max_tracking_error")]
    pub max_tracking_error: f64,
    /// The arms hold when publishing a command has taken longer than this (milliseconds): the
    /// link to the drivers is stuck.
    #[serde(default = "default_max_publish_stall_ms")]
    pub max_publish_stall_ms: f64,
    /// The gripper's command moves at most this many full strokes (open to closed) per second.
    #[serde(default = "default_max_gripper_speed")]
    pub max_gripper_speed: f64,
    /// Joint targets stay this far inside the joint limits (radians).
    pub joint_limit_margin: f64,
    /// Fraction of each joint's velocity limit the commands may use (0, 1].
    pub velocity_scale: f64,
    /// Largest end-effector speed commanded (metres per second).
    pub max_tool_speed: f64,
    /// IK solutions further than this from the target are rejected (metres).
    pub max_ik_position_error: f64,
    /// IK solutions further than this from the target are rejected (radians).
    pub max_ik_rotation_error: f64,
    /// Predicted tool positions outside this box (world frame, metres) are rejected.
    pub workspace_min: [f64; 3],
    pub workspace_max: [f64; 3],
}

fn default_enable_timeout_ms() -> f64 {
    250.0
}

fn default_max_tracking_error() -> f64 {
    0.5
}

/// A Zenoh put returns in microseconds; 50 ms is a stuck link, and the hold starts within one
/// 50 Hz tick of it (inside 100 ms of the stall).
fn default_max_publish_stall_ms() -> f64 {
    50.0
}

/// Five full strokes a second: a 0-to-1 openness step takes 0.2 s (ten 50 Hz ticks), faster than
/// the simulated experts close (0.5 s) and about what the ALOHA gripper servo does on its own.
fn default_max_gripper_speed() -> f64 {
    5.0
}

fn topic(key: &str, t: &str) -> Result<(), Invalid> {
    if t.starts_with('/') && t.len() > 1 && !t.contains(char::is_whitespace) {
        Ok(())
    } else {
        Err(Invalid::new(key, format!("must be an absolute ROS topic name like `/cam_high/color`, got `{t}`")))
    }
}

impl Validate for RobotConfig {
    fn validate(&self) -> Result<(), Invalid> {
        bounded(
            "rates.control_hz",
            self.rates.control_hz,
            1000.0,
            "the servos take commands at a few hundred Hz at most",
        )?;
        if self.rates.control_hz < 1.0 {
            return Err(Invalid::new(
                "rates.control_hz",
                format!("{} is below 1 Hz: that is not a servo loop", self.rates.control_hz),
            ));
        }
        positive("rates.policy_hz", self.rates.policy_hz)?;
        if self.rates.policy_hz < 0.1 {
            return Err(Invalid::new(
                "rates.policy_hz",
                format!("{} is below 0.1: a chunk would be older than its horizon", self.rates.policy_hz),
            ));
        }
        if self.rates.policy_hz > self.rates.control_hz {
            return Err(Invalid::new(
                "rates.policy_hz",
                format!("{} exceeds rates.control_hz = {}", self.rates.policy_hz, self.rates.control_hz),
            ));
        }
        if self.cameras.is_empty() {
            return Err(Invalid::new("cameras", "at least one camera is needed"));
        }
        if self.arms.is_empty() || self.arms.len() > 2 {
            return Err(Invalid::new("arms", format!("one or two arms are supported, got {}", self.arms.len())));
        }
        unique_names("cameras", self.cameras.iter().map(|c| c.name.as_str()))?;
        unique_names("arms", self.arms.iter().map(|a| a.name.as_str()))?;
        for c in &self.cameras {
            let key = format!("cameras[{}]", c.name);
            if c.width == 0 || c.height == 0 {
                return Err(Invalid::new(format!("{key}.width"), "width and height must be positive"));
            }
            let i = &c.intrinsics;
            positive(&format!("{key}.intrinsics.fx"), i.fx)?;
            positive(&format!("{key}.intrinsics.fy"), i.fy)?;
            if !(i.cx.is_finite() && (0.0..=f64::from(c.width)).contains(&i.cx)) {
                return Err(Invalid::new(
                    format!("{key}.intrinsics.cx"),
                    format!("{} lies outside the image width {}", i.cx, c.width),
                ));
            }
            if !(i.cy.is_finite() && (0.0..=f64::from(c.height)).contains(&i.cy)) {
                return Err(Invalid::new(
                    format!("{key}.intrinsics.cy"),
                    format!("{} lies outside the image height {}", i.cy, c.height),
                ));
            }
            if c.mount != "world" && !self.arms.iter().any(|a| a.name == c.mount) {
                return Err(Invalid::new(
                    format!("{key}.mount"),
                    format!("`{}` is neither `world` nor an arm name", c.mount),
                ));
            }
            c.camera_to_mount.validate(&format!("{key}.camera_to_mount"))?;
            non_negative(&format!("{key}.depth.near"), c.depth.near)?;
            ordered(&format!("{key}.depth"), c.depth.near, c.depth.far)?;
            topic(&format!("{key}.topics.color"), &c.topics.color)?;
            topic(&format!("{key}.topics.depth"), &c.topics.depth)?;
            topic(&format!("{key}.topics.info"), &c.topics.info)?;
        }
        for a in &self.arms {
            let key = format!("arms[{}]", a.name);
            a.base_to_world.validate(&format!("{key}.base_to_world"))?;
            if a.tool_offset.iter().any(|x| !x.is_finite()) {
                return Err(Invalid::new(format!("{key}.tool_offset"), "contains a non-finite number"));
            }
            let n = a.model.joint_count();
            if a.joints.len() != n {
                return Err(Invalid::new(
                    format!("{key}.joints"),
                    format!("model {:?} has {n} joints, the file lists {}", a.model, a.joints.len()),
                ));
            }
            unique_names(&format!("{key}.joints"), a.joints.iter().map(|j| j.name.as_str()))?;
            for j in &a.joints {
                let jkey = format!("{key}.joints[{}]", j.name);
                if !(j.lower.is_finite() && j.upper.is_finite() && j.lower < j.upper) {
                    return Err(Invalid::new(
                        format!("{jkey}.lower"),
                        format!("lower limit {} must be below upper limit {}", j.lower, j.upper),
                    ));
                }
                positive(&format!("{jkey}.max_velocity"), j.max_velocity)?;
                if let Some(a) = j.max_acceleration {
                    positive(&format!("{jkey}.max_acceleration"), a)?;
                }
            }
            let g = &a.gripper;
            for (k, v) in [
                ("position_open", g.position_open),
                ("position_close", g.position_close),
                ("joint_open", g.joint_open),
                ("joint_close", g.joint_close),
            ] {
                if !v.is_finite() {
                    return Err(Invalid::new(format!("{key}.gripper.{k}"), "must be finite"));
                }
            }
            if g.position_open == g.position_close {
                return Err(Invalid::new(
                    format!("{key}.gripper.position_open"),
                    "open and closed positions must differ",
                ));
            }
            if g.joint_open == g.joint_close {
                return Err(Invalid::new(
                    format!("{key}.gripper.joint_open"),
                    "open and closed joint angles must differ",
                ));
            }
            topic(&format!("{key}.topics.joint_states"), &a.topics.joint_states)?;
            topic(&format!("{key}.topics.joint_group"), &a.topics.joint_group)?;
            topic(&format!("{key}.topics.joint_single"), &a.topics.joint_single)?;
            if let Some(l) = &a.leader {
                topic(&format!("{key}.leader.joint_states"), &l.joint_states)?;
                for (k, v) in
                    [("gripper_joint_open", l.gripper_joint_open), ("gripper_joint_close", l.gripper_joint_close)]
                {
                    if !v.is_finite() {
                        return Err(Invalid::new(format!("{key}.leader.{k}"), "must be finite"));
                    }
                }
                if l.gripper_joint_open == l.gripper_joint_close {
                    return Err(Invalid::new(
                        format!("{key}.leader.gripper_joint_open"),
                        "open and closed angles must differ",
                    ));
                }
            }
        }
        let leaders = self.arms.iter().filter(|a| a.leader.is_some()).count();
        if leaders != 0 && leaders != self.arms.len() {
            return Err(Invalid::new(
                "arms.leader",
                format!(
                    "{leaders} of {} arms name a leader: teleoperation records every arm's command or none",
                    self.arms.len()
                ),
            ));
        }
        let s = &self.safety;
        bounded("safety.stale_camera_ms", s.stale_camera_ms, 5000.0, "a policy would plan on a scene seconds old")?;
        bounded(
            "safety.stale_joint_state_ms",
            s.stale_joint_state_ms,
            1000.0,
            "an arm would move on a position a second old",
        )?;
        bounded(
            "safety.heartbeat_timeout_ms",
            s.heartbeat_timeout_ms,
            10_000.0,
            "a stalled policy would keep the arms moving",
        )?;
        let policy_period_ms = 1000.0 / self.rates.policy_hz;
        if s.heartbeat_timeout_ms <= policy_period_ms {
            return Err(Invalid::new(
                "safety.heartbeat_timeout_ms",
                format!(
                    "{} ms is not longer than one policy step ({policy_period_ms} ms at rates.policy_hz = {}): \
                     every chunk would time out before the next could arrive",
                    s.heartbeat_timeout_ms, self.rates.policy_hz
                ),
            ));
        }
        bounded(
            "safety.enable_timeout_ms",
            s.enable_timeout_ms,
            1000.0,
            "the enable would latch instead of being a dead-man switch",
        )?;
        bounded(
            "safety.max_tracking_error",
            s.max_tracking_error,
            0.5,
            "a blocked arm would push that far before the hold",
        )?;
        bounded("safety.max_gripper_speed", s.max_gripper_speed, 20.0, "full strokes per second, beyond any gripper")?;
        bounded(
            "safety.max_publish_stall_ms",
            s.max_publish_stall_ms,
            1000.0,
            "a stuck link to the drivers would go unnoticed",
        )?;
        non_negative("safety.joint_limit_margin", s.joint_limit_margin)?;
        positive("safety.velocity_scale", s.velocity_scale)?;
        fraction("safety.velocity_scale", s.velocity_scale, true)?;
        bounded(
            "safety.max_tool_speed",
            s.max_tool_speed,
            2.0,
            "metres per second at the tool, beyond what a teleoperator moves",
        )?;
        positive("safety.max_ik_position_error", s.max_ik_position_error)?;
        positive("safety.max_ik_rotation_error", s.max_ik_rotation_error)?;
        for axis in 0..3 {
            ordered(&format!("safety.workspace_min[{axis}]"), s.workspace_min[axis], s.workspace_max[axis])?;
        }
        for a in &self.arms {
            for j in &a.joints {
                if 2.0 * s.joint_limit_margin >= j.upper - j.lower {
                    return Err(Invalid::new(
                        "safety.joint_limit_margin",
                        format!("leaves no range for joint `{}` of arm `{}`", j.name, a.name),
                    ));
                }
            }
        }
        let z = &self.transport.zenoh;
        for (k, list) in [("transport.zenoh.connect", &z.connect), ("transport.zenoh.listen", &z.listen)] {
            for e in list.iter() {
                if !e.contains('/') {
                    return Err(Invalid::new(k, format!("`{e}` is not a Zenoh endpoint like `tcp/127.0.0.1:7447`")));
                }
            }
        }
        if z.mode == ZenohMode::Client && z.connect.is_empty() {
            return Err(Invalid::new("transport.zenoh.connect", "client mode needs at least one endpoint (a router)"));
        }
        at_least("arms", self.arms.len(), 1)
    }
}
