#![allow(clippy::unwrap_used)]
//! The whole robot loop over Zenoh on 127.0.0.1: a driver stand-in (its own session) publishes
//! joint states that track the commands, camera images and the operator enable; the bridge runs
//! `run::run` with a test-double policy. Every command the driver receives is counted and checked
//! against the limits; when the joint states stop, the status line reports the hold. Run three
//! times: camera frames over Zenoh; over iceoryx2 (`transport.shared_memory_frames = true`) from
//! a frame publisher; and over iceoryx2 from the frames gateway, which takes the driver's Zenoh
//! images (what a robot with real drivers runs).
//!
//! These tests check the path, not its timing: each phase (the arms run, the joint states stop,
//! the loop holds) ends when its outcome is seen, not after a fixed time, and the staleness limits
//! are a second, so a loaded machine delays them without failing them. The limits themselves are
//! tested against a manual clock (watchdog.rs).

mod support;

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use flowactor_bridge::clock::MS;
use flowactor_bridge::codecs::{BoolMsg, Header, Image, JointState, TypeHashMode};
use flowactor_bridge::control::ExecutionChoices;
use flowactor_bridge::jobs::run::{RunSettings, run};
use flowactor_bridge::kinematics::{ArmKinematics, START_ARM_POSE};
use flowactor_bridge::safety::MAX_DT;
use flowactor_bridge::transport::frames::{FrameData, FramePublisher};
use flowactor_bridge::transport::gateway::{self, GatewaySettings};
use flowactor_bridge::transport::robot_io::ENABLE_TOPIC;
use flowactor_bridge::transport::zenoh_io::{Delivery, Keys, RosPublisher, open_session};
use flowactor_runtime::config::robot::{DepthEncoding, ZenohConfig, ZenohMode};
use support::driver::{Lift, camera_images, joint_names, stamp};

#[test]
fn the_loop_runs_on_zenoh_inputs_publishes_safe_commands_and_holds_when_joints_stop() {
    scenario(Frames::Zenoh);
}

#[test]
fn the_loop_runs_on_iceoryx2_frames() {
    scenario(Frames::Iceoryx2);
}

#[test]
fn the_loop_runs_on_iceoryx2_frames_from_the_gateway() {
    scenario(Frames::Gateway);
}

/// Where the bridge's camera frames come from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Frames {
    /// The driver's Zenoh images.
    Zenoh,
    /// iceoryx2 (`flowactor_bridge::transport::frames`), written by the driver.
    Iceoryx2,
    /// iceoryx2, written by `flowactor_bridge::transport::gateway` from the driver's Zenoh images.
    Gateway,
}

fn scenario(source: Frames) {
    let shm = source != Frames::Zenoh;
    let mut robot = support::sim_robot();
    robot.safety.stale_joint_state_ms = 1000.0;
    robot.safety.stale_camera_ms = 1000.0;
    if shm {
        robot.transport.shared_memory_frames = true;
        // iceoryx2 services are host-wide: a name of this process's own.
        robot.cameras[0].name = format!("top{}{source:?}", std::process::id());
    }
    let port = std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
    let ep = format!("tcp/127.0.0.1:{port}");
    let bridge = open_session(&ZenohConfig {
        mode: ZenohMode::Peer,
        connect: vec![],
        listen: vec![ep.clone()],
        multicast_scouting: false,
        shared_memory: false,
        config: None,
    })
    .unwrap();
    let peer = |connect: Vec<String>, listen: Vec<String>| {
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
    // The gateway listens on its own endpoint, and the driver connects to both: peers without
    // scouting do not route for each other.
    let gateway_ep = {
        let port = std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
        format!("tcp/127.0.0.1:{port}")
    };
    let gateway_session = (source == Frames::Gateway).then(|| peer(vec![], vec![gateway_ep.clone()]));
    let driver = if source == Frames::Gateway { peer(vec![ep, gateway_ep], vec![]) } else { peer(vec![ep], vec![]) };
    let gateway_stop = Arc::new(AtomicBool::new(false));
    let gateway = gateway_session.map(|session| {
        let (robot, stop) = (robot.clone(), gateway_stop.clone());
        std::thread::spawn(move || {
            let keys = Keys::new(&robot.transport, TypeHashMode::Humble);
            let settings =
                GatewaySettings { alignment: 5 * MS, max_frames: None, max_duration: Some(Duration::from_secs(30)) };
            gateway::serve(&robot.cameras, &keys, &session, &settings, &stop, &mut |_| {}).unwrap()
        })
    });
    let keys = Keys::new(&robot.transport, TypeHashMode::Humble);

    // Driver side: every command and status line, in arrival order.
    let side = support::driver::listen(&driver, &keys, &robot);
    let (commands, statuses, positions) = (side.commands.clone(), side.statuses.clone(), side.positions.clone());
    let stop_joints = Arc::new(AtomicBool::new(false));
    let done = Arc::new(AtomicBool::new(false));
    let driver_thread = {
        let (robot, keys, positions, stop_joints, done) =
            (robot.clone(), keys, positions.clone(), stop_joints.clone(), done.clone());
        std::thread::spawn(move || {
            let names = joint_names(&robot);
            let mut js: Vec<_> = robot
                .arms
                .iter()
                .enumerate()
                .map(|(i, a)| {
                    RosPublisher::<JointState>::declare(
                        &driver,
                        &keys,
                        &a.topics.joint_states,
                        10 + i as u32,
                        Delivery::Block,
                    )
                    .unwrap()
                })
                .collect();
            let cam = &robot.cameras[0];
            let mut color =
                RosPublisher::<Image>::declare(&driver, &keys, &cam.topics.color, 20, Delivery::Drop).unwrap();
            let mut depth =
                RosPublisher::<Image>::declare(&driver, &keys, &cam.topics.depth, 21, Delivery::Drop).unwrap();
            let mut enable =
                RosPublisher::<BoolMsg>::declare(&driver, &keys, ENABLE_TOPIC, 22, Delivery::Block).unwrap();
            let (w, h) = (cam.width, cam.height);
            let (mut img_c, mut img_d) = camera_images(cam);
            let mut frames = (source == Frames::Iceoryx2)
                .then(|| FramePublisher::create(&cam.name, 0, cam.width, cam.height).unwrap());
            let mut tick = 0u64;
            while !done.load(Ordering::Acquire) {
                let header = Header { stamp: stamp(), frame_id: String::new() };
                if !stop_joints.load(Ordering::Acquire) {
                    for (i, p) in js.iter_mut().enumerate() {
                        let position = positions.lock().unwrap()[i].clone();
                        let m = JointState {
                            header: header.clone(),
                            name: names.clone(),
                            position,
                            ..JointState::default()
                        };
                        p.publish(&m, 0).unwrap();
                    }
                }
                if let (Some(f), true) = (frames.as_mut(), tick.is_multiple_of(3)) {
                    let t = u64::from(header.stamp.sec as u32) * 1_000_000_000 + u64::from(header.stamp.nanosec);
                    let data = FrameData {
                        width: w,
                        height: h,
                        rgb: &img_c.data,
                        depth: &img_d.data,
                        depth_encoding: DepthEncoding::F32Metres,
                        capture_time_ns: t,
                        intrinsics: None,
                    };
                    f.publish(&data).unwrap();
                    enable.publish(&BoolMsg { data: true }, 0).unwrap();
                } else if tick.is_multiple_of(3) {
                    img_c.header = header.clone();
                    img_d.header = header.clone();
                    color.publish(&img_c, 0).unwrap();
                    depth.publish(&img_d, 0).unwrap();
                    enable.publish(&BoolMsg { data: true }, 0).unwrap();
                }
                tick += 1;
                std::thread::sleep(Duration::from_millis(10));
            }
        })
    };

    let settings = RunSettings {
        hash: TypeHashMode::Humble,
        execution: ExecutionChoices::basic(100 * MS),
        alignment_tolerance: 60 * MS,
        history_len: 2,
        // A bound on a test that went wrong; the phases below stop it.
        duration: Some(Duration::from_secs(90)),
        insecure: false,
    };
    let stop = Arc::new(AtomicBool::new(false));
    // The phases: the arms run (30 commands received and a `state=run` status), then the joint
    // states stop, then the loop reports the hold; each waits for its outcome, at most 30 s.
    let phases = {
        let (stop_joints, stop, commands, statuses) =
            (stop_joints.clone(), stop.clone(), commands.clone(), statuses.clone());
        std::thread::spawn(move || {
            let wait_for = |what: &dyn Fn() -> bool| {
                let start = Instant::now();
                while !what() && start.elapsed() < Duration::from_secs(30) {
                    std::thread::sleep(Duration::from_millis(20));
                }
            };
            wait_for(&|| {
                commands.lock().unwrap().len() >= 30 && statuses.lock().unwrap().iter().any(|s| s.contains("state=run"))
            });
            stop_joints.store(true, Ordering::Release);
            wait_for(&|| statuses.lock().unwrap().last().is_some_and(|s| s.contains("joint_state_stale")));
            stop.store(true, Ordering::Release);
        })
    };
    let report = run(&robot, &bridge, Box::new(Lift { metres: 0.02, openness: 0.8 }), &settings, &stop).unwrap();
    phases.join().unwrap();
    done.store(true, Ordering::Release);
    driver_thread.join().unwrap();
    gateway_stop.store(true, Ordering::Release);
    if let Some(g) = gateway {
        let served = g.join().unwrap();
        eprintln!("gateway: {served:?}");
        assert!(served.published[0] >= 10 && served.refused[0] == 0, "{served:?}");
    }
    std::thread::sleep(Duration::from_millis(100));
    eprintln!("{report:?}");

    assert!(report.policy_steps >= 3 && report.chunks_accepted >= 3, "{report:?}");
    assert_eq!(report.publish_errors, 0);
    let commands = commands.lock().unwrap();
    assert!(
        commands.len() as u64 >= report.commands * 9 / 10,
        "the driver got the commands: {} of {}",
        commands.len(),
        report.commands
    );
    let mut last: [Option<Vec<f32>>; 2] = [None, None];
    for (arm, cmd) in commands.iter() {
        let k = ArmKinematics::new(&robot.arms[*arm], &robot.safety).unwrap();
        for j in 0..6 {
            let (lo, hi) = (k.lower_limits()[j] as f32, k.upper_limits()[j] as f32);
            assert!(
                cmd[j] >= lo - 1e-6 && cmd[j] <= hi + 1e-6,
                "arm {arm} joint {j} = {} outside [{lo}, {hi}]",
                cmd[j]
            );
            if let Some(prev) = &last[*arm] {
                let v = robot.safety.velocity_scale * robot.arms[*arm].joints[j].max_velocity;
                assert!((cmd[j] - prev[j]).abs() as f64 <= v * MAX_DT + 1e-5, "arm {arm} joint {j} jumped");
            }
        }
        last[*arm] = Some(cmd.clone());
    }
    let statuses = statuses.lock().unwrap();
    assert!(statuses.iter().any(|s| s.contains("state=run")), "the arms ran");
    let last_status = statuses.last().unwrap();
    assert!(last_status.contains("state=hold") && last_status.contains("joint_state_stale"), "{last_status}");
    // The lift moved the tools: the last running command differs from the start pose.
    assert!(commands.iter().any(|(_, c)| (c[1] - START_ARM_POSE[1] as f32).abs() > 1e-3), "the arms moved");
}
