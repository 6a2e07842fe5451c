//! Shared by the root package's integration tests: the sim robot, temporary folders, loopback
//! sessions and a synthetic recorded episode.
#![allow(dead_code, clippy::unwrap_used)] // each test file uses a part

use std::path::{Path, PathBuf};

use flowactor_bridge::kinematics::START_ARM_POSE;
use flowactor_bridge::transport::zenoh_io::open_session;
use flowactor_runtime::config::RobotConfig;
use flowactor_runtime::config::robot::{ZenohConfig, ZenohMode};
use flowactor_runtime::episode::{EpisodeFrame, EpisodeWriter};
use half::f16;

pub fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

pub fn sim_robot() -> RobotConfig {
    flowactor_runtime::config::load(root().join("configs/aloha-sim.toml")).unwrap()
}

pub fn temp(name: &str) -> PathBuf {
    let d = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join(format!("{name}-{}", std::process::id()));
    std::fs::remove_dir_all(&d).ok();
    std::fs::create_dir_all(&d).unwrap();
    d
}

pub fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port()
}

pub fn session(listen: Option<u16>, connect: Option<u16>) -> zenoh::Session {
    let ep = |p: Option<u16>| p.map(|p| vec![format!("tcp/127.0.0.1:{p}")]).unwrap_or_default();
    open_session(&ZenohConfig {
        mode: ZenohMode::Peer,
        connect: ep(connect),
        listen: ep(listen),
        multicast_scouting: false,
        shared_memory: false,
        config: None,
    })
    .unwrap()
}

/// A short episode for the sim robot: colour and depth patterns of `t`, joints moving.
pub fn write_episode(path: &Path, robot: &RobotConfig, frames: usize, fps: f64) {
    let layout = flowactor_bridge::store_layout::layout(robot, fps).unwrap();
    let (h, w) = (layout.image_size[0], layout.image_size[1]);
    let mut writer = EpisodeWriter::create(path, layout).unwrap();
    writer.begin_episode("replay me").unwrap();
    let cam = &robot.cameras[0];
    let k = cam.k();
    let intrinsics: Vec<f32> = (0..9).map(|i| k[(i / 3, i % 3)]).collect();
    let e = cam.camera_to_mount.matrix();
    let extrinsics: Vec<f32> = (0..16).map(|i| e[(i / 4, i % 4)] as f32).collect();
    for t in 0..frames {
        let rgb: Vec<u8> = (0..3 * h * w).map(|i| ((t * 31 + i * 7) % 256) as u8).collect();
        let depth: Vec<f16> = (0..h * w).map(|i| f16::from_f32(0.6 + ((t + i) % 300) as f32 * 0.001)).collect();
        let mut joints = Vec::new();
        let mut ee = Vec::new();
        for a in 0..2 {
            joints.extend(START_ARM_POSE.iter().map(|&q| q as f32 + 0.001 * t as f32));
            joints.push(0.2 + a as f32 * 0.1);
            ee.extend([0.0, 0.5, 0.3, 0.0, 0.0, 0.0, 1.0, 0.25 + 0.01 * t as f32]);
        }
        let frame = EpisodeFrame {
            rgb: &rgb,
            depth: &depth,
            intrinsics: &intrinsics,
            extrinsics: &extrinsics,
            joints: &joints,
            ee_pose: &ee,
            gripper_command: &[f32::NAN; 2],
            ee_command: &[f32::NAN; 16],
        };
        writer.push(&frame).unwrap();
    }
    writer.end_episode().unwrap();
}

/// The operator's dead-man switch: `true` on the enable topic every 50 ms until stopped.
pub struct Operator {
    done: std::sync::Arc<std::sync::atomic::AtomicBool>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl Operator {
    pub fn start(session: &zenoh::Session, keys: flowactor_bridge::transport::zenoh_io::Keys) -> Self {
        use flowactor_bridge::codecs::BoolMsg;
        use flowactor_bridge::transport::robot_io::ENABLE_TOPIC;
        use flowactor_bridge::transport::zenoh_io::{Delivery, RosPublisher};
        let done = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
        let (d, session) = (done.clone(), session.clone());
        let thread = std::thread::spawn(move || {
            let mut enable =
                RosPublisher::<BoolMsg>::declare(&session, &keys, ENABLE_TOPIC, 1, Delivery::Block).unwrap();
            while !d.load(std::sync::atomic::Ordering::Acquire) {
                enable.publish(&BoolMsg { data: true }, 0).unwrap();
                std::thread::sleep(std::time::Duration::from_millis(50));
            }
        });
        Self { done, thread: Some(thread) }
    }

    /// Stops enabling and waits for the thread.
    pub fn stop(&mut self) {
        self.done.store(true, std::sync::atomic::Ordering::Release);
        if let Some(t) = self.thread.take() {
            t.join().unwrap();
        }
    }
}

/// Appends `f` of every `M` published on `topic` to `into` until the subscriber is dropped.
pub fn collect<M: flowactor_bridge::codecs::RosMessage + 'static, T: Send + 'static>(
    session: &zenoh::Session,
    keys: &flowactor_bridge::transport::zenoh_io::Keys,
    topic: &str,
    into: &std::sync::Arc<std::sync::Mutex<Vec<T>>>,
    f: impl Fn(M) -> T + Send + Sync + 'static,
) -> zenoh::pubsub::Subscriber<()> {
    use zenoh::Wait;
    let into = into.clone();
    session
        .declare_subscriber(keys.subscribe::<M>(topic).unwrap())
        .callback(move |s| into.lock().unwrap().push(f(M::decode(&s.payload().to_bytes()).unwrap())))
        .wait()
        .unwrap()
}

/// The number after `key=` in `flowactor run`'s report line.
pub fn field(line: &str, key: &str) -> u64 {
    line.split_whitespace()
        .find_map(|kv| kv.strip_prefix(&format!("{key}=")).and_then(|v| v.parse().ok()))
        .unwrap_or_else(|| panic!("no {key} in `{line}`"))
}

/// A child process killed when dropped, passing or not.
pub struct Killed(pub std::process::Child);

impl Drop for Killed {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// The simulator's Python (`$FLOWACTOR_SIM_VENV`, else sim/.venv); a test that needs it fails
/// without it and says so.
pub fn sim_python() -> PathBuf {
    let venv = std::env::var_os("FLOWACTOR_SIM_VENV").map_or_else(|| root().join("sim/.venv"), Into::into);
    let python = venv.join("bin/python");
    assert!(python.exists(), "the simulator's Python environment is missing ({}): run sim/setup.sh", python.display());
    python
}
