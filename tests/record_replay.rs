#![allow(clippy::unwrap_used)]
//! Recording and replay over Zenoh on 127.0.0.1.
//!
//! - `kill_9_during_recording_keeps_every_flushed_frame`: the built `flowactor record` binary
//!   records from a driver stand-in in this process, is killed with SIGKILL once it reported a
//!   few flushed frames, and Python zarr 2 (`zarr==2.18.7`, as `.ci/run` installs) opens the
//!   store, finds at least the reported frames and the exact bytes the driver sent.
//! - `replay_publishes_every_frame_with_the_recorded_bytes`: a store written here is replayed
//!   as fast as possible; a subscriber receives every frame, byte for byte.

mod support;

use std::io::{BufRead, BufReader};
use std::process::{Command, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use flowactor_bridge::codecs::{CameraInfo, Header, Image, JointState, RosMessage, Time, TypeHashMode};
use flowactor_bridge::jobs::replay::{ReplaySettings, replay};
use flowactor_bridge::kinematics::START_ARM_POSE;
use flowactor_bridge::store_layout::JOINTS_PER_ARM;
use flowactor_bridge::transport::zenoh_io::{Delivery, Keys, RosPublisher};
use flowactor_runtime::config::RobotConfig;
use flowactor_runtime::episode::EpisodeStore;
use support::{free_port, root, session, sim_robot, temp, write_episode};
use zenoh::Wait;

fn stamp() -> Time {
    let t = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).unwrap();
    Time { sec: t.as_secs() as i32, nanosec: t.subsec_nanos() }
}

/// The colour bytes (rgb8, row-major) of image `seq`: the sequence number in the first four
/// bytes, then a pattern of it. `PYTHON_CHECK` rebuilds it from those four bytes.
fn rgb_pattern(seq: u32, n: usize) -> Vec<u8> {
    let mut v: Vec<u8> = (0..n).map(|i| ((seq as usize * 7 + i * 13) % 251) as u8).collect();
    v[..4].copy_from_slice(&seq.to_le_bytes());
    v
}

/// Depth in metres of pixel `i` of image `seq` (32FC1).
fn depth_pattern(seq: u32, i: usize) -> f32 {
    0.5f32 + ((seq as usize + i) % 1000) as f32 * 0.001f32
}

const PYTHON_CHECK: &str = r#"
import sys
import numpy as np
import zarr
root = zarr.open(sys.argv[1], mode="r")
n = int(sys.argv[2])
names = ["rgb", "depth", "intrinsics", "extrinsics", "joints", "ee_pose"]
lens = [root["data"][k].shape[0] for k in names]
assert min(lens) >= n, f"arrays hold {lens} frames, the recorder reported {n} flushed"
assert root.attrs["flowactor_episodes"] == 1
assert root["data/joints"].shape[1:] == (2, 7), root["data/joints"].shape
for t in (0, n - 1):
    hwc = root["data/rgb"][t][0].transpose(1, 2, 0).reshape(-1)
    seq = int.from_bytes(bytes(hwc[:4]), "little")
    i = np.arange(hwc.size)
    expected = ((seq * 7 + i * 13) % 251).astype(np.uint8)
    expected[:4] = np.frombuffer(seq.to_bytes(4, "little"), np.uint8)
    assert (hwc == expected).all(), f"frame {t}: colour differs from image {seq}"
    d = root["data/depth"][t][0].reshape(-1)
    m = np.float32(0.5) + ((seq + np.arange(d.size)) % 1000).astype(np.float32) * np.float32(0.001)
    assert (d == m.astype(np.float16)).all(), f"frame {t}: depth differs from image {seq}"
    assert np.isfinite(root["data/joints"][t]).all() and np.isfinite(root["data/ee_pose"][t]).all()
print(f"python zarr: {min(lens)} frames, frames 0 and {n - 1} equal to what the driver sent")
"#;

/// The leaders' gripper angle the stand-in publishes: Mobile ALOHA's leader half open
/// (openness 0.5 between -0.8 open and -1.65 closed, configs/aloha-sim.toml).
const LEADER_GRIPPER: f64 = -1.225;

/// Publishes joint states at 100 Hz (the followers' and, as a teleoperator's leader arms, the
/// leaders': the same joints, the gripper half open) and images at 25 Hz until `done`, like the
/// sim drivers.
fn driver(robot: RobotConfig, session: zenoh::Session, done: Arc<AtomicBool>) -> std::thread::JoinHandle<()> {
    driver_with(robot, session, done, u32::MAX)
}

/// As [`driver`]; from image `noisy_from` on the colour images are noise, which no compressor
/// shrinks (a chunk of 256x256x3 bytes where the pattern's takes a few KiB).
fn driver_with(
    robot: RobotConfig,
    session: zenoh::Session,
    done: Arc<AtomicBool>,
    noisy_from: u32,
) -> std::thread::JoinHandle<()> {
    std::thread::spawn(move || {
        let keys = Keys::new(&robot.transport, TypeHashMode::Humble);
        let names: Vec<String> = robot.arms[0]
            .joints
            .iter()
            .map(|j| j.name.clone())
            .chain(["gripper", "left_finger", "right_finger"].map(String::from))
            .collect();
        let mut joints: Vec<_> = robot
            .arms
            .iter()
            .enumerate()
            .map(|(i, a)| {
                RosPublisher::<JointState>::declare(
                    &session,
                    &keys,
                    &a.topics.joint_states,
                    1 + i as u32,
                    Delivery::Block,
                )
                .unwrap()
            })
            .collect();
        let mut leaders: Vec<_> = robot
            .arms
            .iter()
            .enumerate()
            .filter_map(|(i, a)| {
                let l = a.leader.as_ref()?;
                Some(RosPublisher::<JointState>::declare(
                    &session,
                    &keys,
                    &l.joint_states,
                    20 + i as u32,
                    Delivery::Block,
                ))
            })
            .map(Result::unwrap)
            .collect();
        let cam = &robot.cameras[0];
        let mut color =
            RosPublisher::<Image>::declare(&session, &keys, &cam.topics.color, 10, Delivery::Block).unwrap();
        let mut depth =
            RosPublisher::<Image>::declare(&session, &keys, &cam.topics.depth, 11, Delivery::Block).unwrap();
        let mut info =
            RosPublisher::<CameraInfo>::declare(&session, &keys, &cam.topics.info, 12, Delivery::Block).unwrap();
        let (w, h) = (cam.width, cam.height);
        let n = (w * h) as usize;
        let i = &cam.intrinsics;
        let info_msg = CameraInfo {
            width: w,
            height: h,
            k: [i.fx, 0.0, i.cx, 0.0, i.fy, i.cy, 0.0, 0.0, 1.0],
            ..CameraInfo::default()
        };
        let mut tick = 0u32;
        while !done.load(Ordering::Acquire) {
            let header = Header { stamp: stamp(), frame_id: String::new() };
            for (a, p) in joints.iter_mut().enumerate() {
                let mut position: Vec<f64> = START_ARM_POSE.to_vec();
                position[0] = 0.001 * f64::from(tick % 100) * if a == 0 { 1.0 } else { -1.0 };
                position.extend([0.3, 0.04, -0.04]);
                let mut m =
                    JointState { header: header.clone(), name: names.clone(), position, ..JointState::default() };
                p.publish(&m, 0).unwrap();
                if let Some(l) = leaders.get_mut(a) {
                    m.position[6] = LEADER_GRIPPER;
                    l.publish(&m, 0).unwrap();
                }
            }
            if tick.is_multiple_of(4) {
                let seq = tick / 4;
                let c = Image {
                    header: header.clone(),
                    width: w,
                    height: h,
                    encoding: "rgb8".into(),
                    step: w * 3,
                    data: if seq < noisy_from {
                        rgb_pattern(seq, n * 3)
                    } else {
                        let mut x = 0x9e37_79b9_7f4a_7c15u64 ^ u64::from(seq);
                        (0..n * 3)
                            .map(|_| {
                                x ^= x << 13;
                                x ^= x >> 7;
                                x ^= x << 17;
                                (x >> 24) as u8
                            })
                            .collect()
                    },
                    ..Image::default()
                };
                let d = Image {
                    header: header.clone(),
                    width: w,
                    height: h,
                    encoding: "32FC1".into(),
                    step: w * 4,
                    data: (0..n).flat_map(|i| depth_pattern(seq, i).to_le_bytes()).collect(),
                    ..Image::default()
                };
                color.publish(&c, 0).unwrap();
                depth.publish(&d, 0).unwrap();
                info.publish(&CameraInfo { header, ..info_msg.clone() }, 0).unwrap();
            }
            tick += 1;
            std::thread::sleep(Duration::from_millis(10));
        }
    })
}

#[test]
fn kill_9_during_recording_keeps_every_flushed_frame() {
    let dir = temp("record-kill");
    let store = dir.join("episodes.zarr");
    let port = free_port();
    let driver_session = session(Some(port), None);
    let done = Arc::new(AtomicBool::new(false));
    let robot = sim_robot();
    let feeder = driver(robot, driver_session, done.clone());

    let mut child = Command::new(env!("CARGO_BIN_EXE_flowactor"))
        .args(["record", "--robot"])
        .arg(root().join("configs/aloha-sim.toml"))
        .args(["--connect", &format!("tcp/127.0.0.1:{port}"), "--out"])
        .arg(&store)
        .args(["--instruction", "pick up the cube", "--rate", "20", "--print-flushed"])
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .spawn()
        .unwrap();
    let stdout = BufReader::new(child.stdout.take().unwrap());
    let flushed = Arc::new(Mutex::new(0u64));
    let reader = {
        let flushed = flushed.clone();
        std::thread::spawn(move || {
            for line in stdout.lines() {
                let Ok(line) = line else { break };
                if let Some(n) = line.strip_prefix("flushed ").and_then(|n| n.trim().parse::<u64>().ok()) {
                    *flushed.lock().unwrap() = n;
                }
            }
        })
    };
    let deadline = Instant::now() + Duration::from_secs(40);
    while *flushed.lock().unwrap() < 8 {
        assert!(Instant::now() < deadline, "the recorder reported only {} flushed frames", *flushed.lock().unwrap());
        assert!(child.try_wait().unwrap().is_none(), "the recorder exited early");
        std::thread::sleep(Duration::from_millis(5));
    }
    // The last count it reported before dying is the promise to check.
    let promised = {
        let f = flushed.lock().unwrap();
        child.kill().unwrap(); // SIGKILL
        *f
    };
    let status = child.wait().unwrap();
    assert!(!status.success(), "killed: {status:?}");
    reader.join().unwrap();
    done.store(true, Ordering::Release);
    feeder.join().unwrap();

    let store_rs = EpisodeStore::open(&store).unwrap();
    assert!(store_rs.episodes().is_empty(), "the killed episode was never closed");
    assert!(
        store_rs.unfinished_frames() as u64 >= promised,
        "{} frames on disk, {promised} reported flushed",
        store_rs.unfinished_frames()
    );
    let python = std::env::var("PYTHON").unwrap_or_else(|_| "python3".into());
    let out = Command::new(&python)
        .arg("-c")
        .arg(PYTHON_CHECK)
        .arg(&store)
        .arg(promised.to_string())
        .output()
        .unwrap_or_else(|e| panic!("cannot run `{python}` ({e}): this test needs python3 with zarr==2.18.7"));
    let (so, se) = (String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    assert!(out.status.success(), "python zarr check failed:\n{so}\n{se}");
    eprintln!("{so}(killed after {promised} flushed frames)");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn a_full_disk_while_recording_keeps_every_frame_on_disk_as_a_finished_episode() {
    // RLIMIT_FSIZE (64 KiB a file) stands in for a full disk: the pattern's chunks fit, the noise
    // images' do not, and the write fails with EFBIG (SIGXFSZ ignored, as a process that handles
    // the error does).
    let dir = temp("record-disk-full");
    let store = dir.join("episodes.zarr");
    let port = free_port();
    let driver_session = session(Some(port), None);
    let done = Arc::new(AtomicBool::new(false));
    let feeder = driver_with(sim_robot(), driver_session, done.clone(), 30);
    let script = format!(
        "trap '' XFSZ; exec prlimit --fsize=65536 {} record --robot {} --connect tcp/127.0.0.1:{port} --out {} \
         --instruction 'pick up the cube' --rate 20 --seconds 20 --print-flushed",
        env!("CARGO_BIN_EXE_flowactor"),
        root().join("configs/aloha-sim.toml").display(),
        store.display()
    );
    let out = Command::new("sh").args(["-c", &script]).output().unwrap();
    done.store(true, Ordering::Release);
    feeder.join().unwrap();
    let (so, se) = (String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    assert!(!out.status.success(), "the recording went on past a full disk:\n{so}\n{se}");
    assert!(se.contains("kept as a finished episode"), "{se}");
    let promised: u64 = so.lines().filter_map(|l| l.strip_prefix("flushed ")?.trim().parse().ok()).max().unwrap_or(0);
    assert!(promised >= 5, "frames were written before the disk filled: {so}");
    let s = EpisodeStore::open(&store).unwrap();
    assert_eq!(s.episodes().len(), 1, "the episode was closed");
    let frames = s.episodes()[0].len() as u64;
    assert!(frames >= promised, "{frames} frames kept, {promised} reported flushed");
    let follower = &sim_robot().arms[0];
    let k = flowactor_bridge::kinematics::ArmKinematics::new(follower, &sim_robot().safety).unwrap();
    for t in 0..frames as usize {
        assert!(s.rgb(t).is_ok() && s.depth(t).is_ok(), "frame {t} reads back");
        // The leaders' command on every frame: their openness, and the followers' kinematics of
        // their joints (which the stand-in gives the followers too).
        assert_eq!(s.gripper_command(t), [0.5f32, 0.5], "frame {t}");
        let q = &s.joints(t)[..6];
        let joints = flowactor_bridge::kinematics::Joints::from_fn(|j, _| f64::from(q[j]));
        let x = k.forward(&joints);
        let c = &s.ee_command(t)[..8];
        // Leader and follower states of one tick or two (the waist steps 1 mrad a tick and wraps
        // every 100): the same pose within the wrap's 6 cm, the other arm's base being 94 cm away.
        let d = [x[(0, 3)], x[(1, 3)], x[(2, 3)]].iter().zip(c).map(|(w, g)| (w - f64::from(*g)).powi(2)).sum::<f64>();
        assert!(d.sqrt() < 0.07, "frame {t}: ee_command {c:?}, forward kinematics of the joints {:?}", x.column(3));
        let q_norm: f32 = c[3..7].iter().map(|v| v * v).sum::<f32>().sqrt();
        assert!((q_norm - 1.0).abs() < 1e-5, "frame {t}: {c:?}");
        assert_eq!(c[7], 0.5, "frame {t}");
    }
    eprintln!("disk full after {frames} frames: {}", se.lines().last().unwrap_or(""));
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn replay_publishes_every_frame_with_the_recorded_bytes() {
    let dir = temp("replay-bytes");
    let path = dir.join("episode.zarr");
    let robot = sim_robot();
    let frames = 12;
    write_episode(&path, &robot, frames, 50.0);

    let port = free_port();
    let listener = session(Some(port), None);
    let publisher = session(None, Some(port));
    let keys = Keys::new(&robot.transport, TypeHashMode::Humble);
    let colors: Arc<Mutex<Vec<Image>>> = Arc::default();
    let depths: Arc<Mutex<Vec<Image>>> = Arc::default();
    let joints: Arc<Mutex<Vec<Vec<JointState>>>> = Arc::new(Mutex::new(vec![Vec::new(), Vec::new()]));
    let infos: Arc<Mutex<Vec<CameraInfo>>> = Arc::default();
    let cam = &robot.cameras[0];
    let mut subs = Vec::new();
    for (topic, sink) in [(&cam.topics.color, colors.clone()), (&cam.topics.depth, depths.clone())] {
        let key = keys.subscribe::<Image>(topic).unwrap();
        subs.push(
            listener
                .declare_subscriber(key)
                .callback(move |s| sink.lock().unwrap().push(Image::decode(&s.payload().to_bytes()).unwrap()))
                .wait()
                .unwrap(),
        );
    }
    for (a, arm) in robot.arms.iter().enumerate() {
        let sink = joints.clone();
        let key = keys.subscribe::<JointState>(&arm.topics.joint_states).unwrap();
        subs.push(
            listener
                .declare_subscriber(key)
                .callback(move |s| sink.lock().unwrap()[a].push(JointState::decode(&s.payload().to_bytes()).unwrap()))
                .wait()
                .unwrap(),
        );
    }
    let sink = infos.clone();
    subs.push(
        listener
            .declare_subscriber(keys.subscribe::<CameraInfo>(&cam.topics.info).unwrap())
            .callback(move |s| sink.lock().unwrap().push(CameraInfo::decode(&s.payload().to_bytes()).unwrap()))
            .wait()
            .unwrap(),
    );
    let settings = ReplaySettings {
        store: path.clone(),
        episode: None,
        as_fast_as_possible: true,
        repeat: 1,
        hash: TypeHashMode::Humble,
        wait_for_subscribers: Duration::from_secs(10),
        to_real_robot: false,
    };
    let report = replay(&robot, &publisher, &settings, &AtomicBool::new(false), &mut |_| {}).unwrap();
    assert!(report.subscribers_matched);
    assert_eq!(report.frames, frames as u64);
    let deadline = Instant::now() + Duration::from_secs(10);
    while (colors.lock().unwrap().len() < frames || joints.lock().unwrap()[1].len() < frames)
        && Instant::now() < deadline
    {
        std::thread::sleep(Duration::from_millis(10));
    }

    let store = EpisodeStore::open(&path).unwrap();
    let (colors, depths, joints, infos) =
        (colors.lock().unwrap(), depths.lock().unwrap(), joints.lock().unwrap(), infos.lock().unwrap());
    assert_eq!(colors.len(), frames, "colour images received");
    assert_eq!(depths.len(), frames, "depth images received");
    assert_eq!(infos.len(), frames, "camera infos received");
    let (h, w) = (cam.height as usize, cam.width as usize);
    let pixels = h * w;
    for t in 0..frames {
        let rgb = store.rgb(t).unwrap();
        let hwc: Vec<u8> = (0..pixels).flat_map(|p| [rgb[p], rgb[pixels + p], rgb[2 * pixels + p]]).collect();
        assert_eq!(colors[t].encoding, "rgb8");
        assert!(colors[t].data == hwc, "frame {t}: colour bytes differ");
        // The sim camera is configured `32FC1`: the recorded f16 metres, widened.
        let depth: Vec<u8> = store.depth(t).unwrap().iter().flat_map(|d| d.to_f32().to_le_bytes()).collect();
        assert_eq!(depths[t].encoding, "32FC1");
        assert!(depths[t].data == depth, "frame {t}: depth bytes differ");
        assert_eq!(colors[t].header.stamp, depths[t].header.stamp, "frame {t}: one stamp per frame");
        let k = store.intrinsics(t);
        assert!(infos[t].k.iter().zip(k).all(|(a, b)| *a == f64::from(*b)), "frame {t}: intrinsics");
        for (a, arm) in joints.iter().enumerate() {
            let q = &store.joints(t)[a * JOINTS_PER_ARM..(a + 1) * JOINTS_PER_ARM];
            let got: Vec<f32> = arm[t].position[..JOINTS_PER_ARM].iter().map(|&x| x as f32).collect();
            assert_eq!(got, q, "frame {t} arm {a}: joint positions");
            let openness = f64::from(store.ee_pose(t)[a * 8 + 7]);
            let finger =
                flowactor_bridge::observation::openness(&robot.arms[a].gripper, arm[t].position[JOINTS_PER_ARM]);
            assert!((finger - openness).abs() < 1e-6, "frame {t} arm {a}: openness {finger} vs {openness}");
        }
    }
    drop(subs);
    std::fs::remove_dir_all(&dir).ok();
}

/// Ctrl-C (SIGINT) during `flowactor record`: the queue is drained and the episode closed, so
/// the store has one finished episode with at least the frames reported flushed.
#[test]
fn ctrl_c_during_recording_closes_the_episode() {
    let dir = temp("record-sigint");
    let store = dir.join("episodes.zarr");
    let port = free_port();
    let driver_session = session(Some(port), None);
    let done = Arc::new(AtomicBool::new(false));
    let feeder = driver(sim_robot(), driver_session, done.clone());
    let mut child = Command::new(env!("CARGO_BIN_EXE_flowactor"))
        .args(["record", "--robot"])
        .arg(root().join("configs/aloha-sim.toml"))
        .args(["--connect", &format!("tcp/127.0.0.1:{port}"), "--out"])
        .arg(&store)
        .args(["--instruction", "stack the blocks", "--rate", "20", "--print-flushed"])
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .spawn()
        .unwrap();
    let mut lines = BufReader::new(child.stdout.take().unwrap()).lines();
    let mut flushed = 0u64;
    while flushed < 5 {
        let line = lines.next().expect("the recorder ended before 5 frames").unwrap();
        if let Some(n) = line.strip_prefix("flushed ").and_then(|n| n.trim().parse().ok()) {
            flushed = n;
        }
    }
    let pid = child.id().to_string();
    assert!(Command::new("kill").args(["-INT", &pid]).status().unwrap().success());
    let rest: Vec<String> = lines.map_while(Result::ok).collect();
    let status = child.wait().unwrap();
    done.store(true, Ordering::Release);
    feeder.join().unwrap();
    assert!(status.success(), "record exited with {status:?}: {rest:?}");
    let store_rs = EpisodeStore::open(&store).unwrap();
    assert_eq!(store_rs.episodes().len(), 1, "{rest:?}");
    let frames = store_rs.episodes()[0].len() as u64;
    assert!(frames >= flushed, "{frames} frames in the closed episode, {flushed} reported flushed");
    assert_eq!(store_rs.instruction(0), "stack the blocks");
    assert_eq!(store_rs.unfinished_frames(), 0);
    assert!(rest.iter().any(|l| l.contains(&format!("{frames} frames")) && l.contains("episode closed")), "{rest:?}");
    std::fs::remove_dir_all(&dir).ok();
}

/// Replay with camera frames over iceoryx2 (joint states and camera info over Zenoh) feeding the
/// recorder, which reads the frames from iceoryx2 too: every recorded frame is one of the source
/// frames, byte for byte (colour, depth through f16 -> 32FC1 -> f16, intrinsics, extrinsics),
/// with one of the source joint vectors and its openness.
#[test]
fn replay_over_iceoryx2_records_back_to_the_source_frames() {
    use flowactor_bridge::jobs::record::{RecordSettings, record};
    let mut robot = sim_robot();
    robot.transport.shared_memory_frames = true;
    // iceoryx2 services are host-wide: a camera name of this process's own.
    robot.cameras[0].name = format!("top{}", std::process::id());
    let dir = temp("replay-record-iceoryx2");
    let (source, recorded) = (dir.join("source.zarr"), dir.join("recorded.zarr"));
    let source_frames = 30;
    write_episode(&source, &robot, source_frames, 50.0);

    let port = free_port();
    let (rec_session, rep_session) = (session(Some(port), None), session(None, Some(port)));
    let recorder = {
        let (robot, out) = (robot.clone(), recorded.clone());
        std::thread::spawn(move || {
            let settings = RecordSettings {
                out,
                instruction: "again".into(),
                rate_hz: 25.0,
                max_frames: Some(20),
                max_duration: Some(Duration::from_secs(30)),
                hash: TypeHashMode::Humble,
                queue: 64,
                // The replay plays the followers only.
                leaders: false,
            };
            record(&robot, &rec_session, &settings, &AtomicBool::new(false), &mut |_| {})
        })
    };
    let stop_replay = Arc::new(AtomicBool::new(false));
    let player = {
        let (robot, store, stop) = (robot.clone(), source.clone(), stop_replay.clone());
        std::thread::spawn(move || {
            let settings = ReplaySettings {
                store,
                episode: None,
                as_fast_as_possible: false,
                repeat: 20,
                hash: TypeHashMode::Humble,
                wait_for_subscribers: Duration::from_secs(10),
                to_real_robot: false,
            };
            replay(&robot, &rep_session, &settings, &stop, &mut |_| {})
        })
    };
    let report = recorder.join().unwrap().unwrap();
    stop_replay.store(true, Ordering::Release);
    let replayed = player.join().unwrap().unwrap();
    eprintln!("{report:?}\nreplayed {} frames", replayed.frames);
    assert_eq!(report.progress.flushed, 20);
    assert!(report.episode_closed);

    let (src, rec) = (EpisodeStore::open(&source).unwrap(), EpisodeStore::open(&recorded).unwrap());
    assert_eq!(rec.episodes().len(), 1);
    assert_eq!(rec.episodes()[0], 0..20);
    assert_eq!(rec.instruction(0), "again");
    assert_eq!(rec.layout().cameras, src.layout().cameras);
    let mut seen = std::collections::BTreeSet::new();
    for t in 0..20 {
        let rgb = rec.rgb(t).unwrap();
        // Source colour byte 0 is 31 s mod 256 (write_episode); 223 is 31's inverse mod 256.
        let s = usize::from(rgb[0]) * 223 % 256;
        assert!(s < source_frames, "frame {t}: colour is no source frame");
        seen.insert(s);
        assert!(rgb == src.rgb(s).unwrap(), "frame {t}: colour differs from source frame {s}");
        assert!(rec.depth(t).unwrap() == src.depth(s).unwrap(), "frame {t}: depth differs from source frame {s}");
        assert_eq!(rec.intrinsics(t), src.intrinsics(s), "frame {t}: intrinsics");
        assert_eq!(rec.extrinsics(t), src.extrinsics(s), "frame {t}: extrinsics");
        // Each arm's joint states arrive on their own topic, so a tick can sample one arm's newest
        // state a moment before the other's arrives: each arm's joints are some source frame's,
        // at most one frame apart.
        let j = rec.joints(t);
        let mut frames = [0usize; 2];
        for (a, f) in frames.iter_mut().enumerate() {
            let arm = |k: usize| src.joints(k)[a * 7..(a + 1) * 7].to_vec();
            let matching = (0..source_frames).find(|&k| arm(k) == j[a * 7..(a + 1) * 7]);
            *f = matching.unwrap_or_else(|| panic!("frame {t} arm {a}: joints {j:?} are no source frame's"));
            let (got, want) = (rec.ee_pose(t)[a * 8 + 7], src.ee_pose(*f)[a * 8 + 7]);
            assert!((got - want).abs() < 1e-5, "frame {t} arm {a}: openness {got} vs {want}");
        }
        assert!(frames[0].abs_diff(frames[1]) <= 1, "frame {t}: arms from source frames {frames:?}");
    }
    assert!(seen.len() >= 5, "the recording followed the replay: source frames {seen:?}");
    std::fs::remove_dir_all(&dir).ok();
}
