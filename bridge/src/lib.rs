//! flowactor-bridge: connects the flowactor runtime to the Mobile ALOHA drivers.
//!
//! Its rooms (see docs/ARCHITECTURE.md): Zenoh and iceoryx2 sources and sinks speaking the ROS 2
//! messages of docs/PROTOCOL.md, the vx300s kinematics (product of exponentials, IK), the safety
//! layer every command passes through, the control loop, and episode recording and replay in
//! zarr. It depends on `flowactor-runtime` (robot configuration, geometry, the policy) and never
//! on the training crate.
//!
//! Built so far (issue 7, in part):
//!
//! - [`kinematics`]: vx300s forward kinematics in the world frame and a damped-least-squares IK
//!   that reports unreachable targets instead of dropping them;
//! - [`safety`]: the filter between any joint target and an arm (NaN, joint limits, joint and tool
//!   speed, workspace box, gripper mapping), returning the command and the reasons it intervened;
//! - [`codecs`]: CDR for the ROS 2 messages the ALOHA drivers speak, rmw_zenoh key expressions and
//!   the rmw_zenoh sample attachment.
//!
//! Not built yet: transports (Zenoh, iceoryx2), observation assembly, the control loop and its
//! watchdogs, recording and replay.

pub mod codecs;
pub mod kinematics;
pub mod safety;
