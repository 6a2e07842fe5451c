//! The `flowactor` command line: its subcommands and their flags, one file per group.
//!
//! What it is for: what `--help` shows, and turning flags into the crates' settings ([`robot`]:
//! the robot's commands; [`sim`]: the simulator's; [`policy`]: how a model artifact runs;
//! [`values`]: the flags with fixed values). What it must never do: run a job.

pub mod policy;
pub mod robot;
pub mod sim;
pub mod values;

use std::path::PathBuf;

use clap::{Parser, Subcommand};

#[derive(Debug, Parser)]
#[command(name = "flowactor", version, about = "3D FlowMatch Actor on a Mobile ALOHA")]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Debug, Subcommand)]
pub enum Command {
    /// Run the main job on the embedded default: no robot, no router.
    Demo {
        /// Repository root (where configs/ lives).
        #[arg(long, default_value = ".")]
        root: PathBuf,
    },
    /// Validate configuration files (robot, policy or training; recognised by their keys).
    Check {
        #[arg(required = true)]
        files: Vec<PathBuf>,
    },
    /// Record an episode from the robot's cameras and joint states into a zarr episode store.
    Record(robot::RecordArgs),
    /// Import data recorded by other tools (a rosbag2 bag of the drivers' topics) as an episode.
    Import(robot::ImportArgs),
    /// Serve the drivers' Zenoh camera images over iceoryx2 shared memory to every reader on this
    /// host (`run` and `record` with `transport.shared_memory_frames = true`).
    FramesGateway(robot::GatewayArgs),
    /// Publish a recorded episode on the drivers' topics (Zenoh, or iceoryx2 frames).
    Replay(robot::ReplayArgs),
    /// Run a policy artifact on the robot: inputs, policy thread, safety, commands at the servo rate.
    Run(robot::RunArgs),
    /// Hold the operator's dead-man switch from this terminal while watching the bridge's status:
    /// the arms may move while it runs; any key, Ctrl-C or a lost terminal releases it at once.
    Enable(robot::EnableArgs),
    /// Scripted demonstrations in the simulated ALOHA (lockstep), recorded into an episode store.
    Demos(sim::DemosArgs),
    /// Teleoperated demonstrations in the simulated ALOHA (real time): a simulated operator on the
    /// leader arms, the followers mirroring them, `record` storing the leaders' commands.
    Teleop(sim::TeleopArgs),
    /// Closed-loop evaluation of a model artifact (or an oracle) in the simulated ALOHA (lockstep).
    Eval(sim::EvalArgs),
    /// One-way latency of 256x256 RGB-D frames over iceoryx2 and Zenoh, next to the raw library floor.
    BenchTransport(robot::BenchArgs),
}

#[cfg(test)]
mod tests {
    use clap::CommandFactory;

    /// clap's own consistency checks over every subcommand and flag.
    #[test]
    fn the_command_line_is_consistent() {
        super::Cli::command().debug_assert();
    }
}
