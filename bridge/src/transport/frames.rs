//! Same-host RGB-D frames over iceoryx2 shared memory.
//!
//! What it is for: a camera driver on the robot computer (or `flowactor frames-gateway`, which
//! takes the drivers' Zenoh images once per host, or `flowactor-frames`, or a test) writes each
//! frame once into shared memory; every local reader reads it in place. A sample is a
//! [`FrameHeader`] (iceoryx2's user header: magic, layout version, camera id, depth encoding,
//! sequence, capture time, width, height, and the pinhole intrinsics of that size when the
//! producer has them, from the driver's camera info) and a byte payload: `width * height * 3` bytes of
//! rgb8, then `width * height` depth pixels (2 or 4 bytes each, little endian), rows packed.
//! Each publisher reserves room for the frame size it is created for (the robot file's camera
//! size, [`frame_capacity`]), so 1280x720 RGB-D costs what it needs and a small camera no more.
//!
//! Service names (docs/PROTOCOL.md): `flowactor/frames/<camera>/<layout hash>` for the data
//! (publish-subscribe of `[u8]` with the header) and the same name plus `/event` for the wake-up
//! (event service: the publisher notifies after each send, so the reader sleeps in the kernel
//! instead of polling). The layout hash ([`LAYOUT_HASH`]) changes with the header or the payload's
//! layout, so two builds with different layouts never open the same service and misread each
//! other.
//!
//! Startup removes what processes killed earlier left behind: their shared memory segments and
//! their ports in the services, which would otherwise count against the service's port limits
//! (one publisher per camera). iceoryx2 0.10 already does this when a node is created
//! (`cleanup_dead_nodes_on_creation`, default on; measured in `tests/iceoryx2_loopback.rs`); the
//! bridge calls [`Node::try_cleanup_dead_nodes`] again after creating its node, so the cleanup
//! also happens under an `iceoryx2.toml` that turns the default off, and reports what it removed.
//!
//! What it must never do: trust a header (width, height and encoding are checked against the
//! payload's length before any pixel is read), or copy a frame on the publish path more than
//! once. iceoryx2 ports are not `Send`: create them on the thread that uses them.

use std::mem::MaybeUninit;
use std::time::Duration;

use flowactor_runtime::config::robot::DepthEncoding;
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;

use crate::clock::Nanos;
use crate::observation::{DepthPixels, ReceivedFrame};

/// The widest or tallest frame a header may claim (8K); anything larger is refused unread.
pub const FRAME_MAX_SIDE: u32 = 8192;
/// Bytes per pixel a publisher reserves: rgb8 and the widest depth (`32FC1`).
const RESERVED_BYTES_PER_PIXEL: usize = 3 + 4;
/// `"FAF1"`: identifies a flowactor frame.
pub const FRAME_MAGIC: u32 = u32::from_le_bytes(*b"FAF1");
/// Bumped whenever the header or the payload's layout changes.
pub const LAYOUT_VERSION: u32 = 3;

/// Depth encodings on the wire (`FrameHeader::depth_encoding`).
pub const DEPTH_U16_MM: u32 = 1;
pub const DEPTH_F32_M: u32 = 2;

/// The fixed part of a frame: iceoryx2's user header of each sample.
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[repr(C)]
pub struct FrameHeader {
    pub magic: u32,
    pub layout_version: u32,
    /// Index into the robot file's camera list.
    pub camera_id: u32,
    /// [`DEPTH_U16_MM`] or [`DEPTH_F32_M`].
    pub depth_encoding: u32,
    /// Per publisher, from 1; gaps are frames the reader missed.
    pub sequence: u64,
    /// Capture time, nanoseconds since the Unix epoch (`CLOCK_REALTIME`, as ROS stamps).
    pub capture_time_ns: u64,
    pub width: u32,
    pub height: u32,
    /// Pinhole intrinsics of this frame's size, `[fx, fy, cx, cy]` in pixels (3DFA's convention:
    /// the centre of the top-left pixel is (0, 0)); all zero when the producer has none (the
    /// frame must then be the robot file's size, whose intrinsics apply).
    pub intrinsics: [f64; 4],
}

/// FNV-1a, usable in a `const`.
const fn fnv1a(bytes: &[u8], mut h: u64) -> u64 {
    let mut i = 0;
    while i < bytes.len() {
        h ^= bytes[i] as u64;
        h = h.wrapping_mul(0x100_0000_01b3);
        i += 1;
    }
    h
}

/// A hash of the sample layout: the header's fields and size, the payload's layout, the version.
pub const LAYOUT_HASH: u64 = {
    let h = fnv1a(
        b"flowactor.RgbdFrame:header{magic u32,layout_version u32,camera_id u32,depth_encoding u32,sequence u64,\
          capture_time_ns u64,width u32,height u32,intrinsics f64[4]{fx,fy,cx,cy|0}};payload u8[]{rgb8 width*height*3,depth width*height*(2|4) le}",
        0xcbf2_9ce4_8422_2325,
    );
    let h = fnv1a(&(LAYOUT_VERSION as u64).to_le_bytes(), h);
    fnv1a(&(size_of::<FrameHeader>() as u64).to_le_bytes(), h)
};

/// The payload bytes a publisher created for `width x height` frames reserves per sample.
pub fn frame_capacity(width: u32, height: u32) -> usize {
    width as usize * height as usize * RESERVED_BYTES_PER_PIXEL
}

/// The data service name for `camera`.
pub fn service_name(camera: &str) -> String {
    format!("flowactor/frames/{camera}/{LAYOUT_HASH:016x}")
}

/// The wake-up event service name for `camera`.
pub fn event_name(camera: &str) -> String {
    format!("{}/event", service_name(camera))
}

/// A frame transport failure, naming the camera and the step.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum FrameError {
    #[error("iceoryx2 frames, camera `{camera}`: {step} failed: {reason}")]
    Ipc { camera: String, step: &'static str, reason: String },
    #[error("frame from camera `{camera}`: {reason}")]
    BadFrame { camera: String, reason: String },
}

fn ipc<'a>(camera: &'a str, step: &'static str) -> impl FnOnce(String) -> FrameError + 'a {
    move |reason| FrameError::Ipc { camera: camera.to_owned(), step, reason }
}

/// What startup cleanup found.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Cleanup {
    pub removed_dead_nodes: u64,
    pub failed: u64,
}

type Service = ipc::Service;

/// Nodes of processes that died without cleaning up (for a startup self-check and tests).
pub fn count_dead_nodes() -> Result<usize, FrameError> {
    let mut dead = 0;
    Node::<Service>::list(Config::global_config(), |state| {
        if matches!(state, NodeState::Dead(_)) {
            dead += 1;
        }
        CallbackProgression::Continue
    })
    .map_err(|e| ipc("*", "listing nodes")(format!("{e:?}")))?;
    Ok(dead)
}

struct Ports {
    node: Node<Service>,
    pubsub: iceoryx2::service::port_factory::publish_subscribe::PortFactory<Service, [u8], FrameHeader>,
    event: iceoryx2::service::port_factory::event::PortFactory<Service>,
    cleanup: Cleanup,
}

fn open_ports(camera: &str, node_name: &str) -> Result<Ports, FrameError> {
    let name = NodeName::new(node_name).map_err(|e| ipc(camera, "node name")(format!("{e:?}")))?;
    let node = NodeBuilder::new()
        .name(&name)
        // The bridge handles signals itself (Ctrl-C holds the arms first).
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<Service>()
        .map_err(|e| ipc(camera, "node creation")(format!("{e:?}")))?;
    let state = node.try_cleanup_dead_nodes();
    let cleanup = Cleanup { removed_dead_nodes: state.cleanups, failed: state.failed_cleanups };
    let sname = ServiceName::new(&service_name(camera)).map_err(|e| ipc(camera, "service name")(format!("{e:?}")))?;
    let pubsub = node
        .service_builder(&sname)
        .publish_subscribe::<[u8]>()
        .user_header::<FrameHeader>()
        // Newest wins: a slow reader loses old frames, never stalls the camera.
        .enable_safe_overflow(true)
        .subscriber_max_buffer_size(2)
        .history_size(0)
        .max_publishers(1)
        .max_subscribers(4)
        .open_or_create()
        .map_err(|e| ipc(camera, "publish-subscribe service")(format!("{e:?}")))?;
    let ename = ServiceName::new(&event_name(camera)).map_err(|e| ipc(camera, "event name")(format!("{e:?}")))?;
    let event = node
        .service_builder(&ename)
        .event()
        .open_or_create()
        .map_err(|e| ipc(camera, "event service")(format!("{e:?}")))?;
    Ok(Ports { node, pubsub, event, cleanup })
}

/// Publishes one camera's frames.
pub struct FramePublisher {
    camera: String,
    camera_id: u32,
    capacity: usize,
    publisher: Publisher<Service, [u8], FrameHeader>,
    notifier: Notifier<Service>,
    sequence: u64,
    cleanup: Cleanup,
    _node: Node<Service>,
}

impl std::fmt::Debug for FramePublisher {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("FramePublisher")
            .field("camera", &self.camera)
            .field("capacity", &self.capacity)
            .field("sequence", &self.sequence)
            .finish()
    }
}

/// Pixels of a frame to publish.
#[derive(Debug, Clone, Copy)]
pub struct FrameData<'a> {
    pub width: u32,
    pub height: u32,
    pub rgb: &'a [u8],
    pub depth: &'a [u8],
    pub depth_encoding: DepthEncoding,
    pub capture_time_ns: u64,
    /// The camera matrix of this size (the driver's camera info), if known.
    pub intrinsics: Option<[[f64; 3]; 3]>,
}

/// What [`FramePublisher::send`] checks and writes, whatever holds the depth.
struct Sending<'a> {
    width: u32,
    height: u32,
    rgb: &'a [u8],
    depth_encoding: DepthEncoding,
    /// Bytes of depth `write_depth` writes.
    depth_len: usize,
    capture_time_ns: u64,
    intrinsics: Option<[[f64; 3]; 3]>,
}

fn encoding_code(e: DepthEncoding) -> (u32, usize) {
    match e {
        DepthEncoding::U16Millimetres => (DEPTH_U16_MM, 2),
        DepthEncoding::F32Metres => (DEPTH_F32_M, 4),
    }
}

impl FramePublisher {
    /// Opens (or creates) camera `camera`'s services; `camera_id` is its robot-file index.
    /// Shared memory is reserved for frames of up to `width x height` pixels (the robot file's
    /// camera size), with either depth encoding.
    pub fn create(camera: &str, camera_id: u32, width: u32, height: u32) -> Result<Self, FrameError> {
        if width == 0 || height == 0 || width > FRAME_MAX_SIDE || height > FRAME_MAX_SIDE {
            return Err(FrameError::BadFrame {
                camera: camera.to_owned(),
                reason: format!("cannot reserve {width}x{height} frames (1 to {FRAME_MAX_SIDE} pixels a side)"),
            });
        }
        let capacity = frame_capacity(width, height);
        let ports = open_ports(camera, &format!("flowactor-frames-pub-{camera}"))?;
        let publisher = ports
            .pubsub
            .publisher_builder()
            .initial_max_slice_len(capacity)
            .max_loaned_samples(2)
            .create()
            .map_err(|e| ipc(camera, "publisher")(format!("{e:?}")))?;
        let notifier =
            ports.event.notifier_builder().create().map_err(|e| ipc(camera, "notifier")(format!("{e:?}")))?;
        Ok(Self {
            camera: camera.to_owned(),
            camera_id,
            capacity,
            publisher,
            notifier,
            sequence: 0,
            cleanup: ports.cleanup,
            _node: ports.node,
        })
    }

    /// What startup cleanup removed.
    pub fn cleanup(&self) -> Cleanup {
        self.cleanup
    }

    /// Copies `data` into shared memory once, sends it and wakes the readers; returns the
    /// sequence number used.
    pub fn publish(&mut self, data: &FrameData<'_>) -> Result<u64, FrameError> {
        let sent = Sending {
            width: data.width,
            height: data.height,
            rgb: data.rgb,
            depth_encoding: data.depth_encoding,
            depth_len: data.depth.len(),
            capture_time_ns: data.capture_time_ns,
            intrinsics: data.intrinsics,
        };
        self.send(&sent, |out| {
            out.write_copy_of_slice(data.depth);
        })
    }

    /// Publishes a frame the bridge holds (what the gateway forwards), its depth written once,
    /// as little-endian bytes, straight into shared memory.
    pub fn publish_frame(&mut self, frame: &ReceivedFrame, capture_time_ns: u64) -> Result<u64, FrameError> {
        let sent = Sending {
            width: frame.width,
            height: frame.height,
            rgb: &frame.rgb,
            depth_encoding: frame.depth.encoding(),
            depth_len: frame.depth.byte_len(),
            capture_time_ns,
            intrinsics: frame.intrinsics,
        };
        self.send(&sent, |out| frame.depth.write_le(out))
    }

    /// Checks `data` against this publisher, loans a sample, writes the header, the rgb and (with
    /// `write_depth`, into exactly `depth_len` bytes) the depth, sends it and wakes the readers.
    fn send(
        &mut self,
        data: &Sending<'_>,
        write_depth: impl FnOnce(&mut [MaybeUninit<u8>]),
    ) -> Result<u64, FrameError> {
        let bad = |reason: String| FrameError::BadFrame { camera: self.camera.clone(), reason };
        let (w, h) = (data.width as usize, data.height as usize);
        let (code, depth_bytes) = encoding_code(data.depth_encoding);
        if w == 0 || h == 0 || w * h * (3 + depth_bytes) > self.capacity {
            return Err(bad(format!(
                "a {w}x{h} frame does not fit the {} bytes this publisher reserved (create it for the camera's size)",
                self.capacity
            )));
        }
        let intrinsics = match data.intrinsics {
            None => [0.0; 4],
            Some(k) => {
                let v = [k[0][0], k[1][1], k[0][2], k[1][2]];
                let skewless = k[0][1] == 0.0 && k[1][0] == 0.0 && k[2] == [0.0, 0.0, 1.0];
                if !skewless || !pinhole(&v) {
                    return Err(bad(format!("intrinsics {k:?} are not a pinhole camera matrix")));
                }
                v
            }
        };
        if data.rgb.len() != w * h * 3 || data.depth_len != w * h * depth_bytes {
            return Err(bad(format!(
                "{w}x{h} needs {} rgb and {} depth bytes, got {} and {}",
                w * h * 3,
                w * h * depth_bytes,
                data.rgb.len(),
                data.depth_len
            )));
        }
        self.sequence += 1;
        let header = FrameHeader {
            magic: FRAME_MAGIC,
            layout_version: LAYOUT_VERSION,
            camera_id: self.camera_id,
            depth_encoding: code,
            sequence: self.sequence,
            capture_time_ns: data.capture_time_ns,
            width: data.width,
            height: data.height,
            intrinsics,
        };
        let len = data.rgb.len() + data.depth_len;
        let mut sample =
            self.publisher.loan_slice_uninit(len).map_err(|e| ipc(&self.camera, "loan")(format!("{e:?}")))?;
        *sample.user_header_mut() = header;
        let payload: &mut [MaybeUninit<u8>] = sample.payload_mut();
        let (rgb, depth) = payload.split_at_mut(data.rgb.len());
        rgb.write_copy_of_slice(data.rgb);
        write_depth(depth);
        // SAFETY: the payload is exactly `len` bytes; the rgb half was written just above and
        // `write_depth` writes the whole depth half (`depth_len` bytes, checked against the
        // frame's pixels above).
        let sample = unsafe { sample.assume_init() };
        sample.send().map_err(|e| ipc(&self.camera, "send")(format!("{e:?}")))?;
        self.notifier.notify().map_err(|e| ipc(&self.camera, "notify")(format!("{e:?}")))?;
        Ok(self.sequence)
    }
}

/// A received frame, read in place in shared memory: its checked header and pixels.
#[derive(Debug, Clone, Copy)]
pub struct FrameView<'a> {
    pub header: FrameHeader,
    /// `width * height * 3` bytes of rgb8.
    pub rgb: &'a [u8],
    /// `width * height` depth pixels, little endian, 2 or 4 bytes each.
    pub depth: &'a [u8],
}

/// Reads one camera's frames, newest first.
pub struct FrameSubscriber {
    camera: String,
    subscriber: Subscriber<Service, [u8], FrameHeader>,
    listener: Listener<Service>,
    last_sequence: u64,
    dropped: u64,
    cleanup: Cleanup,
    _node: Node<Service>,
}

impl std::fmt::Debug for FrameSubscriber {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("FrameSubscriber").field("camera", &self.camera).field("dropped", &self.dropped).finish()
    }
}

impl FrameSubscriber {
    /// Opens (or creates) camera `camera`'s services; `reader` names this process's node.
    pub fn create(camera: &str, reader: &str) -> Result<Self, FrameError> {
        let ports = open_ports(camera, &format!("flowactor-frames-sub-{reader}-{camera}"))?;
        let subscriber =
            ports.pubsub.subscriber_builder().create().map_err(|e| ipc(camera, "subscriber")(format!("{e:?}")))?;
        let listener =
            ports.event.listener_builder().create().map_err(|e| ipc(camera, "listener")(format!("{e:?}")))?;
        Ok(Self {
            camera: camera.to_owned(),
            subscriber,
            listener,
            last_sequence: 0,
            dropped: 0,
            cleanup: ports.cleanup,
            _node: ports.node,
        })
    }

    /// What startup cleanup removed.
    pub fn cleanup(&self) -> Cleanup {
        self.cleanup
    }

    /// Frames missed (sequence gaps) so far.
    pub fn dropped(&self) -> u64 {
        self.dropped
    }

    /// Sleeps until a publisher notifies or `timeout` passes; returns whether it was woken.
    pub fn wait(&self, timeout: Duration) -> Result<bool, FrameError> {
        let mut woke = false;
        self.listener.timed_wait(|_| woke = true, timeout).map_err(|e| ipc(&self.camera, "wait")(format!("{e:?}")))?;
        Ok(woke)
    }

    /// Applies `f` to the newest waiting frame (older waiting frames are released unread and
    /// counted as dropped); `None` if nothing new arrived. The header is checked against the
    /// payload first.
    pub fn take_newest<R>(&mut self, f: impl FnOnce(FrameView<'_>) -> R) -> Result<Option<R>, FrameError> {
        let mut newest = None;
        loop {
            match self.subscriber.receive() {
                Ok(Some(s)) => newest = Some(s),
                Ok(None) => break,
                Err(e) => return Err(ipc(&self.camera, "receive")(format!("{e:?}"))),
            }
        }
        let Some(sample) = newest else { return Ok(None) };
        let header = *sample.user_header();
        let rgb_len = check_header(&self.camera, &header, sample.payload().len())?;
        let seq = header.sequence;
        if seq > self.last_sequence {
            self.dropped += seq - self.last_sequence - 1;
        }
        // A restarted publisher starts again at 1: follow it.
        self.last_sequence = seq;
        let (rgb, depth) = sample.payload().split_at(rgb_len);
        Ok(Some(f(FrameView { header, rgb, depth })))
    }
}

/// `[fx, fy, cx, cy]` finite, with positive focal lengths.
fn pinhole(k: &[f64; 4]) -> bool {
    k.iter().all(|v| v.is_finite()) && k[0] > 0.0 && k[1] > 0.0
}

/// Checks a header against its payload's length; returns the rgb part's length.
fn check_header(camera: &str, h: &FrameHeader, payload: usize) -> Result<usize, FrameError> {
    let bad = |reason: String| Err(FrameError::BadFrame { camera: camera.to_owned(), reason });
    if h.magic != FRAME_MAGIC || h.layout_version != LAYOUT_VERSION {
        return bad(format!("magic {:#x} / layout version {} is not ours", h.magic, h.layout_version));
    }
    let (w, hh) = (h.width, h.height);
    if w == 0 || hh == 0 || w > FRAME_MAX_SIDE || hh > FRAME_MAX_SIDE {
        return bad(format!("{w}x{hh} is not a frame size (1 to {FRAME_MAX_SIDE} pixels a side)"));
    }
    let depth_bytes = match h.depth_encoding {
        DEPTH_U16_MM => 2,
        DEPTH_F32_M => 4,
        other => return bad(format!("unknown depth encoding {other}")),
    };
    let k = h.intrinsics;
    if k != [0.0; 4] && !pinhole(&k) {
        return bad(format!("intrinsics [fx, fy, cx, cy] = {k:?} are neither a pinhole camera nor all zero"));
    }
    let pixels = w as usize * hh as usize;
    if payload != pixels * (3 + depth_bytes) {
        return bad(format!(
            "a {w}x{hh} frame with {depth_bytes}-byte depth needs {} payload bytes, the sample has {payload}",
            pixels * (3 + depth_bytes)
        ));
    }
    Ok(pixels * 3)
}

impl FrameView<'_> {
    /// The frame as the observation assembler keeps it (copies the pixels into `reuse`'s
    /// buffers when given).
    pub fn to_frame(&self, received: Nanos, reuse: Option<ReceivedFrame>) -> ReceivedFrame {
        let h = &self.header;
        let encoding =
            if h.depth_encoding == DEPTH_F32_M { DepthEncoding::F32Metres } else { DepthEncoding::U16Millimetres };
        let mut f = reuse.unwrap_or_else(|| ReceivedFrame {
            camera: 0,
            sequence: 0,
            stamp: 0,
            received: 0,
            width: 0,
            height: 0,
            rgb: Vec::new(),
            depth: DepthPixels::default(),
            intrinsics: None,
        });
        f.camera = u16::try_from(h.camera_id).unwrap_or(u16::MAX);
        f.sequence = h.sequence;
        f.stamp = h.capture_time_ns;
        f.received = received;
        f.width = h.width;
        f.height = h.height;
        let [fx, fy, cx, cy] = h.intrinsics;
        f.intrinsics = (fx > 0.0).then_some([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]]);
        f.rgb.clear();
        f.rgb.extend_from_slice(self.rgb);
        f.depth.set_from_le_rows(encoding, std::iter::once(self.depth));
        f
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn layout_is_fixed_and_named() {
        assert_eq!(size_of::<FrameHeader>(), 72);
        assert_eq!(align_of::<FrameHeader>(), 8);
        assert_eq!(frame_capacity(1280, 720), 1280 * 720 * 7);
        let n = service_name("cam_high");
        assert!(n.starts_with("flowactor/frames/cam_high/") && n.len() == "flowactor/frames/cam_high/".len() + 16);
        assert_eq!(event_name("cam_high"), format!("{n}/event"));
    }

    #[test]
    fn headers_are_checked_against_the_payload() {
        let h = FrameHeader {
            magic: FRAME_MAGIC,
            layout_version: LAYOUT_VERSION,
            camera_id: 0,
            depth_encoding: DEPTH_U16_MM,
            sequence: 1,
            capture_time_ns: 0,
            width: 640,
            height: 480,
            intrinsics: [0.0; 4],
        };
        assert_eq!(check_header("c", &h, 640 * 480 * 5).unwrap(), 640 * 480 * 3);
        let k = FrameHeader { intrinsics: [600.0, 600.0, 319.5, 239.5], ..h };
        assert!(check_header("c", &k, 640 * 480 * 5).is_ok());
        for bad in [[0.0, 600.0, 319.5, 239.5], [600.0, f64::NAN, 319.5, 239.5], [-1.0, 600.0, 0.0, 0.0]] {
            let err = check_header("c", &FrameHeader { intrinsics: bad, ..h }, 640 * 480 * 5).unwrap_err().to_string();
            assert!(err.contains("intrinsics"), "{err}");
        }
        let err = check_header("c", &h, 640 * 480 * 5 - 1).unwrap_err().to_string();
        assert!(err.contains("camera `c`") && err.contains("payload bytes"), "{err}");
        let f32 = FrameHeader { depth_encoding: DEPTH_F32_M, ..h };
        assert!(check_header("c", &f32, 640 * 480 * 5).is_err());
        assert!(
            check_header("c", &FrameHeader { depth_encoding: 9, ..h }, 0)
                .unwrap_err()
                .to_string()
                .contains("encoding 9")
        );
        assert!(check_header("c", &FrameHeader { width: 0, ..h }, 0).is_err());
        assert!(check_header("c", &FrameHeader { magic: 0, ..h }, 0).unwrap_err().to_string().contains("not ours"));
    }
}
