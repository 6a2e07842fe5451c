//! FK, IK, the safety layer, the attachment and CDR into grown buffers allocate nothing: proved
//! with the counting global allocator of `flowactor_runtime::alloc_counter`. Only the measuring
//! thread's allocations while counting is on are counted.

#![allow(clippy::unwrap_used)] // tests unwrap: a failure is the report

mod support;

use flowactor_bridge::codecs::{Attachment, Image, JointGroupCommand, JointState, RosMessage};
use flowactor_bridge::kinematics::{ArmKinematics, Joints, START_ARM_POSE};
use flowactor_bridge::safety::{ArmState, SafetyLayer, Target};
use flowactor_runtime::alloc_counter::{CountingAllocator, count};

#[global_allocator]
static GLOBAL: CountingAllocator = CountingAllocator;

#[test]
fn kinematics_and_safety_allocate_nothing() {
    let robot = support::sim_robot();
    let kin = ArmKinematics::new(&robot.arms[0], &robot.safety).unwrap();
    let layer = SafetyLayer::new(&robot.arms[0], &robot.safety).unwrap();
    let q = Joints::from(START_ARM_POSE);
    let target = kin.forward(&(q + Joints::from_element(0.05)));
    let (r, n) = count(|| kin.inverse(&target, &q));
    assert!(r.is_ok());
    assert_eq!(n, 0, "IK allocated");
    let (r, n) = count(|| kin.inverse_near(&target, &q, 1e-3));
    assert!(r.is_ok());
    assert_eq!(n, 0, "continuous IK allocated");
    // The error path too (all seeds, then Unreachable naming the arm).
    let mut far = target;
    far[(0, 3)] += 2.0;
    let (r, n) = count(|| kin.inverse(&far, &q));
    assert!(r.is_err());
    assert_eq!(n, 0, "unreachable IK allocated");
    let (r, n) = count(|| kin.inverse_near(&far, &q, 1e-3));
    assert!(r.is_err());
    assert_eq!(n, 0, "unreachable continuous IK allocated");
    let state = ArmState { joints: q, gripper: 0.0 };
    let wild = Target { joints: Joints::from_element(1e6), gripper_openness: 3.0 };
    let (r, n) = count(|| layer.limit(Some(&state), &state, &wild, 0.02));
    assert!(r.is_ok());
    assert_eq!(n, 0, "safety layer allocated");
}

#[test]
fn codecs_allocate_nothing_once_buffers_have_grown() {
    let js = JointState {
        name: (0..9).map(|i| format!("joint{i}")).collect(),
        position: vec![0.5; 9],
        velocity: vec![0.25; 9],
        effort: vec![1.0; 9],
        ..JointState::default()
    };
    let img = Image { encoding: "rgb8".into(), data: vec![7; 256 * 256 * 3], ..Image::default() };
    let cmd = JointGroupCommand { name: "arm".into(), cmd: vec![0.1; 6] };
    let (mut b1, mut b2, mut b3) = (Vec::new(), Vec::new(), Vec::new());
    js.encode(&mut b1).unwrap();
    img.encode(&mut b2).unwrap();
    cmd.encode(&mut b3).unwrap();
    let (mut js_in, mut img_in, mut cmd_in) = (JointState::default(), Image::default(), JointGroupCommand::default());
    js_in.decode_into(&b1).unwrap();
    img_in.decode_into(&b2).unwrap();
    cmd_in.decode_into(&b3).unwrap();
    let (_, n) = count(|| {
        js.encode(&mut b1).unwrap();
        img.encode(&mut b2).unwrap();
        cmd.encode(&mut b3).unwrap();
        js_in.decode_into(&b1).unwrap();
        img_in.decode_into(&b2).unwrap();
        cmd_in.decode_into(&b3).unwrap();
        Attachment::decode(&Attachment { sequence_number: 1, ..Attachment::default() }.encode()).unwrap()
    });
    assert_eq!(n, 0, "steady-state encode/decode allocated");
    assert_eq!(js_in, js);
}
