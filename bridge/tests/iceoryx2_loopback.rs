#![allow(clippy::unwrap_used)]
//! iceoryx2 frames between two processes: `flowactor-frames` publishes, this test reads in
//! place, woken by the event service. Also: a publisher killed with SIGKILL leaves a dead node
//! (shared memory and a port in the one-publisher service) that is gone once the next publisher
//! has started.

use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use std::sync::Mutex;

use flowactor_bridge::transport::frames::{DEPTH_U16_MM, FramePublisher, FrameSubscriber, count_dead_nodes};

/// The tests run one at a time: the cleanup test counts dead nodes, which any node creation may remove.
static SERIAL: Mutex<()> = Mutex::new(());

fn pattern_ok(sequence: u64, buf: &[u8]) -> bool {
    buf.iter().enumerate().all(|(i, &b)| b == ((sequence + i as u64) % 251) as u8)
}

fn feeder(camera: &str, count: u64, rate: f64) -> Child {
    Command::new(env!("CARGO_BIN_EXE_flowactor-frames"))
        .args(["--camera", camera, "--id", "3", "--count", &count.to_string(), "--rate", &rate.to_string()])
        .stdout(Stdio::null())
        .spawn()
        .unwrap()
}

fn unique(name: &str) -> String {
    format!("{name}{}", std::process::id())
}

#[test]
fn frames_round_trip_between_two_processes() {
    let _serial = SERIAL.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
    let camera = unique("roundtrip");
    let mut sub = FrameSubscriber::create(&camera, "test").unwrap();
    const COUNT: u64 = 60;
    let mut child = feeder(&camera, COUNT, 200.0);
    let deadline = Instant::now() + Duration::from_secs(20);
    let (mut received, mut last_seq, mut latencies) = (0u64, 0u64, Vec::new());
    while last_seq < COUNT && Instant::now() < deadline {
        if !sub.wait(Duration::from_millis(100)).unwrap() {
            continue;
        }
        let got = sub
            .take_newest(|f| {
                let now = SystemTime::now().duration_since(UNIX_EPOCH).unwrap().as_nanos() as u64;
                let h = f.header;
                let px = (h.width * h.height) as usize;
                let ok = pattern_ok(h.sequence, &f.rgb[..px * 3]) && pattern_ok(h.sequence + 7, &f.depth[..px * 2]);
                (h, ok, now.saturating_sub(h.capture_time_ns))
            })
            .unwrap();
        if let Some((h, ok, latency)) = got {
            assert!(ok, "frame {} pixels are the publisher's", h.sequence);
            assert_eq!((h.camera_id, h.width, h.height, h.depth_encoding), (3, 256, 256, DEPTH_U16_MM));
            assert!(h.sequence > last_seq, "sequences only grow");
            last_seq = h.sequence;
            received += 1;
            latencies.push(latency);
        }
    }
    assert!(child.wait().unwrap().success());
    assert_eq!(last_seq, COUNT, "the last frame arrived");
    assert_eq!(received + sub.dropped(), COUNT, "every frame was either read or counted as dropped");
    latencies.sort_unstable();
    eprintln!(
        "iceoryx2: {received} read, {} dropped, one-way p50 {} us",
        sub.dropped(),
        latencies[latencies.len() / 2] / 1000
    );
}

#[test]
fn a_killed_publisher_is_cleaned_up_at_the_next_start() {
    let _serial = SERIAL.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
    let camera = unique("killed");
    let mut sub = FrameSubscriber::create(&camera, "test").unwrap();
    let mut child = feeder(&camera, 0, 100.0);
    let deadline = Instant::now() + Duration::from_secs(20);
    let mut got = false;
    while !got && Instant::now() < deadline {
        if sub.wait(Duration::from_millis(100)).unwrap() {
            got = sub.take_newest(|_| ()).unwrap().is_some();
        }
    }
    assert!(got, "the feeder published");
    child.kill().unwrap(); // SIGKILL: no destructor runs, the node and its publisher port stay behind
    child.wait().unwrap();
    let dead_before = count_dead_nodes().unwrap();
    let mut publisher = FramePublisher::create(&camera, 3, 256, 256).unwrap();
    eprintln!("dead nodes before restart: {dead_before}, cleanup: {:?}", publisher.cleanup());
    assert!(dead_before >= 1, "the killed feeder left a dead node");
    assert_eq!(count_dead_nodes().unwrap(), 0, "the restart removed it");
    let rgb = vec![1u8; 16 * 16 * 3];
    let depth = vec![2u8; 16 * 16 * 2];
    let data = flowactor_bridge::transport::frames::FrameData {
        width: 16,
        height: 16,
        rgb: &rgb,
        depth: &depth,
        depth_encoding: flowactor_runtime::config::robot::DepthEncoding::U16Millimetres,
        capture_time_ns: 42,
        intrinsics: None,
    };
    assert_eq!(publisher.publish(&data).unwrap(), 1);
    assert!(sub.wait(Duration::from_secs(2)).unwrap());
    let h = sub.take_newest(|f| f.header).unwrap().unwrap();
    assert_eq!((h.sequence, h.width, h.capture_time_ns), (1, 16, 42));
    // Bad input is refused before touching shared memory.
    let short = flowactor_bridge::transport::frames::FrameData { rgb: &rgb[..10], ..data };
    assert!(publisher.publish(&short).unwrap_err().to_string().contains("rgb"));
}
