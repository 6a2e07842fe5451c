#![allow(clippy::unwrap_used)]
//! RobotObservation assembly: newest inputs, FK poses, history, alignment and staleness.

mod support;

use flowactor_bridge::clock::MS;
use flowactor_bridge::codecs::{Header, JointState, Time};
use flowactor_bridge::kinematics::{ArmKinematics, Joints, START_ARM_POSE};
use flowactor_bridge::observation::{
    ArmSample, DepthPixels, NotReady, ObservationAssembler, ObservationError, ObservationSettings, ReceivedFrame,
    arm_sample_from_joint_state,
};

fn settings() -> ObservationSettings {
    let robot = support::sim_robot();
    ObservationSettings::from_robot(&robot, 30 * MS, 3)
}

fn frame(t: u64) -> ReceivedFrame {
    ReceivedFrame {
        camera: 0,
        sequence: 1,
        stamp: t,
        received: t + MS,
        width: 2,
        height: 1,
        rgb: vec![0; 6],
        depth: DepthPixels::F32Metres(vec![0.0; 2]),
        // Not the robot file's size: the frame carries its camera info.
        intrinsics: Some(K),
    }
}

const K: [[f64; 3]; 3] = [[2.0, 0.0, 0.5], [0.0, 2.0, 0.0], [0.0, 0.0, 1.0]];

fn arm(t: u64, q0: f64) -> ArmSample {
    let mut joints = Joints::from(START_ARM_POSE);
    joints[0] = q0;
    ArmSample { joints, gripper_joint: 0.2, gripper_openness: 0.4, stamp: t, received: t + MS }
}

#[test]
fn refuses_until_every_input_is_there_and_names_it() {
    let robot = support::sim_robot();
    let mut a = ObservationAssembler::new(&robot, settings()).unwrap();
    assert_eq!(a.assemble(0).unwrap_err(), NotReady::MissingCamera { camera: "top".into() });
    a.push_frame(frame(1000 * MS)).unwrap();
    a.push_arm(0, arm(1000 * MS, 0.0)).unwrap();
    assert_eq!(a.assemble(1002 * MS).unwrap_err(), NotReady::MissingJointState { arm: "right".into() });
    a.push_arm(1, arm(1000 * MS, 0.0)).unwrap();
    let obs = a.assemble(1002 * MS).unwrap();
    assert_eq!(obs.time, 1001 * MS, "the oldest arrival");
    assert_eq!(obs.frames.len(), 1);
    assert_eq!(obs.history.len(), 3, "padded to nhist");
    let k = ArmKinematics::new(&robot.arms[1], &robot.safety).unwrap();
    assert!((obs.hands[1].pose - k.forward(&Joints::from(START_ARM_POSE))).abs().max() < 1e-12);
    drop(obs);
    assert!(matches!(a.push_frame(ReceivedFrame { camera: 5, ..frame(0) }), Err(ObservationError::NoSuchCamera(5))));
}

#[test]
fn a_frame_of_another_size_waits_for_its_camera_info() {
    let robot = support::sim_robot();
    let (w, h) = (robot.cameras[0].width, robot.cameras[0].height);
    let mut a = ObservationAssembler::new(&robot, settings()).unwrap();
    a.push_arm(0, arm(1000 * MS, 0.0)).unwrap();
    a.push_arm(1, arm(1000 * MS, 0.0)).unwrap();
    a.push_frame(ReceivedFrame { intrinsics: None, ..frame(1000 * MS) }).unwrap();
    let err = a.assemble(1002 * MS).unwrap_err();
    assert_eq!(
        err,
        NotReady::NoCameraInfo { camera: "top".into(), width: 2, height: 1, expected_width: w, expected_height: h }
    );
    assert!(err.to_string().contains("2x1 frames and no camera info"), "{err}");
    // The robot file's own size needs none; another size with its info is ready.
    let own = ReceivedFrame {
        width: w,
        height: h,
        rgb: vec![0; (w * h * 3) as usize],
        depth: DepthPixels::F32Metres(vec![0.0; (w * h) as usize]),
        intrinsics: None,
        ..frame(1000 * MS)
    };
    a.push_frame(own).unwrap();
    assert!(a.assemble(1002 * MS).is_ok());
    a.push_frame(frame(1000 * MS)).unwrap();
    assert!(a.assemble(1002 * MS).is_ok());
}

#[test]
fn staleness_alignment_and_nan_are_refused() {
    let robot = support::sim_robot();
    let mut a = ObservationAssembler::new(&robot, settings()).unwrap();
    a.push_frame(frame(1000 * MS)).unwrap();
    a.push_arm(0, arm(1000 * MS, 0.0)).unwrap();
    a.push_arm(1, arm(1000 * MS, 0.0)).unwrap();
    // stale_joint_state_ms = 100 in the sim config.
    assert!(a.assemble(1101 * MS).is_ok());
    assert!(matches!(a.assemble(1102 * MS).unwrap_err(), NotReady::StaleJointState { ref arm, .. } if arm == "left"));
    a.push_arm(0, arm(1050 * MS, 0.0)).unwrap();
    a.push_arm(1, arm(1050 * MS, 0.0)).unwrap();
    let err = a.assemble(1060 * MS).unwrap_err();
    assert!(matches!(err, NotReady::Misaligned { spread_ms, .. } if (spread_ms - 50.0).abs() < 1e-9), "{err}");
    a.push_frame(frame(1040 * MS)).unwrap();
    assert!(a.assemble(1060 * MS).is_ok(), "10 ms apart is within 30 ms");
    a.push_arm(1, ArmSample { gripper_joint: f64::NAN, ..arm(1050 * MS, 0.0) }).unwrap();
    assert_eq!(a.assemble(1060 * MS).unwrap_err(), NotReady::NonFiniteJointState { arm: "right".into() });
    // stale_camera_ms = 500.
    a.push_arm(1, arm(1600 * MS, 0.0)).unwrap();
    a.push_arm(0, arm(1600 * MS, 0.0)).unwrap();
    assert!(matches!(a.assemble(1600 * MS).unwrap_err(), NotReady::StaleCamera { .. }));
}

#[test]
fn history_holds_one_entry_per_period_oldest_first() {
    let robot = support::sim_robot();
    let mut a = ObservationAssembler::new(&robot, settings()).unwrap();
    // Joint states at 100 Hz for 1 s, the waist moving; the policy period is 100 ms.
    for i in 0..100u64 {
        let t = 1000 * MS + i * 10 * MS;
        a.push_arm(0, arm(t, i as f64 * 0.01)).unwrap();
        a.push_arm(1, arm(t, 0.0)).unwrap();
    }
    let last = 1000 * MS + 99 * 10 * MS;
    a.push_frame(frame(last)).unwrap();
    let obs = a.assemble(last + 2 * MS).unwrap();
    let times: Vec<u64> = obs.history.iter().map(|e| e.time).collect();
    assert_eq!(times.len(), 3);
    assert!(times.windows(2).all(|w| w[1] - w[0] >= 50 * MS), "{times:?}");
    assert_eq!(obs.history[2].hands[0], obs.hands[0], "the newest entry is now");
    assert_ne!(obs.history[0].hands[0].pose, obs.history[2].hands[0].pose, "history shows motion");
}

#[test]
fn joint_states_are_read_by_name_or_in_driver_order() {
    let robot = support::sim_robot();
    let cfg = &robot.arms[0];
    let names = [
        "waist",
        "shoulder",
        "elbow",
        "forearm_roll",
        "wrist_angle",
        "wrist_rotate",
        "gripper",
        "left_finger",
        "right_finger",
    ];
    let mut msg = JointState {
        header: Header { stamp: Time { sec: 2, nanosec: 5 }, frame_id: String::new() },
        name: names.iter().rev().map(|s| s.to_string()).collect(),
        position: (0..9).rev().map(|i| i as f64 * 0.1).collect(),
        ..JointState::default()
    };
    msg.position[1] = cfg.gripper.position_open; // left_finger, reversed order
    let s = arm_sample_from_joint_state(&msg, cfg, 77).unwrap();
    assert!((s.joints[0] - 0.0).abs() < 1e-12 && (s.joints[5] - 0.5).abs() < 1e-12);
    assert!((s.gripper_joint - 0.6).abs() < 1e-12);
    assert!((s.gripper_openness - 1.0).abs() < 1e-12);
    assert_eq!((s.stamp, s.received), (2_000_000_005, 77));
    msg.name.clear();
    let s = arm_sample_from_joint_state(&msg, cfg, 0).unwrap();
    assert!((s.joints[0] - 0.8).abs() < 1e-12, "positional when unnamed");
    msg.name = vec!["waist".into()];
    let err = arm_sample_from_joint_state(&msg, cfg, 0).unwrap_err().to_string();
    assert!(err.contains("shoulder"), "{err}");
}
