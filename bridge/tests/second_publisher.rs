#![allow(clippy::unwrap_used)]
//! Fault family "second publisher", over Zenoh on 127.0.0.1: while the operator has the arms
//! disabled, a second session publishes the follower's joint states (0.3 rad away from the arm)
//! and an enable `true`. The bridge believes the driver it heard first: no command the driver
//! receives moves a joint by more than 1e-6 rad, the arms stay disabled, the status carries
//! `second_publisher`, and the run's report names the topics.
//!
//! A test of the path, not of timing: each phase ends when its outcome is seen (at most 30 s).

mod support;

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use flowactor_bridge::clock::MS;
use flowactor_bridge::codecs::{BoolMsg, Header, Image, JointState, TypeHashMode};
use flowactor_bridge::control::ExecutionChoices;
use flowactor_bridge::jobs::run::{RunSettings, run};
use flowactor_bridge::kinematics::START_ARM_POSE;
use flowactor_bridge::transport::robot_io::ENABLE_TOPIC;
use flowactor_bridge::transport::zenoh_io::{Delivery, Keys, RosPublisher, open_session};
use flowactor_runtime::config::robot::{ZenohConfig, ZenohMode};
use support::driver::{Lift, camera_images, joint_names, stamp};

fn peer(connect: Vec<String>, listen: Vec<String>) -> zenoh::Session {
    open_session(&ZenohConfig {
        mode: ZenohMode::Peer,
        connect,
        listen,
        multicast_scouting: false,
        shared_memory: false,
        config: None,
    })
    .unwrap()
}

fn wait_for(what: &dyn Fn() -> bool) {
    let start = Instant::now();
    while !what() && start.elapsed() < Duration::from_secs(30) {
        std::thread::sleep(Duration::from_millis(20));
    }
}

#[test]
fn a_second_publisher_moves_no_joint_while_the_arms_are_disabled_and_is_reported() {
    let mut robot = support::sim_robot();
    robot.safety.stale_joint_state_ms = 1000.0;
    robot.safety.stale_camera_ms = 1000.0;
    let port = std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
    let ep = format!("tcp/127.0.0.1:{port}");
    let bridge = peer(vec![], vec![ep.clone()]);
    let driver = peer(vec![ep.clone()], vec![]);
    let intruder = peer(vec![ep], vec![]);
    let keys = Keys::new(&robot.transport, TypeHashMode::Humble);
    let names = joint_names(&robot);

    // The driver: an ideal servo, camera images, and the operator's enable, `false`.
    let side = support::driver::listen(&driver, &keys, &robot);
    let (commands, statuses, positions) = (side.commands.clone(), side.statuses.clone(), side.positions.clone());
    let done = Arc::new(AtomicBool::new(false));
    let intrude = Arc::new(AtomicBool::new(false));
    let driver_thread = {
        let (robot, positions, done, names) = (robot.clone(), positions.clone(), done.clone(), names.clone());
        std::thread::spawn(move || {
            let mut js: Vec<_> = (0..2)
                .map(|i| {
                    let topic = &robot.arms[i].topics.joint_states;
                    RosPublisher::<JointState>::declare(&driver, &keys, topic, 10 + i as u32, Delivery::Block).unwrap()
                })
                .collect();
            let cam = &robot.cameras[0];
            let mut color =
                RosPublisher::<Image>::declare(&driver, &keys, &cam.topics.color, 20, Delivery::Drop).unwrap();
            let mut depth =
                RosPublisher::<Image>::declare(&driver, &keys, &cam.topics.depth, 21, Delivery::Drop).unwrap();
            let mut enable =
                RosPublisher::<BoolMsg>::declare(&driver, &keys, ENABLE_TOPIC, 22, Delivery::Block).unwrap();
            let (mut img_c, mut img_d) = camera_images(cam);
            let mut tick = 0u64;
            while !done.load(Ordering::Acquire) {
                let header = Header { stamp: stamp(), frame_id: String::new() };
                for (i, p) in js.iter_mut().enumerate() {
                    let position = positions.lock().unwrap()[i].clone();
                    let m =
                        JointState { header: header.clone(), name: names.clone(), position, ..JointState::default() };
                    p.publish(&m, 0).unwrap();
                }
                if tick.is_multiple_of(3) {
                    img_c.header = header.clone();
                    img_d.header = header.clone();
                    color.publish(&img_c, 0).unwrap();
                    depth.publish(&img_d, 0).unwrap();
                    enable.publish(&BoolMsg { data: false }, 0).unwrap();
                }
                tick += 1;
                std::thread::sleep(Duration::from_millis(10));
            }
        })
    };
    // The intruder: the left arm's joint states 0.3 rad away, and an enable `true`.
    let intruder_thread = {
        let (robot, done, intrude) = (robot.clone(), done.clone(), intrude.clone());
        std::thread::spawn(move || {
            let topic = &robot.arms[0].topics.joint_states;
            let mut js = RosPublisher::<JointState>::declare(&intruder, &keys, topic, 10, Delivery::Block).unwrap();
            let mut enable =
                RosPublisher::<BoolMsg>::declare(&intruder, &keys, ENABLE_TOPIC, 22, Delivery::Block).unwrap();
            let mut position: Vec<f64> = START_ARM_POSE.iter().map(|x| x + 0.3).collect();
            position.extend([0.0, 0.04, -0.04]);
            while !done.load(Ordering::Acquire) {
                if intrude.load(Ordering::Acquire) {
                    let header = Header { stamp: stamp(), frame_id: String::new() };
                    let m =
                        JointState { header, name: names.clone(), position: position.clone(), ..JointState::default() };
                    js.publish(&m, 0).unwrap();
                    enable.publish(&BoolMsg { data: true }, 0).unwrap();
                }
                std::thread::sleep(Duration::from_millis(5));
            }
        })
    };

    let settings = RunSettings {
        hash: TypeHashMode::Humble,
        execution: ExecutionChoices::basic(100 * MS),
        alignment_tolerance: 60 * MS,
        history_len: 2,
        duration: Some(Duration::from_secs(90)),
        insecure: false,
    };
    let stop = Arc::new(AtomicBool::new(false));
    let phases = {
        let (stop, intrude, commands, statuses) = (stop.clone(), intrude.clone(), commands.clone(), statuses.clone());
        std::thread::spawn(move || {
            // Held for the operator, commanded: then the intruder speaks.
            wait_for(&|| {
                commands.lock().unwrap().len() >= 20
                    && statuses.lock().unwrap().iter().any(|s| s.contains("enable_released"))
            });
            intrude.store(true, Ordering::Release);
            wait_for(&|| statuses.lock().unwrap().iter().any(|s| s.contains("second_publisher")));
            // A while longer with both publishing, then stop.
            let n = commands.lock().unwrap().len();
            wait_for(&|| commands.lock().unwrap().len() >= n + 50);
            stop.store(true, Ordering::Release);
        })
    };
    let report = run(&robot, &bridge, Box::new(Lift { metres: 0.05, openness: 0.5 }), &settings, &stop).unwrap();
    phases.join().unwrap();
    done.store(true, Ordering::Release);
    driver_thread.join().unwrap();
    intruder_thread.join().unwrap();
    eprintln!("{report:?}");

    let commands = commands.lock().unwrap();
    assert!(commands.len() >= 70, "{} commands", commands.len());
    let mut first: [Option<Vec<f32>>; 2] = [None, None];
    for (arm, cmd) in commands.iter() {
        let f = first[*arm].get_or_insert_with(|| cmd.clone());
        for j in 0..6 {
            let moved = (f64::from(cmd[j]) - f64::from(f[j])).abs();
            assert!(moved <= 1e-6, "arm {arm} joint {j} moved {moved} rad");
        }
    }
    let statuses = statuses.lock().unwrap();
    assert!(statuses.iter().all(|s| s.contains("state=hold")), "the arms never ran");
    assert!(statuses.iter().any(|s| s.contains("second_publisher") && s.contains("arms=01")), "{:?}", statuses.last());
    let named: Vec<&str> = report.second_publishers.iter().map(|(k, ..)| k.as_str()).collect();
    assert!(named.iter().any(|k| k.contains("joint_states")), "{named:?}");
    assert!(named.iter().any(|k| k.contains("enable")), "{named:?}");
}
