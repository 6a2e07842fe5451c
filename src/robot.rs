//! The robot commands: `record`, `replay`, `run`, `frames-gateway`, `bench-transport`.
//!
//! What it is for: turning command-line options into calls of the bridge's library functions
//! (`flowactor_bridge::{record, replay, run, gateway, bench}`), with a Zenoh session from the robot file
//! (endpoints optionally overridden on the command line), Ctrl-C / SIGTERM as a stop flag, and
//! progress bars on stderr. It computes nothing the bridge computes.
//!
//! What it must never do: stop without letting the bridge finish (a signal only sets the flag the
//! loops poll: the arms hold, the status is published, the recording is flushed and closed).

use std::ffi::OsString;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use anyhow::{Context, Result, bail};
use flowactor_bridge::bench::FrameSize;
use flowactor_bridge::clock::{Nanos, ms_to_nanos};
use flowactor_bridge::codecs::TypeHashMode;
use flowactor_bridge::control::ExecutionChoices;
use flowactor_bridge::record::{RecordProgress, RecordSettings};
use flowactor_bridge::replay::{ReplayProgress, ReplaySettings};
use flowactor_bridge::run::RunSettings;
use flowactor_bridge::transport::zenoh_io::open_session;
use flowactor_runtime::config::{RobotConfig, load};
use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};

use crate::policy::{AdapterOptions, ArtifactPolicy};

/// Zenoh endpoints that replace the robot file's when given.
#[derive(Debug, Clone, Default)]
pub struct Endpoints {
    pub connect: Option<Vec<String>>,
    pub listen: Option<Vec<String>>,
}

/// Loads the robot file and applies endpoint overrides.
pub fn load_robot(path: &Path, endpoints: &Endpoints) -> Result<RobotConfig> {
    let mut robot: RobotConfig = load(path)?;
    // The Zenoh configuration file is named relative to the robot file.
    if let Some(file) = &mut robot.transport.zenoh.config
        && file.is_relative()
    {
        *file = path.parent().unwrap_or(Path::new(".")).join(&*file);
    }
    if let Some(c) = &endpoints.connect {
        robot.transport.zenoh.connect = c.clone();
    }
    if let Some(l) = &endpoints.listen {
        robot.transport.zenoh.listen = l.clone();
    }
    Ok(robot)
}

/// A flag set by the first SIGINT (Ctrl-C) or SIGTERM; a second one kills the process (for a
/// loop that does not stop).
pub fn stop_on_signals() -> Result<Arc<AtomicBool>> {
    let stop = Arc::new(AtomicBool::new(false));
    for sig in [signal_hook::consts::SIGINT, signal_hook::consts::SIGTERM] {
        // Registered first, this exits on the second signal (when the flag is already set).
        signal_hook::flag::register_conditional_shutdown(sig, 130, stop.clone())
            .with_context(|| format!("cannot install the handler for signal {sig}"))?;
        signal_hook::flag::register(sig, stop.clone())
            .with_context(|| format!("cannot install the handler for signal {sig}"))?;
    }
    Ok(stop)
}

/// The ROS 2 distribution's type-hash mode from its name.
pub fn hash_mode(ros: &str) -> Result<TypeHashMode> {
    Ok(match ros {
        "humble" => TypeHashMode::Humble,
        "jazzy" => TypeHashMode::Jazzy,
        other => bail!("--ros `{other}`: expected `humble` or `jazzy`"),
    })
}

fn bar(len: Option<u64>, template: &str) -> ProgressBar {
    let pb = ProgressBar::with_draw_target(len, ProgressDrawTarget::stderr());
    if let Ok(style) = ProgressStyle::with_template(template) {
        pb.set_style(style);
    }
    pb
}

/// `flowactor record`.
#[derive(Debug, Clone)]
pub struct RecordArgs {
    pub robot: PathBuf,
    pub endpoints: Endpoints,
    pub out: PathBuf,
    pub instruction: String,
    pub frames: Option<u64>,
    pub seconds: Option<f64>,
    /// Frames per second; default the robot's control rate.
    pub rate: Option<f64>,
    pub ros: String,
    pub queue: usize,
    /// Print `flushed N` on stdout each time frame N is on disk (for scripts and tests).
    pub print_flushed: bool,
}

fn duration(seconds: Option<f64>, flag: &str) -> Result<Option<Duration>> {
    seconds
        .map(|s| Duration::try_from_secs_f64(s).with_context(|| format!("{flag} {s}: not a duration in seconds")))
        .transpose()
}

pub fn record(a: &RecordArgs) -> Result<()> {
    let robot = load_robot(&a.robot, &a.endpoints)?;
    let stop = stop_on_signals()?;
    let session = open_session(&robot.transport.zenoh)?;
    let settings = RecordSettings {
        out: a.out.clone(),
        instruction: a.instruction.clone(),
        rate_hz: a.rate.unwrap_or(robot.rates.control_hz),
        max_frames: a.frames,
        max_duration: duration(a.seconds, "--seconds")?,
        hash: hash_mode(&a.ros)?,
        queue: a.queue,
    };
    let pb = bar(a.frames, "{spinner} recording {pos} frames on disk [{elapsed_precise}] {msg}");
    let mut last = 0;
    let report = flowactor_bridge::record::record(&robot, &session, &settings, &stop, &mut |p: &RecordProgress| {
        pb.set_position(p.flushed);
        pb.set_message(format!("sampled {} dropped {} waiting {}", p.sampled, p.dropped, p.waiting));
        if a.print_flushed && p.flushed > last {
            last = p.flushed;
            println!("flushed {last}");
        }
    })?;
    pb.finish_and_clear();
    let p = report.progress;
    println!(
        "{}: {} frames of `{}` in {:.1} s ({} dropped by a full queue, {} ticks waiting for inputs); episode {}",
        report.out.display(),
        p.flushed,
        a.instruction,
        report.elapsed.as_secs_f64(),
        p.dropped,
        p.waiting,
        if report.episode_closed { "closed" } else { "empty, not closed" }
    );
    Ok(())
}

/// `flowactor frames-gateway`.
#[derive(Debug, Clone)]
pub struct GatewayArgs {
    pub robot: PathBuf,
    pub endpoints: Endpoints,
    pub ros: String,
    pub alignment_ms: f64,
    pub frames: Option<u64>,
    pub seconds: Option<f64>,
}

/// `flowactor frames-gateway`.
pub fn frames_gateway(a: &GatewayArgs) -> Result<()> {
    let robot = load_robot(&a.robot, &a.endpoints)?;
    if !(a.alignment_ms.is_finite() && a.alignment_ms >= 0.0) {
        bail!("--alignment-ms must be a non-negative number of milliseconds, got {}", a.alignment_ms);
    }
    let stop = stop_on_signals()?;
    let session = open_session(&robot.transport.zenoh)?;
    let keys = flowactor_bridge::transport::zenoh_io::Keys::new(&robot.transport, hash_mode(&a.ros)?);
    let settings = flowactor_bridge::gateway::GatewaySettings {
        alignment: ms_to_nanos(a.alignment_ms),
        max_frames: a.frames,
        max_duration: duration(a.seconds, "--seconds")?,
    };
    let names: Vec<&str> = robot.cameras.iter().map(|c| c.name.as_str()).collect();
    eprintln!("serving {} over iceoryx2 shared memory (Ctrl-C stops)", names.join(", "));
    let pb = bar(a.frames, "{spinner} {pos} frames served [{elapsed_precise}] {msg}");
    let p = flowactor_bridge::gateway::run(&robot.cameras, &keys, &session, &settings, &stop, &mut |p| {
        pb.set_position(p.published.iter().sum());
        pb.set_message(format!(
            "unpaired {} refused {}",
            p.unpaired.iter().sum::<u64>(),
            p.refused.iter().sum::<u64>()
        ));
    })?;
    pb.finish_and_clear();
    for (i, name) in names.iter().enumerate() {
        println!(
            "{name}: {} frames served, {} colour images never paired with a depth image within {} ms, {} refused{}",
            p.published[i],
            p.unpaired[i],
            a.alignment_ms,
            p.refused[i],
            p.last_refusal[i].as_ref().map(|r| format!(" (last: {r})")).unwrap_or_default()
        );
    }
    Ok(())
}

/// `flowactor replay`.
#[derive(Debug, Clone)]
pub struct ReplayArgs {
    pub robot: PathBuf,
    pub endpoints: Endpoints,
    pub store: PathBuf,
    pub episode: Option<usize>,
    pub as_fast_as_possible: bool,
    pub repeat: u32,
    pub ros: String,
    pub wait_for_subscribers: f64,
}

pub fn replay(a: &ReplayArgs) -> Result<()> {
    let robot = load_robot(&a.robot, &a.endpoints)?;
    let stop = stop_on_signals()?;
    let session = open_session(&robot.transport.zenoh)?;
    let settings = ReplaySettings {
        store: a.store.clone(),
        episode: a.episode,
        as_fast_as_possible: a.as_fast_as_possible,
        repeat: a.repeat,
        hash: hash_mode(&a.ros)?,
        wait_for_subscribers: duration(Some(a.wait_for_subscribers), "--wait-for-subscribers")?.unwrap_or_default(),
    };
    let pb = bar(None, "{spinner} replaying {pos}/{len} frames [{elapsed_precise}]");
    let report = flowactor_bridge::replay::replay(&robot, &session, &settings, &stop, &mut |p: &ReplayProgress| {
        pb.set_length(p.total);
        pb.set_position(p.frames);
    })?;
    pb.finish_and_clear();
    println!(
        "{}: episode {}, {} frames in {:.1} s{}",
        a.store.display(),
        report.episode,
        report.frames,
        report.elapsed.as_secs_f64(),
        if report.subscribers_matched { "" } else { " (not every topic had a subscriber at the start)" }
    );
    Ok(())
}

/// `flowactor run`.
#[derive(Debug, Clone)]
pub struct RunArgs {
    pub robot: PathBuf,
    pub model: PathBuf,
    pub endpoints: Endpoints,
    pub instruction: String,
    /// An instruction feature table to take the instruction's features from (instead of the
    /// artifact's).
    pub instruction_features: Option<PathBuf>,
    pub ros: String,
    /// Time between the policy's trajectory steps (training's `trajectory_interval / fps`).
    pub chunk_step: Nanos,
    /// How the controller executes the chunks.
    pub execution: ExecutionChoices,
    pub alignment_ms: f64,
    pub seconds: Option<f64>,
    pub seed: u64,
    /// `native` (the runtime's static plan) or `tract` (the reference executor).
    pub engine: String,
    /// Native plan threads (0: all cores).
    pub threads: usize,
    /// Pin the native plan's workers to their own cores.
    pub pin_workers: bool,
    /// The native plan's kernels (`None`: `FLOWACTOR_KERNEL`, else the best this CPU runs).
    pub kernel: Option<flowactor_runtime::KernelKind>,
    /// How the native plan stores its weights.
    pub weights: flowactor_runtime::WeightPrecision,
    /// Also record the run's inputs into this store.
    pub record: Option<PathBuf>,
}

pub fn run(a: &RunArgs) -> Result<()> {
    let robot = load_robot(&a.robot, &a.endpoints)?;
    let hash = hash_mode(&a.ros)?;
    let engine = a.engine.parse().map_err(|e: String| anyhow::anyhow!("--engine: {e}"))?;
    let options = AdapterOptions {
        engine,
        threads: a.threads,
        seed: a.seed,
        chunk_step: a.chunk_step,
        pin_workers: a.pin_workers,
        kernel: a.kernel,
        weights: a.weights,
    };
    let policy = ArtifactPolicy::open_with_features(
        &a.model,
        &robot,
        &a.instruction,
        a.instruction_features.as_deref(),
        options,
    )?;
    let [encoder, denoiser] = policy.engines();
    let settings = RunSettings {
        hash,
        execution: a.execution,
        alignment_tolerance: ms_to_nanos(a.alignment_ms),
        history_len: policy.nhist(),
        duration: duration(a.seconds, "--seconds")?,
    };
    let stop = stop_on_signals()?;
    let session = open_session(&robot.transport.zenoh)?;
    // The recorder runs beside the loop on its own subscriptions and stops after it.
    let recording_stop = Arc::new(AtomicBool::new(false));
    let recorder = a
        .record
        .as_ref()
        .map(|out| {
            let (robot, session, stop) = (robot.clone(), session.clone(), recording_stop.clone());
            let settings = RecordSettings {
                out: out.clone(),
                instruction: a.instruction.clone(),
                rate_hz: robot.rates.control_hz,
                max_frames: None,
                max_duration: None,
                hash,
                queue: 32,
            };
            std::thread::Builder::new()
                .name("flowactor-record".into())
                .spawn(move || flowactor_bridge::record::record(&robot, &session, &settings, &stop, &mut |_| {}))
        })
        .transpose()
        .context("cannot start the recorder thread")?;
    eprintln!(
        "running `{}` on `{}` (encoder on {encoder}, denoiser on {denoiser}; Ctrl-C holds the arms and stops)",
        a.model.display(),
        robot.name
    );
    let result = flowactor_bridge::run::run(&robot, &session, Box::new(policy), &settings, &stop);
    recording_stop.store(true, Ordering::Release);
    let recorded = recorder.map(|t| t.join());
    let report = result?;
    println!(
        "ticks={} held_ticks={} commands={} commands_superseded={} publish_errors={} policy_steps={} policy_errors={} chunks_accepted={} chunks_refused={} images={} images_in_shared_memory={}",
        report.ticks,
        report.held_ticks,
        report.commands,
        report.commands_superseded,
        report.publish_errors,
        report.policy_steps,
        report.policy_errors,
        report.chunks_accepted,
        report.chunks_refused,
        report.images,
        report.images_in_shared_memory
    );
    println!("policy step: {}", report.policy_step);
    println!("control tick lateness: {}", report.tick_lateness);
    if let Some(e) = &report.last_policy_error {
        println!("last policy error ({} in all): {}", report.policy_errors, e.message());
    }
    if let Some(why) = &report.last_not_ready {
        println!("last wait for inputs (the policy waited on {} attempts in all): {why}", report.not_ready);
    }
    match recorded {
        None => {}
        Some(Ok(Ok(r))) => println!("recorded {} frames into {}", r.progress.flushed, r.out.display()),
        Some(Ok(Err(e))) => bail!("recording failed: {e}"),
        Some(Err(_)) => bail!("the recorder thread panicked"),
    }
    Ok(())
}

/// `flowactor bench-transport`: the bridge's benchmark, children started as
/// `flowactor bench-transport --child ...`.
pub fn bench_transport(frames: u64, rate: f64, size: FrameSize) -> Result<()> {
    let exe = std::env::current_exe().context("cannot find the flowactor executable to start the publisher")?;
    let child: Vec<OsString> = vec![exe.into_os_string(), "bench-transport".into()];
    print!("{}", flowactor_bridge::bench::run(&child, frames, rate, size));
    Ok(())
}

/// The publishing side of a benchmark path.
pub fn bench_child(mode: &str, arg: &str, frames: u64, rate: f64, size: FrameSize) -> Result<()> {
    flowactor_bridge::bench::child(mode, arg, frames, rate, size)
        .map_err(|e| anyhow::anyhow!("bench child {mode}: {e}"))
}
