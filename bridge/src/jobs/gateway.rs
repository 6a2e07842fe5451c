//! `flowactor frames-gateway`: a robot file's cameras served over iceoryx2 shared memory.
//!
//! What it is for: on the robot computer, taking the drivers' Zenoh camera images once and
//! serving them to every local reader (`run` and `record` with `transport.shared_memory_frames`),
//! through the relay of [`crate::transport::gateway`], with the robot file's key style and the
//! drivers' type-hash mode.
//!
//! What it must never do: publish anything on Zenoh, or stop on one bad image (the relay counts
//! them per camera).

use std::sync::atomic::AtomicBool;

use flowactor_runtime::config::robot::RobotConfig;

use crate::codecs::TypeHashMode;
use crate::transport::gateway::{GatewayError, GatewayProgress, GatewaySettings, serve};
use crate::transport::zenoh_io::Keys;

/// Serves every camera of `robot` until `stop` is set or a limit of `settings` is reached;
/// `progress` is called about ten times a second and once at the end.
pub fn run(
    robot: &RobotConfig,
    session: &zenoh::Session,
    hash: TypeHashMode,
    settings: &GatewaySettings,
    stop: &AtomicBool,
    progress: &mut dyn FnMut(&GatewayProgress),
) -> Result<GatewayProgress, GatewayError> {
    let keys = Keys::new(&robot.transport, hash);
    serve(&robot.cameras, &keys, session, settings, stop, progress)
}
