//! flowactor-bridge: connects the flowactor runtime to the Mobile ALOHA drivers.
//!
//! Its rooms (see docs/ARCHITECTURE.md): Zenoh and iceoryx2 sources and sinks speaking the ROS 2
//! messages of docs/PROTOCOL.md, the vx300s kinematics (product of exponentials, IK), the safety
//! layer every command passes through, the control loop, and episode recording and replay in
//! zarr. It depends on `flowactor-runtime` (robot configuration, geometry, the policy) and never
//! on the training crate.
//!
//! Its modules:
//!
//! - [`kinematics`]: vx300s forward kinematics in the world frame and a damped-least-squares IK
//!   that reports unreachable targets instead of dropping them;
//! - [`safety`]: the filter between any joint target and an arm (NaN, joint limits, joint and tool
//!   speed, workspace box, gripper mapping), returning the command and the reasons it intervened;
//! - [`codecs`]: CDR for the ROS 2 messages the ALOHA drivers speak, rmw_zenoh key expressions and
//!   the rmw_zenoh sample attachment;
//! - [`transport`]: Zenoh sessions from the robot file, typed publishers and newest-only
//!   subscribers for every configured topic, our status and enable topics, rmw_zenoh graph
//!   (liveliness) tokens so ROS tools see the bridge; iceoryx2 RGB-D frames, sized from the
//!   robot file, for same-host cameras (and the `flowactor-frames` publisher);
//! - [`gateway`]: the drivers' Zenoh camera images taken once per host and served over iceoryx2
//!   to every local reader (`flowactor frames-gateway`);
//! - [`observation`]: newest frame per camera, joint states, FK poses, proprioception history,
//!   alignment and staleness;
//! - [`control`]: the policy thread, chunk scheduling and blending, the control tick with its
//!   watchdogs; [`handoff`]: the lock-free mailbox and newest-sample slots between threads;
//!   commands leave through a publisher thread ([`transport::command_link`]);
//!   [`clock`]: the injectable time base;
//! - [`run`]: the robot loop `flowactor run` calls: Zenoh topics, policy thread, control ticks;
//! - [`record`]: episodes from the robot's topics into the zarr episode store, on a writer
//!   thread; [`replay`]: a recorded episode published as the drivers would (Zenoh or iceoryx2);
//! - [`bench`]: the transport latency benchmark behind `flowactor bench-transport`.
//!
//! The policy behind [`control::ChunkSource`] is plugged in by the `flowactor` command: the runtime's
//! engine the artifact was loaded on (native plan, tract reference or tract-cuda), through an
//! adapter in the root crate.

pub mod bench;
pub mod clock;
pub mod codecs;
pub mod control;
pub mod gateway;
pub mod handoff;
pub mod kinematics;
pub mod observation;
pub mod record;
pub mod replay;
pub mod run;
pub mod safety;
pub mod transport;
