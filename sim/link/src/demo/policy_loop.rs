//! The second half of `flowactor demo`: the committed policy driving the bridge, with no robot
//! and no router.
//!
//! 1. Recorded frames: `assets/sim/episode.zarr` (one scripted transfer-cube demonstration from
//!    the simulated ALOHA, every control tick) is replayed on the drivers' topics by an in-process
//!    Zenoh peer, as `flowactor replay` does; a second peer runs the control loop of
//!    `flowactor run` with `assets/sim/compact-128` (the artifact trained in the simulator,
//!    docs/BENCHMARKS.md) on the runtime's native plan, and an operator enables motion. The
//!    replay does not react to the commands (open loop): this shows the whole data path and its
//!    latency.
//! 2. Closed loop (the simulator's Python environment is made first when missing, `sim/setup.sh`): one lockstep
//!    episode per task through `flowactor eval`'s loop, with the outcome the simulator reports.
//!
//! What it must never do: reach beyond 127.0.0.1 (both peers listen or connect on loopback with
//! multicast scouting off) or leave a thread running when it returns.

use std::path::Path;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use anyhow::{Context, Result, anyhow, bail};
use flowactor_bridge::clock::ms_to_nanos;
use flowactor_bridge::codecs::{BoolMsg, TypeHashMode};
use flowactor_bridge::control::ControlSettings;
use flowactor_bridge::jobs::replay::ReplaySettings;
use flowactor_bridge::jobs::run::{RunReport, RunSettings};
use flowactor_bridge::transport::robot_io::ENABLE_TOPIC;
use flowactor_bridge::transport::zenoh_io::{Delivery, Keys, RosPublisher, open_session};
use flowactor_runtime::config::{RobotConfig, load};
use flowactor_runtime::episode::EpisodeStore;
use flowactor_runtime::policy::Engine;

use crate::eval::{Driver, EvalSettings, TaskEval, evaluate};
use crate::{sim_python_or_setup, with_camera_size};
use flowactor_bridge::control::{AdapterOptions, ArtifactPolicy};

/// The committed artifact and episode, relative to the repository root.
pub const ARTIFACT: &str = "assets/sim/compact-128";
pub const EPISODE: &str = "assets/sim/episode.zarr";

/// What the loop did.
#[derive(Debug, Clone, Default)]
pub struct LoopReport {
    pub frames_replayed: u64,
    pub run: RunReport,
    /// One result per task, when the simulator was there.
    pub closed_loop: Option<Vec<TaskEval>>,
}

/// Runs both parts from the repository `root`, printing as it goes.
pub fn run(root: &Path) -> Result<LoopReport> {
    let artifact = root.join(ARTIFACT);
    let episode = root.join(EPISODE);
    let manifest = flowactor_bridge::control::artifact_manifest(&artifact)?;
    let [h, w] = manifest.image_size;
    let size = [u32::try_from(w)?, u32::try_from(h)?];
    // The artifact says how its chunks are executed, as `flowactor run` and `eval` read it.
    let (chunk_step, choices) = flowactor_bridge::control::execution_choices(&manifest.execution);
    let robot = with_camera_size(&load::<RobotConfig>(root.join("configs/aloha-sim.toml"))?, Some(size));
    let mut report = LoopReport::default();

    println!("\n4. recorded frames -> bridge -> policy -> safe commands (in-process Zenoh, no robot, no router)");
    let store = EpisodeStore::open(&episode).with_context(|| format!("opening {}", episode.display()))?;
    let frames = store.episodes().last().map_or(0, |r| r.len());
    let fps = store.layout().fps;
    let seconds = frames as f64 / fps;
    let port = std::net::TcpListener::bind("127.0.0.1:0")?.local_addr()?.port();
    let endpoint = format!("tcp/127.0.0.1:{port}");
    let mut bridge_robot = robot.clone();
    bridge_robot.transport.zenoh.listen = vec![endpoint.clone()];
    bridge_robot.transport.zenoh.connect = vec![];
    let mut driver_robot = robot.clone();
    driver_robot.transport.zenoh.listen = vec![];
    driver_robot.transport.zenoh.connect = vec![endpoint];
    let bridge_session = open_session(&bridge_robot.transport.zenoh)?;
    let driver_session = open_session(&driver_robot.transport.zenoh)?;

    let text = crate::instruction("transfer_cube")?;
    let options = AdapterOptions {
        engine: Engine::Native,
        threads: 0,
        seed: 0,
        chunk_step,
        pin_workers: false,
        kernel: None,
        weights: flowactor_runtime::WeightPrecision::F32,
    };
    let policy = ArtifactPolicy::open(&artifact, &bridge_robot, text, options)?;
    let history_len = policy.nhist();

    let done = Arc::new(AtomicBool::new(false));
    let hash = TypeHashMode::Humble;
    // The operator's enable switch, held on while the loop runs.
    let operator = {
        let (done, session, keys) = (done.clone(), driver_session.clone(), Keys::new(&driver_robot.transport, hash));
        std::thread::Builder::new().name("demo-operator".into()).spawn(move || -> Result<()> {
            let mut enable = RosPublisher::<BoolMsg>::declare(&session, &keys, ENABLE_TOPIC, 1, Delivery::Block)?;
            while !done.load(Ordering::Acquire) {
                enable.publish(&BoolMsg { data: true }, 0)?;
                std::thread::sleep(Duration::from_millis(50));
            }
            Ok(())
        })?
    };
    let replay = {
        let (done, session, robot) = (done.clone(), driver_session.clone(), driver_robot.clone());
        let settings = ReplaySettings {
            store: episode.clone(),
            episode: None,
            as_fast_as_possible: false,
            repeat: 1,
            hash,
            wait_for_subscribers: Duration::from_secs(5),
            to_real_robot: false,
        };
        std::thread::Builder::new().name("demo-replay".into()).spawn(move || {
            let r = flowactor_bridge::jobs::replay::replay(
                &robot,
                &session,
                &settings,
                &AtomicBool::new(false),
                &mut |_| {},
            );
            done.store(true, Ordering::Release);
            r
        })?
    };
    let settings = RunSettings {
        hash,
        execution: choices,
        alignment_tolerance: ms_to_nanos(60.0),
        history_len,
        // The replay waits for the bridge's subscriptions, then plays; a second more shows the hold.
        duration: Some(Duration::from_secs_f64(seconds + 2.0)),
        insecure: false,
    };
    let run = flowactor_bridge::jobs::run::run(
        &bridge_robot,
        &bridge_session,
        Box::new(policy),
        &settings,
        &AtomicBool::new(false),
    );
    done.store(true, Ordering::Release);
    let replayed = replay.join().map_err(|_| anyhow!("the replay thread panicked"))?;
    operator.join().map_err(|_| anyhow!("the operator thread panicked"))??;
    report.run = run?;
    report.frames_replayed = replayed?.frames;
    let r = &report.run;
    println!(
        "   replayed {} frames ({seconds:.1} s at {fps} fps) of {}; the bridge ran {} ticks at 50 Hz, sent {} arm commands \
         (every one through IK and the safety layer), held on {} ticks",
        report.frames_replayed, EPISODE, r.ticks, r.commands, r.held_ticks
    );
    println!(
        "   policy `{ARTIFACT}` on the native plan: {} steps, median {:.1} ms, p99 {:.1} ms; {} chunks accepted, {} refused, {} policy errors",
        r.policy_steps,
        r.policy_step.p50_ms,
        r.policy_step.p99_ms,
        r.chunks_accepted,
        r.chunks_refused,
        r.policy_errors
    );
    println!("   control ticks started late by {}", r.tick_lateness);
    if r.policy_steps == 0 || r.commands == 0 {
        bail!("the loop did not run: {} policy steps, {} commands", r.policy_steps, r.commands);
    }

    println!("\n5. closed loop in the simulated ALOHA (lockstep, one unseen episode per task)");
    if let Err(e) = sim_python_or_setup(root) {
        println!("   {e:#}: skipped");
        return Ok(report);
    }
    let control = ControlSettings::from_robot(&robot, choices);
    let results = evaluate(&EvalSettings {
        root: root.to_path_buf(),
        robot,
        driver: Driver::Model(artifact),
        tasks: crate::TASKS.iter().map(|(t, _)| (*t).to_owned()).collect(),
        episodes: 1,
        first_seed: 1000,
        camera_every: 5,
        engine: Engine::Native,
        threads: 0,
        pin_workers: false,
        seed: 0,
        chunk_step,
        control,
        kernel: None,
        weights: flowactor_runtime::WeightPrecision::F32,
        strip_dir: None,
    })?;
    report.closed_loop = Some(results);
    Ok(report)
}
