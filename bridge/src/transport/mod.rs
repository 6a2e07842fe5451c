//! Transports: Zenoh for everything that may leave the host, iceoryx2 for same-host frames.
//!
//! What it is for: moving the messages of docs/PROTOCOL.md between the bridge and the drivers.
//! Transports only encode, decode, stamp arrival times and keep the newest sample; deciding what
//! is stale or safe is the observation and control modules' job.
//!
//! What it must never do: block the control thread, or open a network socket the robot file did
//! not ask for.

pub mod command_link;
pub mod frames;
pub mod graph;
pub mod robot_io;
pub mod zenoh_io;
