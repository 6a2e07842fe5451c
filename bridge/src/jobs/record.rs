//! Recording episodes from the robot's topics into the episode store (docs/DATASET.md).
//!
//! What it is for: what `flowactor record` (and `flowactor run --record`) calls. It subscribes to
//! every configured camera (colour, depth and camera info over Zenoh, or frames over iceoryx2
//! with `transport.shared_memory_frames`) and every arm's joint states, samples the newest of
//! each at a fixed rate on the calling thread (the *sampler*), and hands each timestep to a
//! writer thread that converts it to the store's layout and appends it with
//! [`EpisodeWriter::push`]: one whole chunk per array per frame.
//!
//! Per frame: RGB as (ncam, 3, H, W) from the frame's packed rgb8 (whatever colour encoding the
//! driver published); depth in metres as f16 from `16UC1` millimetres
//! or `32FC1` metres; intrinsics from the newest `CameraInfo` whose size matches the robot file
//! (the robot file's `intrinsics` until one arrives); extrinsics from the robot file, composed
//! with forward kinematics for a wrist camera; joints as the six arm joints and the gripper motor
//! angle (radians); end-effector poses from forward kinematics with the openness from the left
//! finger. A tick is written only when every input is present and none is stale by the robot
//! file's thresholds; such ticks are counted as `waiting`.
//!
//! Teleoperation: when the robot file names each arm's leader (`arms.leader`), the recorder also
//! subscribes to the leaders' joint states and stores, per frame, the command the followers were
//! given ([`crate::teleop`]): `gripper_command` the mapped openness, `ee_command` the followers'
//! forward kinematics of the leader's joints with that openness. Without leaders both are NaN
//! (unknown) and the report says so: a policy trained on such a store learns the measured poses.
//!
//! An existing store at the output path gets the episode appended after its last one
//! ([`EpisodeWriter::create_or_append`]): one store per task, one `record` per demonstration.
//!
//! Durability: [`RecordProgress::flushed`] counts frames whose every chunk and `.zarray` is on
//! disk; a process killed after that keeps them (the unfinished episode's frames stay in the
//! arrays and are reported by `EpisodeStore::unfinished_frames`). A clean stop (the stop flag, a
//! frame or time limit) drains the queue and closes the episode.
//!
//! What it must never do: block a Zenoh callback or the sampler on disk (the queue between
//! sampler and writer is bounded; a full queue drops the timestep and counts it), publish
//! anything, or write a frame whose images do not match the robot file.

use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc::{Receiver, TrySendError};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use flowactor_runtime::config::robot::RobotConfig;
use flowactor_runtime::episode::{EpisodeError, EpisodeWriter};

use crate::clock::{Clock, MonotonicClock};
use crate::codecs::{CameraInfo, Image, JointState, TypeHashMode};
use crate::store_layout::{LayoutError, layout};
use crate::timestep::{SampleError, Sampler, StepWriter, Timestep};
use crate::transport::frames::{FrameError, FrameSubscriber};
use crate::transport::zenoh_io::{Keys, LatestSubscriber, ZenohError};

/// What to record and for how long.
#[derive(Debug, Clone, PartialEq)]
pub struct RecordSettings {
    /// The store to create, or to append the episode to.
    pub out: PathBuf,
    pub instruction: String,
    /// Timesteps per second (the layout's `fps`).
    pub rate_hz: f64,
    /// Stop after this many frames were handed to the writer.
    pub max_frames: Option<u64>,
    /// Stop after this long.
    pub max_duration: Option<Duration>,
    /// Type-hash mode for keys (subscriptions accept any hash; kept for symmetry with `run`).
    pub hash: TypeHashMode,
    /// Timesteps the writer may lag behind before the sampler drops them.
    pub queue: usize,
    /// Record the leaders' commands when the robot file names leader arms (a teleoperated
    /// demonstration: every frame then waits for the leaders' joint states too). False records
    /// the followers alone, commands NaN (`run --record`, where the policy commands).
    pub leaders: bool,
}

/// Counters, reported to the progress callback after every tick.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct RecordProgress {
    /// Timesteps handed to the writer.
    pub sampled: u64,
    /// Frames on disk (chunks and lengths written and synced).
    pub flushed: u64,
    /// Timesteps dropped because the writer's queue was full.
    pub dropped: u64,
    /// Ticks skipped because an input was missing or stale.
    pub waiting: u64,
    /// Camera frames skipped because they did not match the robot file (size, encoding):
    /// the camera then ages like a missing one.
    pub bad_frames: u64,
}

/// What a recording did.
#[derive(Debug, Clone, PartialEq)]
pub struct RecordReport {
    pub out: PathBuf,
    pub progress: RecordProgress,
    /// Whether the episode was closed (false when no frame was recorded).
    pub episode_closed: bool,
    pub elapsed: Duration,
    /// Why the newest skipped camera frame was skipped.
    pub last_bad_frame: Option<String>,
    /// The leaders' commands were recorded (`ee_command`, `gripper_command`); false: NaN.
    pub commands: bool,
    /// The input the last waiting tick waited for (its topic), when one did.
    pub last_waited_for: Option<String>,
}

/// A recording that could not start or could not continue.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum RecordError {
    #[error(transparent)]
    Zenoh(#[from] ZenohError),
    #[error(transparent)]
    Frames(#[from] FrameError),
    #[error("recording to {}: {source}", .out.display())]
    Episode {
        out: PathBuf,
        #[source]
        source: EpisodeError,
    },
    #[error(transparent)]
    Sample(#[from] SampleError),
    #[error(transparent)]
    Layout(#[from] LayoutError),
    #[error("record settings: `{field}`: {reason}")]
    Settings { field: &'static str, reason: String },
    #[error("the writer thread could not be started: {0}")]
    Spawn(#[from] std::io::Error),
    #[error("the writer thread stopped: {0}")]
    Writer(String),
}

/// One camera's subscriptions.
enum CameraSource {
    Zenoh { color: LatestSubscriber<Image>, depth: LatestSubscriber<Image>, seen: (u64, u64) },
    Iceoryx2(Box<FrameSubscriber>),
}

struct CameraInput {
    source: CameraSource,
    info: LatestSubscriber<CameraInfo>,
    info_seen: u64,
}

/// Records one episode until `stop` is set or a limit is reached. The calling thread samples;
/// `progress` is called after every tick.
pub fn record(
    robot: &RobotConfig,
    session: &zenoh::Session,
    settings: &RecordSettings,
    stop: &AtomicBool,
    progress: &mut dyn FnMut(&RecordProgress),
) -> Result<RecordReport, RecordError> {
    if !(settings.rate_hz.is_finite() && settings.rate_hz > 0.0) {
        return Err(RecordError::Settings {
            field: "rate",
            reason: format!("must be positive, got {}", settings.rate_hz),
        });
    }
    if settings.queue == 0 {
        return Err(RecordError::Settings { field: "queue", reason: "must be at least 1".into() });
    }
    let layout = layout(robot, settings.rate_hz)?;
    let clock: Arc<dyn Clock> = Arc::new(MonotonicClock::new());
    let keys = Keys::new(&robot.transport, settings.hash);
    let mut arms = robot
        .arms
        .iter()
        .map(|a| {
            Ok((LatestSubscriber::<JointState>::declare(session, &keys, &a.topics.joint_states, clock.clone())?, 0u64))
        })
        .collect::<Result<Vec<_>, ZenohError>>()?;
    // The robot file names every arm's leader or none (checked when it loads).
    let teleoperated = crate::teleop::teleoperated(robot, settings.leaders);
    let mut leaders = robot
        .arms
        .iter()
        .filter_map(|a| a.leader.as_ref())
        .filter(|_| teleoperated)
        .map(|l| Ok((LatestSubscriber::<JointState>::declare(session, &keys, &l.joint_states, clock.clone())?, 0u64)))
        .collect::<Result<Vec<_>, ZenohError>>()?;
    let mut sampler = Sampler::new(robot, teleoperated)?;
    let mut cameras = Vec::with_capacity(robot.cameras.len());
    for c in &robot.cameras {
        let source = if robot.transport.shared_memory_frames {
            CameraSource::Iceoryx2(Box::new(FrameSubscriber::create(&c.name, "recorder")?))
        } else {
            CameraSource::Zenoh {
                color: LatestSubscriber::declare(session, &keys, &c.topics.color, clock.clone())?,
                depth: LatestSubscriber::declare(session, &keys, &c.topics.depth, clock.clone())?,
                seen: (0, 0),
            }
        };
        cameras.push(CameraInput {
            source,
            info: LatestSubscriber::declare(session, &keys, &c.topics.info, clock.clone())?,
            info_seen: 0,
        });
    }

    let mut writer = EpisodeWriter::create_or_append(&settings.out, layout)
        .map_err(|source| RecordError::Episode { out: settings.out.clone(), source })?;
    writer
        .begin_episode(&settings.instruction)
        .map_err(|source| RecordError::Episode { out: settings.out.clone(), source })?;
    let flushed = Arc::new(AtomicU64::new(0));
    let (tx, rx) = std::sync::mpsc::sync_channel::<Timestep>(settings.queue);
    let writer_thread = spawn_writer(writer, rx, flushed.clone(), settings.out.clone())?;

    let period = Duration::from_secs_f64(1.0 / settings.rate_hz);
    let mut p = RecordProgress::default();
    let mut waited_for = None;
    let start = Instant::now();
    let mut next = start;
    let mut writer_gone = false;
    loop {
        if stop.load(Ordering::Acquire)
            || settings.max_duration.is_some_and(|d| start.elapsed() >= d)
            || settings.max_frames.is_some_and(|n| p.sampled >= n)
        {
            break;
        }
        let now = clock.now();
        for (i, (sub, seen)) in arms.iter_mut().enumerate() {
            if let Some((s, ())) = sub.latest().read_if_newer(*seen, |r| sampler.joint_state(i, &r.message, r.received))
            {
                *seen = s;
            }
        }
        for (i, (sub, seen)) in leaders.iter_mut().enumerate() {
            if let Some((s, ())) =
                sub.latest().read_if_newer(*seen, |r| sampler.leader_state(i, &r.message, r.received))
            {
                *seen = s;
            }
        }
        for (i, cam) in cameras.iter_mut().enumerate() {
            match &mut cam.source {
                CameraSource::Zenoh { color, depth, seen } => {
                    if let Some((s, c)) = color.latest().read_if_newer(seen.0, |r| (r.message.clone(), r.received)) {
                        seen.0 = s;
                        sampler.color(i, c.0, c.1);
                    }
                    if let Some((s, d)) = depth.latest().read_if_newer(seen.1, |r| (r.message.clone(), r.received)) {
                        seen.1 = s;
                        sampler.depth(i, d.0, d.1);
                    }
                }
                CameraSource::Iceoryx2(sub) => {
                    if let Some(f) = sub.take_newest(|f| f.to_frame(now, None))? {
                        sampler.frame(i, f);
                    }
                }
            }
            if let Some((s, ())) = cam.info.latest().read_if_newer(cam.info_seen, |r| sampler.info(i, &r.message)) {
                cam.info_seen = s;
            }
        }
        p.bad_frames = sampler.bad_frames();
        match sampler.take(now)? {
            Ok(step) => match tx.try_send(step) {
                Ok(()) => p.sampled += 1,
                Err(TrySendError::Full(_)) => p.dropped += 1,
                Err(TrySendError::Disconnected(_)) => {
                    writer_gone = true;
                    break;
                }
            },
            Err(w) => {
                p.waiting += 1;
                waited_for = Some(w);
            }
        }
        p.flushed = flushed.load(Ordering::Acquire);
        progress(&p);
        next += period;
        let now_i = Instant::now();
        if next > now_i {
            std::thread::sleep(next - now_i);
        } else {
            next = now_i;
        }
    }
    drop(tx);
    let outcome = writer_thread.join().map_err(|_| RecordError::Writer("it panicked".into()))?;
    p.flushed = flushed.load(Ordering::Acquire);
    progress(&p);
    let closed = outcome?;
    if writer_gone {
        return Err(RecordError::Writer("it closed its queue without an error".into()));
    }
    Ok(RecordReport {
        out: settings.out.clone(),
        progress: p,
        episode_closed: closed,
        elapsed: start.elapsed(),
        last_bad_frame: sampler.last_bad_frame(),
        commands: teleoperated,
        last_waited_for: waited_for.map(|w| w.describe(robot)),
    })
}

/// Converts and appends timesteps until the sampler hangs up; then closes the episode. Returns
/// whether an episode was closed.
fn spawn_writer(
    mut writer: EpisodeWriter,
    rx: Receiver<Timestep>,
    flushed: Arc<AtomicU64>,
    out: PathBuf,
) -> Result<JoinHandle<Result<bool, RecordError>>, RecordError> {
    let err = move |source| RecordError::Episode { out: out.clone(), source };
    Ok(std::thread::Builder::new().name("flowactor-recorder".into()).spawn(move || {
        // A store appended to holds earlier recordings' frames: count this one's.
        let before = writer.frames();
        let mut rows = StepWriter::new(&writer);
        for step in rx {
            if let Err(e) = rows.write(&mut writer, &step) {
                // Disk full, a read-only folder: the frames already on disk are kept as a
                // finished episode when the close can still be written.
                let kept = writer.frames() - before;
                let closed = kept > 0 && writer.end_episode().is_ok();
                return Err(RecordError::Writer(format!(
                    "{}; {kept} frames were on disk before it, {}",
                    err(e),
                    if closed { "kept as a finished episode" } else { "and the episode could not be closed" }
                )));
            }
            flushed.store(writer.frames() - before, Ordering::Release);
        }
        if writer.frames() == before {
            return Ok(false);
        }
        writer.end_episode().map_err(&err)?;
        Ok(true)
    })?)
}
