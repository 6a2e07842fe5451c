//! Transport latency benchmark: one-way latency of RGB-D frames (640x480 unless told) between two
//! processes.
//!
//! What it is for: `flowactor bench-transport`, which calls [`run`]; the publishing child is the
//! calling program re-executed with `<child command> --child <mode> <arg> <frames> <rate> <WxH>`,
//! served by [`child`]. Seven paths, each
//! measured with a child process publishing at a fixed rate and this process receiving;
//! latency = receive time - the publisher's `CLOCK_REALTIME` stamp (same host, same clock):
//!
//! - `iceoryx2-raw`: the library floor: a byte slice of the same size with the stamp as its user
//!   header, loan, copy, send, notify; the reader wakes on the event and reads the stamp in place;
//! - `iceoryx2-bridge`: `FramePublisher` -> `FrameSubscriber::take_newest` with header checks and
//!   the copy into the observation's `ReceivedFrame` (what the policy thread pays);
//! - `zenoh-raw`: the library floor: one `put` of the same number of bytes (TCP loopback,
//!   blocking congestion control), read in the subscriber callback;
//! - `zenoh-bridge`: the ROS path: colour and depth as two CDR `sensor_msgs/Image` samples with
//!   attachments (`RosPublisher`), decoded in the callback; latency is taken at the depth image;
//! - `zenoh-raw-shm`, `zenoh-bridge-shm`: the same two with Zenoh's shared memory on in both
//!   processes (`shared_memory = true`): the images pass as references into a shared segment; the
//!   report says how many arrived that way;
//! - `zenoh-gateway-iceoryx2`: what a robot with real drivers and `shared_memory_frames` runs:
//!   the child publishes as in `zenoh-bridge`, this process runs the frames gateway
//!   ([`crate::transport::gateway`]: decode, pair, convert, publish into shared memory) on a thread and reads
//!   the frame as `iceoryx2-bridge` does; latency is taken when the frame is in the observation's
//!   `ReceivedFrame`.
//!
//! What it must never do: leave loopback, turn multicast scouting on, or report a path that
//! failed as measured (a failed path is a table row saying so).

use std::ffi::OsString;
use std::process::{Command, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use crate::codecs::{Header, Image, RosMessage, Time, TypeHashMode};
use crate::transport::frames::{FrameData, FramePublisher, FrameSubscriber};
use crate::transport::gateway::{GatewaySettings, serve};
use crate::transport::zenoh_io::{Delivery, Keys, RosPublisher, open_session};
use flowactor_runtime::config::robot::{
    CameraConfig, CameraTopics, DepthConfig, DepthEncoding, Intrinsics, KeyStyle, Pose, ZenohConfig, ZenohMode,
};
use iceoryx2::prelude::*;
use zenoh::Wait;

const TOPIC_RGB: &str = "/bench/color";
const TOPIC_DEPTH: &str = "/bench/depth";

/// A frame size, written `WxH` (or `N` for N x N).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FrameSize {
    pub width: u32,
    pub height: u32,
}

impl FrameSize {
    fn pixels(self) -> usize {
        self.width as usize * self.height as usize
    }
}

impl std::fmt::Display for FrameSize {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}x{}", self.width, self.height)
    }
}

impl std::str::FromStr for FrameSize {
    type Err = String;
    fn from_str(v: &str) -> Result<Self, String> {
        let side = |t: &str| match t.parse::<u32>() {
            Ok(n) if (1..=8192).contains(&n) => Ok(n),
            _ => Err(format!("`{v}` is not a frame size: expected WxH (or N), 1 to 8192 pixels a side")),
        };
        match v.split_once('x') {
            Some((w, h)) => Ok(Self { width: side(w)?, height: side(h)? }),
            None => side(v).map(|n| Self { width: n, height: n }),
        }
    }
}

/// Any failure of a benchmark path, as text for its table row.
pub type BoxError = Box<dyn std::error::Error + Send + Sync>;

/// Paths measured, in table order.
pub const MODES: [&str; 7] = [
    "iceoryx2-raw",
    "iceoryx2-bridge",
    "zenoh-raw",
    "zenoh-raw-shm",
    "zenoh-bridge",
    "zenoh-bridge-shm",
    "zenoh-gateway-iceoryx2",
];

/// The `-shm` paths: both sessions with Zenoh's shared memory on (its implicit transport
/// optimisation puts each image into the publisher's pool; the reader maps it).
fn zenoh_shm(mode: &str) -> bool {
    mode.ends_with("-shm")
}

fn unix_ns() -> u64 {
    SystemTime::now().duration_since(UNIX_EPOCH).map_or(0, |d| d.as_nanos() as u64)
}

fn source(size: FrameSize) -> (Vec<u8>, Vec<u8>) {
    // A camera-like buffer (not zeros: zero pages are unrealistically cheap to read).
    let rgb = (0..size.pixels() * 3).map(|i| (i * 31 % 251) as u8).collect();
    let depth = (0..size.pixels() * 2).map(|i| (i * 17 % 253) as u8).collect();
    (rgb, depth)
}

fn pace(start: Instant, period: Duration, n: u64) {
    let next = start + period.mul_f64(n as f64);
    std::thread::sleep(next.saturating_duration_since(Instant::now()));
}

fn zenoh_cfg(port: u16, listen: bool, shared_memory: bool) -> ZenohConfig {
    let ep = vec![format!("tcp/127.0.0.1:{port}")];
    ZenohConfig {
        mode: ZenohMode::Peer,
        connect: if listen { vec![] } else { ep.clone() },
        listen: if listen { ep } else { vec![] },
        multicast_scouting: false,
        shared_memory,
        config: None,
    }
}

/// The camera the gateway path serves: the child's two topics at `size`.
fn bench_camera(name: &str, size: FrameSize) -> CameraConfig {
    CameraConfig {
        name: name.to_owned(),
        width: size.width,
        height: size.height,
        // Unused by the gateway (it moves pixels, not geometry).
        intrinsics: Intrinsics {
            fx: f64::from(size.width),
            fy: f64::from(size.width),
            cx: f64::from(size.width) / 2.0,
            cy: f64::from(size.height) / 2.0,
        },
        mount: "world".into(),
        camera_to_mount: Pose { translation: [0.0; 3], rotation: [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]] },
        depth: DepthConfig { encoding: DepthEncoding::U16Millimetres, near: 0.1, far: 2.0 },
        topics: CameraTopics { color: TOPIC_RGB.into(), depth: TOPIC_DEPTH.into(), info: "/bench/camera_info".into() },
    }
}

fn keys() -> Keys {
    Keys { style: KeyStyle::RmwZenoh, domain: 0, hash: TypeHashMode::Jazzy }
}

fn iox_raw_service(
    node: &Node<ipc::Service>,
    name: &str,
) -> Result<iceoryx2::service::port_factory::publish_subscribe::PortFactory<ipc::Service, [u8], u64>, BoxError> {
    Ok(node
        .service_builder(&ServiceName::new(name)?)
        .publish_subscribe::<[u8]>()
        .user_header::<u64>()
        .enable_safe_overflow(true)
        .subscriber_max_buffer_size(2)
        .history_size(0)
        .open_or_create()?)
}

/// The publishing side of `mode` (what `--child` runs).
pub fn child(mode: &str, arg: &str, frames: u64, rate: f64, size: FrameSize) -> Result<(), BoxError> {
    let (rgb, depth) = source(size);
    let period = Duration::from_secs_f64(1.0 / rate);
    // Give the reader time to connect.
    std::thread::sleep(Duration::from_millis(300));
    let start = Instant::now();
    match mode {
        "iceoryx2-raw" => {
            let node = NodeBuilder::new().create::<ipc::Service>()?;
            let svc = iox_raw_service(&node, arg)?;
            let ev = node.service_builder(&ServiceName::new(&format!("{arg}/event"))?).event().open_or_create()?;
            let publisher = svc.publisher_builder().initial_max_slice_len(rgb.len() + depth.len()).create()?;
            let notifier = ev.notifier_builder().create()?;
            for n in 1..=frames {
                let mut s = publisher.loan_slice_uninit(rgb.len() + depth.len())?;
                let (a, b) = s.payload_mut().split_at_mut(rgb.len());
                a.write_copy_of_slice(&rgb);
                b.write_copy_of_slice(&depth);
                *s.user_header_mut() = unix_ns();
                // SAFETY: both parts of the payload were written just above.
                let s = unsafe { s.assume_init() };
                s.send()?;
                notifier.notify()?;
                pace(start, period, n);
            }
        }
        "iceoryx2-bridge" => {
            let mut p = FramePublisher::create(arg, 0, size.width, size.height)?;
            for n in 1..=frames {
                let data = FrameData {
                    width: size.width,
                    height: size.height,
                    rgb: &rgb,
                    depth: &depth,
                    depth_encoding: DepthEncoding::U16Millimetres,
                    capture_time_ns: unix_ns(),
                    intrinsics: None,
                };
                p.publish(&data)?;
                pace(start, period, n);
            }
        }
        "zenoh-raw" | "zenoh-raw-shm" => {
            let session = open_session(&zenoh_cfg(arg.parse()?, false, zenoh_shm(mode)))?;
            let publisher = session
                .declare_publisher("bench/raw")
                .congestion_control(zenoh::qos::CongestionControl::Block)
                .express(true)
                .wait()
                .map_err(|e| e.to_string())?;
            let mut buf = Vec::with_capacity(rgb.len() + depth.len() + 8);
            for n in 1..=frames {
                buf.clear();
                buf.extend_from_slice(&unix_ns().to_le_bytes());
                buf.extend_from_slice(&rgb);
                buf.extend_from_slice(&depth);
                publisher.put(buf.clone()).wait().map_err(|e| e.to_string())?;
                pace(start, period, n);
            }
            std::thread::sleep(Duration::from_millis(200));
        }
        "zenoh-bridge" | "zenoh-bridge-shm" | "zenoh-gateway-iceoryx2" => {
            let session = open_session(&zenoh_cfg(arg.parse()?, false, zenoh_shm(mode)))?;
            let mut pc = RosPublisher::<Image>::declare(&session, &keys(), TOPIC_RGB, 1, Delivery::Block)?;
            let mut pd = RosPublisher::<Image>::declare(&session, &keys(), TOPIC_DEPTH, 2, Delivery::Block)?;
            let mut color = Image {
                height: size.height,
                width: size.width,
                encoding: "rgb8".into(),
                step: size.width * 3,
                data: rgb.clone(),
                ..Image::default()
            };
            let mut dimg = Image {
                height: size.height,
                width: size.width,
                encoding: "16UC1".into(),
                step: size.width * 2,
                data: depth.clone(),
                ..Image::default()
            };
            for n in 1..=frames {
                let t = unix_ns();
                let stamp = Time { sec: (t / 1_000_000_000) as i32, nanosec: (t % 1_000_000_000) as u32 };
                color.header = Header { stamp, frame_id: "cam".into() };
                dimg.header = color.header.clone();
                pc.publish(&color, t as i64)?;
                pd.publish(&dimg, t as i64)?;
                pace(start, period, n);
            }
            std::thread::sleep(Duration::from_millis(200));
        }
        other => return Err(format!("unknown mode {other}").into()),
    }
    Ok(())
}

fn spawn(
    child_cmd: &[OsString],
    mode: &str,
    arg: &str,
    frames: u64,
    rate: f64,
    size: FrameSize,
) -> Result<std::process::Child, BoxError> {
    let (program, prefix) = child_cmd.split_first().ok_or("empty child command")?;
    Ok(Command::new(program)
        .args(prefix)
        .args(["--child", mode, arg, &frames.to_string(), &rate.to_string(), &size.to_string()])
        .stdout(Stdio::null())
        .spawn()?)
}

/// The receiving side; returns latencies in nanoseconds, and how many of the frames arrived in
/// Zenoh's shared memory.
fn measure(
    child_cmd: &[OsString],
    mode: &str,
    frames: u64,
    rate: f64,
    size: FrameSize,
) -> Result<(Vec<u64>, u64), BoxError> {
    let in_shm = Arc::new(std::sync::atomic::AtomicU64::new(0));
    let deadline = Instant::now() + Duration::from_secs_f64(frames as f64 / rate + 20.0);
    let name = format!("flowactor/bench/{}/{mode}", std::process::id());
    let mut lat = Vec::with_capacity(frames as usize);
    match mode {
        "iceoryx2-raw" => {
            let node = NodeBuilder::new().create::<ipc::Service>()?;
            let svc = iox_raw_service(&node, &name)?;
            let ev = node.service_builder(&ServiceName::new(&format!("{name}/event"))?).event().open_or_create()?;
            let sub = svc.subscriber_builder().create()?;
            let listener = ev.listener_builder().create()?;
            let mut child = spawn(child_cmd, mode, &name, frames, rate, size)?;
            while (lat.len() as u64) < frames && Instant::now() < deadline {
                listener.timed_wait(|_| {}, Duration::from_millis(100))?;
                while let Some(s) = sub.receive()? {
                    lat.push(unix_ns().saturating_sub(*s.user_header()));
                }
                if child.try_wait()?.is_some() && !sub.has_samples()? {
                    break;
                }
            }
            child.wait()?;
        }
        "iceoryx2-bridge" => {
            let cam = format!("bench{}", std::process::id());
            let mut sub = FrameSubscriber::create(&cam, "bench")?;
            let mut child = spawn(child_cmd, mode, &cam, frames, rate, size)?;
            let mut reuse = None;
            while (lat.len() as u64) < frames && Instant::now() < deadline {
                sub.wait(Duration::from_millis(100))?;
                if let Some(f) = sub.take_newest(|f| f.to_frame(0, reuse.take()))? {
                    lat.push(unix_ns().saturating_sub(f.stamp));
                    reuse = Some(f);
                }
                if child.try_wait()?.is_some() {
                    break;
                }
            }
            child.wait()?;
        }
        "zenoh-gateway-iceoryx2" => {
            let port = std::net::TcpListener::bind("127.0.0.1:0")?.local_addr()?.port();
            let session = open_session(&zenoh_cfg(port, true, false))?;
            let camera = bench_camera(&format!("benchgw{}", std::process::id()), size);
            let mut sub = FrameSubscriber::create(&camera.name, "bench")?;
            let stop = Arc::new(AtomicBool::new(false));
            let gateway = {
                let (stop, session) = (stop.clone(), session.clone());
                let settings = GatewaySettings {
                    alignment: 5_000_000,
                    max_frames: None,
                    max_duration: Some(Duration::from_secs_f64(frames as f64 / rate + 30.0)),
                };
                std::thread::spawn(move || {
                    serve(&[camera], &keys(), &session, &settings, &stop, &mut |_| {}).map(|_| ())
                })
            };
            let mut child = spawn(child_cmd, mode, &port.to_string(), frames, rate, size)?;
            let mut reuse = None;
            while (lat.len() as u64) < frames && Instant::now() < deadline {
                let woke = sub.wait(Duration::from_millis(100))?;
                if let Some(f) = sub.take_newest(|f| f.to_frame(0, reuse.take()))? {
                    lat.push(unix_ns().saturating_sub(f.stamp));
                    reuse = Some(f);
                }
                if !woke && child.try_wait()?.is_some() {
                    break;
                }
            }
            child.wait()?;
            stop.store(true, Ordering::Relaxed);
            gateway.join().map_err(|_| "the gateway thread panicked")??;
        }
        "zenoh-raw" | "zenoh-bridge" | "zenoh-raw-shm" | "zenoh-bridge-shm" => {
            let port = std::net::TcpListener::bind("127.0.0.1:0")?.local_addr()?.port();
            let session = open_session(&zenoh_cfg(port, true, zenoh_shm(mode)))?;
            let out = Arc::new(Mutex::new(Vec::with_capacity(frames as usize)));
            let o = out.clone();
            let shm = in_shm.clone();
            let _sub = if mode.starts_with("zenoh-raw") {
                session
                    .declare_subscriber("bench/raw")
                    .callback(move |s| {
                        if s.payload().as_shm().is_some() {
                            shm.fetch_add(1, Ordering::Relaxed);
                        }
                        let p = s.payload().to_bytes();
                        if p.len() >= 8 {
                            let mut b = [0u8; 8];
                            b.copy_from_slice(&p[..8]);
                            let t = u64::from_le_bytes(b);
                            o.lock()
                                .unwrap_or_else(std::sync::PoisonError::into_inner)
                                .push(unix_ns().saturating_sub(t));
                        }
                    })
                    .wait()
                    .map_err(|e| e.to_string())?
            } else {
                let key = keys().subscribe::<Image>(TOPIC_DEPTH)?;
                let mut img = Image::default();
                session
                    .declare_subscriber(key)
                    .callback_mut(move |s| {
                        if s.payload().as_shm().is_some() {
                            shm.fetch_add(1, Ordering::Relaxed);
                        }
                        if img.decode_into(&s.payload().to_bytes()).is_ok() {
                            let t = u64::try_from(img.header.stamp.sec).unwrap_or(0) * 1_000_000_000
                                + u64::from(img.header.stamp.nanosec);
                            o.lock()
                                .unwrap_or_else(std::sync::PoisonError::into_inner)
                                .push(unix_ns().saturating_sub(t));
                        }
                    })
                    .wait()
                    .map_err(|e| e.to_string())?
            };
            // The colour subscription exists so the bridge path carries both images.
            let _color = if mode.starts_with("zenoh-bridge") {
                let key = keys().subscribe::<Image>(TOPIC_RGB)?;
                let mut img = Image::default();
                Some(
                    session
                        .declare_subscriber(key)
                        .callback_mut(move |s| {
                            let _ = img.decode_into(&s.payload().to_bytes());
                        })
                        .wait()
                        .map_err(|e| e.to_string())?,
                )
            } else {
                None
            };
            let mut child = spawn(child_cmd, mode, &port.to_string(), frames, rate, size)?;
            child.wait()?;
            std::thread::sleep(Duration::from_millis(100));
            lat = std::mem::take(&mut *out.lock().unwrap_or_else(std::sync::PoisonError::into_inner));
        }
        other => return Err(format!("unknown mode {other}").into()),
    }
    Ok((lat, in_shm.load(Ordering::Relaxed)))
}

/// The `p` quantile of latencies in nanoseconds, in microseconds.
fn pct(latencies_ns: &[u64], p: f64) -> f64 {
    let us: Vec<f64> = latencies_ns.iter().map(|&x| x as f64 / 1000.0).collect();
    flowactor_runtime::stats::quantile(&us, p)
}

/// Measures every path with `frames` frames at `rate` Hz; the children are started as
/// `child_cmd --child ...`. Returns the Markdown report.
pub fn run(child_cmd: &[OsString], frames: u64, rate: f64, size: FrameSize) -> String {
    use std::fmt::Write as _;
    let mut out = String::new();
    // Writing to a String cannot fail.
    let _ = writeln!(
        out,
        "{size} RGB-D, 16-bit depth ({} bytes of pixels), {frames} frames at {rate} Hz, two processes",
        size.pixels() * 5
    );
    let _ = writeln!(out);
    let _ = writeln!(out, "| path | received | one-way p50 (us) | p90 (us) | p99 (us) | max (us) |");
    let _ = writeln!(out, "|---|---|---|---|---|---|");
    for mode in MODES {
        match measure(child_cmd, mode, frames, rate, size) {
            Ok((mut l, in_shm)) => {
                l.sort_unstable();
                let shm = if zenoh_shm(mode) { format!(" ({in_shm} in shared memory)") } else { String::new() };
                let _ = writeln!(
                    out,
                    "| {mode} | {}/{frames}{shm} | {:.0} | {:.0} | {:.0} | {:.0} |",
                    l.len(),
                    pct(&l, 0.5),
                    pct(&l, 0.9),
                    pct(&l, 0.99),
                    pct(&l, 1.0)
                );
            }
            Err(e) => {
                let _ = writeln!(out, "| {mode} | failed: {e} | | | | |");
            }
        }
    }
    out
}
