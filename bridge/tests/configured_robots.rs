//! Every robot file in configs/ works with the bridge: each topic gives a valid rmw_zenoh and
//! ros2dds key, and each arm gets kinematics and a safety layer whose start pose is a valid
//! command.

#![allow(clippy::unwrap_used)] // tests unwrap: a failure is the report

use std::path::PathBuf;

use flowactor_bridge::codecs::{
    CameraInfo, Image, JointGroupCommand, JointSingleCommand, JointState, RosMessage, TypeHashMode, rmw_zenoh_key,
    ros2dds_key,
};
use flowactor_bridge::kinematics::{Joints, START_ARM_POSE};
use flowactor_bridge::safety::{ArmState, SafetyLayer, Target};
use flowactor_runtime::config::RobotConfig;

fn robots() -> Vec<(String, RobotConfig)> {
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../configs");
    ["aloha-sim.toml", "mobile-aloha.toml"]
        .iter()
        .map(|f| ((*f).to_owned(), flowactor_runtime::config::load(dir.join(f)).unwrap()))
        .collect()
}

fn keys<M: RosMessage>(domain: u32, topic: &str) -> [String; 3] {
    let humble = rmw_zenoh_key::<M>(domain, topic, TypeHashMode::Humble).unwrap();
    let jazzy = rmw_zenoh_key::<M>(domain, topic, TypeHashMode::Jazzy).unwrap();
    let plain = ros2dds_key(topic).unwrap();
    assert!(humble.ends_with("/TypeHashNotSupported") && jazzy.contains("/RIHS01_"));
    assert_eq!(plain, topic[1..]);
    [humble, jazzy, plain]
}

#[test]
fn every_configured_topic_has_keys() {
    for (file, robot) in robots() {
        let d = robot.transport.ros_domain_id;
        let mut all = Vec::new();
        for c in &robot.cameras {
            all.extend(keys::<Image>(d, &c.topics.color));
            all.extend(keys::<Image>(d, &c.topics.depth));
            all.extend(keys::<CameraInfo>(d, &c.topics.info));
        }
        for a in &robot.arms {
            all.extend(keys::<JointState>(d, &a.topics.joint_states));
            all.extend(keys::<JointGroupCommand>(d, &a.topics.joint_group));
            all.extend(keys::<JointSingleCommand>(d, &a.topics.joint_single));
        }
        let n = all.len();
        all.sort();
        all.dedup();
        assert_eq!(all.len(), n, "{file}: two topics share a key");
        if file == "mobile-aloha.toml" {
            assert!(all.contains(
                &"0/follower_left/joint_states/sensor_msgs::msg::dds_::JointState_/TypeHashNotSupported".to_owned()
            ));
        }
    }
}

#[test]
fn every_configured_arm_accepts_its_start_pose() {
    for (file, robot) in robots() {
        for arm in &robot.arms {
            let layer = SafetyLayer::new(arm, &robot.safety).unwrap();
            let state = ArmState { joints: Joints::from(START_ARM_POSE), gripper: arm.gripper.joint_close };
            let out = layer.limit(Some(&state), &state, &Target { joints: state.joints, gripper_openness: 0.0 }, 0.02);
            let out = out.unwrap();
            assert!(out.interventions.is_empty(), "{file} arm {}: {:?}", arm.name, out.interventions);
            let p = layer.kinematics().tool_position(&state.joints);
            println!("{file} arm {}: start pose tool at {:.3?}", arm.name, p.as_slice());
        }
    }
}
