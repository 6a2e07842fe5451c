//! Transports: Zenoh for everything that may leave the host, iceoryx2 for same-host frames.
//!
//! What it is for: moving the messages of docs/PROTOCOL.md between the bridge and the drivers,
//! and relaying the drivers' Zenoh camera images into iceoryx2 frames for same-host readers
//! ([`gateway`]).
//! Transports only encode, decode, stamp arrival times and keep the newest sample; deciding what
//! is stale or safe is the observation and control modules' job.
//!
//! What it must never do: block the control thread, or open a network socket the robot file did
//! not ask for.

pub mod command_link;
pub mod frames;
pub mod gateway;
pub mod graph;
pub mod robot_io;
pub mod zenoh_io;

use flowactor_runtime::config::robot::RobotConfig;

/// A robot file the bridge's transports cannot serve, naming the key.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("robot `{robot}`: `{key}`: {reason}")]
pub struct Unrunnable {
    pub robot: String,
    pub key: String,
    pub reason: String,
}

/// Refuses a robot file the loop cannot run, naming the key: what the file's own validation
/// cannot know because it depends on the bridge (the shared-memory frames' largest size).
pub fn check_runnable(robot: &RobotConfig) -> Result<(), Unrunnable> {
    use frames::FRAME_MAX_SIDE;
    if robot.transport.shared_memory_frames {
        for c in &robot.cameras {
            if c.width > FRAME_MAX_SIDE || c.height > FRAME_MAX_SIDE {
                return Err(Unrunnable {
                    robot: robot.name.clone(),
                    key: "transport.shared_memory_frames".into(),
                    reason: format!(
                        "camera `{}` publishes {}x{}, beyond the iceoryx2 frames' {FRAME_MAX_SIDE} pixels a side: \
                         every frame would be refused (set it to false to take the drivers' Zenoh image topics)",
                        c.name, c.width, c.height
                    ),
                });
            }
        }
    }
    Ok(())
}
