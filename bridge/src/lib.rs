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
//!   [`transport::gateway`] relays the drivers' Zenoh camera images, taken once per host, into
//!   iceoryx2 for every local reader;
//! - [`observation`]: newest frame per camera, joint states, FK poses, proprioception history,
//!   alignment and staleness;
//! - [`control`]: the policy thread, chunk scheduling and blending, the control tick with its
//!   watchdogs, and the adapter that puts a model artifact behind the policy thread
//!   ([`control::ArtifactPolicy`]); [`handoff`]: the lock-free mailbox and newest-sample slots between threads;
//!   commands leave through a publisher thread ([`transport::command_link`]);
//!   [`clock`]: the injectable time base;
//! - [`store_layout`]: the episode store's layout for a robot file and the rows a timestep is
//!   stored as; [`teleop`]: what a leader arm's joint state commands its follower (ALOHA's
//!   teleoperation mapping), which a teleoperated recording stores; [`timestep`]: the recorder's
//!   sampler (newest inputs, paired and checked, taken as stored timesteps), which `record` feeds
//!   from its subscriptions and `import` from a bag;
//! - [`jobs`]: what each robot subcommand runs, one module each: [`jobs::run`] (the robot loop),
//!   [`jobs::record`] (episodes into the zarr store, on a writer thread), [`jobs::replay`] (a
//!   recorded episode published as the drivers would), [`jobs::gateway`]
//!   (`flowactor frames-gateway`), [`jobs::bench`] (transport latency), [`jobs::check`]
//!   (configuration files).
//!
//! The policy behind [`control::ChunkSource`] is a model artifact on the runtime's engine it was
//! loaded on (native plan, tract reference or tract-cuda), through [`control::ArtifactPolicy`];
//! tests and the simulator's oracles plug in their own.

pub mod clock;
pub mod codecs;
pub mod control;
pub mod handoff;
pub mod jobs;
pub mod kinematics;
pub mod observation;
pub mod safety;
pub mod store_layout;
pub mod teleop;
pub mod timestep;
pub mod transport;
