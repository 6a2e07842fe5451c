//! Shared by the bridge's integration tests: the sim robot configuration.

#![allow(dead_code)] // each test file uses a part

use std::path::PathBuf;

use flowactor_runtime::config::RobotConfig;

/// `configs/aloha-sim.toml`, loaded and validated.
pub fn sim_robot() -> RobotConfig {
    let path = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../configs/aloha-sim.toml");
    flowactor_runtime::config::load(&path).unwrap()
}

pub mod control;
pub mod driver;
pub mod sim;
