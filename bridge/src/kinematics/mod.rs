//! vx300s kinematics: forward kinematics in the world frame and a robust inverse.
//!
//! What it is for: turning the policy's tool poses (world frame) into joint targets for one
//! ViperX 300 S follower arm, and joint states back into tool poses (observations, the safety
//! layer's tool-speed and workspace checks, wrist camera extrinsics).
//!
//! The model is Modern Robotics' product of exponentials in the space frame, with the screw axes
//! `Slist` and home pose `M` of Interbotix's `mr_descriptions.py` for the vx300s (numbers copied
//! from `shared/reference/aloha-and-anchors.md`, section 1, which checks them against the URDF).
//! `M` is the pose of `ee_gripper_link`, the point between the fingertips. On top of it the arm's
//! configured `base_to_world` (so both arms share the policy's world frame) and `tool_offset`
//! (translation in the end-effector frame) are applied: [`ArmKinematics::forward`] returns
//! `base_to_world * e^[S1]q1 ... e^[S6]q6 * M * Trans(tool_offset)`.
//!
//! The IK ([`ArmKinematics::inverse`], in `ik.rs`) is one damped-least-squares loop started
//! from several seeds, every iterate kept inside the joint limits minus the safety margin; the
//! rigid-body maths both use is in `screw.rs`.
//!
//! What it must never do: allocate per call (all maths is on fixed-size nalgebra types; the arm's
//! name is shared through an `Arc`, so even errors do not allocate), panic on any input, or
//! return a joint vector that misses the target by more than the configured tolerance: an
//! unreachable target is an [`IkError::Unreachable`] naming the arm and the residual errors,
//! never a silently dropped or silently degraded command (Interbotix's `set_ee_pose_matrix`
//! drops infeasible solutions without a word; we do not).

use std::f64::consts::PI;
use std::sync::Arc;

use flowactor_runtime::config::robot::{ArmConfig, ArmModel, SafetyConfig};
use nalgebra::{Matrix4, Matrix6, SVector, Vector3, Vector6};

mod ik;
mod screw;

pub use ik::{IK_SEED_COUNT, IkError, IkOptions, IkSolution};
pub use screw::rotation_angle;
use screw::{adjoint, exp_screw, rigid_inverse, translation};

/// Number of arm joints of the vx300s (the gripper excluded).
pub const JOINT_COUNT: usize = 6;

/// Arm joint angles in driver order (waist, shoulder, elbow, forearm_roll, wrist_angle,
/// wrist_rotate), radians.
pub type Joints = SVector<f64, JOINT_COUNT>;

/// ALOHA's `START_ARM_POSE` (the first six values, per arm): where episodes start.
pub const START_ARM_POSE: [f64; JOINT_COUNT] = [0.0, -0.96, 1.16, 0.0, -0.3, 0.0];

/// vx300s space-frame screw axes, one row per joint, `[wx, wy, wz, vx, vy, vz]` with
/// `v = -w x q` at the home configuration (aloha-and-anchors.md section 1, from Interbotix
/// `mr_descriptions.py`; the file stores the transpose).
const VX300S_SLIST: [[f64; 6]; JOINT_COUNT] = [
    [0.0, 0.0, 1.0, 0.0, 0.0, 0.0],
    [0.0, 1.0, 0.0, -0.12705, 0.0, 0.0],
    [0.0, 1.0, 0.0, -0.42705, 0.0, 0.05955],
    [1.0, 0.0, 0.0, 0.0, 0.42705, 0.0],
    [0.0, 1.0, 0.0, -0.42705, 0.0, 0.35955],
    [1.0, 0.0, 0.0, 0.0, 0.42705, 0.0],
];

/// Translation of the vx300s home pose `M` (`ee_gripper_link` at q = 0, identity rotation),
/// aloha-and-anchors.md section 1.
const VX300S_M_TRANSLATION: [f64; 3] = [0.536494, 0.0, 0.42705];

/// An arm configuration the kinematics cannot use.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum KinematicsError {
    /// The joint list does not match the model.
    #[error("arm `{arm}`: model {model:?} has {expected} joints, the configuration lists {got}")]
    JointCount { arm: String, model: ArmModel, expected: usize, got: usize },
    /// A number that must be finite is not.
    #[error("arm `{arm}`: `{what}` contains a non-finite number")]
    NonFinite { arm: String, what: &'static str },
    /// The safety margin leaves no range inside a joint's limits.
    #[error("arm `{arm}`: joint `{joint}`: limits [{lower}, {upper}] minus the safety margin {margin} leave no range")]
    NoJointRange { arm: String, joint: String, lower: f64, upper: f64, margin: f64 },
    /// An IK option is impossible.
    #[error("arm `{arm}`: IK option `{what}` must be positive and finite, got {value}")]
    BadOption { arm: String, what: &'static str, value: f64 },
}

/// Kinematics of one configured arm: FK to the world frame and IK from it.
#[derive(Debug, Clone)]
pub struct ArmKinematics {
    arm: Arc<str>,
    base_to_world: Matrix4<f64>,
    world_to_base: Matrix4<f64>,
    /// Space-frame screws `(w, v)`, base frame.
    screws: [Vector6<f64>; JOINT_COUNT],
    /// `M * Trans(tool_offset)`: the tool frame at q = 0, base frame.
    home: Matrix4<f64>,
    /// Joint limits with the safety margin applied: what IK solutions and commands respect.
    lower: Joints,
    upper: Joints,
    options: IkOptions,
}

impl ArmKinematics {
    /// The kinematics of `arm`, with IK options from `safety` and its joint-limit margin.
    pub fn new(arm: &ArmConfig, safety: &SafetyConfig) -> Result<Self, KinematicsError> {
        Self::with_options(arm, safety.joint_limit_margin, IkOptions::from_safety(safety))
    }

    /// The kinematics of `arm` with explicit IK options and joint-limit margin (radians).
    pub fn with_options(arm: &ArmConfig, margin: f64, options: IkOptions) -> Result<Self, KinematicsError> {
        let name = || arm.name.clone();
        // A match, not an if: a new model must bring its own screw axes here.
        let (slist, m_translation) = match arm.model {
            ArmModel::Vx300s => (&VX300S_SLIST, VX300S_M_TRANSLATION),
        };
        if arm.joints.len() != JOINT_COUNT {
            return Err(KinematicsError::JointCount {
                arm: name(),
                model: arm.model,
                expected: JOINT_COUNT,
                got: arm.joints.len(),
            });
        }
        let base_to_world = arm.base_to_world.matrix();
        if base_to_world.iter().any(|x| !x.is_finite()) {
            return Err(KinematicsError::NonFinite { arm: name(), what: "base_to_world" });
        }
        if arm.tool_offset.iter().any(|x| !x.is_finite()) {
            return Err(KinematicsError::NonFinite { arm: name(), what: "tool_offset" });
        }
        if !(margin.is_finite() && margin >= 0.0) {
            return Err(KinematicsError::NonFinite { arm: name(), what: "joint_limit_margin" });
        }
        for (what, value) in [
            ("position_tolerance", options.position_tolerance),
            ("rotation_tolerance", options.rotation_tolerance),
            ("max_position_error", options.max_position_error),
            ("max_rotation_error", options.max_rotation_error),
            ("max_iterations", f64::from(options.max_iterations)),
        ] {
            if !(value.is_finite() && value > 0.0) {
                return Err(KinematicsError::BadOption { arm: name(), what, value });
            }
        }
        let mut lower = Joints::zeros();
        let mut upper = Joints::zeros();
        for (i, j) in arm.joints.iter().enumerate() {
            let (lo, hi) = (j.lower + margin, j.upper - margin);
            if !(lo.is_finite() && hi.is_finite() && lo < hi) {
                return Err(KinematicsError::NoJointRange {
                    arm: name(),
                    joint: j.name.clone(),
                    lower: j.lower,
                    upper: j.upper,
                    margin,
                });
            }
            lower[i] = lo;
            upper[i] = hi;
        }
        let screws = slist.map(|s| Vector6::from_column_slice(&s));
        let mut home = Matrix4::<f64>::identity();
        home.fixed_view_mut::<3, 1>(0, 3).copy_from(&Vector3::from(m_translation));
        let mut offset = Matrix4::<f64>::identity();
        offset.fixed_view_mut::<3, 1>(0, 3).copy_from(&Vector3::from(arm.tool_offset));
        Ok(Self {
            arm: Arc::from(arm.name.as_str()),
            base_to_world,
            world_to_base: rigid_inverse(&base_to_world),
            screws,
            home: home * offset,
            lower,
            upper,
            options,
        })
    }

    /// The arm's name, as errors report it.
    pub fn arm(&self) -> &str {
        &self.arm
    }

    /// Lower joint limits with the safety margin applied (radians).
    pub fn lower_limits(&self) -> &Joints {
        &self.lower
    }

    /// Upper joint limits with the safety margin applied (radians).
    pub fn upper_limits(&self) -> &Joints {
        &self.upper
    }

    /// The IK options in use.
    pub fn options(&self) -> &IkOptions {
        &self.options
    }

    /// The tool pose in the world frame (4x4 homogeneous) at joints `q`.
    pub fn forward(&self, q: &Joints) -> Matrix4<f64> {
        self.base_to_world * self.forward_base(q)
    }

    /// The tool position in the world frame at joints `q` (metres).
    pub fn tool_position(&self, q: &Joints) -> Vector3<f64> {
        translation(&self.forward(q))
    }

    /// `q` with each joint moved by whole turns into its range when that is possible (the pose is
    /// the same), then clamped into the limits minus the safety margin. NaN stays NaN.
    pub fn wrap_into_limits(&self, q: &Joints) -> Joints {
        let mut out = *q;
        for i in 0..JOINT_COUNT {
            let (lo, hi) = (self.lower[i], self.upper[i]);
            let mut x = q[i];
            if x < lo || x > hi {
                // The representative nearest the middle of the range is inside it if any is.
                let mid = 0.5 * (lo + hi);
                x -= 2.0 * PI * ((x - mid) / (2.0 * PI)).round();
            }
            out[i] = x.clamp(lo, hi);
        }
        out
    }

    /// The tool pose in the arm's base frame.
    fn forward_base(&self, q: &Joints) -> Matrix4<f64> {
        let mut t = Matrix4::<f64>::identity();
        for (s, &theta) in self.screws.iter().zip(q.iter()) {
            t *= exp_screw(s, theta);
        }
        t * self.home
    }

    /// The tool pose (base frame) and the Jacobian mapping joint rates to `[angular velocity;
    /// linear velocity of the tool point]`, both in the base frame. Column i is the space
    /// Jacobian's `Ad(e^[S1]q1 ... e^[S(i-1)]q(i-1)) S_i` with its linear part moved from the
    /// space origin to the tool point (`v + w x p`).
    fn forward_with_jacobian(&self, q: &Joints) -> (Matrix4<f64>, Matrix6<f64>) {
        let mut t = Matrix4::<f64>::identity();
        let mut space = Matrix6::zeros();
        for (i, (s, &theta)) in self.screws.iter().zip(q.iter()).enumerate() {
            space.set_column(i, &adjoint(&t, s));
            t *= exp_screw(s, theta);
        }
        let pose = t * self.home;
        let p = translation(&pose);
        let mut jac = space;
        for i in 0..JOINT_COUNT {
            let w = space.fixed_view::<3, 1>(0, i).into_owned();
            let v = space.fixed_view::<3, 1>(3, i).into_owned();
            jac.fixed_view_mut::<3, 1>(3, i).copy_from(&(v + w.cross(&p)));
        }
        (pose, jac)
    }
}
