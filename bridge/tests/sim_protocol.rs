//! The bridge's own Zenoh wiring (`RobotIo`) against the simulated ALOHA (`sim/`, lockstep) on
//! 127.0.0.1: the sim's joint states, images and camera info decode with the bridge's codecs,
//! carry valid rmw_zenoh attachments, become an observation frame and arm samples as the robot
//! file describes them, and the bridge's commands drive the simulated arms.
//!
//! Needs the simulator's Python environment (`sim/setup.sh`; `.ci/run` creates it). Without it
//! the test fails with a message saying so: it never skips.

#![allow(clippy::unwrap_used)] // tests unwrap: a failure is the report

mod support;

use std::sync::Arc;
use std::sync::atomic::Ordering;
use std::time::Duration;

use flowactor_bridge::clock::{Clock, MonotonicClock};
use flowactor_bridge::codecs::TypeHashMode;
use flowactor_bridge::control::ArmCommand;
use flowactor_bridge::kinematics::{Joints, START_ARM_POSE};
use flowactor_bridge::observation::arm_sample_from_joint_state;
use flowactor_bridge::safety::{ArmState, Interventions};
use flowactor_bridge::transport::robot_io::{RobotIo, frame_from_images};
use flowactor_bridge::transport::zenoh_io::Keys;
use support::sim::wait_for;

#[test]
fn the_bridge_reads_and_drives_the_simulator() {
    let robot = support::sim_robot();
    let endpoint = support::sim::free_endpoint();
    let mut sim = support::sim::start(&endpoint, &["--task", "transfer_cube", "--lockstep", "--camera-every", "10"]);
    let session = support::sim::connect(&mut sim, &endpoint);
    let keys = Keys::new(&robot.transport, TypeHashMode::Humble);
    let clock: Arc<dyn Clock> = Arc::new(MonotonicClock::new());
    let mut io = RobotIo::declare(&session, &robot, &keys, clock.clone()).unwrap();

    // Joint states: commands advance the lockstep sim; send the start pose until both arms and a
    // frame have been heard (the sim publishes them at its start, possibly before we subscribed).
    let hold = |arm| ArmCommand {
        arm,
        command: ArmState { joints: Joints::from(START_ARM_POSE), gripper: robot.arms[arm].gripper.joint_close },
        interventions: Interventions::default(),
    };
    wait_for("joint states and a frame from the simulator", 60, || {
        for arm in 0..2 {
            io.publish_command(&hold(arm), 0).unwrap();
        }
        std::thread::sleep(Duration::from_millis(20));
        let cam = &io.cameras[0];
        let im = cam.images.as_ref().unwrap();
        io.arms.iter().all(|a| a.joint_states.latest().try_read(0, |_| ()).is_some())
            && im.color.latest().try_read(0, |_| ()).is_some()
            && im.depth.latest().try_read(0, |_| ()).is_some()
            && cam.info.latest().try_read(0, |_| ()).is_some()
    });

    // Images: the configured size and encodings, accepted as a frame; intrinsics as configured.
    // No command is sent now, so the lockstep sim waits and the newest colour and depth images
    // end up being one frame's (same stamp).
    let cam = io.cameras[0].images.as_ref().unwrap();
    let mut pair = None;
    wait_for("a colour and a depth image of the same frame", 10, || {
        let c = cam.color.latest().try_read(0, |r| r.clone()).unwrap().1;
        let d = cam.depth.latest().try_read(0, |r| r.clone()).unwrap().1;
        let same = c.message.header.stamp == d.message.header.stamp;
        pair = Some((c, d));
        same
    });
    let (color, depth) = pair.unwrap();
    let info = io.cameras[0].info.latest().try_read(0, |r| r.clone()).unwrap().1;
    let frame = frame_from_images(0, &robot.cameras[0], &color.message, &depth.message, depth.received).unwrap();
    assert_eq!((frame.width, frame.height, frame.rgb.len(), frame.depth.byte_len()), (256, 256, 196_608, 262_144));
    let k = robot.cameras[0].intrinsics;
    assert!((info.message.k[0] - k.fx).abs() < 1e-6 && (info.message.k[4] - k.fy).abs() < 1e-6, "{:?}", info.message.k);
    assert_eq!((info.message.k[2], info.message.k[5]), (k.cx, k.cy));
    for r in [&color.attachment, &depth.attachment] {
        assert!(r.is_some_and(|a| a.sequence_number >= 1), "an image without a valid rmw_zenoh attachment");
    }

    // Arm samples: joints by name, gripper motor angle, openness from the left finger.
    for (i, a) in io.arms.iter().enumerate() {
        let js = a.joint_states.latest().try_read(0, |r| r.clone()).unwrap().1;
        assert!(js.attachment.is_some(), "arm {i}: joint state without a valid attachment");
        let s = arm_sample_from_joint_state(&js.message, &robot.arms[i], js.received).unwrap();
        assert!((s.joints - Joints::from(START_ARM_POSE)).amax() < 0.02, "arm {i}: {:?}", s.joints);
        assert!(s.gripper_openness < 0.2, "arm {i}: the gripper is commanded closed, openness {}", s.gripper_openness);
    }

    // Commands: the left arm turns its waist and opens its gripper; the sim follows.
    let g = &robot.arms[0].gripper;
    let mut target = Joints::from(START_ARM_POSE);
    target[0] = 0.4;
    let go = ArmCommand {
        arm: 0,
        command: ArmState { joints: target, gripper: g.joint_open },
        interventions: Interventions::default(),
    };
    wait_for("the left arm to reach its target", 60, || {
        io.publish_command(&go, 0).unwrap();
        io.publish_command(&hold(1), 0).unwrap();
        std::thread::sleep(Duration::from_millis(5));
        let s = io.arms[0].joint_states.latest().try_read(0, |r| r.clone()).unwrap().1;
        let s = arm_sample_from_joint_state(&s.message, &robot.arms[0], s.received).unwrap();
        (s.joints[0] - 0.4).abs() < 0.01 && s.gripper_openness > 0.9
    });
    for a in &io.arms {
        assert_eq!(a.joint_states.stats().decode_errors.load(Ordering::Relaxed), 0);
    }
    let im = io.cameras[0].images.as_ref().unwrap();
    for s in [&im.color, &im.depth] {
        assert_eq!(s.stats().decode_errors.load(Ordering::Relaxed), 0);
    }
    assert!(sim.0.try_wait().unwrap().is_none(), "the simulator died during the test");
}
