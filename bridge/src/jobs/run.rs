//! The robot loop: Zenoh topics in, policy on its own thread, safe commands out at the servo rate.
//!
//! What it is for: what `flowactor run` calls. It declares every topic of the robot file
//! ([`RobotIo`]), feeds the policy thread's [`ObservationAssembler`] from the newest joint states
//! and camera images, and runs the [`Controller`] every servo period on the calling thread:
//! newest chunk from the mailbox, newest joint states and camera arrival times (never waiting for
//! a lock), one tick, the arms' commands handed to the [`CommandLink`]'s publisher thread (a
//! stalled link holds the arms instead of stopping this thread) and the status line published
//! (best effort: it drops rather than waits).
//!
//! Camera frames come over Zenoh, or, with `transport.shared_memory_frames`, from iceoryx2: the
//! frame subscribers are created on the policy thread (iceoryx2 ports are not `Send`), which
//! also records each camera's newest arrival time in an atomic for the control thread's
//! staleness watchdog. The policy thread polls them every `poll` (2 ms) between steps.
//!
//! Stopping (the `stop` flag, e.g. Ctrl-C, or the duration): the controller is told to shut
//! down and one last tick runs, so the last commands go to the measured position and the last
//! status line says `state=hold reasons=shutdown...`; then the policy thread is joined.
//!
//! Every change of state or hold reasons is logged as it happens (`tracing`, target
//! `flowactor::run`), from a logger thread the control thread hands the change to without waiting
//! (a full queue drops the message, never the tick).
//!
//! What it must never do: publish anything but the controller's commands, stop without the
//! policy thread joined, let a publish error stop the loop (it is counted; the watchdogs on the
//! driver side and ours cover a dead link), or write a log line on the control thread.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use flowactor_runtime::config::robot::RobotConfig;

use crate::clock::{Clock, MonotonicClock, Nanos};
use crate::codecs::TypeHashMode;
use crate::control::HoldReasons;
use crate::control::{
    ChunkSource, ControlInputs, ControlSettings, Controller, ExecutionChoices, Feed, FeedFactory, LocalFeed,
    PolicyWorker, WorkerSettings,
};
use crate::handoff::Mailbox;
use crate::observation::{
    ArmSample, MAX_ARMS, MAX_CAMERAS, ObservationAssembler, ObservationError, ObservationSettings,
    arm_sample_from_joint_state,
};
use crate::safety::SafetyError;
use crate::transport::command_link::CommandLink;
use crate::transport::frames::FrameSubscriber;
use crate::transport::robot_io::{DepthTiming, RobotIo, RunStatus, camera_matrix, pair_newest};
use crate::transport::zenoh_io::{Keys, ZenohError};
use crate::transport::{Unrunnable, check_runnable};

/// Settings the robot file has no keys for yet.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RunSettings {
    /// Type-hash mode of the drivers' ROS 2 distribution (ALOHA 2 runs Humble).
    pub hash: TypeHashMode,
    /// How the controller executes the policy's chunks.
    pub execution: ExecutionChoices,
    /// Largest spread of capture stamps in one observation.
    pub alignment_tolerance: Nanos,
    /// Proprioception history entries per observation (the policy's `nhist`).
    pub history_len: usize,
    /// Stop after this long (`None`: until `stop` is set).
    pub duration: Option<Duration>,
    /// The session is reachable from the network without access control (`--insecure`): the
    /// status line says `security=off`.
    pub insecure: bool,
}

/// What a run did.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct RunReport {
    pub ticks: u64,
    pub held_ticks: u64,
    /// Commands the drivers' link accepted.
    pub commands: u64,
    /// Commands replaced by a newer one before the link could send them (a slow link), or not
    /// handed over at all.
    pub commands_superseded: u64,
    pub publish_errors: u64,
    pub chunks_accepted: u64,
    pub chunks_refused: u64,
    pub policy_steps: u64,
    pub policy_errors: u64,
    /// Why the latest failed policy step failed.
    pub last_policy_error: Option<crate::control::PolicyError>,
    /// Policy attempts that found no observation to step on (an input missing, stale,
    /// misaligned, or a frame without its camera info).
    pub not_ready: u64,
    /// Why the latest of them had none.
    pub last_not_ready: Option<crate::observation::NotReady>,
    /// Colour and depth images received over Zenoh, and how many of them arrived in Zenoh's
    /// shared memory (a driver on this host with it on).
    pub images: u64,
    pub images_in_shared_memory: u64,
    /// How long the policy's steps took (inputs taken to chunk handed over).
    pub policy_step: crate::control::LatencySummary,
    /// How late each control tick started against its schedule (the servo period's jitter: what
    /// other work on the computer costs the control thread).
    pub tick_lateness: crate::control::LatencySummary,
    /// The policy thread's panic message, when it panicked (the arms then held, `policy_crashed`).
    pub policy_crash: Option<String>,
    /// Driver topics that heard a second publisher: key, samples dropped, the foreign GID's first
    /// 8 bytes (hex).
    pub second_publishers: Vec<(String, u64, String)>,
}

/// A change of the loop's state, for the logger thread.
#[derive(Debug, Clone, Copy)]
struct StateChange {
    tick: u64,
    holding: bool,
    reasons: HoldReasons,
}

/// How long a change of reasons within a hold must last to be logged (a held loop's `no_chunk`
/// comes and goes with every policy step; the status line has every tick).
const REASONS_SETTLE: Duration = Duration::from_millis(150);

fn log_state(c: &StateChange) {
    if c.holding {
        let reasons: Vec<&str> = c.reasons.iter().map(|r| r.name()).collect();
        tracing::info!(target: "flowactor::run", "tick {}: hold ({})", c.tick, reasons.join(", "));
    } else {
        tracing::info!(target: "flowactor::run", "tick {}: run", c.tick);
    }
}

/// Logs the state changes the control thread hands over, until the sender is dropped: run to
/// hold and back at once, a change of reasons within a hold once it lasted [`REASONS_SETTLE`].
fn spawn_state_logger(rx: std::sync::mpsc::Receiver<StateChange>) -> std::io::Result<std::thread::JoinHandle<()>> {
    use std::sync::mpsc::RecvTimeoutError;
    std::thread::Builder::new().name("flowactor-run-log".into()).spawn(move || {
        let mut logged: Option<(bool, HoldReasons)> = None;
        let mut pending: Option<StateChange> = None;
        loop {
            let next = match pending {
                Some(_) => rx.recv_timeout(REASONS_SETTLE),
                None => rx.recv().map_err(|_| RecvTimeoutError::Disconnected),
            };
            let settled = match next {
                Ok(c) if logged.is_none_or(|(holding, _)| holding != c.holding) => {
                    pending = None;
                    Some(c)
                }
                Ok(c) => {
                    pending = Some(c);
                    None
                }
                Err(RecvTimeoutError::Timeout) => pending.take(),
                Err(RecvTimeoutError::Disconnected) => {
                    if let Some(c) = pending.take().filter(|c| logged != Some((c.holding, c.reasons))) {
                        log_state(&c);
                    }
                    break;
                }
            };
            if let Some(c) = settled.filter(|c| logged != Some((c.holding, c.reasons))) {
                log_state(&c);
                logged = Some((c.holding, c.reasons));
            }
        }
    })
}

/// How long a second publisher stays on the status after its last sample.
const SECOND_PUBLISHER_SHOWN: Nanos = 1_000_000_000;

/// The loop could not start.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum RobotLoopError {
    #[error(transparent)]
    Zenoh(#[from] ZenohError),
    #[error(transparent)]
    Safety(#[from] SafetyError),
    #[error(transparent)]
    RobotObservation(#[from] ObservationError),
    #[error("the policy thread could not be started: {0}")]
    Spawn(#[from] std::io::Error),
    #[error(transparent)]
    Unrunnable(#[from] Unrunnable),
}

fn unix_ns() -> i64 {
    SystemTime::now().duration_since(UNIX_EPOCH).map_or(0, |d| i64::try_from(d.as_nanos()).unwrap_or(i64::MAX))
}

type JointSlots = Vec<Arc<crate::handoff::Latest<crate::transport::zenoh_io::Received<crate::codecs::JointState>>>>;

/// Moves the newest joint states into the assembler.
fn feed_joints(
    asm: &mut ObservationAssembler,
    joints: &JointSlots,
    arms_cfg: &[flowactor_runtime::config::robot::ArmConfig],
    seen: &mut [u64],
) {
    for (i, slot) in joints.iter().enumerate() {
        if let Some((s, sample)) =
            slot.read_if_newer(seen[i], |r| arm_sample_from_joint_state(&r.message, &arms_cfg[i], r.received))
        {
            seen[i] = s;
            // A malformed joint state is skipped: the previous one ages and trips staleness.
            if let Ok(sample) = sample {
                let _ = asm.push_arm(i, sample);
            }
        }
    }
}

/// The policy thread's feed over Zenoh: newest joint states and colour+depth pairs, each frame
/// with the camera matrix of the newest camera info of its size.
fn zenoh_feed(robot: &RobotConfig, io: &RobotIo, alignment: Nanos, paired: CameraArrivals) -> Feed {
    let arms_cfg = robot.arms.clone();
    let cams_cfg = robot.cameras.clone();
    let joints: JointSlots = io.arms.iter().map(|a| a.joint_states.latest().clone()).collect();
    // Only called without iceoryx2 frames, when every camera has its image subscriptions.
    let cams: Vec<_> = io
        .cameras
        .iter()
        .filter_map(|c| {
            let im = c.images.as_ref()?;
            Some((im.color.latest().clone(), im.depth.latest().clone(), c.info.latest().clone()))
        })
        .collect();
    let mut seen_joints = vec![0u64; joints.len()];
    let mut seen_color = vec![0u64; cams.len()];
    let mut depth_timing = vec![DepthTiming::default(); cams.len()];
    Box::new(move |asm: &mut ObservationAssembler| {
        feed_joints(asm, &joints, &arms_cfg, &mut seen_joints);
        for (i, (color, depth, info)) in cams.iter().enumerate() {
            let index = u16::try_from(i).unwrap_or(u16::MAX);
            let pair = pair_newest(color, depth, seen_color[i], &mut depth_timing[i], alignment, index, &cams_cfg[i]);
            let Some((s, Some(frame))) = pair else { continue };
            seen_color[i] = s;
            if let Ok(mut frame) = frame {
                if let Some(a) = paired.get(i) {
                    a.store(frame.received.max(1), Ordering::Release);
                }
                frame.intrinsics = info
                    .read_if_newer(0, |r| camera_matrix(&r.message, frame.width, frame.height))
                    .and_then(|(_, k)| k);
                let _ = asm.push_frame(frame);
            }
        }
    })
}

/// When each camera's newest frame arrived (bridge time, 0 = none yet), written by the policy
/// thread's iceoryx2 feed, read by the control thread.
type CameraArrivals = Arc<[AtomicU64; MAX_CAMERAS]>;

/// The policy thread's feed with same-host frames: joint states over Zenoh, frames from
/// iceoryx2 (subscribers created on the policy thread, where they stay).
fn iceoryx2_feed(
    robot: &RobotConfig,
    io: &RobotIo,
    clock: Arc<MonotonicClock>,
    arrivals: CameraArrivals,
) -> FeedFactory {
    let arms_cfg = robot.arms.clone();
    let cams_cfg = robot.cameras.clone();
    let joints: JointSlots = io.arms.iter().map(|a| a.joint_states.latest().clone()).collect();
    Box::new(move || {
        let mut subs = Vec::new();
        for c in &cams_cfg {
            subs.push(FrameSubscriber::create(&c.name, "bridge").map_err(|e| e.to_string())?);
        }
        let mut seen_joints = vec![0u64; joints.len()];
        let mut spare: Vec<Option<crate::observation::ReceivedFrame>> = vec![None; subs.len()];
        let feed: LocalFeed = Box::new(move |asm: &mut ObservationAssembler| {
            feed_joints(asm, &joints, &arms_cfg, &mut seen_joints);
            for (i, sub) in subs.iter_mut().enumerate() {
                let now = clock.now();
                if let Ok(Some(mut frame)) = sub.take_newest(|f| f.to_frame(now, spare[i].take())) {
                    // The service is per camera name: its index in this robot file is `i`.
                    frame.camera = u16::try_from(i).unwrap_or(u16::MAX);
                    if let Some(a) = arrivals.get(i) {
                        a.store(now.max(1), Ordering::Release);
                    }
                    spare[i] = asm.push_frame(frame).ok().flatten();
                }
            }
        });
        Ok(feed)
    })
}

/// Runs the robot until `stop` is set (or `settings.duration` passes). The calling thread is the
/// control thread.
pub fn run(
    robot: &RobotConfig,
    session: &zenoh::Session,
    policy: Box<dyn ChunkSource>,
    settings: &RunSettings,
    stop: &AtomicBool,
) -> Result<RunReport, RobotLoopError> {
    check_runnable(robot)?;
    let clock = Arc::new(MonotonicClock::new());
    let keys = Keys::new(&robot.transport, settings.hash);
    let mut io = RobotIo::declare(session, robot, &keys, clock.clone())?;
    io.mark_insecure(settings.insecure);
    // Commands go out from their own thread: a stalled link must not stop the control thread.
    let publishers = io
        .take_command_publishers()
        .ok_or_else(|| RobotLoopError::Spawn(std::io::Error::other("the command publishers were already taken")))?;
    let link = CommandLink::spawn(publishers, clock.clone())?;
    let obs_settings = ObservationSettings::from_robot(robot, settings.alignment_tolerance, settings.history_len);
    let assembler = ObservationAssembler::new(robot, obs_settings)?;
    let mut ctl = Controller::new(robot, ControlSettings::from_robot(robot, settings.execution))?;
    let mailbox = Arc::new(Mailbox::new());
    let worker_settings = WorkerSettings {
        min_period: Duration::from_secs_f64(1.0 / robot.rates.policy_hz),
        poll: Duration::from_millis(2),
    };
    let shm = robot.transport.shared_memory_frames;
    let arrivals: CameraArrivals = Arc::new(std::array::from_fn(|_| AtomicU64::new(0)));
    let factory: FeedFactory = if shm {
        iceoryx2_feed(robot, &io, clock.clone(), arrivals.clone())
    } else {
        let feed = zenoh_feed(robot, &io, settings.alignment_tolerance, arrivals.clone());
        Box::new(move || Ok(feed as LocalFeed))
    };
    let mut worker =
        PolicyWorker::spawn_with(policy, assembler, factory, clock.clone(), mailbox.clone(), worker_settings)?;

    let period = Duration::from_secs_f64(1.0 / robot.rates.control_hz);
    let n_arms = robot.arms.len().min(MAX_ARMS);
    let n_cams = robot.cameras.len().min(MAX_CAMERAS);
    let mut arms: [Option<ArmSample>; MAX_ARMS] = [None; MAX_ARMS];
    let mut cams: [Option<Nanos>; MAX_CAMERAS] = [None; MAX_CAMERAS];
    let mut enable = None;
    let (mut seen_arms, mut seen_cams) = ([0u64; MAX_ARMS], [0u64; MAX_CAMERAS]);
    let mut first_color: [Option<Nanos>; MAX_CAMERAS] = [None; MAX_CAMERAS];
    let stale_camera = crate::clock::ms_to_nanos(robot.safety.stale_camera_ms);
    let mut report = RunReport::default();
    let mut status_errors = 0u64;
    let mut extras = RunStatus { cameras: n_cams, ..RunStatus::default() };
    let mut last_arrival = [0u64; MAX_CAMERAS];
    let (changes, changes_rx) = std::sync::mpsc::sync_channel::<StateChange>(64);
    let logger = spawn_state_logger(changes_rx)?;
    let mut last_state: Option<(bool, HoldReasons)> = None;
    let start = Instant::now();
    let mut next = start;
    let mut last_round = false;
    let lateness = crate::control::LatencyHistogram::default();
    loop {
        lateness.record(Instant::now().saturating_duration_since(next));
        if !last_round && (stop.load(Ordering::Acquire) || settings.duration.is_some_and(|d| start.elapsed() >= d)) {
            // One more tick, holding: the drivers' last goal is where the arms are.
            ctl.shut_down();
            last_round = true;
        }
        let now = clock.now();
        while let Some(chunk) = mailbox.take() {
            let _ = ctl.offer_chunk(chunk, now);
        }
        for (i, a) in io.arms.iter().enumerate().take(n_arms) {
            let arm_cfg = &robot.arms[i];
            if let Some((s, sample)) = a
                .joint_states
                .latest()
                .try_read(seen_arms[i], |r| arm_sample_from_joint_state(&r.message, arm_cfg, r.received))
            {
                seen_arms[i] = s;
                if let Ok(sample) = sample {
                    arms[i] = Some(sample);
                }
            }
        }
        for (i, c) in io.cameras.iter().enumerate().take(n_cams) {
            if shm {
                let t = arrivals[i].load(Ordering::Acquire);
                cams[i] = (t != 0).then_some(t);
                if t != last_arrival[i] {
                    last_arrival[i] = t;
                    extras.frames[i] += 1;
                }
            } else if let Some(im) = &c.images
                && let Some((s, received)) = im.color.latest().try_read(seen_cams[i], |r| r.received)
            {
                seen_cams[i] = s;
                cams[i] = Some(received);
                extras.frames[i] += 1;
            }
        }
        if let Some(e) = io.enable_input() {
            enable = Some(e);
        }
        // Over Zenoh, colour images may keep coming while none pairs with its depth image: that
        // is its own reason, not a stale camera.
        let mut unpaired = 0u8;
        if !shm {
            for (i, c) in cams.iter().enumerate().take(n_cams) {
                let Some(color) = *c else { continue };
                let first = *first_color[i].get_or_insert(color);
                let last_pair = arrivals[i].load(Ordering::Acquire);
                let since = if last_pair == 0 { first } else { last_pair };
                if now.saturating_sub(color) <= stale_camera && now.saturating_sub(since) > stale_camera {
                    unpaired |= 1 << i;
                }
            }
        }
        let inputs = ControlInputs {
            arms: &arms[..n_arms],
            cameras_received: &cams[..n_cams],
            enable,
            publish_busy_since: link.busy_since(),
            // Shown on the status for a second; the controller latches it until a new enable.
            second_publishers: io.second_publishers(now.saturating_sub(SECOND_PUBLISHER_SHOWN)),
            policy_crashed: worker.stats().crashed.load(Ordering::Acquire),
            cameras_unpaired: unpaired,
        };
        let (commands, status) = ctl.tick(now, &inputs);
        let unix = unix_ns();
        for c in &commands {
            link.send(c, unix);
        }
        let state = (status.holding, status.reasons);
        if last_state != Some(state) {
            last_state = Some(state);
            // Dropped when the logger is behind: the status line still says it.
            let _ =
                changes.try_send(StateChange { tick: status.tick, holding: status.holding, reasons: status.reasons });
        }
        extras.policy_step_ns = worker.stats().step_time.last_ns();
        if io.publish_status(&status, &extras, unix).is_err() {
            status_errors += 1;
        }
        report.ticks += 1;
        report.held_ticks += u64::from(status.holding);
        if last_round {
            break;
        }
        next += period;
        let now_i = Instant::now();
        if next > now_i {
            std::thread::sleep(next - now_i);
        } else {
            // Overran: do not try to catch up with a burst of ticks.
            next = now_i;
        }
    }
    worker.stop();
    drop(changes);
    let _ = logger.join();
    // The last tick's hold commands still go out; a link stuck for longer is left behind.
    let stats = link.stats();
    let _ = link.finish(Duration::from_secs(1));
    report.commands = stats.sent;
    report.commands_superseded = stats.superseded + stats.missed;
    report.publish_errors = stats.errors + status_errors;
    let s = ctl.status();
    report.chunks_accepted = s.chunks_accepted;
    report.chunks_refused = s.chunks_refused;
    report.policy_steps = worker.stats().steps.load(Ordering::Relaxed);
    report.policy_step = worker.stats().step_time.summary();
    report.tick_lateness = lateness.summary();
    report.policy_errors = worker.stats().errors.load(Ordering::Relaxed);
    report.last_policy_error =
        worker.stats().last_error.lock().unwrap_or_else(std::sync::PoisonError::into_inner).clone();
    report.not_ready = worker.stats().not_ready.load(Ordering::Relaxed);
    for s in io.cameras.iter().filter_map(|c| c.images.as_ref()).flat_map(|im| [im.color.stats(), im.depth.stats()]) {
        report.images += s.received.load(Ordering::Relaxed);
        report.images_in_shared_memory += s.shared_memory.load(Ordering::Relaxed);
    }
    report.last_not_ready =
        worker.stats().last_not_ready.lock().unwrap_or_else(std::sync::PoisonError::into_inner).clone();
    report.policy_crash = worker.stats().crash.lock().unwrap_or_else(std::sync::PoisonError::into_inner).clone();
    report.second_publishers = io.foreign_publishers();
    // The last tick held: the arms keep their measured position as the goal.
    Ok(report)
}
