#![allow(clippy::unwrap_used)]
//! The robot-level Zenoh wiring: a bridge session with every topic of `configs/aloha-sim.toml`
//! and a driver stand-in session on 127.0.0.1. Commands arrive as the Interbotix messages the
//! drivers take, the status line arrives on `/flowactor/status`, the operator input is read, and
//! ROS images become observation frames only when they match the camera's configuration.

mod support;

use std::sync::Arc;
use std::time::{Duration, Instant};

use flowactor_bridge::clock::{Clock, MonotonicClock};
use flowactor_bridge::codecs::{BoolMsg, Image, JointGroupCommand, JointSingleCommand, StringMsg, TypeHashMode};
use flowactor_bridge::control::{ArmCommand, Status};
use flowactor_bridge::kinematics::{Joints, START_ARM_POSE};
use flowactor_bridge::safety::{ArmState, Interventions};
use flowactor_bridge::transport::robot_io::{ENABLE_TOPIC, RobotIo, STATUS_TOPIC, frame_from_images};
use flowactor_bridge::transport::zenoh_io::{Delivery, Keys, LatestSubscriber, RosPublisher, open_session};
use flowactor_runtime::config::robot::{ZenohConfig, ZenohMode};

fn wait_for(what: &str, mut ok: impl FnMut() -> bool) {
    let start = Instant::now();
    while !ok() {
        assert!(start.elapsed() < Duration::from_secs(10), "timed out waiting for {what}");
        std::thread::sleep(Duration::from_millis(2));
    }
}

#[test]
fn commands_status_and_operator_input_reach_the_other_side() {
    let robot = support::sim_robot();
    let port = std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
    let ep = format!("tcp/127.0.0.1:{port}");
    let bridge_cfg = ZenohConfig {
        mode: ZenohMode::Peer,
        connect: vec![],
        listen: vec![ep.clone()],
        multicast_scouting: false,
        shared_memory: false,
        config: None,
    };
    let driver_cfg = ZenohConfig {
        mode: ZenohMode::Peer,
        connect: vec![ep],
        listen: vec![],
        multicast_scouting: false,
        shared_memory: false,
        config: None,
    };
    let (bridge, driver) = (open_session(&bridge_cfg).unwrap(), open_session(&driver_cfg).unwrap());
    let keys = Keys::new(&robot.transport, TypeHashMode::Humble);
    let clock: Arc<dyn Clock> = Arc::new(MonotonicClock::new());
    let mut io = RobotIo::declare(&bridge, &robot, &keys, clock.clone()).unwrap();
    assert_eq!((io.arms.len(), io.cameras.len()), (2, 1));

    let group = LatestSubscriber::<JointGroupCommand>::declare(
        &driver,
        &keys,
        &robot.arms[1].topics.joint_group,
        clock.clone(),
    )
    .unwrap();
    let single = LatestSubscriber::<JointSingleCommand>::declare(
        &driver,
        &keys,
        &robot.arms[1].topics.joint_single,
        clock.clone(),
    )
    .unwrap();
    let status = LatestSubscriber::<StringMsg>::declare(&driver, &keys, STATUS_TOPIC, clock.clone()).unwrap();
    let mut enable = RosPublisher::<BoolMsg>::declare(&driver, &keys, ENABLE_TOPIC, 1, Delivery::Block).unwrap();

    assert!(io.enable_input().is_none(), "no operator input yet");
    wait_for("the enable subscriber", || enable.has_subscribers());
    enable.publish(&BoolMsg { data: true }, 0).unwrap();
    wait_for("enable", || io.enable_input().is_some_and(|e| e.on));

    let cmd = ArmCommand {
        arm: 1,
        command: ArmState { joints: Joints::from(START_ARM_POSE), gripper: 0.25 },
        interventions: Interventions::default(),
    };
    // Publish until the driver has heard it (discovery of the new subscribers takes a moment).
    let mut got = None;
    wait_for("the commands", || {
        io.publish_command(&cmd, 0).unwrap();
        io.publish_status(&Status { tick: 7, holding: true, ..Status::default() }, &Default::default(), 0).unwrap();
        let g = group.latest().read_if_newer(0, |r| r.message.clone());
        let s = single.latest().read_if_newer(0, |r| r.message.clone());
        let t = status.latest().read_if_newer(0, |r| r.message.data.clone());
        if let (Some((_, g)), Some((_, s)), Some((_, t))) = (g, s, t) {
            got = Some((g, s, t));
        }
        got.is_some()
    });
    let (g, s, t) = got.unwrap();
    assert_eq!(g.name, "arm");
    assert_eq!(g.cmd, START_ARM_POSE.map(|x| x as f32));
    assert_eq!((s.name.as_str(), s.cmd), ("gripper", 0.25));
    assert!(t.starts_with("tick=7 ") && t.contains("state=hold") && t.contains("reasons=none"), "{t}");
    assert!(io.publish_command(&ArmCommand { arm: 5, ..cmd }, 0).is_ok(), "an unknown arm publishes nothing");
}

#[test]
fn images_that_cannot_make_a_frame_are_refused_by_name() {
    let robot = support::sim_robot();
    let cam = &robot.cameras[0]; // 256x256, depth 32FC1
    let color = Image {
        width: 256,
        height: 256,
        encoding: "rgb8".into(),
        step: 768,
        data: vec![7; 256 * 768],
        ..Image::default()
    };
    let depth = Image {
        width: 256,
        height: 256,
        encoding: "32FC1".into(),
        step: 1024,
        data: vec![0; 256 * 1024],
        ..Image::default()
    };
    let f = frame_from_images(0, cam, &color, &depth, 99).unwrap();
    assert_eq!((f.width, f.received, f.rgb.len(), f.depth.byte_len()), (256, 99, 196_608, 262_144));
    // Millimetre depth is taken whatever the robot file says: the frame carries its encoding.
    let mm = Image { encoding: "16UC1".into(), step: 512, data: vec![0; 256 * 512], ..depth.clone() };
    let f = frame_from_images(0, cam, &color, &mm, 0).unwrap();
    assert_eq!(f.depth.encoding(), flowactor_runtime::config::robot::DepthEncoding::U16Millimetres);
    let e =
        frame_from_images(0, cam, &color, &Image { encoding: "8UC1".into(), ..mm.clone() }, 0).unwrap_err().to_string();
    assert!(e.contains("depth") && e.contains("8UC1") && e.contains("16UC1"), "{e}");
    let short = Image { data: vec![0; 10], ..color.clone() };
    assert!(frame_from_images(0, cam, &short, &depth, 0).unwrap_err().to_string().contains("colour"));
    // Unaligned depth is named, with the driver setting that fixes it.
    let small = Image { width: 128, height: 128, step: 512, data: vec![0; 128 * 512], ..depth.clone() };
    let e = frame_from_images(0, cam, &color, &small, 0).unwrap_err().to_string();
    assert!(e.contains("128x128") && e.contains("align"), "{e}");
}

#[test]
fn driver_images_of_any_size_encoding_and_row_padding_become_packed_rgb8_frames() {
    let robot = support::sim_robot();
    let cam = &robot.cameras[0];
    // A 3x2 bgra8 image with 4 bytes of padding per row (zed-ros2-wrapper publishes bgra8), and
    // 16UC1 depth padded to 8 bytes per row.
    let (w, h) = (3u32, 2u32);
    let mut bgra = Vec::new();
    for y in 0..h {
        for x in 0..w {
            let v = (10 * (y * w + x)) as u8;
            bgra.extend_from_slice(&[v + 2, v + 1, v, 255]); // b, g, r, a
        }
        bgra.extend_from_slice(&[9; 4]);
    }
    let color = Image { width: w, height: h, encoding: "bgra8".into(), step: 16, data: bgra, ..Image::default() };
    let mut mm = Vec::new();
    for y in 0..h {
        for x in 0..w {
            mm.extend_from_slice(&(1000 + 10 * (y * w + x) as u16).to_le_bytes());
        }
        mm.extend_from_slice(&[7, 7]);
    }
    let depth = Image { width: w, height: h, encoding: "16UC1".into(), step: 8, data: mm, ..Image::default() };
    let f = frame_from_images(0, cam, &color, &depth, 0).unwrap();
    assert_eq!((f.width, f.height), (3, 2));
    let want: Vec<u8> = (0..6u8).flat_map(|i| [10 * i, 10 * i + 1, 10 * i + 2]).collect();
    assert_eq!(f.rgb, want, "bgra8 with padding to packed rgb8");
    let flowactor_bridge::observation::DepthPixels::U16Millimetres(d) = &f.depth else { panic!("millimetre depth") };
    assert_eq!(*d, [1000, 1010, 1020, 1030, 1040, 1050]);
    // The same pixels as bgr8 and rgb8 give the same frame.
    let bgr: Vec<u8> = want.chunks_exact(3).flat_map(|p| [p[2], p[1], p[0]]).collect();
    let as_bgr = Image { encoding: "bgr8".into(), step: 9, data: bgr, ..color.clone() };
    assert_eq!(frame_from_images(0, cam, &as_bgr, &depth, 0).unwrap().rgb, want);
    let as_rgb = Image { encoding: "rgb8".into(), step: 9, data: want.clone(), ..color.clone() };
    assert_eq!(frame_from_images(0, cam, &as_rgb, &depth, 0).unwrap().rgb, want);
    // A step shorter than a row is refused by name.
    let e = frame_from_images(0, cam, &Image { step: 8, ..color }, &depth, 0).unwrap_err().to_string();
    assert!(e.contains("colour") && e.contains("step 8"), "{e}");
}

/// The rmw_zenoh graph: another session lists the bridge's node token and one token per topic
/// with `liveliness().get("@ros2_lv/**")`, and sees them go when the bridge's topics are dropped.
#[test]
fn graph_tokens_are_visible_to_another_session_and_retracted_on_drop() {
    use zenoh::Wait;
    let robot = support::sim_robot();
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
    let tool = open_session(&ZenohConfig {
        mode: ZenohMode::Peer,
        connect: vec![ep],
        listen: vec![],
        multicast_scouting: false,
        shared_memory: false,
        config: None,
    })
    .unwrap();
    let keys = Keys::new(&robot.transport, TypeHashMode::Humble);
    let io = RobotIo::declare(&bridge, &robot, &keys, Arc::new(MonotonicClock::new())).unwrap();
    let declared: Vec<String> = io.graph_keys().to_vec();
    // Node + 3 per camera + 3 per arm + enable + status.
    assert_eq!(declared.len(), 1 + 3 * robot.cameras.len() + 3 * robot.arms.len() + 2);
    let zid = bridge.zid().to_string();
    assert_eq!(declared[0], format!("@ros2_lv/0/{zid}/0/0/NN/%/%/flowactor_bridge"));
    assert!(declared.iter().any(|k| k.contains("/MS/%/%/flowactor_bridge/%follower_left%joint_states/")));
    assert!(declared.iter().any(|k| k.contains("/MP/%/%/flowactor_bridge/%follower_right%commands%joint_group/")));
    assert!(
        declared.iter().any(|k| k.contains("/MP/%/%/flowactor_bridge/%flowactor%status/std_msgs::msg::dds_::String_/"))
    );

    let listed = || -> Vec<String> {
        let replies = tool.liveliness().get("@ros2_lv/**").wait().unwrap();
        let mut out = Vec::new();
        while let Ok(r) = replies.recv() {
            if let Ok(s) = r.result() {
                out.push(s.key_expr().as_str().to_owned());
            }
        }
        out.sort();
        out
    };
    let mut want = declared.clone();
    want.sort();
    wait_for("the graph tokens", || listed() == want);
    drop(io);
    wait_for("the tokens to be retracted", || listed().is_empty());
}
