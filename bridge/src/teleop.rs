//! Teleoperation: what a leader arm's joint state commands its follower, as ALOHA's teleoperation
//! maps it.
//!
//! What it is for: the command a teleoperated demonstration must store (`record` with leader arms
//! in the robot file), and the simulator's stand-in for ALOHA's teleoperation node. ALOHA copies
//! the leader's six arm joints to the follower one to one and maps the gripper through both
//! grippers' normalisation: openness = (leader angle - leader closed) / (leader open - leader
//! closed), follower angle = follower closed + openness * (follower open - follower closed)
//! (`MASTER_GRIPPER_JOINT_NORMALIZE_FN`, then `PUPPET_GRIPPER_JOINT_UNNORMALIZE_FN`). The leader's
//! joint names are the follower's (the wx250s and the vx300s share them).
//!
//! What it must never do: send anything to an arm (the mapped command is a record of what the
//! teleoperation gave the follower, or an input to the simulator's teleoperation, not a command
//! that bypasses the safety layer on a robot), or clamp the openness (the follower's gripper
//! limits it; the store keeps what was asked).

use flowactor_runtime::config::robot::{ArmConfig, LeaderConfig};

use crate::clock::Nanos;
use crate::codecs::JointState;
use crate::kinematics::Joints;
use crate::observation::{ObservationError, arm_sample_from_joint_state};

/// Whether a recording of `robot` takes the leaders' commands: `wanted`, and every arm names its
/// leader (the robot file names all or none).
pub fn teleoperated(robot: &flowactor_runtime::config::robot::RobotConfig, wanted: bool) -> bool {
    wanted && !robot.arms.is_empty() && robot.arms.iter().all(|a| a.leader.is_some())
}

/// What a leader's joint state commands its follower.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LeaderCommand {
    /// The follower's six arm joints (the leader's, one to one).
    pub joints: Joints,
    /// The follower's gripper motor angle (radians, what `joint_single` takes).
    pub gripper_joint: f64,
    /// The commanded openness, 0 closed, 1 open (unclamped).
    pub openness: f64,
    /// The leader joint state's header stamp and when it arrived (bridge time).
    pub stamp: Nanos,
    pub received: Nanos,
}

/// The leader's gripper angle as ALOHA normalises it: 0 closed, 1 open.
pub fn leader_openness(leader: &LeaderConfig, angle: f64) -> f64 {
    (angle - leader.gripper_joint_close) / (leader.gripper_joint_open - leader.gripper_joint_close)
}

/// The leader gripper angle of an openness (the inverse of [`leader_openness`]).
pub fn leader_gripper_angle(leader: &LeaderConfig, openness: f64) -> f64 {
    leader.gripper_joint_close + openness * (leader.gripper_joint_open - leader.gripper_joint_close)
}

/// The command `follower`'s leader gives it with joint state `msg` (received at `received`).
pub fn follower_command(
    msg: &JointState,
    follower: &ArmConfig,
    received: Nanos,
) -> Result<LeaderCommand, ObservationError> {
    let leader = follower.leader.as_ref().ok_or_else(|| ObservationError::MissingJoint {
        arm: follower.name.clone(),
        joint: "leader".into(),
        reason: "the robot file names no leader arm for it",
    })?;
    let s = arm_sample_from_joint_state(msg, follower, received).map_err(|e| match e {
        ObservationError::MissingJoint { arm, joint, reason } => {
            ObservationError::MissingJoint { arm: format!("{arm}'s leader"), joint, reason }
        }
        other => other,
    })?;
    let openness = leader_openness(leader, s.gripper_joint);
    let g = &follower.gripper;
    Ok(LeaderCommand {
        joints: s.joints,
        gripper_joint: g.joint_close + openness * (g.joint_open - g.joint_close),
        openness,
        stamp: s.stamp,
        received,
    })
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use flowactor_runtime::config::robot::LeaderConfig;

    use super::{leader_gripper_angle, leader_openness};

    /// Mobile ALOHA's constants (docs/ROBOT.md): the leader's gripper open at -0.8 rad, closed
    /// at -1.65; the follower's 1.4910 and -0.6213.
    #[test]
    fn the_gripper_maps_through_both_normalisations_as_alohas_teleoperation_does() {
        let leader = LeaderConfig {
            joint_states: "/leader_left/joint_states".into(),
            gripper_joint_open: -0.8,
            gripper_joint_close: -1.65,
        };
        assert!((leader_openness(&leader, -0.8) - 1.0).abs() < 1e-12);
        assert!(leader_openness(&leader, -1.65).abs() < 1e-12);
        let half = leader_openness(&leader, -1.225);
        assert!((half - 0.5).abs() < 1e-12);
        // PUPPET_GRIPPER_JOINT_UNNORMALIZE_FN(0.5) = 0.5 * (1.4910 + 0.6213) - 0.6213.
        let follower = -0.6213 + half * (1.4910 + 0.6213);
        assert!((follower - 0.43485).abs() < 1e-9);
        for o in [-0.1, 0.0, 0.37, 1.0, 1.2] {
            assert!((leader_openness(&leader, leader_gripper_angle(&leader, o)) - o).abs() < 1e-12);
        }
    }
}
