//! Transport latency benchmark: one-way latency of 256x256 RGB-D frames between two processes.
//!
//! What it is for: `flowactor bench-transport`, which calls [`run`]; the publishing child is the
//! calling program re-executed with `<child command> --child <mode> <arg> <frames> <rate>`,
//! served by [`child`]. Four paths, each
//! measured with a child process publishing at a fixed rate and this process receiving;
//! latency = receive time - the publisher's `CLOCK_REALTIME` stamp (same host, same clock):
//!
//! - `iceoryx2-raw`: the library floor: a plain `#[repr(C)]` struct of the same size, loan, copy,
//!   send, notify; the reader wakes on the event and reads the stamp in place;
//! - `iceoryx2-bridge`: `FramePublisher` -> `FrameSubscriber::take_newest` with header checks and
//!   the copy into the observation's `Frame` (what the policy thread pays);
//! - `zenoh-raw`: the library floor: one `put` of the same number of bytes (TCP loopback,
//!   blocking congestion control), read in the subscriber callback;
//! - `zenoh-bridge`: the ROS path: colour and depth as two CDR `sensor_msgs/Image` samples with
//!   attachments (`RosPublisher`), decoded in the callback; latency is taken at the depth image.
//!
//! What it must never do: leave loopback, turn multicast scouting on, or report a path that
//! failed as measured (a failed path is a table row saying so).

use std::ffi::OsString;
use std::process::{Command, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use crate::codecs::{Header, Image, RosMessage, Time, TypeHashMode};
use crate::transport::frames::{FrameData, FramePublisher, FrameSubscriber};
use crate::transport::zenoh_io::{Delivery, Keys, RosPublisher, open_session};
use flowactor_runtime::config::robot::{DepthEncoding, KeyStyle, ZenohConfig, ZenohMode};
use iceoryx2::prelude::*;
use zenoh::Wait;

const W: usize = 256;
const RGB: usize = W * W * 3;
const DEPTH: usize = W * W * 2;
const TOPIC_RGB: &str = "/bench/color";
const TOPIC_DEPTH: &str = "/bench/depth";

/// Any failure of a benchmark path, as text for its table row.
pub type BoxError = Box<dyn std::error::Error + Send + Sync>;

/// Paths measured, in table order.
pub const MODES: [&str; 4] = ["iceoryx2-raw", "iceoryx2-bridge", "zenoh-raw", "zenoh-bridge"];

#[derive(Debug, ZeroCopySend)]
#[repr(C)]
struct RawFrame {
    stamp_ns: u64,
    data: [u8; RGB + DEPTH],
}

fn unix_ns() -> u64 {
    SystemTime::now().duration_since(UNIX_EPOCH).map_or(0, |d| d.as_nanos() as u64)
}

fn source() -> (Vec<u8>, Vec<u8>) {
    // A camera-like buffer (not zeros: zero pages are unrealistically cheap to read).
    let rgb = (0..RGB).map(|i| (i * 31 % 251) as u8).collect();
    let depth = (0..DEPTH).map(|i| (i * 17 % 253) as u8).collect();
    (rgb, depth)
}

fn pace(start: Instant, period: Duration, n: u64) {
    let next = start + period.mul_f64(n as f64);
    std::thread::sleep(next.saturating_duration_since(Instant::now()));
}

fn zenoh_cfg(port: u16, listen: bool) -> ZenohConfig {
    let ep = vec![format!("tcp/127.0.0.1:{port}")];
    ZenohConfig {
        mode: ZenohMode::Peer,
        connect: if listen { vec![] } else { ep.clone() },
        listen: if listen { ep } else { vec![] },
        multicast_scouting: false,
        config: None,
    }
}

fn keys() -> Keys {
    Keys { style: KeyStyle::RmwZenoh, domain: 0, hash: TypeHashMode::Jazzy }
}

fn iox_raw_service(
    node: &Node<ipc::Service>,
    name: &str,
) -> Result<iceoryx2::service::port_factory::publish_subscribe::PortFactory<ipc::Service, RawFrame, ()>, BoxError> {
    Ok(node
        .service_builder(&ServiceName::new(name)?)
        .publish_subscribe::<RawFrame>()
        .enable_safe_overflow(true)
        .subscriber_max_buffer_size(2)
        .history_size(0)
        .open_or_create()?)
}

/// The publishing side of `mode` (what `--child` runs).
pub fn child(mode: &str, arg: &str, frames: u64, rate: f64) -> Result<(), BoxError> {
    let (rgb, depth) = source();
    let period = Duration::from_secs_f64(1.0 / rate);
    // Give the reader time to connect.
    std::thread::sleep(Duration::from_millis(300));
    let start = Instant::now();
    match mode {
        "iceoryx2-raw" => {
            let node = NodeBuilder::new().create::<ipc::Service>()?;
            let svc = iox_raw_service(&node, arg)?;
            let ev = node.service_builder(&ServiceName::new(&format!("{arg}/event"))?).event().open_or_create()?;
            let publisher = svc.publisher_builder().create()?;
            let notifier = ev.notifier_builder().create()?;
            for n in 1..=frames {
                let mut s = publisher.loan_uninit()?;
                let p: *mut RawFrame = s.payload_mut().as_mut_ptr();
                // SAFETY: `p` is the loaned, aligned sample; both fields are written in full below
                // (integers and bytes only), so the sample is initialised before `assume_init`.
                let s = unsafe {
                    let data = std::ptr::addr_of_mut!((*p).data).cast::<u8>();
                    std::ptr::copy_nonoverlapping(rgb.as_ptr(), data, RGB);
                    std::ptr::copy_nonoverlapping(depth.as_ptr(), data.add(RGB), DEPTH);
                    std::ptr::addr_of_mut!((*p).stamp_ns).write(unix_ns());
                    s.assume_init()
                };
                s.send()?;
                notifier.notify()?;
                pace(start, period, n);
            }
        }
        "iceoryx2-bridge" => {
            let mut p = FramePublisher::create(arg, 0)?;
            for n in 1..=frames {
                let data = FrameData {
                    width: W as u32,
                    height: W as u32,
                    rgb: &rgb,
                    depth: &depth,
                    depth_encoding: DepthEncoding::U16Millimetres,
                    capture_time_ns: unix_ns(),
                };
                p.publish(&data)?;
                pace(start, period, n);
            }
        }
        "zenoh-raw" => {
            let session = open_session(&zenoh_cfg(arg.parse()?, false))?;
            let publisher = session
                .declare_publisher("bench/raw")
                .congestion_control(zenoh::qos::CongestionControl::Block)
                .express(true)
                .wait()
                .map_err(|e| e.to_string())?;
            let mut buf = Vec::with_capacity(RGB + DEPTH + 8);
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
        "zenoh-bridge" => {
            let session = open_session(&zenoh_cfg(arg.parse()?, false))?;
            let mut pc = RosPublisher::<Image>::declare(&session, &keys(), TOPIC_RGB, 1, Delivery::Block)?;
            let mut pd = RosPublisher::<Image>::declare(&session, &keys(), TOPIC_DEPTH, 2, Delivery::Block)?;
            let mut color = Image {
                height: W as u32,
                width: W as u32,
                encoding: "rgb8".into(),
                step: (W * 3) as u32,
                data: rgb.clone(),
                ..Image::default()
            };
            let mut dimg = Image {
                height: W as u32,
                width: W as u32,
                encoding: "16UC1".into(),
                step: (W * 2) as u32,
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
) -> Result<std::process::Child, BoxError> {
    let (program, prefix) = child_cmd.split_first().ok_or("empty child command")?;
    Ok(Command::new(program)
        .args(prefix)
        .args(["--child", mode, arg, &frames.to_string(), &rate.to_string()])
        .stdout(Stdio::null())
        .spawn()?)
}

/// The receiving side; returns latencies in nanoseconds.
fn measure(child_cmd: &[OsString], mode: &str, frames: u64, rate: f64) -> Result<Vec<u64>, BoxError> {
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
            let mut child = spawn(child_cmd, mode, &name, frames, rate)?;
            while (lat.len() as u64) < frames && Instant::now() < deadline {
                listener.timed_wait(|_| {}, Duration::from_millis(100))?;
                while let Some(s) = sub.receive()? {
                    lat.push(unix_ns().saturating_sub(s.payload().stamp_ns));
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
            let mut child = spawn(child_cmd, mode, &cam, frames, rate)?;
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
        "zenoh-raw" | "zenoh-bridge" => {
            let port = std::net::TcpListener::bind("127.0.0.1:0")?.local_addr()?.port();
            let session = open_session(&zenoh_cfg(port, true))?;
            let out = Arc::new(Mutex::new(Vec::with_capacity(frames as usize)));
            let o = out.clone();
            let _sub = if mode == "zenoh-raw" {
                session
                    .declare_subscriber("bench/raw")
                    .callback(move |s| {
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
            let _color = if mode == "zenoh-bridge" {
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
            let mut child = spawn(child_cmd, mode, &port.to_string(), frames, rate)?;
            child.wait()?;
            std::thread::sleep(Duration::from_millis(100));
            lat = std::mem::take(&mut *out.lock().unwrap_or_else(std::sync::PoisonError::into_inner));
        }
        other => return Err(format!("unknown mode {other}").into()),
    }
    Ok(lat)
}

/// The `p` quantile of latencies in nanoseconds, in microseconds.
fn pct(latencies_ns: &[u64], p: f64) -> f64 {
    let us: Vec<f64> = latencies_ns.iter().map(|&x| x as f64 / 1000.0).collect();
    flowactor_runtime::stats::quantile(&us, p)
}

/// Measures every path with `frames` frames at `rate` Hz; the children are started as
/// `child_cmd --child ...`. Returns the Markdown report.
pub fn run(child_cmd: &[OsString], frames: u64, rate: f64) -> String {
    use std::fmt::Write as _;
    let mut out = String::new();
    // Writing to a String cannot fail.
    let _ =
        writeln!(out, "256x256 RGB-D ({} bytes of pixels), {frames} frames at {rate} Hz, two processes", RGB + DEPTH);
    let _ = writeln!(out);
    let _ = writeln!(out, "| path | received | one-way p50 (us) | p90 (us) | p99 (us) | max (us) |");
    let _ = writeln!(out, "|---|---|---|---|---|---|");
    for mode in MODES {
        match measure(child_cmd, mode, frames, rate) {
            Ok(mut l) => {
                l.sort_unstable();
                let _ = writeln!(
                    out,
                    "| {mode} | {}/{frames} | {:.0} | {:.0} | {:.0} | {:.0} |",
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
