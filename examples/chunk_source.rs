//! Plugging your own policy into the bridge: implement [`ChunkSource`] and hand it to the robot
//! loop that `flowactor run` runs. Everything it returns still passes the bridge's IK, limits and
//! watchdogs; motion needs the operator's enable (`true`, repeated, on `/flowactor/enable`).
//!
//! ```sh
//! # the simulated ALOHA in real time, speaking the drivers' protocol on loopback
//! sim/.venv/bin/python -m flowactor_sim --task transfer_cube --listen tcp/127.0.0.1:7447 &
//! cargo run --release --example chunk_source -- configs/aloha-sim.toml 10
//! ```
//!
//! This source raises each tool 2 cm over one second from where the arms are observed, gripper
//! half open: a stand-in for a model that is not a flowactor artifact (those load with
//! `flowactor run --model DIR`).

use std::sync::atomic::AtomicBool;
use std::time::Duration;

use flowactor_bridge::clock::MS;
use flowactor_bridge::codecs::TypeHashMode;
use flowactor_bridge::control::{ChunkSource, ExecutionChoices, HandAction, PolicyError, TimedChunk};
use flowactor_bridge::jobs::run::{RunSettings, run};
use flowactor_bridge::observation::RobotObservation;
use flowactor_bridge::transport::zenoh_io::open_session;
use flowactor_runtime::config::{RobotConfig, load};

/// One chunk of 50 steps 20 ms apart per observation; the bridge executes it until a newer
/// chunk arrives.
struct Lift;

impl ChunkSource for Lift {
    fn step(&mut self, obs: &RobotObservation<'_>) -> Result<TimedChunk, PolicyError> {
        let rest = HandAction { position: [0.0; 3], rotation_xyzw: [0.0, 0.0, 0.0, 1.0], gripper_openness: 0.5 };
        let mut actions = heapless::Vec::new();
        for i in 0..50 {
            let mut step = [rest; 2];
            for (action, pose) in step.iter_mut().zip(&obs.hands) {
                *action = HandAction::from_hand_pose(pose);
                action.position[2] += 0.02 * f64::from(i) / 50.0;
                action.gripper_openness = 0.5;
            }
            actions.push(step).map_err(|_| PolicyError::new("chunk longer than the bridge's horizon"))?;
        }
        Ok(TimedChunk { observation_time: obs.time, step: 20 * MS, hands: obs.hands.len(), actions })
    }
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut args = std::env::args().skip(1);
    let robot_file = args.next().unwrap_or_else(|| "configs/aloha-sim.toml".into());
    let seconds: f64 = args.next().map_or(Ok(10.0), |s| s.parse())?;
    let robot: RobotConfig = load(&robot_file)?;
    let session = open_session(&robot.transport.zenoh)?;
    let settings = RunSettings {
        hash: TypeHashMode::Humble,
        execution: ExecutionChoices::basic(100 * MS),
        alignment_tolerance: 60 * MS,
        history_len: 1,
        duration: Some(Duration::from_secs_f64(seconds)),
        insecure: false,
    };
    let report = run(&robot, &session, Box::new(Lift), &settings, &AtomicBool::new(false))?;
    println!(
        "{} ticks ({} held), {} policy steps, {} chunks accepted, {} commands sent",
        report.ticks, report.held_ticks, report.policy_steps, report.chunks_accepted, report.commands
    );
    Ok(())
}
