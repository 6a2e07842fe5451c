//! Shared by the loopback loop tests: the drivers' side of the robot loop over Zenoh (an ideal
//! servo taking the bridge's commands, the status it publishes) and the images a camera driver
//! sends.

#![allow(dead_code)]

use std::sync::{Arc, Mutex};

use flowactor_bridge::clock::MS;
use flowactor_bridge::codecs::{Image, JointGroupCommand, RosMessage, StringMsg, Time};
use flowactor_bridge::control::{ChunkSource, HandAction, PolicyError, TimedChunk};
use flowactor_bridge::kinematics::START_ARM_POSE;
use flowactor_bridge::observation::RobotObservation;
use flowactor_bridge::transport::robot_io::STATUS_TOPIC;
use flowactor_bridge::transport::zenoh_io::Keys;
use flowactor_runtime::config::RobotConfig;
use flowactor_runtime::config::robot::CameraConfig;
use zenoh::Wait;

/// (arm index, joint-group values) as the driver received it.
pub type Command = (usize, Vec<f32>);

/// What the driver side heard, in arrival order, and where its ideal servos put the arms.
pub struct DriverSide {
    pub commands: Arc<Mutex<Vec<Command>>>,
    pub statuses: Arc<Mutex<Vec<String>>>,
    /// Per arm: six joints (the last command), then the gripper and the two fingers.
    pub positions: Arc<Mutex<[Vec<f64>; 2]>>,
    _subscribers: Vec<zenoh::pubsub::Subscriber<()>>,
}

/// Subscribes `session` to every arm's joint-group commands (an ideal servo: the arm is where it
/// was told to be) and to the bridge's status line.
pub fn listen(session: &zenoh::Session, keys: &Keys, robot: &RobotConfig) -> DriverSide {
    let commands: Arc<Mutex<Vec<Command>>> = Arc::default();
    let statuses: Arc<Mutex<Vec<String>>> = Arc::default();
    let positions: Arc<Mutex<[Vec<f64>; 2]>> = Arc::new(Mutex::new([0, 1].map(|_| {
        let mut p = START_ARM_POSE.to_vec();
        p.extend([0.0, 0.04, -0.04]);
        p
    })));
    let mut subscribers = Vec::new();
    for (i, arm) in robot.arms.iter().enumerate() {
        let (c, pos) = (commands.clone(), positions.clone());
        let key = keys.subscribe::<JointGroupCommand>(&arm.topics.joint_group).unwrap();
        subscribers.push(
            session
                .declare_subscriber(key)
                .callback(move |s| {
                    let m = JointGroupCommand::decode(&s.payload().to_bytes()).unwrap();
                    pos.lock().unwrap()[i][..6]
                        .copy_from_slice(&m.cmd.iter().map(|&x| f64::from(x)).collect::<Vec<_>>());
                    c.lock().unwrap().push((i, m.cmd));
                })
                .wait()
                .unwrap(),
        );
    }
    let st = statuses.clone();
    subscribers.push(
        session
            .declare_subscriber(keys.subscribe::<StringMsg>(STATUS_TOPIC).unwrap())
            .callback(move |s| st.lock().unwrap().push(StringMsg::decode(&s.payload().to_bytes()).unwrap().data))
            .wait()
            .unwrap(),
    );
    DriverSide { commands, statuses, positions, _subscribers: subscribers }
}

/// The joint names of an arm's joint states: the robot file's six, then the gripper's three.
pub fn joint_names(robot: &RobotConfig) -> Vec<String> {
    robot.arms[0]
        .joints
        .iter()
        .map(|j| j.name.clone())
        .chain(["gripper", "left_finger", "right_finger"].map(String::from))
        .collect()
}

/// Now, as a ROS stamp.
pub fn stamp() -> Time {
    let t = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).unwrap();
    Time { sec: t.as_secs() as i32, nanosec: t.subsec_nanos() }
}

/// A uniform rgb8 image and a 32FC1 depth image at 0.7 m of `cam`'s size (headers to be set).
pub fn camera_images(cam: &CameraConfig) -> (Image, Image) {
    let (w, h) = (cam.width, cam.height);
    let color = Image {
        width: w,
        height: h,
        encoding: "rgb8".into(),
        step: w * 3,
        data: vec![90; (w * h * 3) as usize],
        ..Image::default()
    };
    let depth = Image {
        width: w,
        height: h,
        encoding: "32FC1".into(),
        step: w * 4,
        data: 0.7f32.to_le_bytes().repeat((w * h) as usize),
        ..Image::default()
    };
    (color, depth)
}

/// A policy double: each tool rises `metres` over a 20-step chunk from where it is observed, the
/// grippers at `openness`.
pub struct Lift {
    pub metres: f64,
    pub openness: f64,
}

impl ChunkSource for Lift {
    fn step(&mut self, obs: &RobotObservation<'_>) -> Result<TimedChunk, PolicyError> {
        let mut actions = heapless::Vec::new();
        for i in 0..20 {
            let mut step =
                [HandAction { position: [0.0; 3], rotation_xyzw: [0.0, 0.0, 0.0, 1.0], gripper_openness: 0.5 }; 2];
            for (h, pose) in step.iter_mut().zip(&obs.hands) {
                *h = HandAction::from_hand_pose(pose);
                h.position[2] += self.metres * f64::from(i) / 20.0;
                h.gripper_openness = self.openness;
            }
            actions.push(step).map_err(|_| PolicyError::new("horizon"))?;
        }
        Ok(TimedChunk { observation_time: obs.time, step: 20 * MS, hands: 2, actions })
    }
}
