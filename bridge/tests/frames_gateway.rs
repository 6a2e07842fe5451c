#![allow(clippy::unwrap_used)]
//! The frames gateway at a RealSense's size: a driver stand-in (its own Zenoh session) publishes
//! 640x480 bgr8 colour with padded rows and 16UC1 aligned depth; `gateway::serve` serves them over
//! iceoryx2, sized from the robot file; a local reader gets every pixel in rgb8 with packed rows
//! and the capture stamp, and, once the driver's camera info of that size has arrived, its
//! intrinsics in the frame header. A second camera whose depth is not aligned to its colour is refused,
//! with the reason, and serves nothing; a third whose driver sends frames larger than its
//! robot-file size (more than its shared-memory service holds) has each frame counted and skipped,
//! and the gateway goes on serving the others. The driver-to-reader latency is printed (p50, p99).

mod support;

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use flowactor_bridge::codecs::{CameraInfo, Header, Image, Time, TypeHashMode};
use flowactor_bridge::transport::frames::{DEPTH_U16_MM, FrameSubscriber};
use flowactor_bridge::transport::gateway::{GatewaySettings, serve};
use flowactor_bridge::transport::zenoh_io::{Delivery, Keys, RosPublisher, open_session};
use flowactor_runtime::config::robot::{ZenohConfig, ZenohMode};
use flowactor_runtime::stats::quantile;

const W: u32 = 640;
const H: u32 = 480;
/// Row padding the driver adds to each colour row.
const PAD: u32 = 64;
/// The driver's calibration, `[fx, fy, cx, cy]`: not the robot file's.
const K: [f64; 4] = [601.5, 602.5, 318.25, 241.75];

fn unix_ns() -> u64 {
    SystemTime::now().duration_since(UNIX_EPOCH).unwrap().as_nanos() as u64
}

/// The colour pixel (r, g, b) of (x, y) in frame `n`.
fn rgb_at(n: u64, x: u32, y: u32) -> [u8; 3] {
    [(x % 256) as u8, (y % 256) as u8, (n % 256) as u8]
}

/// The depth (millimetres) of (x, y) in frame `n`.
fn depth_at(n: u64, x: u32, y: u32) -> u16 {
    (300 + x + y + n as u32 % 7) as u16
}

#[test]
fn the_gateway_serves_a_realsense_sized_camera_over_shared_memory() {
    let mut robot = support::sim_robot();
    robot.transport.shared_memory_frames = true;
    // iceoryx2 services are host-wide: names of this process's own.
    let pid = std::process::id();
    let mut good = robot.cameras[0].resized(W, H);
    good.name = format!("gw{pid}good");
    let mut bad = good.clone();
    bad.name = format!("gw{pid}bad");
    // Its service holds a 320x240 frame; the driver publishes 640x480.
    let mut small = robot.cameras[0].resized(W / 2, H / 2);
    small.name = format!("gw{pid}small");
    for c in [&mut good, &mut bad, &mut small] {
        c.topics.color = format!("/{}/color/image_raw", c.name);
        c.topics.depth = format!("/{}/aligned_depth_to_color/image_raw", c.name);
    }
    robot.cameras = vec![good.clone(), bad.clone(), small.clone()];

    let port = std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
    let ep = format!("tcp/127.0.0.1:{port}");
    let zenoh = |listen: Vec<String>, connect: Vec<String>| {
        open_session(&ZenohConfig {
            mode: ZenohMode::Peer,
            connect,
            listen,
            multicast_scouting: false,
            shared_memory: false,
            config: None,
        })
        .unwrap()
    };
    let gateway_session = zenoh(vec![ep.clone()], vec![]);
    let driver = zenoh(vec![], vec![ep]);
    let keys = Keys::new(&robot.transport, TypeHashMode::Humble);

    let mut sub = FrameSubscriber::create(&good.name, "test").unwrap();
    let stop = Arc::new(AtomicBool::new(false));
    let gateway = {
        let (robot, stop) = (robot.clone(), stop.clone());
        std::thread::spawn(move || {
            let settings =
                GatewaySettings { alignment: 5_000_000, max_frames: None, max_duration: Some(Duration::from_secs(30)) };
            serve(&robot.cameras, &keys, &gateway_session, &settings, &stop, &mut |_| {}).unwrap()
        })
    };

    // Driver: 40 frames at 30 Hz on both cameras; the bad camera's depth is half size.
    let publisher =
        |topic: &str, id: u32| RosPublisher::<Image>::declare(&driver, &keys, topic, id, Delivery::Block).unwrap();
    let (mut gc, mut gd) = (publisher(&good.topics.color, 30), publisher(&good.topics.depth, 31));
    let (mut bc, mut bd) = (publisher(&bad.topics.color, 32), publisher(&bad.topics.depth, 33));
    let (mut sc, mut sd) = (publisher(&small.topics.color, 35), publisher(&small.topics.depth, 36));
    let mut gi = RosPublisher::<CameraInfo>::declare(&driver, &keys, &good.topics.info, 34, Delivery::Block).unwrap();
    std::thread::sleep(Duration::from_millis(300)); // the gateway's subscribers are declared
    const FRAMES: u64 = 40;
    let driver_thread = std::thread::spawn(move || {
        for n in 1..=FRAMES {
            let mut color = vec![0u8; ((W * 3 + PAD) * H) as usize];
            let mut depth = vec![0u8; (W * H * 2) as usize];
            for y in 0..H {
                for x in 0..W {
                    let [r, g, b] = rgb_at(n, x, y);
                    let o = (y * (W * 3 + PAD) + x * 3) as usize;
                    color[o..o + 3].copy_from_slice(&[b, g, r]); // bgr8
                    let d = (2 * (y * W + x)) as usize;
                    depth[d..d + 2].copy_from_slice(&depth_at(n, x, y).to_le_bytes());
                }
            }
            // Stamped once the pixels exist, as a driver stamps at capture.
            let now = unix_ns();
            let header = Header {
                stamp: Time { sec: (now / 1_000_000_000) as i32, nanosec: (now % 1_000_000_000) as u32 },
                frame_id: "camera_color_optical_frame".into(),
            };
            let c = Image {
                header: header.clone(),
                height: H,
                width: W,
                encoding: "bgr8".into(),
                is_bigendian: 0,
                step: W * 3 + PAD,
                data: color,
            };
            let d = Image {
                header: header.clone(),
                height: H,
                width: W,
                encoding: "16UC1".into(),
                is_bigendian: 0,
                step: W * 2,
                data: depth,
            };
            let half = Image { height: H / 2, width: W / 2, step: W, data: vec![0; (W * H / 2) as usize], ..d.clone() };
            // From the tenth frame on the driver also publishes its camera info (before, the
            // frames go out without intrinsics: the reader must take the robot file's).
            if n >= 10 {
                let [fx, fy, cx, cy] = K;
                let info = CameraInfo {
                    header: header.clone(),
                    height: H,
                    width: W,
                    distortion_model: "plumb_bob".into(),
                    d: vec![0.0; 5],
                    k: [fx, 0.0, cx, 0.0, fy, cy, 0.0, 0.0, 1.0],
                    r: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
                    p: [fx, 0.0, cx, 0.0, 0.0, fy, cy, 0.0, 0.0, 0.0, 1.0, 0.0],
                    ..CameraInfo::default()
                };
                gi.publish(&info, 0).unwrap();
            }
            gd.publish(&d, 0).unwrap();
            gc.publish(&c, 0).unwrap();
            bd.publish(&half, 0).unwrap();
            bc.publish(&c, 0).unwrap();
            sd.publish(&d, 0).unwrap();
            sc.publish(&c, 0).unwrap();
            std::thread::sleep(Duration::from_millis(33));
        }
    });

    let (mut got, mut latencies_ms, mut with_info) = (0u64, Vec::new(), 0u64);
    let deadline = Instant::now() + Duration::from_secs(20);
    let mut last = 0;
    while last < FRAMES && Instant::now() < deadline {
        if !sub.wait(Duration::from_millis(100)).unwrap() {
            continue;
        }
        let seen = sub
            .take_newest(|f| {
                let now = unix_ns();
                let h = f.header;
                assert_eq!((h.width, h.height, h.depth_encoding, h.camera_id), (W, H, DEPTH_U16_MM, 0));
                assert_eq!((f.rgb.len(), f.depth.len()), ((W * H * 3) as usize, (W * H * 2) as usize));
                // The frame number is in every pixel's blue channel: check the whole frame by it.
                let n = u64::from(f.rgb[2]);
                for y in (0..H).step_by(7) {
                    for x in (0..W).step_by(5) {
                        let o = ((y * W + x) * 3) as usize;
                        assert_eq!(f.rgb[o..o + 3], rgb_at(n, x, y), "pixel ({x}, {y})");
                        let d = (2 * (y * W + x)) as usize;
                        assert_eq!(u16::from_le_bytes([f.depth[d], f.depth[d + 1]]), depth_at(n, x, y));
                    }
                }
                // Until the camera info, none; after it, the driver's, as the frame also carries it.
                let k = h.intrinsics;
                assert!(k == [0.0; 4] || k == K, "frame {n}: intrinsics {k:?}");
                // (Two frames of slack: Zenoh orders samples per key, not across the two topics.)
                assert!(n < 12 || k == K, "frame {n} came after the camera info without it");
                let frame = f.to_frame(0, None);
                let matrix = [[K[0], 0.0, K[2]], [0.0, K[1], K[3]], [0.0, 0.0, 1.0]];
                assert_eq!(frame.intrinsics, (k == K).then_some(matrix));
                (n, now.saturating_sub(h.capture_time_ns), k == K)
            })
            .unwrap();
        if let Some((n, latency, info)) = seen {
            got += 1;
            with_info += u64::from(info);
            last = n;
            latencies_ms.push(latency as f64 / 1e6);
        }
    }
    driver_thread.join().unwrap();
    std::thread::sleep(Duration::from_millis(100));
    stop.store(true, Ordering::Relaxed);
    let p = gateway.join().unwrap();
    eprintln!(
        "gateway: {p:?}; reader got {got} frames, latency driver->reader p50 {:.2} ms, p99 {:.2} ms",
        quantile(&latencies_ms, 0.5),
        quantile(&latencies_ms, 0.99)
    );
    assert!(got >= FRAMES / 2, "the reader got {got} of {FRAMES} frames");
    assert!(with_info >= got / 2, "{with_info} of {got} frames carried the driver's intrinsics");
    assert!(p.published[0] >= FRAMES * 9 / 10, "{p:?}");
    assert_eq!(p.published[1], 0, "unaligned depth is never served: {p:?}");
    assert!(p.refused[1] >= FRAMES * 9 / 10, "{p:?}");
    let reason = p.last_refusal[1].as_deref().unwrap();
    assert!(reason.contains(&bad.name) && reason.contains("320x240 next to a 640x480"), "{reason}");
    // Oversized frames: each counted and skipped, with the reason; the gateway did not stop.
    assert_eq!(p.published[2], 0, "{p:?}");
    assert!(p.refused[2] >= FRAMES * 9 / 10, "{p:?}");
    let reason = p.last_refusal[2].as_deref().unwrap();
    assert!(reason.contains(&small.name) && reason.contains("does not fit"), "{reason}");
}
