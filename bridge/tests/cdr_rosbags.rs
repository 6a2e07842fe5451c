//! CDR bytes equal to what the Python `rosbags` library serialises, and rosbags' bytes decode to
//! the same messages. `tests/cdr_reference.py` produces the reference; it needs `python3` with
//! `rosbags` (`pip install rosbags`). Without them this test fails: it never skips.

#![allow(clippy::unwrap_used)] // tests unwrap: a failure is the report

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::process::Command;

use flowactor_bridge::codecs::{
    CameraInfo, Header, Image, JointGroupCommand, JointSingleCommand, JointState, RegionOfInterest, RosMessage, Time,
};

struct Reference {
    /// name -> (ROS type, bytes)
    messages: BTreeMap<String, (String, Vec<u8>)>,
    /// ROS type -> RIHS01 hash (Jazzy store)
    hashes: BTreeMap<String, String>,
}

fn hex(s: &str) -> Vec<u8> {
    assert!(s.len().is_multiple_of(2), "odd hex length");
    (0..s.len()).step_by(2).map(|i| u8::from_str_radix(&s[i..i + 2], 16).unwrap()).collect()
}

fn to_hex(b: &[u8]) -> String {
    b.iter().map(|x| format!("{x:02x}")).collect()
}

fn reference() -> Reference {
    let script = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/cdr_reference.py");
    let out = match Command::new("python3").arg(&script).output() {
        Ok(out) => out,
        Err(e) => panic!(
            "cannot run python3 ({e}): the CDR reference needs Python 3 with rosbags: install Python 3, then \
             `pip install rosbags`"
        ),
    };
    assert!(
        out.status.success(),
        "{} failed ({}): {}\nthe CDR reference needs rosbags: `pip install rosbags`",
        script.display(),
        out.status,
        String::from_utf8_lossy(&out.stderr)
    );
    let mut r = Reference { messages: BTreeMap::new(), hashes: BTreeMap::new() };
    for line in String::from_utf8(out.stdout).unwrap().lines() {
        let parts: Vec<&str> = line.split_whitespace().collect();
        match parts.as_slice() {
            ["msg", name, ty, bytes] => {
                r.messages.insert((*name).to_owned(), ((*ty).to_owned(), hex(bytes)));
            }
            ["hash", ty, hash] => {
                r.hashes.insert((*ty).to_owned(), (*hash).to_owned());
            }
            _ => panic!("unexpected line from cdr_reference.py: {line}"),
        }
    }
    r
}

fn header(sec: i32, nanosec: u32, frame: &str) -> Header {
    Header { stamp: Time { sec, nanosec }, frame_id: frame.to_owned() }
}

fn strings(v: &[&str]) -> Vec<String> {
    v.iter().map(|s| (*s).to_owned()).collect()
}

/// The same messages as `examples()` in cdr_reference.py.
#[allow(clippy::large_enum_variant)] // a test fixture, built once
enum Example {
    JointState(JointState),
    Image(Image),
    CameraInfo(CameraInfo),
    Group(JointGroupCommand),
    Single(JointSingleCommand),
}

fn examples() -> Vec<(&'static str, Example)> {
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
    let mut depth32 = Vec::new();
    depth32.extend_from_slice(&0.5f32.to_le_bytes());
    depth32.extend_from_slice(&1.25f32.to_le_bytes());
    vec![
        (
            "joint_state",
            Example::JointState(JointState {
                header: header(1_700_000_000, 123_456_789, ""),
                name: strings(&names),
                position: vec![0.0, -0.96, 1.16, 0.0, -0.3, 0.0, 1.491, 0.058, -0.058],
                velocity: vec![0.1, -0.2, 0.3, -0.4, 0.5, -0.6, 0.7, 0.0, 0.0],
                effort: vec![10.0, -20.0, 30.0, -40.0, 50.0, -60.0, 70.0, 0.0, 0.0],
            }),
        ),
        (
            "joint_state_odd",
            Example::JointState(JointState {
                header: header(-5, 7, "base"),
                name: strings(&["a", "bc", "def"]),
                position: vec![1.5],
                velocity: vec![],
                effort: vec![-2.25, 3.0],
            }),
        ),
        ("joint_state_empty", Example::JointState(JointState::default())),
        (
            "image_rgb8",
            Example::Image(Image {
                header: header(12, 34, "cam_high_color_optical_frame"),
                height: 2,
                width: 3,
                encoding: "rgb8".into(),
                is_bigendian: 0,
                step: 9,
                data: (0..18).collect(),
            }),
        ),
        (
            "image_16uc1",
            Example::Image(Image {
                header: header(56, 78, "cam_high_depth_optical_frame"),
                height: 2,
                width: 2,
                encoding: "16UC1".into(),
                is_bigendian: 0,
                step: 4,
                data: vec![0xE8, 0x03, 0x00, 0x00, 0xFF, 0xFF, 0x34, 0x12],
            }),
        ),
        (
            "image_32fc1",
            Example::Image(Image {
                header: header(9, 10, "d"),
                height: 1,
                width: 2,
                encoding: "32FC1".into(),
                is_bigendian: 0,
                step: 8,
                data: depth32,
            }),
        ),
        (
            "camera_info",
            Example::CameraInfo(CameraInfo {
                header: header(1, 2, "cam_high_color_optical_frame"),
                height: 480,
                width: 640,
                distortion_model: "plumb_bob".into(),
                d: vec![0.1, -0.2, 0.001, 0.002, 0.0],
                k: [615.0, 0.0, 319.5, 0.0, 615.5, 239.5, 0.0, 0.0, 1.0],
                r: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
                p: [615.0, 0.0, 319.5, 0.0, 0.0, 615.5, 239.5, 0.0, 0.0, 0.0, 1.0, 0.0],
                binning_x: 0,
                binning_y: 2,
                roi: RegionOfInterest { x_offset: 1, y_offset: 2, height: 3, width: 4, do_rectify: true },
            }),
        ),
        (
            "joint_group_command",
            Example::Group(JointGroupCommand { name: "arm".into(), cmd: vec![0.0, -0.96, 1.16, 0.0, -0.3, 0.0] }),
        ),
        ("joint_group_command_empty", Example::Group(JointGroupCommand::default())),
        ("joint_single_command", Example::Single(JointSingleCommand { name: "gripper".into(), cmd: 1.491 })),
    ]
}

/// Encodes `m`, compares with rosbags' bytes, decodes rosbags' bytes and compares with `m`.
fn check<M: RosMessage + PartialEq + std::fmt::Debug>(name: &str, m: &M, reference: &Reference) {
    let (ty, expected) = reference.messages.get(name).unwrap_or_else(|| panic!("rosbags gave no `{name}`"));
    assert_eq!(ty, M::ROS_TYPE, "{name}: type");
    let mut bytes = Vec::new();
    m.encode(&mut bytes).unwrap();
    assert_eq!(to_hex(&bytes), to_hex(expected), "{name}: our bytes (left) differ from rosbags' (right)");
    let decoded = M::decode(expected).unwrap_or_else(|e| panic!("{name}: decoding rosbags' bytes: {e}"));
    assert_eq!(&decoded, m, "{name}: rosbags' bytes decode to a different message");
    // Decoding into a message that already holds other data gives the same message.
    let mut reused = M::default();
    reused.decode_into(&reference.messages["joint_state"].1).ok();
    reused.decode_into(expected).unwrap();
    assert_eq!(&reused, m, "{name}: decode_into a used message");
}

#[test]
fn cdr_bytes_equal_rosbags_and_rosbags_bytes_decode() {
    let reference = reference();
    let examples = examples();
    for (name, example) in &examples {
        match example {
            Example::JointState(m) => check(name, m, &reference),
            Example::Image(m) => check(name, m, &reference),
            Example::CameraInfo(m) => check(name, m, &reference),
            Example::Group(m) => check(name, m, &reference),
            Example::Single(m) => check(name, m, &reference),
        }
    }
    let ours: Vec<&str> = examples.iter().map(|(n, _)| *n).collect();
    let theirs: Vec<&str> = reference.messages.keys().map(String::as_str).collect();
    let mut ours_sorted = ours.clone();
    ours_sorted.sort_unstable();
    assert_eq!(ours_sorted, theirs, "the Rust and Python example lists differ");
}

#[test]
fn type_hashes_equal_rosbags_jazzy() {
    let reference = reference();
    fn check<M: RosMessage>(r: &Reference) {
        let expected = r.hashes.get(M::ROS_TYPE).unwrap_or_else(|| panic!("rosbags gave no hash for {}", M::ROS_TYPE));
        assert_eq!(M::TYPE_HASH, expected, "{}", M::ROS_TYPE);
    }
    check::<JointState>(&reference);
    check::<Image>(&reference);
    check::<CameraInfo>(&reference);
    check::<JointGroupCommand>(&reference);
    check::<JointSingleCommand>(&reference);
    assert_eq!(reference.hashes.len(), 5);
}
