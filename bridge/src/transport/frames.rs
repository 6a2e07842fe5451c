//! Same-host RGB-D frames over iceoryx2 shared memory.
//!
//! What it is for: a camera driver on the robot computer (or `flowactor-frames`, or a test)
//! writes each frame once into shared memory; the bridge reads it in place. Layout:
//! [`RgbdFrame`], `#[repr(C)]`: a [`FrameHeader`] (magic, layout version, camera id, depth
//! encoding, sequence, capture time, width, height) then fixed-capacity RGB and depth arrays for
//! up to [`FRAME_MAX_WIDTH`] x [`FRAME_MAX_HEIGHT`] pixels, row-major, packed from the start.
//!
//! Service names (docs/PROTOCOL.md): `flowactor/frames/<camera>/<layout hash>` for the data
//! (publish-subscribe of `RgbdFrame`) and the same name plus `/event` for the wake-up (event
//! service: the publisher notifies after each send, so the reader sleeps in the kernel instead of
//! polling). The layout hash ([`LAYOUT_HASH`]) changes with the frame's size or field layout, so
//! two builds with different layouts never open the same service and misread each other.
//!
//! Startup removes what processes killed earlier left behind: their shared memory segments and
//! their ports in the services, which would otherwise count against the service's port limits
//! (one publisher per camera). iceoryx2 0.10 already does this when a node is created
//! (`cleanup_dead_nodes_on_creation`, default on; measured in `tests/iceoryx2_loopback.rs`); the
//! bridge calls [`Node::try_cleanup_dead_nodes`] again after creating its node, so the cleanup
//! also happens under an `iceoryx2.toml` that turns the default off, and reports what it removed.
//!
//! What it must never do: trust a header (width, height and encoding are checked against the
//! layout before any pixel is read), copy a frame on the publish path more than once, or build a
//! 450 KB frame on the stack. iceoryx2 ports are not `Send`: create them on the thread that
//! uses them.

use std::mem::MaybeUninit;
use std::ptr;
use std::time::Duration;

use flowactor_runtime::config::robot::DepthEncoding;
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;

use crate::clock::Nanos;
use crate::observation::Frame;

/// Widest frame the layout holds.
pub const FRAME_MAX_WIDTH: usize = 256;
/// Tallest frame the layout holds.
pub const FRAME_MAX_HEIGHT: usize = 256;
const PIXELS: usize = FRAME_MAX_WIDTH * FRAME_MAX_HEIGHT;
/// Bytes per depth pixel the layout reserves (enough for `32FC1`).
const DEPTH_STRIDE: usize = 4;
/// `"FAF1"`: identifies a flowactor frame.
pub const FRAME_MAGIC: u32 = u32::from_le_bytes(*b"FAF1");
/// Bumped whenever [`RgbdFrame`] changes.
pub const LAYOUT_VERSION: u32 = 1;

/// Depth encodings on the wire (`FrameHeader::depth_encoding`).
pub const DEPTH_U16_MM: u32 = 1;
pub const DEPTH_F32_M: u32 = 2;

/// The fixed part of a frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ZeroCopySend)]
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
}

/// One RGB-D frame in shared memory.
#[derive(Debug, ZeroCopySend)]
#[repr(C)]
pub struct RgbdFrame {
    pub header: FrameHeader,
    /// `width * height * 3` bytes of rgb8 from the start.
    pub rgb: [u8; PIXELS * 3],
    /// `width * height` depth pixels from the start, little endian, 2 or 4 bytes each.
    pub depth: [u8; PIXELS * DEPTH_STRIDE],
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

/// A hash of the payload layout: field list, capacities, version and total size.
pub const LAYOUT_HASH: u64 = {
    let h = fnv1a(
        b"flowactor.RgbdFrame:magic u32,layout_version u32,camera_id u32,depth_encoding u32,sequence u64,\
          capture_time_ns u64,width u32,height u32,rgb u8[256*256*3],depth u8[256*256*4]",
        0xcbf2_9ce4_8422_2325,
    );
    let h = fnv1a(&(LAYOUT_VERSION as u64).to_le_bytes(), h);
    fnv1a(&(size_of::<RgbdFrame>() as u64).to_le_bytes(), h)
};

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
    pubsub: iceoryx2::service::port_factory::publish_subscribe::PortFactory<Service, RgbdFrame, ()>,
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
        .publish_subscribe::<RgbdFrame>()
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
    publisher: Publisher<Service, RgbdFrame, ()>,
    notifier: Notifier<Service>,
    sequence: u64,
    cleanup: Cleanup,
    _node: Node<Service>,
}

impl std::fmt::Debug for FramePublisher {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("FramePublisher").field("camera", &self.camera).field("sequence", &self.sequence).finish()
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
}

fn encoding_code(e: DepthEncoding) -> (u32, usize) {
    match e {
        DepthEncoding::U16Millimetres => (DEPTH_U16_MM, 2),
        DepthEncoding::F32Metres => (DEPTH_F32_M, 4),
    }
}

impl FramePublisher {
    /// Opens (or creates) camera `camera`'s services; `camera_id` is its robot-file index.
    pub fn create(camera: &str, camera_id: u32) -> Result<Self, FrameError> {
        let ports = open_ports(camera, &format!("flowactor-frames-pub-{camera}"))?;
        let publisher = ports
            .pubsub
            .publisher_builder()
            .max_loaned_samples(2)
            .create()
            .map_err(|e| ipc(camera, "publisher")(format!("{e:?}")))?;
        let notifier =
            ports.event.notifier_builder().create().map_err(|e| ipc(camera, "notifier")(format!("{e:?}")))?;
        Ok(Self {
            camera: camera.to_owned(),
            camera_id,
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
        let bad = |reason: String| FrameError::BadFrame { camera: self.camera.clone(), reason };
        let (w, h) = (data.width as usize, data.height as usize);
        if w == 0 || h == 0 || w > FRAME_MAX_WIDTH || h > FRAME_MAX_HEIGHT {
            return Err(bad(format!("{w}x{h} does not fit the {FRAME_MAX_WIDTH}x{FRAME_MAX_HEIGHT} layout")));
        }
        let (code, depth_bytes) = encoding_code(data.depth_encoding);
        if data.rgb.len() != w * h * 3 || data.depth.len() != w * h * depth_bytes {
            return Err(bad(format!(
                "{w}x{h} needs {} rgb and {} depth bytes, got {} and {}",
                w * h * 3,
                w * h * depth_bytes,
                data.rgb.len(),
                data.depth.len()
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
        };
        let mut sample = self.publisher.loan_uninit().map_err(|e| ipc(&self.camera, "loan")(format!("{e:?}")))?;
        let p: *mut RgbdFrame = MaybeUninit::as_mut_ptr(sample.payload_mut());
        // SAFETY: `p` points to a loaned, properly aligned `RgbdFrame` in shared memory that only
        // this sample can reach. Every byte of it is written below (header; the used parts of
        // both arrays from `data`, whose lengths were checked against the capacity; the rest of
        // both arrays zeroed), and all-bytes-initialised is a valid `RgbdFrame` (integers and byte
        // arrays only), so `assume_init` afterwards is sound.
        let sample = unsafe {
            ptr::addr_of_mut!((*p).header).write(header);
            let rgb = ptr::addr_of_mut!((*p).rgb).cast::<u8>();
            ptr::copy_nonoverlapping(data.rgb.as_ptr(), rgb, data.rgb.len());
            ptr::write_bytes(rgb.add(data.rgb.len()), 0, PIXELS * 3 - data.rgb.len());
            let depth = ptr::addr_of_mut!((*p).depth).cast::<u8>();
            ptr::copy_nonoverlapping(data.depth.as_ptr(), depth, data.depth.len());
            ptr::write_bytes(depth.add(data.depth.len()), 0, PIXELS * DEPTH_STRIDE - data.depth.len());
            sample.assume_init()
        };
        sample.send().map_err(|e| ipc(&self.camera, "send")(format!("{e:?}")))?;
        self.notifier.notify().map_err(|e| ipc(&self.camera, "notify")(format!("{e:?}")))?;
        Ok(self.sequence)
    }
}

/// Reads one camera's frames, newest first.
pub struct FrameSubscriber {
    camera: String,
    subscriber: Subscriber<Service, RgbdFrame, ()>,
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
    /// counted as dropped); `None` if nothing new arrived. The header is checked first.
    pub fn take_newest<R>(&mut self, f: impl FnOnce(&RgbdFrame) -> R) -> Result<Option<R>, FrameError> {
        let mut newest = None;
        loop {
            match self.subscriber.receive() {
                Ok(Some(s)) => newest = Some(s),
                Ok(None) => break,
                Err(e) => return Err(ipc(&self.camera, "receive")(format!("{e:?}"))),
            }
        }
        let Some(sample) = newest else { return Ok(None) };
        let frame: &RgbdFrame = sample.payload();
        check_header(&self.camera, &frame.header)?;
        let seq = frame.header.sequence;
        if seq > self.last_sequence {
            self.dropped += seq - self.last_sequence - 1;
        }
        // A restarted publisher starts again at 1: follow it.
        self.last_sequence = seq;
        Ok(Some(f(frame)))
    }
}

fn check_header(camera: &str, h: &FrameHeader) -> Result<(), FrameError> {
    let bad = |reason: String| Err(FrameError::BadFrame { camera: camera.to_owned(), reason });
    if h.magic != FRAME_MAGIC || h.layout_version != LAYOUT_VERSION {
        return bad(format!("magic {:#x} / layout version {} is not ours", h.magic, h.layout_version));
    }
    let (w, hh) = (h.width as usize, h.height as usize);
    if w == 0 || hh == 0 || w > FRAME_MAX_WIDTH || hh > FRAME_MAX_HEIGHT {
        return bad(format!("{w}x{hh} does not fit the layout"));
    }
    if h.depth_encoding != DEPTH_U16_MM && h.depth_encoding != DEPTH_F32_M {
        return bad(format!("unknown depth encoding {}", h.depth_encoding));
    }
    Ok(())
}

impl RgbdFrame {
    /// The frame as the observation assembler keeps it (copies the used pixels into `reuse`'s
    /// buffers when given). The header must have passed the subscriber's check.
    pub fn to_frame(&self, received: Nanos, reuse: Option<Frame>) -> Frame {
        let h = &self.header;
        let pixels = h.width as usize * h.height as usize;
        let (encoding, stride) = if h.depth_encoding == DEPTH_F32_M {
            (DepthEncoding::F32Metres, 4)
        } else {
            (DepthEncoding::U16Millimetres, 2)
        };
        let mut f = reuse.unwrap_or_else(|| Frame {
            camera: 0,
            sequence: 0,
            stamp: 0,
            received: 0,
            width: 0,
            height: 0,
            rgb: Vec::new(),
            depth: Vec::new(),
            depth_encoding: encoding,
        });
        f.camera = u16::try_from(h.camera_id).unwrap_or(u16::MAX);
        f.sequence = h.sequence;
        f.stamp = h.capture_time_ns;
        f.received = received;
        f.width = h.width;
        f.height = h.height;
        f.depth_encoding = encoding;
        f.rgb.clear();
        f.rgb.extend_from_slice(&self.rgb[..(pixels * 3).min(self.rgb.len())]);
        f.depth.clear();
        f.depth.extend_from_slice(&self.depth[..(pixels * stride).min(self.depth.len())]);
        f
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn layout_is_fixed_and_named() {
        assert_eq!(size_of::<FrameHeader>(), 40);
        assert_eq!(std::mem::offset_of!(RgbdFrame, rgb), 40);
        assert_eq!(size_of::<RgbdFrame>(), 40 + 256 * 256 * 7);
        assert_eq!(align_of::<RgbdFrame>(), 8);
        let n = service_name("cam_high");
        assert!(n.starts_with("flowactor/frames/cam_high/") && n.len() == "flowactor/frames/cam_high/".len() + 16);
        assert_eq!(event_name("cam_high"), format!("{n}/event"));
    }
}
