#![allow(clippy::unwrap_used)]
//! `flowactor run` with the committed artifact against an independent driver playing
//! RealSense-size cameras: the simulated ALOHA (`sim/`: Python, zenoh-python, its own CDR writer,
//! which sim/tests checks against rosbags) in real time, its top camera at 640x480 with 16UC1
//! millimetre depth and camera info, and both arms' joint states. The policy must step, the
//! control loop must run (not only hold), and every command that reaches the arms must move them
//! within the joint and velocity limits. Three times: frames over Zenoh, which passes them through
//! its shared memory (the simulator's zenoh-python has it on, and the test's robot file turns it
//! on; `run` as root may lock the segments); over
//! iceoryx2 shared memory filled by `flowactor frames-gateway` from the simulator's images and
//! camera info (what a robot computer with real drivers runs), `run`'s robot file still saying
//! 256x256; and over Zenoh with shared memory off (the robot file's
//! default: every image then comes as bytes on the socket), `run`'s file still saying 256x256: the
//! driver's camera info gives the 640x480 frames their intrinsics.
//!
//! Needs the simulator's Python environment (`sim/setup.sh`; `.ci/run` creates it): without it
//! the test fails and says so.

mod support;

use std::io::Read;
use std::process::{Command, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use flowactor_bridge::codecs::{JointGroupCommand, StringMsg, TypeHashMode};
use flowactor_bridge::kinematics::ArmKinematics;
use flowactor_bridge::safety::MAX_DT;
use flowactor_bridge::transport::robot_io::STATUS_TOPIC;
use flowactor_bridge::transport::zenoh_io::Keys;
use support::{Killed, Operator, collect, field, free_port, root, session, sim_python, temp};

/// (arm index, joint-group values) as the arms received them.
type Commands = Arc<Mutex<Vec<(usize, Vec<f32>)>>>;

/// One simulator at a time: each renders 640x480 on the CPU.
static SERIAL: Mutex<()> = Mutex::new(());

/// configs/aloha-sim.toml with its top camera as a RealSense streams: 640x480, the same 45 degree
/// vertical lens (fx = fy = 240 / tan(22.5 degrees)), 16UC1 millimetre depth.
fn realsense_robot(frames: Frames, dir: &std::path::Path) -> std::path::PathBuf {
    let text = std::fs::read_to_string(root().join("configs/aloha-sim.toml")).unwrap();
    let replace = |t: String, a: &str, b: &str| {
        assert!(t.contains(a), "configs/aloha-sim.toml no longer has `{a}`");
        t.replace(a, b)
    };
    let mut t = replace(text, "width = 256\nheight = 256\n", "width = 640\nheight = 480\n");
    t = replace(
        t,
        "intrinsics = { fx = 309.019336, fy = 309.019336, cx = 127.5, cy = 127.5 }",
        "intrinsics = { fx = 579.411255, fy = 579.411255, cx = 319.5, cy = 239.5 }",
    );
    t = replace(t, "depth = { encoding = \"f32_metres\"", "depth = { encoding = \"u16_millimetres\"");
    // 640x480 RGB-D renders slowly on a CI machine's CPU.
    t = replace(t, "stale_camera_ms = 500.0", "stale_camera_ms = 3000.0");
    match frames {
        Frames::Iceoryx2 => t = replace(t, "shared_memory_frames = false", "shared_memory_frames = true"),
        Frames::Zenoh => {
            t = replace(t, "multicast_scouting = false }", "multicast_scouting = false, shared_memory = true }")
        }
        // Zenoh's shared memory stays off, the robot file's default.
        Frames::ZenohBytesOfAnotherSize => {}
    }
    let path = dir.join(if frames == Frames::Iceoryx2 { "realsense-iceoryx2.toml" } else { "realsense.toml" });
    std::fs::write(&path, t).unwrap();
    path
}

/// How the frames reach `run`.
#[derive(Clone, Copy, PartialEq, Debug)]
enum Frames {
    /// Over Zenoh, through its shared memory.
    Zenoh,
    /// Over iceoryx2 from `frames-gateway`, `run`'s robot file giving the 256x256 camera: the
    /// intrinsics come in each frame's header.
    Iceoryx2,
    /// Over Zenoh with `run`'s shared memory off, and `run`'s robot file still giving the top
    /// camera as the 256x256 one (size and intrinsics) while the simulator streams 640x480 with
    /// its camera info: the frames must then be taken with the camera info's intrinsics.
    ZenohBytesOfAnotherSize,
}

fn scenario(frames: Frames) {
    let _serial = SERIAL.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
    let dir = temp(match frames {
        Frames::Zenoh => "sim-realsense-zenoh",
        Frames::Iceoryx2 => "sim-realsense-iceoryx2",
        Frames::ZenohBytesOfAnotherSize => "sim-realsense-camera-info",
    });
    let iceoryx2 = frames == Frames::Iceoryx2;
    let robot_file = realsense_robot(frames, &dir);
    // Over iceoryx2 too, `run`'s file keeps the 256x256 camera: the gateway puts the camera
    // info's intrinsics into each frame's header.
    let run_file = if frames == Frames::Zenoh {
        robot_file.clone()
    } else {
        let t = std::fs::read_to_string(&robot_file)
            .unwrap()
            .replace("width = 640\nheight = 480\n", "width = 256\nheight = 256\n")
            .replace(
                "intrinsics = { fx = 579.411255, fy = 579.411255, cx = 319.5, cy = 239.5 }",
                "intrinsics = { fx = 309.019336, fy = 309.019336, cx = 127.5, cy = 127.5 }",
            );
        assert!(t.contains("width = 256\nheight = 256\n"), "the run's robot file keeps the 256x256 camera");
        let path = dir.join("run-256.toml");
        std::fs::write(&path, t).unwrap();
        path
    };
    let robot: flowactor_runtime::config::RobotConfig = flowactor_runtime::config::load(&robot_file).unwrap();
    let (sim_port, run_port) = (free_port(), free_port());
    let (sim_ep, run_ep) = (format!("tcp/127.0.0.1:{sim_port}"), format!("tcp/127.0.0.1:{run_port}"));

    let _sim = Killed(
        Command::new(sim_python())
            .args(["-m", "flowactor_sim", "--realtime", "--task", "transfer_cube", "--camera-hz", "10", "--listen"])
            .arg(&sim_ep)
            .arg("--robot")
            .arg(&robot_file)
            .current_dir(root().join("sim"))
            .stdout(Stdio::null())
            .stderr(Stdio::inherit())
            .spawn()
            .unwrap(),
    );
    let gateway = iceoryx2.then(|| {
        Killed(
            Command::new(env!("CARGO_BIN_EXE_flowactor"))
                .args(["frames-gateway", "--robot"])
                .arg(&robot_file)
                .args(["--connect", &sim_ep])
                .stdout(Stdio::piped())
                .stderr(Stdio::inherit())
                .spawn()
                .unwrap(),
        )
    });
    let instruction = flowactor_sim::instruction("transfer_cube").unwrap();
    let mut run = Killed(
        Command::new(env!("CARGO_BIN_EXE_flowactor"))
            .args(["run", "--robot"])
            .arg(&run_file)
            .args(["--connect", &sim_ep, "--listen", &run_ep, "--model"])
            .arg(root().join("assets/sim/compact-128"))
            .args(["--instruction", instruction, "--seconds", "25", "--threads", "1"])
            // The simulator publishes a 640x480 frame some 0.2-0.5 s after its stamp on a CPU,
            // while its joint states are fresh: a wider spread than a RealSense's.
            .args(["--alignment-ms", "800"])
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit())
            .spawn()
            .unwrap(),
    );

    // The operator (and the observer of what reaches the arms) talks to the run directly.
    let observer = session(None, Some(run_port));
    let keys = Keys::new(&robot.transport, TypeHashMode::Humble);
    let commands: Commands = Arc::default();
    let statuses: Arc<Mutex<Vec<String>>> = Arc::default();
    let mut subs: Vec<_> = robot
        .arms
        .iter()
        .enumerate()
        .map(|(i, arm)| {
            collect(&observer, &keys, &arm.topics.joint_group, &commands, move |m: JointGroupCommand| (i, m.cmd))
        })
        .collect();
    subs.push(collect(&observer, &keys, STATUS_TOPIC, &statuses, |m: StringMsg| m.data));
    let mut operator = Operator::start(&observer, keys);

    let deadline = Instant::now() + Duration::from_secs(90);
    let status = loop {
        if let Some(s) = run.0.try_wait().unwrap() {
            break s;
        }
        assert!(Instant::now() < deadline, "flowactor run did not end after its 25 s");
        std::thread::sleep(Duration::from_millis(50));
    };
    operator.stop();
    let mut out = String::new();
    run.0.stdout.take().unwrap().read_to_string(&mut out).unwrap();
    assert!(status.success(), "flowactor run exited with {status:?}: {out}");
    let report = out.lines().find(|l| l.starts_with("ticks=")).unwrap_or_else(|| panic!("no report: {out}"));
    eprintln!("realsense-size run (iceoryx2 frames: {iceoryx2}): {report}");
    for line in out.lines().filter(|l| l.starts_with("last ")) {
        eprintln!("  {line}");
    }
    let served = gateway.map(|mut g| {
        let _ = Command::new("kill").args(["-INT", &g.0.id().to_string()]).status();
        let _ = g.0.wait();
        let mut text = String::new();
        g.0.stdout.take().unwrap().read_to_string(&mut text).unwrap();
        eprintln!("frames-gateway: {text}");
        text
    });

    let statuses = statuses.lock().unwrap();
    let ran = statuses.iter().filter(|s| s.contains("state=run")).count();
    let holds: std::collections::BTreeSet<&str> =
        statuses.iter().filter_map(|s| s.split_whitespace().find(|w| w.starts_with("reasons="))).collect();
    assert!(field(report, "policy_steps") >= 3, "the policy stepped on 640x480 frames: {report} ({holds:?})");
    assert!(field(report, "chunks_accepted") >= 1, "{report} ({holds:?})");
    assert_eq!((field(report, "policy_errors"), field(report, "publish_errors")), (0, 0), "{report}");
    let (images, in_shm) = (field(report, "images"), field(report, "images_in_shared_memory"));
    match frames {
        // The first images may go out while the publisher's pool is being set up.
        Frames::Zenoh => {
            assert!(images >= 20 && in_shm * 10 >= images * 9, "images through Zenoh's shared memory: {report}")
        }
        Frames::Iceoryx2 => assert_eq!(images, 0, "the frames came from the gateway: {report}"),
        Frames::ZenohBytesOfAnotherSize => {
            assert!(images >= 20 && in_shm == 0, "with shared memory off every image is bytes: {report}")
        }
    }
    assert!(ran >= 3, "the policy drove the arms: {ran} of {} status lines said state=run ({holds:?})", statuses.len());
    let commands = commands.lock().unwrap();
    let mut first: [Option<&Vec<f32>>; 2] = [None, None];
    let mut last: [Option<&Vec<f32>>; 2] = [None, None];
    let mut moved = 0f32;
    let superseded = field(report, "commands_superseded");
    let mut beyond_one_tick = 0u64;
    for (arm, cmd) in commands.iter() {
        let k = ArmKinematics::new(&robot.arms[*arm], &robot.safety).unwrap();
        let mut over_one_tick = false;
        for j in 0..6 {
            let (lo, hi) = (k.lower_limits()[j] as f32, k.upper_limits()[j] as f32);
            assert!(
                cmd[j].is_finite() && cmd[j] >= lo - 1e-6 && cmd[j] <= hi + 1e-6,
                "arm {arm} joint {j} = {}",
                cmd[j]
            );
            if let Some(prev) = last[*arm] {
                let v = robot.safety.velocity_scale * robot.arms[*arm].joints[j].max_velocity;
                let step = f64::from((cmd[j] - prev[j]).abs());
                // A command the link superseded (newest wins when the publisher lags) is one the
                // driver never saw: the next one may carry two ticks' motion.
                assert!(step <= v * MAX_DT * (1 + superseded) as f64 + 1e-5, "arm {arm} joint {j} jumped {step} rad");
                over_one_tick |= step > v * MAX_DT + 1e-5;
            }
            if let Some(f) = first[*arm] {
                moved = moved.max((cmd[j] - f[j]).abs());
            }
        }
        beyond_one_tick += u64::from(over_one_tick);
        first[*arm].get_or_insert(cmd);
        last[*arm] = Some(cmd);
    }
    assert!(
        beyond_one_tick <= superseded,
        "{beyond_one_tick} commands moved more than a tick allows, {superseded} superseded"
    );
    assert!(moved > 1e-3, "the commands moved the arms (largest change {moved} rad over {} commands)", commands.len());
    if let Some(text) = served {
        let top = text.lines().find(|l| l.starts_with("top:")).unwrap_or_else(|| panic!("{text}"));
        let n: u64 = top.split_whitespace().nth(1).and_then(|v| v.parse().ok()).unwrap_or(0);
        assert!(n >= 3 && top.contains(" 0 refused"), "the gateway served the frames: {top}");
    }
    drop(subs);
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn run_drives_the_sim_from_640x480_frames_through_zenohs_shared_memory() {
    scenario(Frames::Zenoh);
}

#[test]
fn run_drives_the_sim_from_640x480_frames_through_the_gateway_over_iceoryx2() {
    scenario(Frames::Iceoryx2);
}

#[test]
fn run_takes_frames_of_another_size_with_the_drivers_camera_info_as_bytes_on_the_socket() {
    scenario(Frames::ZenohBytesOfAnotherSize);
}
