//! Replaying a recorded episode as a stand-in for the ALOHA drivers.
//!
//! What it is for: what `flowactor replay` calls. It reads an episode of the store
//! (docs/DATASET.md) and publishes it on the robot file's topics exactly as the drivers do
//! (docs/PROTOCOL.md): per frame and camera a colour `Image` (rgb8), a depth `Image` in the
//! camera's configured encoding (`16UC1` millimetres or `32FC1` metres) and a `CameraInfo` with
//! the recorded intrinsics, then per arm a `JointState` (six arm joints, `gripper`, `left_finger`,
//! `right_finger`, positions only). With `transport.shared_memory_frames` the images go out as
//! iceoryx2 frames instead (joint states stay on Zenoh). Every message of a frame carries the
//! same stamp: the wall-clock time it is published, so a bridge downstream sees fresh, aligned
//! inputs. Timing: frame `t` at `t / fps` after the start (the recorder samples at a fixed rate,
//! so this is the recorded timing), or back to back with `as_fast_as_possible`.
//!
//! Recorded depth is f16 metres: replayed `16UC1` is `round(1000 d)` millimetres and `32FC1` the
//! f16 value widened, so a replay of a recording reproduces the recorded depth up to f16
//! rounding. The finger position is rebuilt from the openness with the robot file's gripper
//! constants (the inverse of the recorder's normalisation).
//!
//! What it must never do: publish commands (only what drivers publish), drop a frame on a full
//! transmit queue (every publisher blocks: a replay is a data source, it must be complete), or
//! publish an image whose size differs from the robot file.

use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use flowactor_runtime::config::robot::{DepthEncoding, RobotConfig};
use flowactor_runtime::episode::{EpisodeError, EpisodeStore};

use crate::codecs::{CameraInfo, Header, Image, JointState, Time, TypeHashMode};
use crate::store_layout::JOINTS_PER_ARM;
use crate::transport::frames::{FrameData, FrameError, FramePublisher};
use crate::transport::zenoh_io::{Delivery, Keys, RosPublisher, ZenohError};

/// What to replay and how fast.
#[derive(Debug, Clone, PartialEq)]
pub struct ReplaySettings {
    pub store: PathBuf,
    /// Episode index; `None` replays the last finished one.
    pub episode: Option<usize>,
    /// Publish frames back to back instead of at the recorded rate.
    pub as_fast_as_possible: bool,
    /// Times to play the episode (at least 1).
    pub repeat: u32,
    /// Type-hash mode of the keys published on.
    pub hash: TypeHashMode,
    /// Wait at most this long for every topic to have a subscriber before the first frame.
    pub wait_for_subscribers: Duration,
    /// Replay into a robot file that is not a simulator's (`simulated = true`): its joint
    /// states and images would reach whatever listens on the real robot's topics.
    pub to_real_robot: bool,
}

/// Counters, reported after every frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct ReplayProgress {
    pub frames: u64,
    /// Frames of the whole replay (episode length times `repeat`).
    pub total: u64,
}

/// What a replay did.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ReplayReport {
    pub frames: u64,
    pub episode: usize,
    /// Whether every topic had a subscriber before the first frame.
    pub subscribers_matched: bool,
    pub elapsed: Duration,
}

/// A replay that could not start or continue.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum ReplayError {
    #[error(transparent)]
    Episode(#[from] EpisodeError),
    #[error(transparent)]
    Zenoh(#[from] ZenohError),
    #[error(transparent)]
    Frames(#[from] FrameError),
    #[error("{}: {reason}", .store.display())]
    Mismatch { store: PathBuf, reason: String },
    #[error(
        "robot `{robot}` is not a simulator (its file does not say `simulated = true`): a replay publishes its joint states and images, and a bridge on that robot would take them for the drivers' (it holds with `second_publisher` when it hears two). Replay into a simulator's file, or pass --to-real-robot if no bridge or driver is on that network"
    )]
    RealRobot { robot: String },
}

/// A replay publishes joint states and images as the drivers do: refused into a robot file that is
/// not a simulator's unless `to_real_robot` (a bridge there would take it for its drivers).
pub fn check_target(robot: &RobotConfig, to_real_robot: bool) -> Result<(), ReplayError> {
    if robot.simulated || to_real_robot { Ok(()) } else { Err(ReplayError::RealRobot { robot: robot.name.clone() }) }
}

fn unix_ns() -> u64 {
    SystemTime::now().duration_since(UNIX_EPOCH).map_or(0, |d| u64::try_from(d.as_nanos()).unwrap_or(u64::MAX))
}

fn stamp(t: u64) -> Time {
    Time { sec: i32::try_from(t / 1_000_000_000).unwrap_or(i32::MAX), nanosec: (t % 1_000_000_000) as u32 }
}

struct CameraOut {
    /// Index of the camera in the store's camera axis.
    store_index: usize,
    color: RosPublisher<Image>,
    depth: RosPublisher<Image>,
    info: RosPublisher<CameraInfo>,
    frames: Option<FramePublisher>,
    color_msg: Image,
    depth_msg: Image,
    info_msg: CameraInfo,
    encoding: DepthEncoding,
}

/// Publishes episode `settings.episode` of `settings.store` on `robot`'s driver topics.
pub fn replay(
    robot: &RobotConfig,
    session: &zenoh::Session,
    settings: &ReplaySettings,
    stop: &AtomicBool,
    progress: &mut dyn FnMut(&ReplayProgress),
) -> Result<ReplayReport, ReplayError> {
    check_target(robot, settings.to_real_robot)?;
    let store = EpisodeStore::open(&settings.store)?;
    let mismatch = |reason: String| ReplayError::Mismatch { store: settings.store.clone(), reason };
    let l = store.layout().clone();
    let episodes = store.episodes();
    let episode = match settings.episode {
        Some(e) if e < episodes.len() => e,
        Some(e) => return Err(mismatch(format!("episode {e} does not exist ({} finished episodes)", episodes.len()))),
        None => episodes.len().checked_sub(1).ok_or_else(|| mismatch("the store has no finished episode".into()))?,
    };
    let range = episodes[episode].clone();
    if l.nhand != robot.arms.len() || l.joints_per_arm != JOINTS_PER_ARM {
        return Err(mismatch(format!(
            "{} arms with {} joints each, the robot file has {} arms with {JOINTS_PER_ARM}",
            l.nhand,
            l.joints_per_arm,
            robot.arms.len()
        )));
    }
    let [h, w] = l.image_size;
    let pixels = h * w;
    let keys = Keys::new(&robot.transport, settings.hash);
    let shm = robot.transport.shared_memory_frames;
    let mut entity = 100u32;
    let mut next = || {
        entity += 1;
        entity
    };
    let mut cams = Vec::new();
    for (ci, c) in robot.cameras.iter().enumerate() {
        let store_index = l.cameras.iter().position(|n| n == &c.name).ok_or_else(|| {
            mismatch(format!("camera `{}` of the robot file is not in the store ({:?})", c.name, l.cameras))
        })?;
        if (c.height as usize, c.width as usize) != (h, w) {
            return Err(mismatch(format!(
                "camera `{}` is {}x{} in the robot file, {w}x{h} in the store",
                c.name, c.width, c.height
            )));
        }
        let bpp = match c.depth.encoding {
            DepthEncoding::U16Millimetres => 2,
            DepthEncoding::F32Metres => 4,
        };
        let header = Header { stamp: Time::default(), frame_id: format!("{}_color_optical_frame", c.name) };
        cams.push(CameraOut {
            store_index,
            color: RosPublisher::declare(session, &keys, &c.topics.color, next(), Delivery::Block)?,
            depth: RosPublisher::declare(session, &keys, &c.topics.depth, next(), Delivery::Block)?,
            info: RosPublisher::declare(session, &keys, &c.topics.info, next(), Delivery::Block)?,
            frames: if shm {
                Some(FramePublisher::create(&c.name, u32::try_from(ci).unwrap_or(u32::MAX), c.width, c.height)?)
            } else {
                None
            },
            color_msg: Image {
                header: header.clone(),
                height: h as u32,
                width: w as u32,
                encoding: "rgb8".into(),
                is_bigendian: 0,
                step: (w * 3) as u32,
                data: vec![0; pixels * 3],
            },
            depth_msg: Image {
                header: header.clone(),
                height: h as u32,
                width: w as u32,
                encoding: if bpp == 2 { "16UC1".into() } else { "32FC1".into() },
                is_bigendian: 0,
                step: (w * bpp) as u32,
                data: vec![0; pixels * bpp],
            },
            info_msg: CameraInfo {
                header,
                height: h as u32,
                width: w as u32,
                distortion_model: "plumb_bob".into(),
                d: vec![0.0; 5],
                r: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
                ..CameraInfo::default()
            },
            encoding: c.depth.encoding,
        });
    }
    let mut joint_pubs = Vec::new();
    let mut joint_msgs = Vec::new();
    for a in &robot.arms {
        joint_pubs.push(RosPublisher::<JointState>::declare(
            session,
            &keys,
            &a.topics.joint_states,
            next(),
            Delivery::Block,
        )?);
        let name =
            a.joints.iter().map(|j| j.name.clone()).chain(["gripper", "left_finger", "right_finger"].map(String::from));
        joint_msgs.push(JointState {
            name: name.collect(),
            position: vec![0.0; JOINTS_PER_ARM + 2],
            ..JointState::default()
        });
    }

    // Discovery: the first samples of a fresh publisher are lost until its subscribers match.
    let deadline = Instant::now() + settings.wait_for_subscribers;
    let matched = loop {
        let all = joint_pubs.iter().all(RosPublisher::has_subscribers)
            && cams.iter().all(|c| shm || (c.color.has_subscribers() && c.depth.has_subscribers()));
        if all || Instant::now() >= deadline || stop.load(Ordering::Acquire) {
            break all;
        }
        std::thread::sleep(Duration::from_millis(10));
    };

    let period = Duration::from_secs_f64(1.0 / l.fps);
    let total = range.len() as u64 * u64::from(settings.repeat.max(1));
    let mut p = ReplayProgress { frames: 0, total };
    let start = Instant::now();
    'outer: for _ in 0..settings.repeat.max(1) {
        for t in range.clone() {
            if stop.load(Ordering::Acquire) {
                break 'outer;
            }
            if !settings.as_fast_as_possible {
                let due = start + period.mul_f64(p.frames as f64);
                std::thread::sleep(due.saturating_duration_since(Instant::now()));
            }
            let rgb = store.rgb(t)?;
            let depth = store.depth(t)?;
            let (intrinsics, joints, ee) = (store.intrinsics(t), store.joints(t), store.ee_pose(t));
            let now = unix_ns();
            let header_stamp = stamp(now);
            for c in &mut cams {
                let s = c.store_index;
                let planes = &rgb[s * 3 * pixels..(s + 1) * 3 * pixels];
                for (i, px) in c.color_msg.data.chunks_exact_mut(3).enumerate() {
                    px.copy_from_slice(&[planes[i], planes[pixels + i], planes[2 * pixels + i]]);
                }
                let d = &depth[s * pixels..(s + 1) * pixels];
                match c.encoding {
                    DepthEncoding::U16Millimetres => {
                        for (o, v) in c.depth_msg.data.chunks_exact_mut(2).zip(d) {
                            let mm = (v.to_f32() * 1000.0).round().clamp(0.0, f32::from(u16::MAX)) as u16;
                            o.copy_from_slice(&mm.to_le_bytes());
                        }
                    }
                    DepthEncoding::F32Metres => {
                        for (o, v) in c.depth_msg.data.chunks_exact_mut(4).zip(d) {
                            o.copy_from_slice(&v.to_f32().to_le_bytes());
                        }
                    }
                }
                let k = intrinsics.get(s * 9..(s + 1) * 9).unwrap_or(&[]);
                for (dst, src) in c.info_msg.k.iter_mut().zip(k) {
                    *dst = f64::from(*src);
                }
                for r in 0..3 {
                    for col in 0..3 {
                        c.info_msg.p[r * 4 + col] = c.info_msg.k[r * 3 + col];
                    }
                }
                c.color_msg.header.stamp = header_stamp;
                c.depth_msg.header.stamp = header_stamp;
                c.info_msg.header.stamp = header_stamp;
                let source_time = i64::try_from(now).unwrap_or(i64::MAX);
                if let Some(f) = c.frames.as_mut() {
                    f.publish(&FrameData {
                        width: w as u32,
                        height: h as u32,
                        rgb: &c.color_msg.data,
                        depth: &c.depth_msg.data,
                        depth_encoding: c.encoding,
                        capture_time_ns: now,
                        intrinsics: crate::transport::robot_io::camera_matrix(&c.info_msg, w as u32, h as u32),
                    })?;
                } else {
                    c.color.publish(&c.color_msg, source_time)?;
                    c.depth.publish(&c.depth_msg, source_time)?;
                }
                c.info.publish(&c.info_msg, source_time)?;
            }
            for (a, ((publisher, msg), cfg)) in joint_pubs.iter_mut().zip(&mut joint_msgs).zip(&robot.arms).enumerate()
            {
                let q = joints.get(a * JOINTS_PER_ARM..(a + 1) * JOINTS_PER_ARM).unwrap_or(&[]);
                for (dst, src) in msg.position.iter_mut().zip(q) {
                    *dst = f64::from(*src);
                }
                let openness = ee.get(a * 8 + 7).copied().map_or(0.0, f64::from);
                let g = &cfg.gripper;
                let finger = g.position_close + openness * (g.position_open - g.position_close);
                msg.position[JOINTS_PER_ARM] = finger;
                msg.position[JOINTS_PER_ARM + 1] = -finger;
                msg.header.stamp = header_stamp;
                publisher.publish(msg, i64::try_from(now).unwrap_or(i64::MAX))?;
            }
            p.frames += 1;
            progress(&p);
        }
    }
    Ok(ReplayReport { frames: p.frames, episode, subscribers_matched: matched, elapsed: start.elapsed() })
}
