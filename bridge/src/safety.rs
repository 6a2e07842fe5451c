//! The safety layer: the one filter every joint command passes through before it reaches an arm.
//!
//! What it is for: whatever the policy, the IK or a bug produces, what goes to the drivers is
//! finite, inside the joint limits minus the configured margin, no faster per joint than
//! `velocity_scale * max_velocity`, no faster at the tool than `max_tool_speed`, and keeps the
//! tool inside the workspace box. The ALOHA servos run with profile velocity 0 (no smoothing,
//! aloha-and-anchors.md section 2), so this layer is the only speed limit there is.
//!
//! Each call returns the command and the [`Interventions`] it made, so the control loop can
//! publish why an arm is slower than asked or holding. A "hold" repeats the last safe command
//! (or, before the first one, the measured position): it never invents a new target.
//!
//! What it must never do: allocate (it runs in the 50 Hz control loop), panic, return a
//! non-finite number, or let a target through silently changed: every change is flagged.
//!
//! Order of the checks, each on the result of the previous one:
//! 1. `dt` not finite or not positive: hold. `dt` above [`MAX_DT`] is capped (a stalled loop must
//!    not earn a big step).
//! 2. A non-finite joint target or gripper openness: hold (a policy that emits NaN is not trusted
//!    for the other numbers either).
//! 3. Joint targets clamped into the limits minus the margin.
//! 4. The step from the reference shortened until every joint is within
//!    `velocity_scale * max_velocity * dt`: as a whole, so the joint-space direction is kept
//!    ([`VelocityLimit::Uniform`]), or joint by joint ([`VelocityLimit::PerJoint`]).
//!    With `max_acceleration` set for a joint and the previous command's velocity given
//!    ([`SafetyLayer::limit_moving`]), that joint's velocity then changes by at most
//!    `max_acceleration * dt` per tick, and approaches its goal no faster than it can brake
//!    (about `sqrt(2 * max_acceleration * distance)`), unless that would break step 3 or the velocity
//!    limit: the hard limits win over smoothness, and a hold stops at once.
//! 5. The step scaled down again until the tool (FK) moves at most `max_tool_speed * dt`.
//! 6. A tool position outside the workspace box: hold, unless the arm is already outside and the
//!    step brings it closer (so an arm can always come back).
//! 7. Gripper openness clamped to [0, 1] and mapped to the motor angle
//!    `joint_close + o * (joint_open - joint_close)` (ALOHA's unnormalize), then moved from the
//!    reference by at most `max_gripper_speed` full strokes per second.

use flowactor_runtime::config::robot::{ArmConfig, GripperConfig, SafetyConfig};
use nalgebra::Vector3;

use crate::kinematics::{ArmKinematics, JOINT_COUNT, Joints, KinematicsError};

/// The largest `dt` the velocity limits are scaled by (seconds). Five 50 Hz ticks: a longer gap
/// means the loop stalled, and the arm must not jump to make up for it.
pub const MAX_DT: f64 = 0.1;

/// Tool-speed scaling passes before the layer gives up and holds (FK is nonlinear, so one
/// proportional scaling may leave the step slightly too long).
const TOOL_SPEED_PASSES: usize = 6;

/// Each tool-speed pass aims this far below the limit, so the passes converge from below.
const TOOL_SPEED_MARGIN: f64 = 0.98;

/// How step 4 shortens a step that is too fast for some joint.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum VelocityLimit {
    /// One factor for the whole step, so the joint-space direction is kept: one fast joint slows
    /// every other joint with it.
    Uniform,
    /// Each joint's step clamped to its own limit: the other joints keep their speed, and the
    /// joints that were clamped catch up on later ticks.
    PerJoint,
}

/// An arm's joints and gripper motor angle (radians), measured or commanded.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ArmState {
    pub joints: Joints,
    /// Gripper motor angle (radians), what `joint_single` takes.
    pub gripper: f64,
}

impl ArmState {
    fn is_finite(&self) -> bool {
        self.gripper.is_finite() && self.joints.iter().all(|x| x.is_finite())
    }
}

/// What the policy side asks for.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Target {
    pub joints: Joints,
    /// 0 = closed, 1 = open (ALOHA's normalisation).
    pub gripper_openness: f64,
}

/// One thing the safety layer did to a target.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u16)]
pub enum Intervention {
    /// `dt` was not a positive finite number: held.
    BadDt = 1 << 0,
    /// `dt` was above [`MAX_DT`] and was capped.
    DtCapped = 1 << 1,
    /// A joint target or the gripper openness was NaN or infinite: held.
    NonFiniteTarget = 1 << 2,
    /// One or more joint targets were clamped into the limits minus the margin.
    JointLimit = 1 << 3,
    /// The step was shortened to the joint velocity limit.
    JointVelocity = 1 << 4,
    /// A joint's velocity change was limited to its acceleration limit.
    JointAcceleration = 1 << 11,
    /// The step was shortened to the tool speed limit.
    ToolSpeed = 1 << 5,
    /// The tool speed limit could not be met by shortening the step: held.
    ToolSpeedHold = 1 << 6,
    /// The tool would leave the workspace box: held.
    Workspace = 1 << 7,
    /// The tool is outside the workspace box and was allowed to move back toward it.
    WorkspaceRecovery = 1 << 8,
    /// The gripper openness was outside [0, 1] and was clamped.
    GripperClamped = 1 << 9,
    /// The gripper's step was shortened to its speed limit.
    GripperSpeed = 1 << 10,
}

impl Intervention {
    /// Every intervention, in bit order.
    pub const ALL: [Intervention; 12] = [
        Intervention::BadDt,
        Intervention::DtCapped,
        Intervention::NonFiniteTarget,
        Intervention::JointLimit,
        Intervention::JointVelocity,
        Intervention::ToolSpeed,
        Intervention::ToolSpeedHold,
        Intervention::Workspace,
        Intervention::WorkspaceRecovery,
        Intervention::GripperClamped,
        Intervention::GripperSpeed,
        Intervention::JointAcceleration,
    ];

    /// A short reason for the status topic.
    pub fn reason(self) -> &'static str {
        match self {
            Intervention::BadDt => "dt not positive and finite: holding",
            Intervention::DtCapped => "dt above the cap: velocity limits use the cap",
            Intervention::NonFiniteTarget => "non-finite joint target or gripper openness: holding",
            Intervention::JointLimit => "joint target clamped into the limits",
            Intervention::JointVelocity => "step shortened to the joint velocity limit",
            Intervention::ToolSpeed => "step shortened to the tool speed limit",
            Intervention::ToolSpeedHold => "tool speed limit not met: holding",
            Intervention::Workspace => "tool would leave the workspace box: holding",
            Intervention::WorkspaceRecovery => "tool outside the workspace box, moving back toward it",
            Intervention::GripperClamped => "gripper openness clamped into [0, 1]",
            Intervention::GripperSpeed => "gripper step shortened to its speed limit",
            Intervention::JointAcceleration => "joint velocity change limited to the acceleration limit",
        }
    }

    /// Whether this intervention means the arm holds its last safe command.
    pub fn is_hold(self) -> bool {
        matches!(
            self,
            Intervention::BadDt | Intervention::NonFiniteTarget | Intervention::ToolSpeedHold | Intervention::Workspace
        )
    }
}

/// The interventions of one call, as a bitset, plus which joints were clamped or speed-limited.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Interventions {
    bits: u16,
    /// Bit i: joint i's target was clamped into its limits.
    pub clamped_joints: u8,
    /// Bit i: joint i asked for more than its velocity limit.
    pub velocity_limited_joints: u8,
}

impl Interventions {
    /// The raw bitset (bits as in [`Intervention`]), for the status message.
    pub fn bits(&self) -> u16 {
        self.bits
    }

    /// Whether `i` happened.
    pub fn contains(&self, i: Intervention) -> bool {
        self.bits & i as u16 != 0
    }

    /// Whether nothing was changed.
    pub fn is_empty(&self) -> bool {
        self.bits == 0
    }

    /// Whether the command is a hold.
    pub fn is_hold(&self) -> bool {
        Intervention::ALL.iter().any(|&i| i.is_hold() && self.contains(i))
    }

    /// The interventions that happened, in bit order.
    pub fn iter(&self) -> impl Iterator<Item = Intervention> + '_ {
        Intervention::ALL.into_iter().filter(|&i| self.contains(i))
    }

    fn insert(&mut self, i: Intervention) {
        self.bits |= i as u16;
    }
}

/// What may be sent to the arm, and what was done to get it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SafeCommand {
    pub command: ArmState,
    pub interventions: Interventions,
}

/// The layer could not produce a safe command.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum SafetyError {
    /// There is nothing safe to hold: no finite previous command and a non-finite measured state.
    #[error("arm `{arm}`: no safe command to hold: no finite previous command and the measured state is not finite")]
    NoSafeReference { arm: String },
    /// The configuration is unusable (from the kinematics).
    #[error(transparent)]
    Kinematics(#[from] KinematicsError),
    /// A safety setting is impossible.
    #[error("arm `{arm}`: safety setting `{what}` must be positive and finite, got {value}")]
    BadSetting { arm: String, what: &'static str, value: f64 },
}

/// The safety layer for one arm: its limits, precomputed from the configuration.
#[derive(Debug, Clone)]
pub struct SafetyLayer {
    kinematics: ArmKinematics,
    /// `velocity_scale * max_velocity` per joint (radians per second).
    joint_speed: Joints,
    /// `max_acceleration` per joint (radians per second squared); infinite where unlimited.
    joint_acceleration: Joints,
    max_tool_speed: f64,
    /// Largest gripper motor speed (radians per second).
    gripper_speed: f64,
    workspace_min: Vector3<f64>,
    workspace_max: Vector3<f64>,
    gripper: GripperConfig,
    velocity_limit: VelocityLimit,
}

impl SafetyLayer {
    /// The layer for `arm` under `safety`.
    pub fn new(arm: &ArmConfig, safety: &SafetyConfig) -> Result<Self, SafetyError> {
        let kinematics = ArmKinematics::new(arm, safety)?;
        let bad = |what, value| SafetyError::BadSetting { arm: arm.name.clone(), what, value };
        let scale = safety.velocity_scale;
        if !(scale.is_finite() && scale > 0.0 && scale <= 1.0) {
            return Err(bad("velocity_scale", scale));
        }
        let mut joint_speed = Joints::zeros();
        let mut joint_acceleration = Joints::repeat(f64::INFINITY);
        for (i, j) in arm.joints.iter().enumerate().take(JOINT_COUNT) {
            let v = scale * j.max_velocity;
            if !(v.is_finite() && v > 0.0) {
                return Err(bad("joints[].max_velocity", j.max_velocity));
            }
            joint_speed[i] = v;
            if let Some(a) = j.max_acceleration {
                if !(a.is_finite() && a > 0.0) {
                    return Err(bad("joints[].max_acceleration", a));
                }
                joint_acceleration[i] = a;
            }
        }
        if !(safety.max_tool_speed.is_finite() && safety.max_tool_speed > 0.0) {
            return Err(bad("max_tool_speed", safety.max_tool_speed));
        }
        let workspace_min = Vector3::from(safety.workspace_min);
        let workspace_max = Vector3::from(safety.workspace_max);
        for axis in 0..3 {
            let (lo, hi) = (workspace_min[axis], workspace_max[axis]);
            if !(lo.is_finite() && hi.is_finite() && lo < hi) {
                return Err(bad("workspace_max - workspace_min", hi - lo));
            }
        }
        let g = arm.gripper;
        if !(g.joint_open.is_finite() && g.joint_close.is_finite()) {
            return Err(bad("gripper.joint_open/joint_close", g.joint_open - g.joint_close));
        }
        if !(safety.max_gripper_speed.is_finite() && safety.max_gripper_speed > 0.0) {
            return Err(bad("max_gripper_speed", safety.max_gripper_speed));
        }
        Ok(Self {
            kinematics,
            joint_speed,
            joint_acceleration,
            max_tool_speed: safety.max_tool_speed,
            gripper_speed: safety.max_gripper_speed * (g.joint_open - g.joint_close).abs(),
            workspace_min,
            workspace_max,
            gripper: g,
            velocity_limit: VelocityLimit::Uniform,
        })
    }

    /// The layer with step 4 done as `v` says.
    pub fn with_velocity_limit(mut self, v: VelocityLimit) -> Self {
        self.velocity_limit = v;
        self
    }

    /// How step 4 shortens a step.
    pub fn velocity_limit(&self) -> VelocityLimit {
        self.velocity_limit
    }

    /// The kinematics the layer uses (its limits include the safety margin).
    pub fn kinematics(&self) -> &ArmKinematics {
        &self.kinematics
    }

    /// Per-joint speed limit, `velocity_scale * max_velocity` (radians per second).
    pub fn joint_speed_limits(&self) -> &Joints {
        &self.joint_speed
    }

    /// The gripper motor angle for an openness (clamped to [0, 1]; NaN gives NaN).
    pub fn gripper_joint(&self, openness: f64) -> f64 {
        let g = &self.gripper;
        let angle = g.joint_close + openness.clamp(0.0, 1.0) * (g.joint_open - g.joint_close);
        // Rounding can put `close + 1 * (open - close)` one ulp past `open`: keep it in range.
        angle.clamp(g.joint_close.min(g.joint_open), g.joint_close.max(g.joint_open))
    }

    /// The command to send for `target`, given the last command sent (`None` before the first),
    /// the measured state and the time since the last command (seconds).
    ///
    /// The reference the step is measured from is `previous` when it is finite, else `measured`.
    /// The result is within every limit relative to that reference; if the reference itself is
    /// outside the joint limits (an arm switched on outside them), joints move toward the range
    /// at the velocity limit rather than jump into it.
    pub fn limit(
        &self,
        previous: Option<&ArmState>,
        measured: &ArmState,
        target: &Target,
        dt: f64,
    ) -> Result<SafeCommand, SafetyError> {
        self.limit_moving(previous, None, measured, target, dt)
    }

    /// [`limit`](Self::limit) for an arm in motion: `velocity` is the velocity of the previous
    /// command (its step over its `dt`, radians per second), which the joints' acceleration
    /// limits apply to. `None` (the first command, or after a hold) starts from rest without a
    /// limit on stopping: a hold must be able to stop the arm at once.
    pub fn limit_moving(
        &self,
        previous: Option<&ArmState>,
        velocity: Option<&Joints>,
        measured: &ArmState,
        target: &Target,
        dt: f64,
    ) -> Result<SafeCommand, SafetyError> {
        let reference = match previous {
            Some(p) if p.is_finite() => *p,
            _ if measured.is_finite() => *measured,
            _ => return Err(SafetyError::NoSafeReference { arm: self.kinematics.arm().to_owned() }),
        };
        let mut iv = Interventions::default();
        let hold = |mut iv: Interventions, why| {
            iv.insert(why);
            Ok(SafeCommand { command: reference, interventions: iv })
        };

        // 1. dt.
        if !(dt.is_finite() && dt > 0.0) {
            return hold(iv, Intervention::BadDt);
        }
        let dt = if dt > MAX_DT {
            iv.insert(Intervention::DtCapped);
            MAX_DT
        } else {
            dt
        };

        // 2. Non-finite input.
        if !(target.gripper_openness.is_finite() && target.joints.iter().all(|x| x.is_finite())) {
            return hold(iv, Intervention::NonFiniteTarget);
        }

        // 3. Joint limits.
        let (lower, upper) = (self.kinematics.lower_limits(), self.kinematics.upper_limits());
        let mut goal = target.joints;
        for i in 0..JOINT_COUNT {
            let clamped = goal[i].clamp(lower[i], upper[i]);
            if clamped != goal[i] {
                iv.clamped_joints |= 1 << i;
                goal[i] = clamped;
            }
        }
        if iv.clamped_joints != 0 {
            iv.insert(Intervention::JointLimit);
        }

        // 4. Joint velocity: one scale for the whole step, or each joint clamped on its own
        // (either way each joint moves toward its goal by at most its limit).
        let mut step = goal - reference.joints;
        let mut scale = 1.0f64;
        for i in 0..JOINT_COUNT {
            let allowed = self.joint_speed[i] * dt;
            if step[i].abs() > allowed {
                iv.velocity_limited_joints |= 1 << i;
                match self.velocity_limit {
                    VelocityLimit::Uniform => scale = scale.min(allowed / step[i].abs()),
                    VelocityLimit::PerJoint => step[i] = step[i].clamp(-allowed, allowed),
                }
            }
        }
        if iv.velocity_limited_joints != 0 {
            iv.insert(Intervention::JointVelocity);
            step *= scale;
        }
        if let Some(v) = velocity.filter(|v| v.iter().all(|x| x.is_finite())) {
            self.limit_acceleration(&mut step, v, &goal, &reference.joints, dt, &mut iv);
        }

        // 5. Tool speed. Shortening the step only ever shrinks the joint motion, so 3 and 4 hold.
        let p_ref = self.kinematics.tool_position(&reference.joints);
        let allowed = self.max_tool_speed * dt;
        let mut p_new = self.kinematics.tool_position(&(reference.joints + step));
        let mut passes = 0;
        while (p_new - p_ref).norm() > allowed {
            if passes == TOOL_SPEED_PASSES {
                return hold(iv, Intervention::ToolSpeedHold);
            }
            passes += 1;
            step *= TOOL_SPEED_MARGIN * allowed / (p_new - p_ref).norm();
            p_new = self.kinematics.tool_position(&(reference.joints + step));
        }
        if passes > 0 {
            iv.insert(Intervention::ToolSpeed);
        }

        // 6. Workspace box.
        let outside_new = self.distance_outside(&p_new);
        if outside_new > 0.0 {
            let outside_ref = self.distance_outside(&p_ref);
            if outside_ref > 0.0 && outside_new < outside_ref {
                iv.insert(Intervention::WorkspaceRecovery);
            } else {
                return hold(iv, Intervention::Workspace);
            }
        }

        // 7. Gripper.
        let o = target.gripper_openness;
        if !(0.0..=1.0).contains(&o) {
            iv.insert(Intervention::GripperClamped);
        }
        let wanted = self.gripper_joint(o);
        let allowed = self.gripper_speed * dt;
        let gripper = if (wanted - reference.gripper).abs() > allowed {
            iv.insert(Intervention::GripperSpeed);
            reference.gripper + (wanted - reference.gripper).clamp(-allowed, allowed)
        } else {
            wanted
        };
        let command = ArmState { joints: reference.joints + step, gripper };
        Ok(SafeCommand { command, interventions: iv })
    }

    /// Step 4's acceleration part, joint by joint: the velocity `step / dt` is kept within
    /// `a * dt` of `v` and, toward the goal, under the braking speed (about `sqrt(2 a d)`), as far as the
    /// joint limits and the velocity limit allow (they win).
    fn limit_acceleration(
        &self,
        step: &mut Joints,
        v: &Joints,
        goal: &Joints,
        from: &Joints,
        dt: f64,
        iv: &mut Interventions,
    ) {
        let (lower, upper) = (self.kinematics.lower_limits(), self.kinematics.upper_limits());
        let mut limited = false;
        for i in 0..JOINT_COUNT {
            let a = self.joint_acceleration[i];
            if !a.is_finite() {
                continue;
            }
            let wanted = step[i] / dt;
            // Braking: the largest speed toward the goal from which the joint still stops on it,
            // slowing by `a * dt` a tick after this one (u^2 / 2a + u dt <= d: the discrete
            // stopping distance with a tick of margin, so the goal is not overshot).
            let d = goal[i] - from[i];
            let h = a * dt;
            let brake = (h * h + 2.0 * a * d.abs()).sqrt() - h;
            let toward = wanted.clamp(-brake, brake);
            let (lo, hi) = (v[i] - a * dt, v[i] + a * dt);
            // The hard limits win: the velocity limit, then the joint range.
            let vmax = self.joint_speed[i];
            let u = toward.clamp(lo, hi).clamp(-vmax, vmax);
            if u == wanted {
                continue;
            }
            let q = (from[i] + u * dt).clamp(lower[i].min(from[i]), upper[i].max(from[i]));
            limited = true;
            step[i] = q - from[i];
        }
        if limited {
            iv.insert(Intervention::JointAcceleration);
        }
    }

    /// Euclidean distance from `p` to the workspace box (0 inside).
    fn distance_outside(&self, p: &Vector3<f64>) -> f64 {
        let below = (self.workspace_min - p).sup(&Vector3::zeros());
        let above = (p - self.workspace_max).sup(&Vector3::zeros());
        (below + above).norm()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn interventions_report_what_was_inserted() {
        let mut iv = Interventions::default();
        assert!(iv.is_empty() && !iv.is_hold());
        iv.insert(Intervention::JointVelocity);
        iv.insert(Intervention::Workspace);
        let got: Vec<_> = iv.iter().collect();
        assert_eq!(got, [Intervention::JointVelocity, Intervention::Workspace]);
        assert!(iv.is_hold());
        assert_eq!(iv.bits(), (1 << 4) | (1 << 7));
    }

    #[test]
    fn every_intervention_has_its_own_bit() {
        let mut seen = 0u16;
        for i in Intervention::ALL {
            assert_eq!(seen & i as u16, 0, "{i:?}");
            seen |= i as u16;
            assert!(!i.reason().is_empty());
        }
    }
}
