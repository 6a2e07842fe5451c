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
use flowactor_runtime::episode::{EpisodeError, EpisodeFrame, EpisodeWriter};
use half::f16;
use nalgebra::Matrix4;

use crate::clock::{Clock, MonotonicClock, Nanos, ms_to_nanos};
use crate::codecs::{CameraInfo, Image, JointState, TypeHashMode};
use crate::kinematics::{ArmKinematics, KinematicsError};
use crate::observation::{ArmSample, ReceivedFrame, arm_sample_from_joint_state};
use crate::store_layout::{JOINTS_PER_ARM, LayoutError, ee_row, hwc_to_chw, layout};
use crate::teleop::{LeaderCommand, follower_command};
use crate::transport::frames::{FrameError, FrameSubscriber};
use crate::transport::robot_io::{ImageError, frame_from_images, stamp_ns};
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
    Kinematics(#[from] KinematicsError),
    #[error("robot file: {field}: {reason}")]
    Robot { field: String, reason: String },
    #[error(transparent)]
    Layout(#[from] LayoutError),
    #[error("record settings: `{field}`: {reason}")]
    Settings { field: &'static str, reason: String },
    #[error("the writer thread could not be started: {0}")]
    Spawn(#[from] std::io::Error),
    #[error("the writer thread stopped: {0}")]
    Writer(String),
}

/// One timestep as the sampler took it; the writer converts it.
struct Timestep {
    frames: Vec<ReceivedFrame>,
    intrinsics: Vec<f32>,
    extrinsics: Vec<f32>,
    joints: Vec<f32>,
    ee_pose: Vec<f32>,
    gripper_command: Vec<f32>,
    ee_command: Vec<f32>,
}

/// A received image and when it arrived.
type Arrived = Option<(Image, Nanos)>;

/// One camera's Zenoh subscriptions and newest images.
struct ZenohCamera {
    color: LatestSubscriber<Image>,
    depth: LatestSubscriber<Image>,
    /// Sequence numbers of the colour and depth slots last read.
    seen: (u64, u64),
    color_newest: Arrived,
    /// The colour and depth images before the newest: one stream's image of a capture can
    /// arrive before the other's, and then the other's newest pairs with this one's previous.
    color_previous: Arrived,
    depth_newest: Arrived,
    depth_previous: Arrived,
}

/// Where each camera's frames come from.
enum CameraSource {
    Zenoh(Box<ZenohCamera>),
    Iceoryx2(Box<FrameSubscriber>),
}

/// The sampler's view of one camera.
struct CameraInput {
    source: CameraSource,
    info: LatestSubscriber<CameraInfo>,
    info_seen: u64,
    k: [f32; 9],
    newest: Option<ReceivedFrame>,
    /// Arm index for a wrist camera.
    mount_arm: Option<usize>,
    camera_to_mount: Matrix4<f64>,
    /// Frames skipped as not matching the robot file, and why the newest was.
    bad: u64,
    last_bad: Option<String>,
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
    let kinematics = robot.arms.iter().map(|a| ArmKinematics::new(a, &robot.safety)).collect::<Result<Vec<_>, _>>()?;
    let mut arms = robot
        .arms
        .iter()
        .map(|a| {
            Ok((LatestSubscriber::<JointState>::declare(session, &keys, &a.topics.joint_states, clock.clone())?, 0u64))
        })
        .collect::<Result<Vec<_>, ZenohError>>()?;
    // The robot file names every arm's leader or none (checked when it loads).
    let mut leaders = robot
        .arms
        .iter()
        .filter_map(|a| a.leader.as_ref())
        .map(|l| Ok((LatestSubscriber::<JointState>::declare(session, &keys, &l.joint_states, clock.clone())?, 0u64)))
        .collect::<Result<Vec<_>, ZenohError>>()?;
    let teleoperated = settings.leaders && !leaders.is_empty() && leaders.len() == robot.arms.len();
    if !teleoperated {
        leaders.clear();
    }
    let mut cameras = Vec::with_capacity(robot.cameras.len());
    for c in &robot.cameras {
        let source = if robot.transport.shared_memory_frames {
            CameraSource::Iceoryx2(Box::new(FrameSubscriber::create(&c.name, "recorder")?))
        } else {
            CameraSource::Zenoh(Box::new(ZenohCamera {
                color: LatestSubscriber::declare(session, &keys, &c.topics.color, clock.clone())?,
                depth: LatestSubscriber::declare(session, &keys, &c.topics.depth, clock.clone())?,
                seen: (0, 0),
                color_newest: None,
                color_previous: None,
                depth_newest: None,
                depth_previous: None,
            }))
        };
        let mount_arm = if c.mount == "world" {
            None
        } else {
            Some(robot.arms.iter().position(|a| a.name == c.mount).ok_or_else(|| RecordError::Robot {
                field: format!("cameras.{}.mount", c.name),
                reason: format!("`{}` is neither `world` nor an arm", c.mount),
            })?)
        };
        let k = c.k();
        cameras.push(CameraInput {
            source,
            info: LatestSubscriber::declare(session, &keys, &c.topics.info, clock.clone())?,
            info_seen: 0,
            k: std::array::from_fn(|i| k[(i / 3, i % 3)]),
            newest: None,
            mount_arm,
            camera_to_mount: c.camera_to_mount.matrix(),
            bad: 0,
            last_bad: None,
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

    let stale_camera = ms_to_nanos(robot.safety.stale_camera_ms);
    let stale_joints = ms_to_nanos(robot.safety.stale_joint_state_ms);
    let period = Duration::from_secs_f64(1.0 / settings.rate_hz);
    let mut p = RecordProgress::default();
    let mut samples: Vec<Option<ArmSample>> = vec![None; robot.arms.len()];
    let mut commands: Vec<Option<LeaderCommand>> = vec![None; if teleoperated { robot.arms.len() } else { 0 }];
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
            if let Some((s, sample)) = sub
                .latest()
                .read_if_newer(*seen, |r| arm_sample_from_joint_state(&r.message, &robot.arms[i], r.received))
            {
                *seen = s;
                // A malformed joint state is skipped: the previous one ages and trips staleness.
                if let Ok(sample) = sample {
                    samples[i] = Some(sample);
                }
            }
        }
        for (i, (sub, seen)) in leaders.iter_mut().enumerate() {
            if let Some((s, command)) =
                sub.latest().read_if_newer(*seen, |r| follower_command(&r.message, &robot.arms[i], r.received))
            {
                *seen = s;
                // Like a follower's: a malformed leader state ages and trips staleness.
                if let Ok(c) = command {
                    commands[i] = Some(c);
                }
            }
        }
        for (i, cam) in cameras.iter_mut().enumerate() {
            update_camera(i, cam, robot, now)?;
        }
        p.bad_frames = cameras.iter().map(|c| c.bad).sum();
        let arms_ready = samples.iter().all(|s| s.is_some_and(|s| now.saturating_sub(s.received) <= stale_joints))
            && commands.iter().all(|c| c.is_some_and(|c| now.saturating_sub(c.received) <= stale_joints));
        let cams_ready =
            cameras.iter().all(|c| c.newest.as_ref().is_some_and(|f| now.saturating_sub(f.received) <= stale_camera));
        if arms_ready && cams_ready {
            let step = timestep(&cameras, &samples, &commands, &kinematics)?;
            match tx.try_send(step) {
                Ok(()) => p.sampled += 1,
                Err(TrySendError::Full(_)) => p.dropped += 1,
                Err(TrySendError::Disconnected(_)) => {
                    writer_gone = true;
                    break;
                }
            }
        } else {
            p.waiting += 1;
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
    let last_bad_frame = cameras.iter().rev().find_map(|c| c.last_bad.clone());
    Ok(RecordReport {
        out: settings.out.clone(),
        progress: p,
        episode_closed: closed,
        elapsed: start.elapsed(),
        last_bad_frame,
        commands: teleoperated,
    })
}

impl CameraInput {
    /// Counts a frame that does not match the robot file, keeping why.
    fn skip(&mut self, why: String) {
        self.bad += 1;
        self.last_bad = Some(why);
    }
}

/// Takes camera `i`'s newest colour/depth pair (or iceoryx2 frame) and camera info.
fn update_camera(i: usize, cam: &mut CameraInput, robot: &RobotConfig, now: Nanos) -> Result<(), RecordError> {
    let cfg = &robot.cameras[i];
    let index = u16::try_from(i).unwrap_or(u16::MAX);
    match &mut cam.source {
        CameraSource::Zenoh(z) => {
            let mut fresh = false;
            if let Some((s, c)) = z.color.latest().read_if_newer(z.seen.0, |r| (r.message.clone(), r.received)) {
                z.seen.0 = s;
                z.color_previous = z.color_newest.replace(c);
                fresh = true;
            }
            if let Some((s, d)) = z.depth.latest().read_if_newer(z.seen.1, |r| (r.message.clone(), r.received)) {
                z.seen.1 = s;
                z.depth_previous = z.depth_newest.replace(d);
                fresh = true;
            }
            // Of the two newest colour and the two newest depth images, the pair captured
            // closest together (the newer on a tie): colour and depth of one capture, not of two.
            let mut pair = None;
            for c in [&z.color_newest, &z.color_previous].into_iter().flatten() {
                for d in [&z.depth_newest, &z.depth_previous].into_iter().flatten() {
                    let gap = stamp_ns(&c.0.header).abs_diff(stamp_ns(&d.0.header));
                    if pair.is_none_or(|(g, _, _)| gap < g) {
                        pair = Some((gap, c, d));
                    }
                }
            }
            // Only a pair of one capture: the same stamp, or closer than half the colour stream's
            // period (then no other depth image can be closer). A colour image whose depth image
            // has not come yet waits for it rather than pair with the previous capture's.
            let colour_period = match (&z.color_newest, &z.color_previous) {
                (Some(n), Some(p)) => Some(stamp_ns(&n.0.header).abs_diff(stamp_ns(&p.0.header))),
                _ => None,
            };
            let same_capture = |gap: u64| gap == 0 || colour_period.is_some_and(|t| 2 * gap <= t);
            if fresh
                && let Some((gap, (c, rc), (d, rd))) = pair
                && same_capture(gap)
            {
                match frame_from_images(index, cfg, c, d, (*rc).min(*rd)) {
                    // The store keeps frames at the robot file's size, which its intrinsics are for.
                    Ok(f) if (f.width, f.height) != (cfg.width, cfg.height) => cam.skip(format!(
                        "cameras.{}: the driver publishes {}x{} images, the robot file says {}x{} (set width, \
                         height and intrinsics to what the camera publishes)",
                        cfg.name, f.width, f.height, cfg.width, cfg.height
                    )),
                    Ok(f) => cam.newest = Some(f),
                    // One mismatching image is skipped (and counted): the camera ages, the
                    // episode goes on and keeps every frame it has.
                    Err(ImageError { camera, what, reason }) => {
                        cam.skip(format!("cameras.{camera}: {what} image does not match the robot file: {reason}"))
                    }
                }
            }
        }
        CameraSource::Iceoryx2(sub) => {
            if let Some(mut f) = sub.take_newest(|f| f.to_frame(now, None))? {
                // The writer converts either depth encoding; the size must be the robot file's.
                if (f.width, f.height) != (cfg.width, cfg.height) {
                    cam.skip(format!(
                        "cameras.{}: iceoryx2 frame {}x{} does not match the robot file's {}x{}",
                        cfg.name, f.width, f.height, cfg.width, cfg.height
                    ));
                } else {
                    f.camera = index;
                    cam.newest = Some(f);
                }
            }
        }
    }
    if let Some((s, k)) = cam.info.latest().read_if_newer(cam.info_seen, |r| {
        (r.message.width == cfg.width && r.message.height == cfg.height && r.message.k.iter().all(|x| x.is_finite()))
            .then_some(r.message.k)
    }) {
        cam.info_seen = s;
        if let Some(k) = k {
            cam.k = k.map(|x| x as f32);
        }
    }
    Ok(())
}

/// One timestep's rows; `commands` is empty without leaders (the commands are then NaN).
fn timestep(
    cameras: &[CameraInput],
    samples: &[Option<ArmSample>],
    commands: &[Option<LeaderCommand>],
    kinematics: &[ArmKinematics],
) -> Result<Timestep, RecordError> {
    let mut poses = Vec::with_capacity(samples.len());
    let mut joints = Vec::with_capacity(samples.len() * JOINTS_PER_ARM);
    let mut ee_pose = Vec::with_capacity(samples.len() * 8);
    let mut gripper_command = vec![f32::NAN; samples.len()];
    let mut ee_command = vec![f32::NAN; samples.len() * 8];
    // The caller checked every leader is present when there are leaders.
    for (i, (c, k)) in commands.iter().zip(kinematics).enumerate() {
        let Some(c) = c else { continue };
        gripper_command[i] = c.openness as f32;
        let mut row = Vec::with_capacity(8);
        ee_row(&k.forward(&c.joints), c.openness, &mut row)?;
        ee_command[i * 8..i * 8 + 8].copy_from_slice(&row);
    }
    for (s, k) in samples.iter().zip(kinematics) {
        // The caller checked every arm is present.
        let Some(s) = s else { continue };
        let pose = k.forward(&s.joints);
        joints.extend(s.joints.iter().map(|&x| x as f32));
        joints.push(s.gripper_joint as f32);
        ee_row(&pose, s.gripper_openness, &mut ee_pose)?;
        poses.push(pose);
    }
    let mut frames = Vec::with_capacity(cameras.len());
    let mut intrinsics = Vec::with_capacity(cameras.len() * 9);
    let mut extrinsics = Vec::with_capacity(cameras.len() * 16);
    for c in cameras {
        let Some(f) = &c.newest else { continue };
        frames.push(f.clone());
        intrinsics.extend(c.k);
        let e = match c.mount_arm.and_then(|a| poses.get(a)) {
            Some(tool) => tool * c.camera_to_mount,
            None => c.camera_to_mount,
        };
        // Row-major, as the store's (4, 4) arrays.
        extrinsics.extend((0..16).map(|i| e[(i / 4, i % 4)] as f32));
    }
    Ok(Timestep { frames, intrinsics, extrinsics, joints, ee_pose, gripper_command, ee_command })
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
        let l = writer.layout().clone();
        let pixels = l.image_size[0] * l.image_size[1];
        let mut rgb = vec![0u8; l.cameras.len() * 3 * pixels];
        let mut depth = vec![f16::ZERO; l.cameras.len() * pixels];
        for step in rx {
            for (c, f) in step.frames.iter().enumerate() {
                hwc_to_chw(&f.rgb, &mut rgb[c * 3 * pixels..(c + 1) * 3 * pixels]);
                f.depth.to_f16_metres(&mut depth[c * pixels..(c + 1) * pixels]);
            }
            let frame = EpisodeFrame {
                rgb: &rgb,
                depth: &depth,
                intrinsics: &step.intrinsics,
                extrinsics: &step.extrinsics,
                joints: &step.joints,
                ee_pose: &step.ee_pose,
                gripper_command: &step.gripper_command,
                ee_command: &step.ee_command,
            };
            if let Err(e) = writer.push(&frame) {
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
