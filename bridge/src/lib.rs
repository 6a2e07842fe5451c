//! flowactor-bridge: connects the flowactor runtime to the Mobile ALOHA drivers.
//!
//! Its rooms (see docs/ARCHITECTURE.md): Zenoh and iceoryx2 sources and sinks speaking the ROS 2
//! messages of docs/PROTOCOL.md, the vx300s kinematics (product of exponentials, IK), the safety
//! layer every command passes through, the control loop, and episode recording and replay in
//! zarr. It depends on `flowactor-runtime` (robot configuration, geometry, the policy) and never
//! on the training crate.
//!
//! Not built yet beyond this crate boundary: the bridge issue (7) fills it.
