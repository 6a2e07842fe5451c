//! The robot commands: `record`, `replay`, `run`, `frames-gateway`, `bench-transport`.
//!
//! What it is for: turning the command line's flags ([`crate::cli::robot`]) into calls of the
//! bridge's jobs (`flowactor_bridge::jobs::{record, replay, run, gateway, bench}`), with a Zenoh
//! session from the robot file (endpoints optionally overridden on the command line), Ctrl-C /
//! SIGTERM as a stop flag, progress bars on stderr and the report on stdout. It computes nothing
//! the bridge computes.
//!
//! What it must never do: stop without letting the bridge finish (a signal only sets the flag the
//! loops poll: the arms hold, the status is published, the recording is flushed and closed).

use std::ffi::OsString;
use std::path::Path;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use anyhow::{Context, Result, bail};
use flowactor_bridge::clock::ms_to_nanos;
use flowactor_bridge::codecs::TypeHashMode;
use flowactor_bridge::control::{ArtifactPolicy, artifact_manifest};
use flowactor_bridge::jobs::record::{RecordProgress, RecordSettings};
use flowactor_bridge::jobs::replay::{ReplayProgress, ReplaySettings};
use flowactor_bridge::jobs::run::RunSettings;
use flowactor_bridge::transport::gateway::GatewaySettings;
use flowactor_bridge::transport::zenoh_io::{Security, open_session, require_secure};
use flowactor_runtime::config::{RobotConfig, load};
use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};

use crate::cli::robot::{BenchArgs, EnableArgs, GatewayArgs, ImportArgs, RecordArgs, ReplayArgs, RunArgs};
use crate::terminal::{KeyEvent, RawMode, on_first_key, require_terminal};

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

/// Refuses `job` before any session opens when the robot's Zenoh session can be reached from the
/// network without access control and `insecure` is not given ([`require_secure`]); with
/// `insecure`, warns (at every start). Returns whether the session is insecure.
fn require_secure_start(robot: &RobotConfig, insecure: bool, job: &str) -> Result<bool> {
    let security = require_secure(&robot.transport.zenoh, insecure).with_context(|| format!("{job}: not starting"))?;
    if let Security::Insecure(why) = &security {
        eprintln!(
            "warning: {job}: security is off (--insecure): {why}. Anyone who reaches this network can publish joint states, images and the enable to this bridge"
        );
    }
    Ok(matches!(security, Security::Insecure(_)))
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

fn bar(len: Option<u64>, template: &str) -> ProgressBar {
    let pb = ProgressBar::with_draw_target(len, ProgressDrawTarget::stderr());
    if let Ok(style) = ProgressStyle::with_template(template) {
        pb.set_style(style);
    }
    pb
}

pub fn record(a: &RecordArgs) -> Result<()> {
    let robot = load_robot(&a.robot.robot, &a.robot.endpoints())?;
    require_secure_start(&robot, a.robot.insecure, "record")?;
    if a.no_leaders || robot.arms.iter().all(|arm| arm.leader.is_none()) {
        eprintln!(
            "warning: record: no leader arms (`arms.leader` in the robot file, or --no-leaders): this recording stores the \
             measured poses only, and a policy trained on it learns them, which trail and sag below what was \
             commanded (docs/DATASET.md)"
        );
    }
    let stop = stop_on_signals()?;
    let session = open_session(&robot.transport.zenoh)?;
    let settings = RecordSettings {
        out: a.out.clone(),
        instruction: a.instruction.clone(),
        rate_hz: a.rate.unwrap_or(robot.rates.control_hz),
        max_frames: a.frames,
        max_duration: a.seconds,
        hash: TypeHashMode::from(a.robot.ros),
        queue: a.queue,
        leaders: !a.no_leaders,
    };
    let pb = bar(a.frames, "{spinner} recording {pos} frames on disk [{elapsed_precise}] {msg}");
    let mut last = 0;
    let report =
        flowactor_bridge::jobs::record::record(&robot, &session, &settings, &stop, &mut |p: &RecordProgress| {
            pb.set_position(p.flushed);
            pb.set_message(format!(
                "sampled {} dropped {} waiting {} bad frames {}",
                p.sampled, p.dropped, p.waiting, p.bad_frames
            ));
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
    println!(
        "commands: {}",
        if report.commands {
            "the leader arms' (ee_command, gripper_command)"
        } else {
            "unknown (no leader arms in the robot file): ee_command and gripper_command are NaN"
        }
    );
    if let Some(why) = &report.last_bad_frame {
        println!("{} camera frames skipped as not matching the robot file; the last: {why}", p.bad_frames);
    }
    Ok(())
}

/// `flowactor import`.
pub fn import(a: &ImportArgs) -> Result<()> {
    use flowactor_bridge::jobs::import::{ImportSettings, import_rosbag2};
    let robot = load_robot(&a.robot, &Endpoints::default())?;
    let settings = ImportSettings {
        bag: a.path.clone(),
        out: a.out.clone(),
        instruction: a.instruction.clone(),
        rate_hz: a.rate,
        leaders: !a.no_leaders,
    };
    let pb = bar(None, "{spinner} {pos}/{len} messages [{elapsed_precise}<{eta}]");
    let report = import_rosbag2(&robot, &settings, &mut |read, total| {
        pb.set_length(total);
        pb.set_position(read);
    })?;
    pb.finish_and_clear();
    for (topic, n) in &report.messages {
        println!("{topic}: {n} messages");
    }
    if !report.other_topics.is_empty() {
        println!("not imported (the robot file does not name them): {}", report.other_topics.join(", "));
    }
    if let Some(why) = &report.last_undecodable {
        println!("{} messages did not decode and were skipped; the last: {why}", report.undecodable);
    }
    if let Some(why) = &report.last_bad_frame {
        println!("{} camera frames skipped as not matching the robot file; the last: {why}", report.bad_frames);
    }
    let waited = report.last_waited_for.as_deref().map(|w| format!(" (the last waited for {w})")).unwrap_or_default();
    if report.frames == 0 {
        bail!("{}: no timestep had every input fresh, nothing stored{waited}", a.path.display());
    }
    println!(
        "{}: {} frames of `{}` from {:.1} s of bag, {} timesteps waiting for inputs{waited}; commands: {}",
        a.out.display(),
        report.frames,
        a.instruction,
        report.seconds,
        report.waiting,
        if report.commands { "the leader arms'" } else { "unknown (NaN)" }
    );
    Ok(())
}

/// `flowactor frames-gateway`.
pub fn frames_gateway(a: &GatewayArgs) -> Result<()> {
    let robot = load_robot(&a.robot.robot, &a.robot.endpoints())?;
    require_secure_start(&robot, a.robot.insecure, "frames-gateway")?;
    let stop = stop_on_signals()?;
    let session = open_session(&robot.transport.zenoh)?;
    let settings =
        GatewaySettings { alignment: ms_to_nanos(a.alignment_ms), max_frames: a.frames, max_duration: a.seconds };
    let names: Vec<&str> = robot.cameras.iter().map(|c| c.name.as_str()).collect();
    eprintln!("serving {} over iceoryx2 shared memory (Ctrl-C stops)", names.join(", "));
    let pb = bar(a.frames, "{spinner} {pos} frames served [{elapsed_precise}] {msg}");
    let p = flowactor_bridge::jobs::gateway::run(&robot, &session, a.robot.ros.into(), &settings, &stop, &mut |p| {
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

pub fn replay(a: &ReplayArgs) -> Result<()> {
    let robot = load_robot(&a.robot.robot, &a.robot.endpoints())?;
    flowactor_bridge::jobs::replay::check_target(&robot, a.to_real_robot)?;
    let stop = stop_on_signals()?;
    let session = open_session(&robot.transport.zenoh)?;
    let settings = ReplaySettings {
        store: a.store.clone(),
        episode: a.episode,
        as_fast_as_possible: a.as_fast_as_possible,
        repeat: a.repeat,
        hash: TypeHashMode::from(a.robot.ros),
        wait_for_subscribers: a.wait_for_subscribers,
        to_real_robot: a.to_real_robot,
    };
    let pb = bar(None, "{spinner} replaying {pos}/{len} frames [{elapsed_precise}]");
    let report =
        flowactor_bridge::jobs::replay::replay(&robot, &session, &settings, &stop, &mut |p: &ReplayProgress| {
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

pub fn run(a: &RunArgs) -> Result<()> {
    let robot = load_robot(&a.robot.robot, &a.robot.endpoints())?;
    // Refused before the model loads, so the fix comes first.
    let insecure = require_secure_start(&robot, a.robot.insecure, "run")?;
    let hash = TypeHashMode::from(a.robot.ros);
    let spec = artifact_manifest(&a.model)?.execution;
    let (chunk_step, execution) = a.policy.execution.resolve(&spec)?;
    let options = a.policy.adapter_options(chunk_step);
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
        execution,
        alignment_tolerance: ms_to_nanos(a.alignment_ms),
        history_len: policy.nhist(),
        duration: a.seconds,
        insecure,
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
                // The policy commands the arms, not a leader: its inputs are what is recorded.
                leaders: false,
            };
            std::thread::Builder::new()
                .name("flowactor-record".into())
                .spawn(move || flowactor_bridge::jobs::record::record(&robot, &session, &settings, &stop, &mut |_| {}))
        })
        .transpose()
        .context("cannot start the recorder thread")?;
    eprintln!(
        "running `{}` on `{}` (encoder on {encoder}, denoiser on {denoiser}; Ctrl-C holds the arms and stops)",
        a.model.display(),
        robot.name
    );
    let result = flowactor_bridge::jobs::run::run(&robot, &session, Box::new(policy), &settings, &stop);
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
    if let Some(why) = &report.policy_crash {
        println!("the policy thread panicked (the arms held, policy_crashed): {why}");
    }
    for (key, n, gid) in &report.second_publishers {
        println!(
            "second publisher on `{key}`: {n} samples from GID {gid}.. dropped, the arms held (second_publisher); find and stop it (`flowactor replay` pointed at this robot is one)"
        );
    }
    match recorded {
        None => {}
        Some(Ok(Ok(r))) => println!("recorded {} frames into {}", r.progress.flushed, r.out.display()),
        Some(Ok(Err(e))) => bail!("recording failed: {e}"),
        Some(Err(_)) => bail!("the recorder thread panicked"),
    }
    Ok(())
}

/// `flowactor enable`: the dead-man switch held from this terminal, the bridge's status live.
pub fn enable(a: &EnableArgs) -> Result<()> {
    use flowactor_bridge::jobs::enable::{BridgeStatus, EnableSettings, hold_enable, release_channel};
    let robot = load_robot(&a.robot.robot, &a.robot.endpoints())?;
    let period = Duration::from_secs_f64(a.period_ms / 1e3);
    let timeout_ms = robot.safety.enable_timeout_ms;
    if a.period_ms <= 0.0 || 3.0 * a.period_ms > timeout_ms {
        bail!(
            "enable: --period-ms {} does not fit the robot file's safety.enable_timeout_ms = {timeout_ms}: one lost              sample would hold the arms; give at most a third of it",
            a.period_ms
        );
    }
    require_secure_start(&robot, a.robot.insecure, "enable")?;
    // Before any session opens: without a terminal there is no key to let go with.
    require_terminal().context("enable")?;
    let stop = stop_on_signals()?;
    // A closed window or SSH session hangs the terminal up: let go.
    signal_hook::flag::register(signal_hook::consts::SIGHUP, stop.clone()).context("cannot handle SIGHUP")?;
    let session = open_session(&robot.transport.zenoh)?;
    let raw = RawMode::enter().context("enable")?;
    let (release, released) = release_channel();
    let why = Arc::new(std::sync::Mutex::new(None::<String>));
    let key_done = {
        let why = why.clone();
        on_first_key(move |e| {
            let text = match e {
                KeyEvent::Key(3) => Some("Ctrl-C".to_owned()),
                KeyEvent::Key(b) => Some(format!("a key ({:?})", char::from(b))),
                KeyEvent::Lost(reason) => Some(reason),
                KeyEvent::Stopped => None,
            };
            if let Some(t) = text {
                *why.lock().unwrap_or_else(std::sync::PoisonError::into_inner) = Some(t);
                release.now();
            }
        })?
    };
    println!("enabled on `{}`: the arms may move. Any key lets go (Ctrl-C too).", robot.name);
    let pb = bar(None, "{spinner} {msg}");
    let names: Vec<&str> = robot.cameras.iter().map(|c| c.name.as_str()).collect();
    let mut last: Option<(bool, Vec<String>)> = None;
    let mut rate = (std::time::Instant::now(), Vec::<u64>::new());
    let mut fps = vec![0.0f64; names.len()];
    let settings = EnableSettings { hash: a.robot.ros.into(), period };
    let report = hold_enable(&robot, &session, &settings, &stop, &released, &mut |s: &BridgeStatus| {
        let state = (s.holding, s.reasons.clone());
        if last.as_ref() != Some(&state) {
            pb.println(if s.holding {
                format!("tick {}: hold ({})", s.tick, s.reasons.join(", "))
            } else {
                format!("tick {}: run", s.tick)
            });
            last = Some(state);
        }
        let dt = rate.0.elapsed().as_secs_f64();
        if dt >= 1.0 || rate.1.len() != s.frames.len() {
            for (i, (&n, f)) in s.frames.iter().zip(fps.iter_mut()).enumerate() {
                *f = rate.1.get(i).map_or(0.0, |&m| n.saturating_sub(m) as f64 / dt.max(1e-9));
            }
            rate = (std::time::Instant::now(), s.frames.clone());
        }
        let lags: Vec<String> = s.joint_lags.iter().map(|l| format!("{l:.3}")).collect();
        let frames: Vec<String> = names.iter().zip(&fps).map(|(n, f)| format!("{n} {f:.1}/s")).collect();
        pb.set_message(format!(
            "{} | policy {} | joint lag {} rad | frames {}{}",
            if s.holding { format!("hold: {}", s.reasons.join(", ")) } else { "run".to_owned() },
            s.policy_ms.map_or("-".to_owned(), |m| format!("{m:.1} ms")),
            lags.join(", "),
            frames.join(", "),
            if s.insecure { " | security off" } else { "" }
        ));
        pb.tick();
    });
    key_done.store(true, Ordering::Release);
    pb.finish_and_clear();
    drop(raw);
    let report = report?;
    let why = why.lock().unwrap_or_else(std::sync::PoisonError::into_inner).clone();
    println!(
        "released ({}): `false` sent, the bridge holds with enable_released. {} enables over {:.1} s, {} status lines{}",
        why.as_deref().unwrap_or("a signal"),
        report.enables,
        report.held.as_secs_f64(),
        report.statuses,
        if report.statuses == 0 { " (no bridge answered: is `flowactor run` on this robot file?)" } else { "" }
    );
    if report.publish_errors > 0 {
        println!("{} publishes failed", report.publish_errors);
    }
    Ok(())
}

/// `flowactor bench-transport`: the bridge's benchmark, children started as
/// `flowactor bench-transport --child ...`, which publish.
pub fn bench_transport(a: &BenchArgs) -> Result<()> {
    if let Some(c) = &a.child {
        return bench_child(c);
    }
    let exe = std::env::current_exe().context("cannot find the flowactor executable to start the publisher")?;
    let child: Vec<OsString> = vec![exe.into_os_string(), "bench-transport".into()];
    print!("{}", flowactor_bridge::jobs::bench::run(&child, a.frames, a.rate, a.size));
    Ok(())
}

/// The publishing side of a benchmark path: `--child MODE ARG FRAMES RATE WxH`.
fn bench_child(c: &[String]) -> Result<()> {
    let [mode, arg, frames, rate, size] = c else { bail!("bench child: expected 5 values, got {}", c.len()) };
    let (frames, rate) = (frames.parse().unwrap_or(0), rate.parse().unwrap_or(1.0));
    let size = size.parse().map_err(|e| anyhow::anyhow!("bench child: {e}"))?;
    flowactor_bridge::jobs::bench::child(mode, arg, frames, rate, size)
        .map_err(|e| anyhow::anyhow!("bench child {mode}: {e}"))
}
