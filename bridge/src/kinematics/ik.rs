//! The inverse kinematics of [`ArmKinematics`]: damped least squares from several seeds.
//!
//! One loop (`ArmKinematics::refine`): Levenberg-Marquardt damping adaptation on the space
//! Jacobian (rewritten for the tool point's linear velocity, so that position and rotation errors
//! are decoupled and in metres and radians), optionally with a pull toward the warm start (the
//! continuity weight `mu`; 0 is plain Gauss-Newton / pseudo-inverse steps). It is started from
//! several seeds: the current joints first, then Interbotix's zeros and waist -120/+120 degree
//! guesses, then fixed poses aimed at the target. Each iterate is wrapped into the joint range and
//! clamped inside the limits minus the safety margin, so a solution always satisfies the limits
//! the safety layer enforces.
//!
//! What it must never do: allocate per call, panic on any input, or return joints that miss the
//! target by more than the accepted errors (that is an [`IkError::Unreachable`]).

use std::f64::consts::PI;
use std::sync::Arc;

use flowactor_runtime::config::robot::SafetyConfig;
use nalgebra::{Matrix3, Matrix4, Matrix6, Vector6};

use super::screw::{rotation_log, translation};
use super::{ArmKinematics, Joints, START_ARM_POSE};

/// Rotation residuals are multiplied by this length (metres per radian) before they are mixed
/// with position residuals: 0.01 rad then weighs like 1 mm, the accuracy we ask of both.
const ROTATION_WEIGHT: f64 = 0.1;

/// Largest joint step of one IK iteration (radians): a Gauss-Newton step far from the solution
/// can be several turns, which wrapping would turn into nonsense; LM would reject it anyway,
/// but capping it saves the rejected iterations.
const MAX_IK_STEP: f64 = 1.0;

/// With a continuity weight, the IK loop stops once a step moves no joint by more than this
/// (radians): the minimum it seeks is off the target, so no tolerance on the target says when.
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

impl ArmKinematics {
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
            let near = self.refine(&goal, &self.wrap_into_limits(&warm), continuity);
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
            let result = self.refine(&goal, &self.wrap_into_limits(seed), 0.0);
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

    /// Levenberg-Marquardt from `anchor` toward `goal` (base frame) on the weighted pose residual
    /// squared plus `mu` times the squared joint distance from `anchor` (see
    /// [`Self::inverse_near`]), every iterate kept inside the limits (a projected method: the
    /// clamp may stall a seed at a limit, which is why there are several seeds).
    ///
    /// With `mu` 0 this is plain damped least squares on the pose error, whose minimum is the
    /// target itself: it stops within the options' tolerances. With `mu` > 0 the minimum lies off
    /// the target (toward `anchor`), so it stops once a step no longer moves a joint by
    /// [`NEAR_STEP_TOLERANCE`]. Either way it stops at the iteration limit or when the damping
    /// reaches [`DAMPING_GIVE_UP`].
    fn refine(&self, goal: &Matrix4<f64>, anchor: &Joints, mu: f64) -> SeedResult {
        let exact = mu == 0.0;
        let mut q = *anchor;
        let (pose, mut jac) = self.forward_with_jacobian(&q);
        let mut err = pose_error(goal, &pose);
        // The weighted pose residual squared, without the distance term.
        let mut cost = weighted(&err).norm_squared();
        let mut damping = DAMPING_START;
        let mut iterations = 0;
        while iterations < self.options.max_iterations {
            if exact
                && err.fixed_rows::<3>(3).norm() <= self.options.position_tolerance
                && err.fixed_rows::<3>(0).norm() <= self.options.rotation_tolerance
            {
                break;
            }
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
            let cost_new = weighted(&err_new).norm_squared();
            if cost_new + mu * (q_new - anchor).norm_squared() < cost + mu * (q - anchor).norm_squared() {
                let moved = (q_new - q).amax();
                (q, jac, err, cost) = (q_new, jac_new, err_new, cost_new);
                damping = (damping * 0.3).max(DAMPING_MIN);
                if !exact && moved < NEAR_STEP_TOLERANCE {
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
