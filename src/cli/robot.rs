//! `record`, `import`, `frames-gateway`, `replay`, `run`, `enable`, `bench-transport`: the robot's commands.
//!
//! What it is for: their flags; [`crate::robot`] turns them into the bridge's jobs. What it must
//! never do: run anything.

use std::path::PathBuf;
use std::time::Duration;

use clap::Args;
use flowactor_bridge::jobs::bench::FrameSize;

use super::policy::PolicyArgs;
use super::values::RosFlag;
use crate::robot::Endpoints;

/// A number of seconds as a duration.
fn seconds(v: &str) -> Result<Duration, String> {
    let s: f64 = v.parse().map_err(|_| format!("`{v}`: not a number of seconds"))?;
    Duration::try_from_secs_f64(s).map_err(|_| format!("{s}: not a duration in seconds"))
}

/// A non-negative, finite number of milliseconds.
fn milliseconds(v: &str) -> Result<f64, String> {
    match v.parse::<f64>() {
        Ok(ms) if ms.is_finite() && ms >= 0.0 => Ok(ms),
        _ => Err(format!("`{v}`: expected a non-negative number of milliseconds")),
    }
}

/// The robot file and how to reach its drivers.
#[derive(Debug, Args)]
pub struct RobotArgs {
    /// The robot file (configs/...).
    #[arg(long)]
    pub robot: PathBuf,
    /// Zenoh endpoints to connect to, replacing the robot file's (repeatable).
    #[arg(long)]
    pub connect: Vec<String>,
    /// Zenoh endpoints to listen on, replacing the robot file's (repeatable).
    #[arg(long)]
    pub listen: Vec<String>,
    /// ROS 2 distribution of the drivers (type hashes in keys).
    #[arg(long, value_enum, default_value_t = RosFlag::Humble)]
    pub ros: RosFlag,
    /// Go on when the robot file's Zenoh session can be reached from the network (client mode,
    /// an endpoint beyond loopback) without an access-control `config`: a warning at every
    /// start, `security=off` on the status (docs/PROTOCOL.md, threat model).
    #[arg(long)]
    pub insecure: bool,
}

impl RobotArgs {
    /// The endpoints given on the command line (each `None` keeps the robot file's).
    pub fn endpoints(&self) -> Endpoints {
        let given = |v: &Vec<String>| (!v.is_empty()).then(|| v.clone());
        Endpoints { connect: given(&self.connect), listen: given(&self.listen) }
    }
}

#[derive(Debug, Args)]
pub struct RecordArgs {
    #[command(flatten)]
    pub robot: RobotArgs,
    /// The store to create, or to append this episode to (docs/DATASET.md).
    #[arg(long)]
    pub out: PathBuf,
    #[arg(long)]
    pub instruction: String,
    /// Record the followers alone, without the leader arms the robot file names (the commands
    /// are then unknown, NaN).
    #[arg(long)]
    pub no_leaders: bool,
    /// Stop after this many frames.
    #[arg(long)]
    pub frames: Option<u64>,
    /// Stop after this many seconds.
    #[arg(long, value_parser = seconds)]
    pub seconds: Option<Duration>,
    /// Frames per second (default: the robot's control rate).
    #[arg(long)]
    pub rate: Option<f64>,
    /// Frames the writer may lag behind before frames are dropped (and counted).
    #[arg(long, default_value_t = 32)]
    pub queue: usize,
    /// Print `flushed N` on stdout whenever frame N is on disk.
    #[arg(long)]
    pub print_flushed: bool,
}

#[derive(Debug, Args)]
pub struct GatewayArgs {
    #[command(flatten)]
    pub robot: RobotArgs,
    /// Largest capture-time gap between a colour image and the depth image it is paired with.
    #[arg(long, default_value_t = 60.0, value_parser = milliseconds)]
    pub alignment_ms: f64,
    /// Stop after this many frames, all cameras together (default: until Ctrl-C).
    #[arg(long)]
    pub frames: Option<u64>,
    /// Stop after this many seconds (default: until Ctrl-C).
    #[arg(long, value_parser = seconds)]
    pub seconds: Option<Duration>,
}

#[derive(Debug, Args)]
pub struct ReplayArgs {
    #[command(flatten)]
    pub robot: RobotArgs,
    /// The episode store.
    #[arg(long)]
    pub store: PathBuf,
    /// Episode index (default: the last finished one).
    #[arg(long)]
    pub episode: Option<usize>,
    /// Publish frames back to back instead of at the recorded rate.
    #[arg(long)]
    pub as_fast_as_possible: bool,
    /// Play the episode this many times.
    #[arg(long, default_value_t = 1)]
    pub repeat: u32,
    /// Wait at most this many seconds for subscribers before the first frame.
    #[arg(long, default_value = "3", value_parser = seconds)]
    pub wait_for_subscribers: Duration,
    /// Replay into a robot file that is not a simulator's (no bridge or driver may listen there:
    /// a bridge would take the replay for its drivers).
    #[arg(long)]
    pub to_real_robot: bool,
}

#[derive(Debug, Args)]
pub struct RunArgs {
    #[command(flatten)]
    pub robot: RobotArgs,
    /// Model artifact directory (flowactor-export export).
    #[arg(long)]
    pub model: PathBuf,
    /// The task's instruction: a name in the artifact's instruction table (an unknown one is
    /// refused with the table's names), or any text for the fallback features.
    #[arg(long)]
    pub instruction: String,
    /// Take the instruction's features from this table (safetensors, (tokens, 512) f32 per
    /// instruction; docs/ARTIFACT.md) instead of the artifact's.
    #[arg(long)]
    pub instruction_features: Option<PathBuf>,
    #[command(flatten)]
    pub policy: PolicyArgs,
    /// Largest spread of capture stamps in one observation.
    #[arg(long, default_value_t = 60.0, value_parser = milliseconds)]
    pub alignment_ms: f64,
    /// Stop after this many seconds (default: until Ctrl-C).
    #[arg(long, value_parser = seconds)]
    pub seconds: Option<Duration>,
    /// Also record the run's inputs into this new store.
    #[arg(long)]
    pub record: Option<PathBuf>,
}

#[derive(Debug, Args)]
pub struct ImportArgs {
    /// What the data is.
    #[arg(long, value_enum)]
    pub from: super::values::ImportFormat,
    /// The bag (a rosbag2 folder or one .mcap file).
    pub path: PathBuf,
    /// The robot file whose topics, cameras and calibration the bag was recorded with.
    #[arg(long)]
    pub robot: PathBuf,
    /// The store to create, or to append the episode to.
    #[arg(long)]
    pub out: PathBuf,
    #[arg(long)]
    pub instruction: String,
    /// Frames per second stored.
    #[arg(long, default_value_t = 10.0)]
    pub rate: f64,
    /// Import without the leader arms the robot file names (the commands are then NaN).
    #[arg(long)]
    pub no_leaders: bool,
}

#[derive(Debug, Args)]
pub struct EnableArgs {
    #[command(flatten)]
    pub robot: RobotArgs,
    /// Milliseconds between two `true`s (the bridge's `safety.enable_timeout_ms` should be at
    /// least three of these).
    #[arg(long, default_value_t = 50.0, value_parser = milliseconds)]
    pub period_ms: f64,
}

#[derive(Debug, Args)]
pub struct BenchArgs {
    #[arg(long, default_value_t = 300)]
    pub frames: u64,
    #[arg(long, default_value_t = 100.0)]
    pub rate: f64,
    /// Frame size, WxH (a RealSense's colour stream by default).
    #[arg(long, default_value = "640x480")]
    pub size: FrameSize,
    /// Internal: the publishing child (mode, argument, frames, rate, size).
    #[arg(long, num_args = 5, hide = true)]
    pub child: Option<Vec<String>>,
}
