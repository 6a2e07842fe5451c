//! Every Zenoh topic of one robot file, declared once: what `flowactor run` talks through.
//!
//! What it is for: subscribing to each arm's joint states and each camera's colour, depth and
//! camera info (newest only), publishing each arm's joint-group and gripper commands (blocking
//! congestion control, so `flowactor run` publishes them from a
//! [`CommandLink`](super::command_link::CommandLink)'s thread), our status line and reading the operator enable input
//! ([`STATUS_TOPIC`], [`ENABLE_TOPIC`], see docs/PROTOCOL.md). Also the conversions between
//! these messages and the bridge's types: ROS images to a [`ReceivedFrame`], an [`ArmCommand`] to the two
//! Interbotix commands.
//!
//! What it must never do: publish a command that is not an [`ArmCommand`] from the controller
//! (which passed the safety layer), or accept an image whose encoding it does not know, whose
//! depth is not aligned to its colour, or whose bytes do not hold its rows.

use std::sync::Arc;

use flowactor_runtime::config::robot::{CameraConfig, DepthEncoding, KeyStyle, RobotConfig};

use super::command_link::CommandSink;
use super::graph::{Endpoint, EndpointKind, GraphTokens};
use super::zenoh_io::{Delivery, Keys, LatestSubscriber, Pinning, Received, RosPublisher, ZenohError};
use crate::clock::{Clock, Nanos};
use crate::codecs::{BoolMsg, CameraInfo, Image, JointGroupCommand, JointSingleCommand, JointState, StringMsg};
use crate::control::{ArmCommand, Enable, SecondPublishers, Status, status_text};
use crate::handoff::Latest;
use crate::observation::{DepthPixels, MAX_CAMERAS, ReceivedFrame};

/// Our status/heartbeat topic: one `std_msgs/String` line per control tick.
pub const STATUS_TOPIC: &str = "/flowactor/status";
/// Operator input: `std_msgs/Bool`, `true` enables motion for the robot file's
/// `safety.enable_timeout_ms` (a dead-man switch: the operator's publisher refreshes it). Absent,
/// `false` or expired holds the arms.
pub const ENABLE_TOPIC: &str = "/flowactor/enable";

/// One camera's subscriptions.
#[derive(Debug)]
pub struct CameraIo {
    /// `None` when the robot file takes frames from iceoryx2 (`shared_memory_frames`): then no
    /// image is decoded off Zenoh at all.
    pub images: Option<ImageSubscribers>,
    pub info: LatestSubscriber<CameraInfo>,
}

/// A camera's colour and depth image subscriptions.
#[derive(Debug)]
pub struct ImageSubscribers {
    pub color: LatestSubscriber<Image>,
    pub depth: LatestSubscriber<Image>,
}

/// One arm's subscription.
#[derive(Debug)]
pub struct ArmIo {
    pub joint_states: LatestSubscriber<JointState>,
}

/// One arm's command publishers and their reused messages.
#[derive(Debug)]
struct ArmPublishers {
    joint_group: RosPublisher<JointGroupCommand>,
    joint_single: RosPublisher<JointSingleCommand>,
    group_msg: JointGroupCommand,
    single_msg: JointSingleCommand,
}

/// Every arm's command publishers: the drivers' end of a [`CommandLink`](super::command_link::CommandLink).
#[derive(Debug)]
pub struct CommandPublishers {
    arms: Vec<ArmPublishers>,
}

impl CommandSink for CommandPublishers {
    /// One arm's command: six joints (`joint_group`, name `arm`) then the gripper angle
    /// (`joint_single`, name `gripper`). `unix_ns` stamps the attachments.
    fn publish(&mut self, c: &ArmCommand, unix_ns: i64) -> Result<(), ZenohError> {
        let Some(arm) = self.arms.get_mut(c.arm) else { return Ok(()) };
        for (dst, src) in arm.group_msg.cmd.iter_mut().zip(c.command.joints.iter()) {
            *dst = *src as f32;
        }
        arm.joint_group.publish(&arm.group_msg, unix_ns)?;
        arm.single_msg.cmd = c.command.gripper as f32;
        arm.joint_single.publish(&arm.single_msg, unix_ns)
    }
}

/// What the robot loop adds to the controller's status line.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct RunStatus {
    /// The newest policy step's duration, inputs taken to chunk handed over (ns; 0 before the first).
    pub policy_step_ns: u64,
    /// Images (colour, or iceoryx2 frames) received per camera so far.
    pub frames: [u64; MAX_CAMERAS],
    /// How many of `frames` are the robot file's cameras.
    pub cameras: usize,
}

/// All of a robot's topics on one session.
#[derive(Debug)]
pub struct RobotIo {
    pub cameras: Vec<CameraIo>,
    pub arms: Vec<ArmIo>,
    pub enable: LatestSubscriber<BoolMsg>,
    /// `None` once [`RobotIo::take_command_publishers`] handed them to a publisher thread.
    commands: Option<CommandPublishers>,
    status: RosPublisher<StringMsg>,
    status_msg: StringMsg,
    /// rmw_zenoh graph tokens (rmw_zenoh key style only).
    graph: Option<GraphTokens>,
    /// The status line ends in `security=off` (a session reachable without access control).
    insecure: bool,
}

impl RobotIo {
    /// Declares every topic of `robot` on `session`.
    pub fn declare(
        session: &zenoh::Session,
        robot: &RobotConfig,
        keys: &Keys,
        clock: Arc<dyn Clock>,
    ) -> Result<Self, ZenohError> {
        let mut entity = 0u32;
        let mut next = || {
            entity += 1;
            entity
        };
        let cameras = robot
            .cameras
            .iter()
            .map(|c| {
                let images = (!robot.transport.shared_memory_frames)
                    .then(|| {
                        Ok::<_, ZenohError>(ImageSubscribers {
                            color: LatestSubscriber::declare_pinned(
                                session,
                                keys,
                                &c.topics.color,
                                clock.clone(),
                                Pinning::First,
                            )?,
                            depth: LatestSubscriber::declare_pinned(
                                session,
                                keys,
                                &c.topics.depth,
                                clock.clone(),
                                Pinning::First,
                            )?,
                        })
                    })
                    .transpose()?;
                Ok(CameraIo { images, info: LatestSubscriber::declare(session, keys, &c.topics.info, clock.clone())? })
            })
            .collect::<Result<Vec<_>, ZenohError>>()?;
        let arms = robot
            .arms
            .iter()
            .map(|a| {
                Ok(ArmIo {
                    joint_states: LatestSubscriber::declare_pinned(
                        session,
                        keys,
                        &a.topics.joint_states,
                        clock.clone(),
                        Pinning::First,
                    )?,
                })
            })
            .collect::<Result<Vec<_>, ZenohError>>()?;
        let publishers = robot
            .arms
            .iter()
            .map(|a| {
                Ok(ArmPublishers {
                    joint_group: RosPublisher::declare(session, keys, &a.topics.joint_group, next(), Delivery::Block)?,
                    joint_single: RosPublisher::declare(
                        session,
                        keys,
                        &a.topics.joint_single,
                        next(),
                        Delivery::Block,
                    )?,
                    group_msg: JointGroupCommand { name: "arm".into(), cmd: vec![0.0; 6] },
                    single_msg: JointSingleCommand { name: "gripper".into(), cmd: 0.0 },
                })
            })
            .collect::<Result<Vec<_>, ZenohError>>()?;
        let graph = if keys.style == KeyStyle::RmwZenoh {
            Some(GraphTokens::declare(session, keys, &graph_endpoints(robot, keys)?)?)
        } else {
            None
        };
        Ok(Self {
            cameras,
            arms,
            commands: Some(CommandPublishers { arms: publishers }),
            enable: LatestSubscriber::declare_pinned(session, keys, ENABLE_TOPIC, clock, Pinning::First)?,
            status: RosPublisher::declare(session, keys, STATUS_TOPIC, next(), Delivery::Drop)?,
            status_msg: StringMsg::default(),
            graph,
            insecure: false,
        })
    }

    /// The rmw_zenoh graph token keys declared for this node (empty in `ros2dds` key style).
    pub fn graph_keys(&self) -> &[String] {
        self.graph.as_ref().map_or(&[], GraphTokens::keys)
    }

    /// Publishes one arm's command on the calling thread (lockstep loops; `flowactor run` hands
    /// the publishers to a [`CommandLink`](super::command_link::CommandLink) instead).
    pub fn publish_command(&mut self, c: &ArmCommand, unix_ns: i64) -> Result<(), ZenohError> {
        match &mut self.commands {
            Some(p) => p.publish(c, unix_ns),
            None => Err(ZenohError::Put {
                key: format!("arm {} commands", c.arm),
                reason: "the publishers were handed to a command link".into(),
            }),
        }
    }

    /// The command publishers, for a publisher thread (once; `None` after).
    pub fn take_command_publishers(&mut self) -> Option<CommandPublishers> {
        self.commands.take()
    }

    /// Publishes the status line: the controller's [`Status`], then what the loop around it adds
    /// (`policy_ms=` the newest policy step, `frames=` each camera's images so far).
    pub fn publish_status(&mut self, status: &Status, run: &RunStatus, unix_ns: i64) -> Result<(), ZenohError> {
        use std::fmt::Write as _;
        status_text(status, &mut self.status_msg.data);
        let out = &mut self.status_msg.data;
        // Writing to a String cannot fail; after the first lines it does not allocate either.
        let _ = write!(out, " policy_ms={:.1} frames=", run.policy_step_ns as f64 * 1e-6);
        for (i, n) in run.frames.iter().take(run.cameras).enumerate() {
            if i > 0 {
                out.push(',');
            }
            let _ = write!(out, "{n}");
        }
        if self.insecure {
            self.status_msg.data.push_str(" security=off");
        }
        self.status.publish(&self.status_msg, unix_ns)
    }

    /// Marks the session as reachable from the network without access control: every status
    /// line then says `security=off`.
    pub fn mark_insecure(&mut self, insecure: bool) {
        self.insecure = insecure;
    }

    /// The driver topics that heard a second publisher (or an enable out of sequence) after
    /// `since` (bridge time).
    pub fn second_publishers(&self, since: Nanos) -> SecondPublishers {
        let mut out = SecondPublishers::default();
        for (i, a) in self.arms.iter().enumerate().take(8) {
            if a.joint_states.stats().foreign_since(since) {
                out.arms |= 1 << i;
            }
        }
        for (i, c) in self.cameras.iter().enumerate().take(8) {
            if let Some(im) = &c.images
                && (im.color.stats().foreign_since(since) || im.depth.stats().foreign_since(since))
            {
                out.cameras |= 1 << i;
            }
        }
        out.enable = self.enable.stats().foreign_since(since);
        out
    }

    /// Each driver topic that heard a second publisher: its key, the samples dropped, and the
    /// first 8 bytes of the last foreign GID (hex), for the run's report.
    pub fn foreign_publishers(&self) -> Vec<(String, u64, String)> {
        let images = self.cameras.iter().filter_map(|c| c.images.as_ref()).flat_map(|im| [&im.color, &im.depth]);
        let mut out: Vec<(String, u64, String)> = self
            .arms
            .iter()
            .map(|a| (a.joint_states.key().to_owned(), a.joint_states.stats()))
            .chain(images.map(|s| (s.key().to_owned(), s.stats())))
            .chain(std::iter::once((self.enable.key().to_owned(), self.enable.stats())))
            .filter_map(|(key, st)| {
                let n = st.foreign.load(std::sync::atomic::Ordering::Relaxed);
                let gid = st.foreign_gid.load(std::sync::atomic::Ordering::Relaxed).to_le_bytes();
                (n > 0).then(|| (key, n, gid.iter().map(|b| format!("{b:02x}")).collect()))
            })
            .collect();
        out.sort();
        out
    }

    /// The operator's newest enable input, without waiting: `None` when none has arrived or
    /// the subscriber is writing one this instant (the caller keeps the last it read, so a busy
    /// slot never reads as disabled).
    pub fn enable_input(&self) -> Option<Enable> {
        self.enable.latest().try_read(0, |r| Enable { on: r.message.data, received: r.received }).map(|(_, e)| e)
    }
}

/// Every topic of [`RobotIo`] as a graph endpoint, in declaration order.
fn graph_endpoints(robot: &RobotConfig, keys: &Keys) -> Result<Vec<Endpoint>, ZenohError> {
    let (sub, publ, h) = (EndpointKind::Subscription, EndpointKind::Publisher, keys.hash);
    let mut e = Vec::new();
    for c in &robot.cameras {
        e.push(Endpoint::of::<Image>(sub, &c.topics.color, h)?);
        e.push(Endpoint::of::<Image>(sub, &c.topics.depth, h)?);
        e.push(Endpoint::of::<CameraInfo>(sub, &c.topics.info, h)?);
    }
    for a in &robot.arms {
        e.push(Endpoint::of::<JointState>(sub, &a.topics.joint_states, h)?);
        e.push(Endpoint::of::<JointGroupCommand>(publ, &a.topics.joint_group, h)?);
        e.push(Endpoint::of::<JointSingleCommand>(publ, &a.topics.joint_single, h)?);
    }
    e.push(Endpoint::of::<BoolMsg>(sub, ENABLE_TOPIC, h)?);
    e.push(Endpoint::of::<StringMsg>(publ, STATUS_TOPIC, h)?);
    Ok(e)
}

/// An image that does not match its camera's configuration.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("camera `{camera}`: {what} image: {reason}")]
pub struct ImageError {
    pub camera: String,
    pub what: &'static str,
    pub reason: String,
}

/// Seconds and nanoseconds of a ROS stamp as nanoseconds (negative stamps read as 0).
pub(crate) fn stamp_ns(h: &crate::codecs::Header) -> Nanos {
    (i64::from(h.stamp.sec) * 1_000_000_000 + i64::from(h.stamp.nanosec)).max(0) as Nanos
}

/// Intervals the depth period is the median of.
const DEPTH_INTERVALS: usize = 9;

/// A camera's depth stream as pairing sees it: the newest depth image read (its sequence in the
/// subscriber's slot and its capture stamp) and the stream's period, the median of the last
/// [`DEPTH_INTERVALS`] intervals per message between two depth images read (the slot's sequence
/// counts the messages a poll missed). A median: one pair of stamps close together (a driver
/// hiccup, a restamped frame) must not shrink the period for good and stop all pairing.
#[derive(Debug, Clone, Copy, Default)]
pub(crate) struct DepthTiming {
    newest: Option<(u64, Nanos)>,
    intervals: [Nanos; DEPTH_INTERVALS],
    /// Intervals recorded so far (the ring holds the last `DEPTH_INTERVALS`).
    count: usize,
    period: Option<Nanos>,
}

impl DepthTiming {
    /// Takes note of the depth image `seq` stamped `stamp`.
    fn observe(&mut self, seq: u64, stamp: Nanos) {
        if let Some((s0, t0)) = self.newest {
            if seq <= s0 {
                return;
            }
            if stamp > t0 {
                let interval = (stamp - t0) / (seq - s0);
                self.intervals[self.count % DEPTH_INTERVALS] = interval;
                self.count += 1;
                let n = self.count.min(DEPTH_INTERVALS);
                let mut sorted = self.intervals;
                sorted[..n].sort_unstable();
                self.period = Some(sorted[n / 2]);
            }
        }
        self.newest = Some((seq, stamp));
    }

    /// Whether the depth image stamped `depth` is the one of the capture of the colour image
    /// stamped `color`: within `alignment`, and no farther than half the depth stream's period,
    /// so that neither the depth image before it nor the one after it can be closer. Until the
    /// period is known (two depth images), only the same stamp pairs.
    fn same_capture(&self, color: Nanos, depth: Nanos, alignment: Nanos) -> bool {
        let gap = color.abs_diff(depth);
        gap <= alignment && self.period.map_or(gap == 0, |t| 2 * gap <= t)
    }
}

/// The newest colour image newer than `seen_color`, paired with the newest depth image if that
/// is the same capture's ([`DepthTiming::same_capture`]: a colour image that arrives before its
/// depth image is not paired with the previous capture's, whose stamp is a frame period away but
/// may be within `alignment`), converted by [`frame_from_images`] straight from the subscribers'
/// slots (one copy). `timing` is this camera's, updated with the depth image read. `None`: no
/// new colour image. `Some((seq, None))`: a new colour image (sequence `seq`) whose depth image
/// has not come yet (or was already replaced by a newer one); the caller keeps `seen_color` so
/// the next depth image may still pair with it. What the run's Zenoh feed and the frames gateway
/// share.
pub(crate) fn pair_newest(
    color: &Latest<Received<Image>>,
    depth: &Latest<Received<Image>>,
    seen_color: u64,
    timing: &mut DepthTiming,
    alignment: Nanos,
    index: u16,
    cfg: &CameraConfig,
) -> Option<(u64, Option<Result<ReceivedFrame, ImageError>>)> {
    color.read_if_newer(seen_color, |c| {
        let color_stamp = stamp_ns(&c.message.header);
        let pairing = *timing;
        let (seq, (depth_stamp, frame)) = depth.read_if_newer(0, |d| {
            let depth_stamp = stamp_ns(&d.message.header);
            let frame = pairing
                .same_capture(color_stamp, depth_stamp, alignment)
                .then(|| frame_from_images(index, cfg, &c.message, &d.message, c.received.max(d.received)));
            (depth_stamp, frame)
        })?;
        timing.observe(seq, depth_stamp);
        frame
    })
}

/// Colour encodings drivers publish (realsense2_camera: rgb8; zed-ros2-wrapper: bgra8; others
/// bgr8, rgba8): bytes per pixel and where red and blue are.
fn colour_layout(encoding: &str) -> Option<(usize, usize, usize)> {
    match encoding {
        "rgb8" => Some((3, 0, 2)),
        "bgr8" => Some((3, 2, 0)),
        "rgba8" => Some((4, 0, 2)),
        "bgra8" => Some((4, 2, 0)),
        _ => None,
    }
}

/// Depth encodings drivers publish: `16UC1` (or `mono16`) millimetres, `32FC1` metres.
fn depth_layout(encoding: &str) -> Option<(DepthEncoding, usize)> {
    match encoding {
        "16UC1" | "mono16" => Some((DepthEncoding::U16Millimetres, 2)),
        "32FC1" => Some((DepthEncoding::F32Metres, 4)),
        _ => None,
    }
}

/// Pairs a colour and a depth image of camera `index` into a [`ReceivedFrame`] as real drivers publish
/// them: colour in rgb8, bgr8, rgba8 or bgra8; depth in `16UC1`/`mono16` millimetres or `32FC1`
/// metres, aligned to the colour image (the same size); little endian; rows may be padded
/// (`step` past the row). Any size: the policy and the recorder take frames to their own size
/// with [`flowactor_runtime::geometry::Resample`]. The pixels are copied once, into the frame's
/// packed rgb8 and its depth pixels (decoded from the message's little-endian bytes). The stamp is the colour image's, `received` the later arrival.
pub fn frame_from_images(
    index: u16,
    cfg: &CameraConfig,
    color: &Image,
    depth: &Image,
    received: Nanos,
) -> Result<ReceivedFrame, ImageError> {
    let bad = |what, reason: String| ImageError { camera: cfg.name.clone(), what, reason };
    let (bpp, red, blue) = colour_layout(&color.encoding)
        .ok_or_else(|| bad("colour", format!("encoding `{}`, expected rgb8, bgr8, rgba8 or bgra8", color.encoding)))?;
    let (encoding, dbpp) = depth_layout(&depth.encoding)
        .ok_or_else(|| bad("depth", format!("encoding `{}`, expected 16UC1, mono16 or 32FC1", depth.encoding)))?;
    let (w, h) = (color.width, color.height);
    if (depth.width, depth.height) != (w, h) {
        return Err(bad(
            "depth",
            format!(
                "{}x{} next to a {w}x{h} colour image: publish depth aligned to colour (realsense2_camera: \
                 align_depth.enable:=true)",
                depth.width, depth.height
            ),
        ));
    }
    if w == 0 || h == 0 {
        return Err(bad("colour", format!("an empty {w}x{h} image")));
    }
    let rows = |what, img: &Image, b: usize| -> Result<usize, ImageError> {
        if img.is_bigendian != 0 {
            return Err(bad(what, "big endian data is not supported".into()));
        }
        let (row, step) = (w as usize * b, img.step as usize);
        // The last row need not carry its padding.
        if step < row || img.data.len() < step * (h as usize - 1) + row {
            return Err(bad(
                what,
                format!(
                    "step {step} and {} bytes do not hold {h} rows of {w} {} pixels ({row} bytes each)",
                    img.data.len(),
                    img.encoding
                ),
            ));
        }
        Ok(step)
    };
    let (cstep, dstep) = (rows("colour", color, bpp)?, rows("depth", depth, dbpp)?);
    let (wu, hu) = (w as usize, h as usize);
    let mut rgb = Vec::with_capacity(3 * wu * hu);
    for row in color.data.chunks(cstep).take(hu) {
        let row = &row[..wu * bpp];
        if (bpp, red) == (3, 0) {
            // rgb8 already: the row as it is.
            rgb.extend_from_slice(row);
        } else {
            for p in row.chunks_exact(bpp) {
                rgb.extend_from_slice(&[p[red], p[1], p[blue]]);
            }
        }
    }
    let mut depth_pixels = DepthPixels::default();
    depth_pixels.set_from_le_rows(encoding, depth.data.chunks(dstep).take(hu).map(|row| &row[..wu * dbpp]));
    Ok(ReceivedFrame {
        camera: index,
        sequence: 0,
        stamp: stamp_ns(&color.header),
        received,
        width: w,
        height: h,
        rgb,
        depth: depth_pixels,
        intrinsics: None,
    })
}

/// The camera matrix of `info` if it describes a `width x height` image and is a pinhole matrix
/// with positive, finite focal lengths (a driver's info for another stream size, or an
/// uncalibrated all-zero one, is not used).
pub(crate) fn camera_matrix(info: &CameraInfo, width: u32, height: u32) -> Option<[[f64; 3]; 3]> {
    let k = info.k;
    let pinhole = k.iter().all(|v| v.is_finite())
        && k[0] > 0.0
        && k[4] > 0.0
        && k[1] == 0.0
        && k[3] == 0.0
        && k[6] == 0.0
        && k[7] == 0.0
        && k[8] == 1.0;
    ((info.width, info.height) == (width, height) && pinhole)
        .then(|| [[k[0], k[1], k[2]], [k[3], k[4], k[5]], [k[6], k[7], k[8]]])
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::codecs::{Header, Time};

    const MS: Nanos = 1_000_000;

    /// An image of camera 0 of the sim robot (256x256) stamped `at`: colour all `fill`, or depth
    /// (32FC1) all `fill` metres.
    fn image(colour: bool, at: Nanos, fill: u8) -> Received<Image> {
        let header = Header {
            stamp: Time { sec: (at / 1_000_000_000) as i32, nanosec: (at % 1_000_000_000) as u32 },
            ..Header::default()
        };
        let message = if colour {
            Image {
                header,
                width: 256,
                height: 256,
                encoding: "rgb8".into(),
                step: 768,
                data: vec![fill; 256 * 768],
                ..Image::default()
            }
        } else {
            let metres = f32::from(fill).to_le_bytes();
            let data = metres.iter().copied().cycle().take(256 * 1024).collect();
            Image { header, width: 256, height: 256, encoding: "32FC1".into(), step: 1024, data, ..Image::default() }
        };
        Received { message, received: at, attachment: None }
    }

    fn camera() -> CameraConfig {
        let path = std::path::PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../configs/aloha-sim.toml");
        let robot: RobotConfig = flowactor_runtime::config::load(&path).unwrap();
        robot.cameras[0].clone()
    }

    /// The depth (metres) of the frame paired now, if any; the colour image is consumed when paired.
    fn poll(
        color: &Latest<Received<Image>>,
        depth: &Latest<Received<Image>>,
        seen: &mut u64,
        timing: &mut DepthTiming,
        cfg: &CameraConfig,
    ) -> Option<f32> {
        let (seq, frame) = pair_newest(color, depth, *seen, timing, 60 * MS, 0, cfg)?;
        let frame = frame?.unwrap();
        *seen = seq;
        match &frame.depth {
            DepthPixels::F32Metres(v) => v.first().copied(),
            DepthPixels::U16Millimetres(_) => None,
        }
    }

    #[test]
    fn a_colour_image_pairs_with_its_own_captures_depth_not_the_previous_one() {
        let cfg = camera();
        let (color, depth) = (Latest::new(), Latest::new());
        let (mut seen, mut timing) = (0, DepthTiming::default());
        // 30 Hz, depth image i filled with i metres. Capture 1: colour and depth together.
        depth.write(image(false, 0, 1));
        color.write(image(true, 0, 1));
        assert_eq!(poll(&color, &depth, &mut seen, &mut timing, &cfg), Some(1.0), "the same stamp pairs at once");
        // Capture 2 arrives depth first; the period is learnt from it.
        depth.write(image(false, 33 * MS, 2));
        color.write(image(true, 33 * MS, 2));
        assert_eq!(poll(&color, &depth, &mut seen, &mut timing, &cfg), Some(2.0));
        assert_eq!(timing.period, Some(33 * MS));
        // Capture 3's colour image comes before its depth image: capture 2's depth (33 ms away,
        // within the 60 ms tolerance) must not pair with it.
        color.write(image(true, 66 * MS, 3));
        assert_eq!(poll(&color, &depth, &mut seen, &mut timing, &cfg), None, "paired with the previous capture");
        depth.write(image(false, 66 * MS + 2 * MS, 3)); // stamped 2 ms after its colour image
        assert_eq!(poll(&color, &depth, &mut seen, &mut timing, &cfg), Some(3.0), "its own depth image pairs");
        // A poll that comes late: capture 4's depth replaced by capture 5's before capture 4's
        // colour image is read: no pair (capture 4's depth is gone), then capture 5 pairs.
        color.write(image(true, 99 * MS, 4));
        depth.write(image(false, 99 * MS, 4));
        depth.write(image(false, 132 * MS, 5));
        assert_eq!(poll(&color, &depth, &mut seen, &mut timing, &cfg), None, "paired with the next capture");
        color.write(image(true, 132 * MS, 5));
        assert_eq!(poll(&color, &depth, &mut seen, &mut timing, &cfg), Some(5.0));
        // Two depth images since the last read count as two periods: (132 - 68) / 2 = 32 ms; the
        // period is the median of the intervals so far (33, 35, 32 ms).
        assert_eq!(timing.period, Some(33 * MS));
    }

    #[test]
    fn one_close_pair_of_depth_stamps_does_not_stop_pairing() {
        let mut t = DepthTiming::default();
        let period = 33 * MS;
        let mut stamp = 1_000 * MS;
        for seq in 1..=5 {
            t.observe(seq, stamp);
            stamp += period;
        }
        // A restamped frame 1 ms after the last one.
        t.observe(6, stamp - period + MS);
        t.observe(7, stamp + MS);
        assert_eq!(t.period, Some(period), "the median keeps the stream's period");
        // A colour image 10 ms off its depth image still pairs; with a 1 ms period it would not.
        assert!(t.same_capture(stamp + 11 * MS, stamp + MS, 60 * MS));
    }

    #[test]
    fn until_the_depth_period_is_known_only_the_same_stamp_pairs() {
        let cfg = camera();
        let (color, depth) = (Latest::new(), Latest::new());
        let (mut seen, mut timing) = (0, DepthTiming::default());
        depth.write(image(false, 0, 1));
        color.write(image(true, 5 * MS, 1));
        assert_eq!(poll(&color, &depth, &mut seen, &mut timing, &cfg), None);
        depth.write(image(false, 33 * MS, 2));
        color.write(image(true, 38 * MS, 2));
        // The period (33 ms) is learnt with this poll's depth image, for the next ones.
        assert_eq!(poll(&color, &depth, &mut seen, &mut timing, &cfg), None);
        depth.write(image(false, 66 * MS, 3));
        color.write(image(true, 71 * MS, 3));
        assert_eq!(poll(&color, &depth, &mut seen, &mut timing, &cfg), Some(3.0), "5 ms apart, under half a period");
        // Beyond the alignment tolerance nothing pairs, whatever the period.
        let wide = DepthTiming { period: Some(1_000 * MS), ..DepthTiming::default() };
        assert!(!wide.same_capture(0, 61 * MS, 60 * MS) && wide.same_capture(0, 60 * MS, 60 * MS));
    }

    fn info(width: u32, height: u32, k: [f64; 9]) -> CameraInfo {
        CameraInfo { width, height, k, ..CameraInfo::default() }
    }

    #[test]
    fn a_camera_info_gives_its_matrix_only_for_its_own_size_and_only_if_it_is_a_pinhole() {
        let k = [615.0, 0.0, 320.5, 0.0, 614.0, 240.5, 0.0, 0.0, 1.0];
        assert_eq!(
            camera_matrix(&info(640, 480, k), 640, 480),
            Some([[615.0, 0.0, 320.5], [0.0, 614.0, 240.5], [0.0, 0.0, 1.0]])
        );
        // The info of another stream size (a driver's colour info beside a resized image).
        assert_eq!(camera_matrix(&info(1280, 720, k), 640, 480), None);
        // An uncalibrated driver publishes zeros; a skewed or NaN matrix is not a pinhole one.
        assert_eq!(camera_matrix(&info(640, 480, [0.0; 9]), 640, 480), None);
        let mut skew = k;
        skew[1] = 0.5;
        assert_eq!(camera_matrix(&info(640, 480, skew), 640, 480), None);
        let mut nan = k;
        nan[2] = f64::NAN;
        assert_eq!(camera_matrix(&info(640, 480, nan), 640, 480), None);
    }
}
