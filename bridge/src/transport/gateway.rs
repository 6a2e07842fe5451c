//! The frames gateway: the drivers' Zenoh camera images, taken once on the robot computer and
//! served over iceoryx2 shared memory to every local reader.
//!
//! What it is for: `flowactor frames-gateway` ([`crate::jobs::gateway`]) and the transport
//! benchmark's gateway path. Real drivers (realsense2_camera, zed-ros2-wrapper
//! under rmw_zenoh) publish colour and aligned depth images on Zenoh. With
//! `transport.shared_memory_frames = true` in the robot file, `run` and `record` read their frames
//! from iceoryx2 instead, and this gateway is what writes them there: it subscribes to each
//! camera's two image topics once, pairs each colour image with the depth image of the same
//! capture (within the alignment tolerance and half the depth stream's period), converts the pair with the same [`frame_from_images`](crate::transport::robot_io::frame_from_images) the Zenoh
//! path uses (every encoding and resolution the bridge takes) and publishes it into that camera's
//! frame service, sized from the robot file's camera, with the intrinsics of the driver's newest
//! camera info of the frame's size (so a reader takes a stream of any size). Each further local reader then costs one
//! read of shared memory instead of another Zenoh subscription and decode.
//!
//! What it must never do: publish a colour image without a depth image that goes with it, or stop
//! on one bad image (bad images are counted, and the last reason kept, per camera).

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use flowactor_runtime::config::robot::CameraConfig;

use crate::clock::{Clock, MonotonicClock, Nanos};
use crate::codecs::{CameraInfo, Image};
use crate::transport::frames::{FrameError, FramePublisher};
use crate::transport::robot_io::{DepthTiming, camera_matrix, pair_newest};
use crate::transport::zenoh_io::{Keys, LatestSubscriber, ZenohError};

/// How the gateway runs.
#[derive(Debug, Clone)]
pub struct GatewaySettings {
    /// The largest capture-time gap between a colour image and its depth image.
    pub alignment: Nanos,
    /// Stop after this many frames in all (None: until stopped).
    pub max_frames: Option<u64>,
    /// Stop after this long (None: until stopped).
    pub max_duration: Option<Duration>,
}

/// Per camera, in the robot file's order.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct GatewayProgress {
    /// Frames published into shared memory.
    pub published: Vec<u64>,
    /// Colour images superseded by a newer one before the depth image of their capture arrived:
    /// never served.
    pub unpaired: Vec<u64>,
    /// Image pairs refused (encoding, size, padding), and the newest reason.
    pub refused: Vec<u64>,
    pub last_refusal: Vec<Option<String>>,
}

impl GatewayProgress {
    fn total(&self) -> u64 {
        self.published.iter().sum()
    }
}

/// The gateway could not start or lost its transport.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum GatewayError {
    #[error(transparent)]
    Zenoh(#[from] ZenohError),
    #[error(transparent)]
    Frames(#[from] FrameError),
    #[error("no camera to serve")]
    NoCamera,
}

struct Camera {
    color: LatestSubscriber<Image>,
    depth: LatestSubscriber<Image>,
    /// The driver's camera info: each frame carries the matrix of its size.
    info: LatestSubscriber<CameraInfo>,
    publisher: FramePublisher,
    seen_color: u64,
    /// What pairing learnt of the depth stream (its newest stamp, its period).
    depth_timing: DepthTiming,
    /// The colour image waiting for its depth image (0: none).
    waiting: u64,
}

/// Serves `cameras` (a robot file's, in its order: the index is each frame's camera id) until
/// `stop` is set or a limit is reached, with the drivers' topics under `keys` (the robot file's
/// key style and the drivers' type-hash mode); `progress` is called about ten times a second and
/// once at the end.
pub fn serve(
    cameras: &[CameraConfig],
    keys: &Keys,
    session: &zenoh::Session,
    settings: &GatewaySettings,
    stop: &AtomicBool,
    progress: &mut dyn FnMut(&GatewayProgress),
) -> Result<GatewayProgress, GatewayError> {
    if cameras.is_empty() {
        return Err(GatewayError::NoCamera);
    }
    let configs = cameras;
    let clock: Arc<dyn Clock> = Arc::new(MonotonicClock::new());
    let mut cameras = Vec::with_capacity(configs.len());
    for (i, c) in configs.iter().enumerate() {
        cameras.push(Camera {
            color: LatestSubscriber::declare(session, keys, &c.topics.color, clock.clone())?,
            depth: LatestSubscriber::declare(session, keys, &c.topics.depth, clock.clone())?,
            info: LatestSubscriber::declare(session, keys, &c.topics.info, clock.clone())?,
            publisher: FramePublisher::create(&c.name, u32::try_from(i).unwrap_or(u32::MAX), c.width, c.height)?,
            seen_color: 0,
            depth_timing: DepthTiming::default(),
            waiting: 0,
        });
    }
    let n = cameras.len();
    let mut p = GatewayProgress {
        published: vec![0; n],
        unpaired: vec![0; n],
        refused: vec![0; n],
        last_refusal: vec![None; n],
    };
    let start = Instant::now();
    let mut last_report = start;
    while !stop.load(Ordering::Relaxed)
        && settings.max_frames.is_none_or(|m| p.total() < m)
        && settings.max_duration.is_none_or(|d| start.elapsed() < d)
    {
        let mut busy = false;
        for (i, cam) in cameras.iter_mut().enumerate() {
            let cfg = &configs[i];
            let index = u16::try_from(i).unwrap_or(u16::MAX);
            let paired = pair_newest(
                cam.color.latest(),
                cam.depth.latest(),
                cam.seen_color,
                &mut cam.depth_timing,
                settings.alignment,
                index,
                cfg,
            );
            let Some((seq, frame)) = paired else { continue };
            if cam.waiting != 0 && cam.waiting != seq {
                // A newer colour image came before the waiting one found its depth image.
                p.unpaired[i] += 1;
            }
            cam.waiting = 0;
            match frame {
                // Not consumed: the next depth image may still pair with this colour image.
                None => cam.waiting = seq,
                Some(Err(e)) => {
                    busy = true;
                    cam.seen_color = seq;
                    p.refused[i] += 1;
                    p.last_refusal[i] = Some(e.to_string());
                }
                Some(Ok(mut frame)) => {
                    busy = true;
                    cam.seen_color = seq;
                    frame.intrinsics = cam
                        .info
                        .latest()
                        .read_if_newer(0, |r| camera_matrix(&r.message, frame.width, frame.height))
                        .and_then(|(_, k)| k);
                    match cam.publisher.publish_frame(&frame, frame.stamp) {
                        Ok(_) => p.published[i] += 1,
                        // One frame the service cannot take (too large for the robot file's
                        // camera, a wrong depth size): counted and skipped, the next may fit.
                        Err(e @ FrameError::BadFrame { .. }) => {
                            p.refused[i] += 1;
                            p.last_refusal[i] = Some(e.to_string());
                        }
                        Err(e) => return Err(e.into()),
                    }
                }
            }
        }
        if last_report.elapsed() >= Duration::from_millis(100) {
            last_report = Instant::now();
            progress(&p);
        }
        if !busy {
            // Zenoh delivers on its own threads; a millisecond's poll adds at most that to a frame.
            std::thread::sleep(Duration::from_millis(1));
        }
    }
    progress(&p);
    Ok(p)
}
