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
//! The IK is damped least squares with Levenberg-Marquardt damping adaptation on the space
//! Jacobian (rewritten for the tool point's linear velocity, so that position and rotation errors
//! are decoupled and in metres and radians), started from several seeds: the current joints
//! first, then Interbotix's zeros and waist -120/+120 degree guesses, then fixed poses aimed at
//! the target. Each iterate is wrapped into the joint range and clamped inside the limits minus
//! the safety margin, so a solution always satisfies the limits the safety layer enforces.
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
use nalgebra::{Matrix3, Matrix4, Matrix6, Rotation3, SVector, UnitQuaternion, Vector3, Vector6};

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

/// Rotation residuals are multiplied by this length (metres per radian) before they are mixed
/// with position residuals: 0.01 rad then weighs like 1 mm, the accuracy we ask of both.
const ROTATION_WEIGHT: f64 = 0.1;

/// Largest joint step of one IK iteration (radians): a Gauss-Newton step far from the solution
/// can be several turns, which wrapping would turn into nonsense; LM would reject it anyway,
/// but capping it saves the rejected iterations.
const MAX_IK_STEP: f64 = 1.0;

/// [`ArmKinematics::inverse_near`] stops once a step moves no joint by more than this (radians).
const NEAR_STEP_TOLERANCE: f64 = 1e-7;

/// Levenberg-Marquardt damping: start, floor and the point where a seed is given up.
const DAMPING_START: f64 = 1e-3;
const DAMPING_MIN: f64 = 1e-9;
const DAMPING_GIVE_UP: f64 = 1e8;

/// Tolerance on the target's rotation matrix: the same as the configuration's pose check.
const ROTATION_ORTHONORMALITY_TOLERANCE: f64 = 1e-4;

/// Number of IK seeds tried at most (see [`ArmKinematics::inverse`]).
pub const IK_SEED_COUNT: usize = 8;

/// IK iteration limits and acceptance thresholds.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct IkOptions {
    /// Iterations per seed at most (accepted and rejected LM steps both count).
    pub max_iterations: u32,
    /// A seed stops as soon as it is this close in position (metres) ...
    pub position_tolerance: f64,
    /// ... and in rotation (radians).
    pub rotation_tolerance: f64,
    /// The best solution over all seeds is returned only if it is within this position error
    /// (metres) ...
    pub max_position_error: f64,
    /// ... and this rotation error (radians); otherwise the target is unreachable.
    pub max_rotation_error: f64,
}

impl IkOptions {
    /// Tight convergence (10 um, 0.1 mrad) and the configuration's acceptance thresholds
    /// (`safety.max_ik_position_error`, `safety.max_ik_rotation_error`).
    pub fn from_safety(safety: &SafetyConfig) -> Self {
        Self {
            max_iterations: 60,
            position_tolerance: 1e-5,
            rotation_tolerance: 1e-4,
            max_position_error: safety.max_ik_position_error,
            max_rotation_error: safety.max_ik_rotation_error,
        }
    }
}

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

/// A target the IK could not turn into joints. Every variant names the arm.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum IkError {
    /// The target pose contains NaN or an infinity.
    #[error("arm `{arm}`: IK target pose contains a non-finite number")]
    NonFiniteTarget { arm: Arc<str> },
    /// The target's rotation block is not a rotation matrix.
    #[error("arm `{arm}`: IK target rotation is not orthonormal (|R^T R - I| = {orthonormality_error:.2e})")]
    InvalidRotation { arm: Arc<str>, orthonormality_error: f64 },
    /// No seed came within the accepted errors of the target.
    #[error(
        "arm `{arm}`: IK target unreachable: the best solution misses it by {position_error:.4} m and \
         {rotation_error:.4} rad (accepted: {max_position_error} m, {max_rotation_error} rad; {iterations} iterations)"
    )]
    Unreachable {
        arm: Arc<str>,
        position_error: f64,
        rotation_error: f64,
        max_position_error: f64,
        max_rotation_error: f64,
        iterations: u32,
    },
}

/// A joint vector that reaches the target within the accepted errors.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct IkSolution {
    /// Inside the joint limits minus the safety margin, wrapped into the joint range.
    pub joints: Joints,
    /// Distance from the target position (metres).
    pub position_error: f64,
    /// Angle of the rotation from the solution's orientation to the target's (radians).
    pub rotation_error: f64,
    /// Iterations spent over all seeds tried.
    pub iterations: u32,
    /// Which seed gave the solution: 0 is the current joints (see [`ArmKinematics::inverse`]).
    pub seed: usize,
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

    /// Joints that put the tool at `target` (world frame), within the accepted errors.
    ///
    /// Seeds, in order, each refined until it converges or gives up: `current` (when finite),
    /// all zeros, waist -120 degrees, waist +120 degrees (Interbotix's guesses), then four fixed
    /// poses (ALOHA's start pose and three others) with the waist turned toward the target. The
    /// first seed to converge to the tight tolerances wins, so a warm start keeps the solution
    /// on the branch the arm is on; otherwise the best seed is returned if within the accepted
    /// errors, else [`IkError::Unreachable`].
    pub fn inverse(&self, target: &Matrix4<f64>, current: &Joints) -> Result<IkSolution, IkError> {
        self.inverse_near(target, current, 0.0)
    }

    /// As [`Self::inverse`], but first the joints nearest `current` that nearly reach `target`:
    /// the minimum of the weighted pose residual squared plus `continuity` times the squared
    /// joint distance from `current` (radians). Where the arm is well conditioned that is the
    /// exact solution to within micrometres; near a singularity (ALOHA's wrist, where
    /// forearm_roll and wrist_rotate line up) a small change of orientation no longer swings
    /// those joints by up to pi: the residual it leaves shrinks over the following calls, each
    /// starting where the last ended. Taken when within the accepted errors; otherwise the seeds
    /// of [`Self::inverse`] decide. `continuity` 0 is [`Self::inverse`].
    pub fn inverse_near(
        &self,
        target: &Matrix4<f64>,
        current: &Joints,
        continuity: f64,
    ) -> Result<IkSolution, IkError> {
        if target.iter().any(|x| !x.is_finite()) {
            return Err(IkError::NonFiniteTarget { arm: self.arm.clone() });
        }
        let r = target.fixed_view::<3, 3>(0, 0).into_owned();
        let orthonormality_error = (r.transpose() * r - Matrix3::identity()).abs().max();
        if orthonormality_error > ROTATION_ORTHONORMALITY_TOLERANCE || r.determinant() < 0.0 {
            return Err(IkError::InvalidRotation { arm: self.arm.clone(), orthonormality_error });
        }
        let goal = self.world_to_base * target;
        let goal_position = translation(&goal);
        let aim = goal_position.y.atan2(goal_position.x);
        let seeds: [Option<Joints>; IK_SEED_COUNT] = [
            current.iter().all(|x| x.is_finite()).then_some(*current),
            Some(Joints::zeros()),
            Some(Joints::from([-2.0 * PI / 3.0, 0.0, 0.0, 0.0, 0.0, 0.0])),
            Some(Joints::from([2.0 * PI / 3.0, 0.0, 0.0, 0.0, 0.0, 0.0])),
            Some(Joints::from([aim, START_ARM_POSE[1], START_ARM_POSE[2], 0.0, START_ARM_POSE[4], 0.0])),
            Some(Joints::from([aim, -0.5, 0.5, 0.0, 0.0, 0.0])),
            Some(Joints::from([aim, 0.3, -0.3, 0.0, 1.0, 0.0])),
            Some(Joints::from([aim, -1.2, 1.3, 0.0, 1.2, 0.0])),
        ];
        let mut iterations = 0u32;
        if continuity > 0.0
            && let Some(warm) = seeds[0]
        {
            let near = self.refine_near(&goal, &self.wrap_into_limits(&warm), continuity);
            iterations += near.iterations;
            if near.position_error <= self.options.max_position_error
                && near.rotation_error <= self.options.max_rotation_error
            {
                return Ok(IkSolution {
                    joints: near.joints,
                    position_error: near.position_error,
                    rotation_error: near.rotation_error,
                    iterations,
                    seed: 0,
                });
            }
        }
        let mut best: Option<(SeedResult, usize)> = None;
        for (index, seed) in seeds.iter().enumerate() {
            let Some(seed) = seed else { continue };
            let result = self.refine(&goal, &self.wrap_into_limits(seed));
            iterations += result.iterations;
            let converged = result.position_error <= self.options.position_tolerance
                && result.rotation_error <= self.options.rotation_tolerance;
            if best.as_ref().is_none_or(|(b, _)| result.cost < b.cost) {
                best = Some((result, index));
            }
            if converged {
                break;
            }
        }
        // At least the zeros seed ran, so `best` is set; the fallback only keeps this panic-free.
        let Some((best, seed)) = best else {
            return Err(self.unreachable(f64::INFINITY, f64::INFINITY, iterations));
        };
        if best.position_error <= self.options.max_position_error
            && best.rotation_error <= self.options.max_rotation_error
        {
            Ok(IkSolution {
                joints: best.joints,
                position_error: best.position_error,
                rotation_error: best.rotation_error,
                iterations,
                seed,
            })
        } else {
            Err(self.unreachable(best.position_error, best.rotation_error, iterations))
        }
    }

    fn unreachable(&self, position_error: f64, rotation_error: f64, iterations: u32) -> IkError {
        IkError::Unreachable {
            arm: self.arm.clone(),
            position_error,
            rotation_error,
            max_position_error: self.options.max_position_error,
            max_rotation_error: self.options.max_rotation_error,
            iterations,
        }
    }

    /// Levenberg-Marquardt from one seed toward `goal` (base frame), every iterate kept inside
    /// the limits (a projected method: the clamp may stall a seed at a limit, which is why there
    /// are several seeds).
    /// Levenberg-Marquardt on the weighted residual squared plus `mu` times the squared distance
    /// from `anchor` (see [`Self::inverse_near`]), from `anchor`; stops when a step no longer
    /// changes a joint by [`NEAR_STEP_TOLERANCE`].
    fn refine_near(&self, goal: &Matrix4<f64>, anchor: &Joints, mu: f64) -> SeedResult {
        let mut q = *anchor;
        let (pose, mut jac) = self.forward_with_jacobian(&q);
        let mut err = pose_error(goal, &pose);
        let mut cost = weighted(&err).norm_squared();
        let mut damping = DAMPING_START;
        let mut iterations = 0;
        while iterations < self.options.max_iterations {
            iterations += 1;
            let jw = weight_rows(&jac);
            let h = jw.transpose() * jw + Matrix6::identity() * (mu + damping);
            let g = jw.transpose() * weighted(&err) - (q - anchor) * mu;
            let Some(chol) = h.cholesky() else {
                damping *= 10.0;
                if damping > DAMPING_GIVE_UP {
                    break;
                }
                continue;
            };
            let mut dq = chol.solve(&g);
            let largest = dq.amax();
            if !largest.is_finite() {
                break;
            }
            if largest > MAX_IK_STEP {
                dq *= MAX_IK_STEP / largest;
            }
            let q_new = self.wrap_into_limits(&(q + dq));
            let (pose_new, jac_new) = self.forward_with_jacobian(&q_new);
            let err_new = pose_error(goal, &pose_new);
            let cost_new = weighted(&err_new).norm_squared() + mu * (q_new - anchor).norm_squared();
            if cost_new < cost + mu * (q - anchor).norm_squared() {
                let moved = (q_new - q).amax();
                (q, jac, err, cost) = (q_new, jac_new, err_new, weighted(&err_new).norm_squared());
                damping = (damping * 0.3).max(DAMPING_MIN);
                if moved < NEAR_STEP_TOLERANCE {
                    break;
                }
            } else {
                damping *= 10.0;
                if damping > DAMPING_GIVE_UP {
                    break;
                }
            }
        }
        SeedResult {
            joints: q,
            position_error: err.fixed_rows::<3>(3).norm(),
            rotation_error: err.fixed_rows::<3>(0).norm(),
            cost,
            iterations,
        }
    }

    fn refine(&self, goal: &Matrix4<f64>, seed: &Joints) -> SeedResult {
        let mut q = *seed;
        let (pose, mut jac) = self.forward_with_jacobian(&q);
        let mut err = pose_error(goal, &pose);
        let mut cost = weighted(&err).norm_squared();
        let mut damping = DAMPING_START;
        let mut iterations = 0;
        while iterations < self.options.max_iterations {
            if err.fixed_rows::<3>(3).norm() <= self.options.position_tolerance
                && err.fixed_rows::<3>(0).norm() <= self.options.rotation_tolerance
            {
                break;
            }
            iterations += 1;
            let jw = weight_rows(&jac);
            let h = jw.transpose() * jw + Matrix6::identity() * damping;
            let g = jw.transpose() * weighted(&err);
            let Some(chol) = h.cholesky() else {
                damping *= 10.0;
                if damping > DAMPING_GIVE_UP {
                    break;
                }
                continue;
            };
            let mut dq = chol.solve(&g);
            let largest = dq.amax();
            if !largest.is_finite() {
                break;
            }
            if largest > MAX_IK_STEP {
                dq *= MAX_IK_STEP / largest;
            }
            let q_new = self.wrap_into_limits(&(q + dq));
            let (pose_new, jac_new) = self.forward_with_jacobian(&q_new);
            let err_new = pose_error(goal, &pose_new);
            let cost_new = weighted(&err_new).norm_squared();
            if cost_new < cost {
                (q, jac, err, cost) = (q_new, jac_new, err_new, cost_new);
                damping = (damping * 0.3).max(DAMPING_MIN);
            } else {
                damping *= 10.0;
                if damping > DAMPING_GIVE_UP {
                    break;
                }
            }
        }
        SeedResult {
            joints: q,
            position_error: err.fixed_rows::<3>(3).norm(),
            rotation_error: err.fixed_rows::<3>(0).norm(),
            cost,
            iterations,
        }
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

/// What one seed reached.
#[derive(Debug, Clone, Copy)]
struct SeedResult {
    joints: Joints,
    position_error: f64,
    rotation_error: f64,
    cost: f64,
    iterations: u32,
}

/// `[log(R_goal R^T); p_goal - p]`: the rotation (space frame, axis times angle) and translation
/// that take `pose` to `goal`.
fn pose_error(goal: &Matrix4<f64>, pose: &Matrix4<f64>) -> Vector6<f64> {
    let r_goal = goal.fixed_view::<3, 3>(0, 0).into_owned();
    let r = pose.fixed_view::<3, 3>(0, 0).into_owned();
    let w = rotation_log(&(r_goal * r.transpose()));
    let p = translation(goal) - translation(pose);
    Vector6::new(w.x, w.y, w.z, p.x, p.y, p.z)
}

/// The residual with its rotation part weighted (see [`ROTATION_WEIGHT`]).
fn weighted(e: &Vector6<f64>) -> Vector6<f64> {
    let mut out = *e;
    out.fixed_rows_mut::<3>(0).scale_mut(ROTATION_WEIGHT);
    out
}

fn weight_rows(j: &Matrix6<f64>) -> Matrix6<f64> {
    let mut out = *j;
    out.fixed_rows_mut::<3>(0).scale_mut(ROTATION_WEIGHT);
    out
}

/// Axis times angle of a rotation matrix, angle in [0, pi]. Goes through a quaternion (Shepperd's
/// method in nalgebra), which stays accurate near pi where the skew-part formula breaks down.
fn rotation_log(r: &Matrix3<f64>) -> Vector3<f64> {
    let q = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(*r));
    let (mut w, mut v) = (q.w, q.imag());
    if w < 0.0 {
        // q and -q are the same rotation; w >= 0 picks the angle in [0, pi].
        w = -w;
        v = -v;
    }
    let s = v.norm();
    if s < 1e-12 {
        // sin(angle/2) ~ angle/2: the log is 2v to first order.
        return 2.0 * v;
    }
    v * (2.0 * s.atan2(w) / s)
}

/// The angle of the rotation between two rotation matrices (radians, in [0, pi]): the rotation
/// error [`IkSolution`] reports.
pub fn rotation_angle(a: &Matrix3<f64>, b: &Matrix3<f64>) -> f64 {
    rotation_log(&(a * b.transpose())).norm()
}

fn translation(t: &Matrix4<f64>) -> Vector3<f64> {
    t.fixed_view::<3, 1>(0, 3).into_owned()
}

fn skew(w: &Vector3<f64>) -> Matrix3<f64> {
    Matrix3::new(0.0, -w.z, w.y, w.z, 0.0, -w.x, -w.y, w.x, 0.0)
}

/// `e^[S] theta` for a revolute screw (unit angular part), Modern Robotics eq. 3.88.
fn exp_screw(s: &Vector6<f64>, theta: f64) -> Matrix4<f64> {
    let w = Vector3::new(s[0], s[1], s[2]);
    let v = Vector3::new(s[3], s[4], s[5]);
    let k = skew(&w);
    let k2 = k * k;
    let (sin, cos) = theta.sin_cos();
    let r = Matrix3::identity() + k * sin + k2 * (1.0 - cos);
    let p = (Matrix3::identity() * theta + k * (1.0 - cos) + k2 * (theta - sin)) * v;
    let mut t = Matrix4::<f64>::identity();
    t.fixed_view_mut::<3, 3>(0, 0).copy_from(&r);
    t.fixed_view_mut::<3, 1>(0, 3).copy_from(&p);
    t
}

/// `Ad(T) S` for a twist `S = (w, v)`.
fn adjoint(t: &Matrix4<f64>, s: &Vector6<f64>) -> Vector6<f64> {
    let r = t.fixed_view::<3, 3>(0, 0).into_owned();
    let p = translation(t);
    let w = r * Vector3::new(s[0], s[1], s[2]);
    let v = p.cross(&w) + r * Vector3::new(s[3], s[4], s[5]);
    Vector6::new(w.x, w.y, w.z, v.x, v.y, v.z)
}

/// Inverse of a rigid transform: `[R^T | -R^T t]` (exact for a rotation, unlike a general
/// inverse that could fail).
fn rigid_inverse(t: &Matrix4<f64>) -> Matrix4<f64> {
    let rt = t.fixed_view::<3, 3>(0, 0).transpose();
    let p = -(rt * translation(t));
    let mut out = Matrix4::<f64>::identity();
    out.fixed_view_mut::<3, 3>(0, 0).copy_from(&rt);
    out.fixed_view_mut::<3, 1>(0, 3).copy_from(&p);
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exp_screw_matches_a_rotation_about_z() {
        let s = Vector6::new(0.0, 0.0, 1.0, 0.0, 0.0, 0.0);
        let t = exp_screw(&s, PI / 2.0);
        let expected = Matrix3::new(0.0, -1.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0);
        assert!((t.fixed_view::<3, 3>(0, 0) - expected).abs().max() < 1e-12);
        assert!(translation(&t).norm() < 1e-12);
    }

    #[test]
    fn rotation_log_is_accurate_near_pi() {
        let axis = Vector3::new(1.0, 2.0, -0.5).normalize();
        for angle in [0.0, 1e-9, 0.3, PI - 1e-9, PI] {
            let r = Rotation3::from_scaled_axis(axis * angle).into_inner();
            let w = rotation_log(&r);
            assert!((w.norm() - angle).abs() < 1e-7, "angle {angle}: got {}", w.norm());
            // Near pi, the axis is defined up to sign.
            let r_back = Rotation3::from_scaled_axis(w).into_inner();
            assert!((r_back - r).abs().max() < 1e-7);
        }
    }

    #[test]
    fn rigid_inverse_inverts() {
        let r = Rotation3::from_euler_angles(0.1, -0.4, 2.0).into_inner();
        let mut t = Matrix4::<f64>::identity();
        t.fixed_view_mut::<3, 3>(0, 0).copy_from(&r);
        t.fixed_view_mut::<3, 1>(0, 3).copy_from(&Vector3::new(0.3, -1.0, 2.0));
        assert!((rigid_inverse(&t) * t - Matrix4::identity()).abs().max() < 1e-12);
    }
}
