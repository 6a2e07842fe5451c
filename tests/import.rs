#![allow(clippy::unwrap_used)]
//! `flowactor import --from rosbag2` on bags written by rosbags (the Python library ROS users
//! convert bags with, not our writer), in MCAP storage, with the simulated ALOHA's topics: the
//! followers' and the leaders' joint states at 50 Hz, the top camera's colour (rgb8), depth
//! (32FC1, metres) and camera info at 10 Hz. The store it makes holds, frame by frame, what
//! the bag's stream held at each 10 Hz tick (each image's own colour and depth, the joints then,
//! the leaders' mapped command); it trains (one step of a tiny policy) and replays; a bag without
//! the depth topic is refused naming it.
//!
//! Needs the simulator's Python environment (`sim/setup.sh`; `.ci/run` creates it), which has
//! rosbags: without it the test fails and says so.

mod support;
// The training tests' tiny policy and training file: one step of it shows the store trains.
#[path = "../export/tests/train_support/mod.rs"]
mod train_support;

use std::path::Path;
use std::process::Command;

use burn::tensor::Device;
use flowactor_export::train::{TrainOptions, train};
use flowactor_runtime::episode::EpisodeStore;
use support::{root, sim_python, sim_robot, temp};

/// Writes a bag: `python WRITE_BAG <bag> <skip_topic or ''>`. Image `i` (stamped 100 ms apart)
/// carries `i` in its first colour bytes and depth 0.5 + i mm; the joint states' waist is
/// `0.002 * k` at tick `k` (20 ms apart, stamped like the images), the leaders' the same with
/// their gripper half open.
const WRITE_BAG: &str = r#"
import sys
import numpy as np
from rosbags.rosbag2 import Writer
from rosbags.rosbag2.enums import StoragePlugin
from rosbags.typesys import Stores, get_typestore

bag, skip = sys.argv[1], sys.argv[2]
ts = get_typestore(Stores.ROS2_HUMBLE)
Time = ts.types['builtin_interfaces/msg/Time']
Header = ts.types['std_msgs/msg/Header']
JointState = ts.types['sensor_msgs/msg/JointState']
Image = ts.types['sensor_msgs/msg/Image']
CameraInfo = ts.types['sensor_msgs/msg/CameraInfo']
RegionOfInterest = ts.types['sensor_msgs/msg/RegionOfInterest']
T0 = 1_700_000_000_000_000_000
W = H = 256
names = ['waist', 'shoulder', 'elbow', 'forearm_roll', 'wrist_angle', 'wrist_rotate', 'gripper', 'left_finger', 'right_finger']
start = [0.0, -0.96, 1.16, 0.0, -0.3, 0.0]

def header(ns):
    return Header(stamp=Time(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000), frame_id='top')

with Writer(bag, version=9, storage_plugin=StoragePlugin.MCAP) as w:
    conns = {}
    def conn(topic, t):
        if topic not in conns:
            conns[topic] = w.add_connection(topic, t, typestore=ts)
        return conns[topic]
    for k in range(150):
        ns = T0 + k * 20_000_000
        for side in ('left', 'right'):
            q = list(start)
            q[0] = 0.002 * k
            for who, grip in (('follower', 0.3), ('leader', -1.225)):
                topic = f'/{who}_{side}/joint_states'
                if topic == skip:
                    continue
                m = JointState(header=header(ns), name=names, position=np.array(q + [grip, 0.04, -0.04]),
                               velocity=np.array([], dtype=np.float64), effort=np.array([], dtype=np.float64))
                w.write(conn(topic, 'sensor_msgs/msg/JointState'), ns + 1_000_000, ts.serialize_cdr(m, 'sensor_msgs/msg/JointState'))
        if k % 5 == 0:
            i = k // 5
            rgb = ((np.arange(W * H * 3) * 7 + i * 13) % 251).astype(np.uint8)
            rgb[:4] = np.frombuffer(i.to_bytes(4, 'little'), np.uint8)
            depth = np.full(W * H, 0.5 + i * 0.001, np.float32)
            msgs = [
                ('/cam_high/camera/color/image_rect_raw', Image(header=header(ns), height=H, width=W, encoding='rgb8', is_bigendian=0, step=3 * W, data=rgb)),
                ('/cam_high/camera/depth/image_rect_raw', Image(header=header(ns), height=H, width=W, encoding='32FC1', is_bigendian=0, step=4 * W, data=depth.view(np.uint8))),
            ]
            for topic, m in msgs:
                if topic != skip:
                    w.write(conn(topic, 'sensor_msgs/msg/Image'), ns + 30_000_000, ts.serialize_cdr(m, 'sensor_msgs/msg/Image'))
            f = 309.019336
            info = CameraInfo(header=header(ns), height=H, width=W, distortion_model='plumb_bob', d=np.zeros(5),
                              k=np.array([f, 0, 127.5, 0, f, 127.5, 0, 0, 1.0]), r=np.eye(3).reshape(-1),
                              p=np.array([f, 0, 127.5, 0, 0, f, 127.5, 0, 0, 0, 1.0, 0]), binning_x=0, binning_y=0,
                              roi=RegionOfInterest(x_offset=0, y_offset=0, height=0, width=0, do_rectify=False))
            w.write(conn('/cam_high/camera/color/camera_info', 'sensor_msgs/msg/CameraInfo'), ns + 30_000_000,
                    ts.serialize_cdr(info, 'sensor_msgs/msg/CameraInfo'))
"#;

fn write_bag(bag: &Path, skip: &str) {
    let out = Command::new(sim_python()).arg("-c").arg(WRITE_BAG).arg(bag).arg(skip).output().unwrap();
    assert!(out.status.success(), "rosbags could not write the bag: {}", String::from_utf8_lossy(&out.stderr));
}

fn flowactor(args: &[&str]) -> (bool, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_flowactor")).args(args).current_dir(root()).output().unwrap();
    (out.status.success(), format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr)))
}

#[test]
fn a_rosbags_mcap_bag_imports_frame_by_frame_trains_and_replays_and_a_missing_topic_is_named() {
    let dir = temp("import-rosbag2");
    let bag = dir.join("demo_bag");
    write_bag(&bag, "");
    let store = dir.join("episodes.zarr");
    let robot_file = root().join("configs/aloha-sim.toml");
    let args = |bag: &Path, store: &Path| {
        vec![
            "import".to_owned(),
            "--from".into(),
            "rosbag2".into(),
            bag.to_str().unwrap().into(),
            "--robot".into(),
            robot_file.to_str().unwrap().into(),
            "--out".into(),
            store.to_str().unwrap().into(),
            "--instruction".into(),
            "transfer the cube".into(),
        ]
    };
    let a = args(&bag, &store);
    let (ok, out) = flowactor(&a.iter().map(String::as_str).collect::<Vec<_>>());
    assert!(ok, "import failed:\n{out}");
    assert!(out.contains("commands: the leader arms'"), "{out}");

    let s = EpisodeStore::open(&store).unwrap();
    assert_eq!(s.episodes().len(), 1);
    let frames = s.episodes()[0].clone();
    // 3 s of bag at 10 Hz; the first ticks wait for the first image pair.
    assert!((25..=31).contains(&frames.len()), "{} frames:\n{out}", frames.len());
    let robot = sim_robot();
    let kin = flowactor_bridge::kinematics::ArmKinematics::new(&robot.arms[0], &robot.safety).unwrap();
    let mut previous_image = None;
    for t in frames {
        // Colour and depth of one capture, as the bag held them.
        let rgb = s.rgb(t).unwrap();
        let plane = 256 * 256;
        let first = [rgb[0], rgb[plane], rgb[2 * plane]];
        let image = u32::from(first[0]);
        assert_eq!([first[1], first[2]], [0, 0], "frame {t}: image number {first:?}");
        let depth = s.depth(t).unwrap();
        let want = half::f16::from_f32(0.5 + image as f32 * 0.001);
        assert!(depth.iter().all(|&d| d == want), "frame {t}: depth of image {image}");
        assert!(previous_image.is_none_or(|p| image >= p), "frame {t}: images in order");
        previous_image = Some(image);
        // The joints of the bag's time: the waist 2 mrad a tick, at most 2 ticks off the image's.
        let waist = s.joints(t)[0];
        let tick = 5.0 * image as f32;
        assert!((waist / 0.002 - tick).abs() <= 6.0, "frame {t}: waist {waist} for image {image}");
        // The leaders' command: their joints through the followers' kinematics, the gripper half open.
        assert_eq!(s.gripper_command(t), [0.5, 0.5], "frame {t}");
        let c = s.ee_command(t);
        let mut q = flowactor_bridge::kinematics::Joints::from(flowactor_bridge::kinematics::START_ARM_POSE);
        q[0] = f64::from(waist);
        let x = kin.forward(&q);
        // The leader's state is the same tick's as the follower's, or the next.
        let d = (0..3).map(|i| (f64::from(c[i]) - x[(i, 3)]).powi(2)).sum::<f64>().sqrt();
        assert!(d < 0.01, "frame {t}: ee_command {:?} vs forward kinematics {:?}", &c[..3], x.column(3));
    }

    // It trains (one step of a tiny policy) ...
    std::fs::write(dir.join("tiny-policy.toml"), train_support::TINY_POLICY).unwrap();
    // One episode: none to hold out for validation.
    let training = train_support::tiny_train_file(1, 1, 1, 1e-4)
        .replace("validation_fraction = 0.25", "validation_fraction = 0.0");
    assert!(training.contains("validation_fraction = 0.0"));
    std::fs::write(dir.join("train.toml"), training).unwrap();
    let opts = TrainOptions { device: Device::flex(), progress: false, resume: false, stop_at: None };
    let report = train(&dir.join("train.toml"), &opts).unwrap();
    assert!(report.step == 1 && report.losses.iter().all(|l| l.is_finite()), "{report:?}");
    // ... and replays.
    let (ok, out) = flowactor(&[
        "replay",
        "--robot",
        robot_file.to_str().unwrap(),
        "--store",
        store.to_str().unwrap(),
        "--as-fast-as-possible",
    ]);
    assert!(ok && out.contains("frames in"), "replay failed:\n{out}");

    // A second bag appends its episode; one without the depth topic is refused naming it.
    let (ok, out) = flowactor(&a.iter().map(String::as_str).collect::<Vec<_>>());
    assert!(ok, "{out}");
    assert_eq!(EpisodeStore::open(&store).unwrap().episodes().len(), 2);
    let no_depth = dir.join("no_depth");
    write_bag(&no_depth, "/cam_high/camera/depth/image_rect_raw");
    let (ok, out) =
        flowactor(&args(&no_depth, &dir.join("refused.zarr")).iter().map(String::as_str).collect::<Vec<_>>());
    assert!(!ok, "a bag without depth was imported:\n{out}");
    assert!(out.contains("/cam_high/camera/depth/image_rect_raw") && out.contains("depth"), "{out}");
    assert!(!dir.join("refused.zarr").exists(), "nothing was written for the refused bag");
    std::fs::remove_dir_all(&dir).ok();
}
