//! CDR round trips and hostile input: decoding returns errors, never panics.

#![allow(clippy::unwrap_used)] // tests unwrap: a failure is the report

use flowactor_bridge::codecs::{
    CameraInfo, CodecError, Header, Image, JointGroupCommand, JointSingleCommand, JointState, RegionOfInterest,
    RosMessage, Time,
};
use proptest::prelude::*;

fn header() -> impl Strategy<Value = Header> {
    (any::<i32>(), any::<u32>(), "[a-z_]{0,12}")
        .prop_map(|(sec, nanosec, frame_id)| Header { stamp: Time { sec, nanosec }, frame_id })
}

fn joint_state() -> impl Strategy<Value = JointState> {
    let f = || proptest::collection::vec(-1e3f64..1e3, 0..10);
    (header(), proptest::collection::vec("[a-z_]{0,9}", 0..10), f(), f(), f())
        .prop_map(|(header, name, position, velocity, effort)| JointState { header, name, position, velocity, effort })
}

fn image() -> impl Strategy<Value = Image> {
    (header(), 0u32..8, 0u32..8, "(rgb8|16UC1|32FC1)", any::<u8>(), proptest::collection::vec(any::<u8>(), 0..64))
        .prop_map(|(header, height, width, encoding, is_bigendian, data)| Image {
            header,
            height,
            width,
            step: width * 3,
            encoding,
            is_bigendian,
            data,
        })
}

fn camera_info() -> impl Strategy<Value = CameraInfo> {
    (header(), proptest::collection::vec(-1.0f64..1.0, 0..8), proptest::array::uniform9(-1e3f64..1e3), any::<bool>())
        .prop_map(|(header, d, k, do_rectify)| CameraInfo {
            header,
            height: 480,
            width: 640,
            distortion_model: "plumb_bob".into(),
            d,
            k,
            r: k,
            p: [k[0], k[1], k[2], 0.5, k[3], k[4], k[5], -0.5, k[6], k[7], k[8], 1.0],
            binning_x: 1,
            binning_y: 0,
            roi: RegionOfInterest { x_offset: 3, y_offset: 4, height: 5, width: 6, do_rectify },
        })
}

/// Encodes, decodes, compares; then every truncation and a flipped header byte must be errors.
fn round_trip<M: RosMessage + PartialEq + std::fmt::Debug>(m: &M) -> Result<(), TestCaseError> {
    let mut bytes = Vec::new();
    m.encode(&mut bytes).unwrap();
    prop_assert_eq!(&M::decode(&bytes).unwrap(), m);
    for cut in 0..bytes.len() {
        // A shorter buffer must fail, unless the cut only drops nothing the decoder reads
        // (impossible here: the last byte always belongs to the last field).
        prop_assert!(M::decode(&bytes[..cut]).is_err(), "{} decoded from {cut} of {} bytes", M::ROS_TYPE, bytes.len());
    }
    let mut bad = bytes.clone();
    bad[1] = 0x00;
    prop_assert!(matches!(M::decode(&bad), Err(CodecError::BadEncapsulation { .. })), "big-endian header not refused");
    Ok(())
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 256, failure_persistence: None, ..ProptestConfig::default() })]

    #[test]
    fn joint_state_round_trips(m in joint_state()) { round_trip(&m)?; }

    #[test]
    fn image_round_trips(m in image()) { round_trip(&m)?; }

    #[test]
    fn camera_info_round_trips(m in camera_info()) { round_trip(&m)?; }

    #[test]
    fn commands_round_trip(name in "[a-z_]{0,10}", cmd in proptest::collection::vec(-10.0f32..10.0, 0..8)) {
        round_trip(&JointGroupCommand { name: name.clone(), cmd: cmd.clone() })?;
        round_trip(&JointSingleCommand { name, cmd: cmd.first().copied().unwrap_or(0.5) })?;
    }

    /// Random bytes after a valid header: any result but a panic (or an unbounded allocation).
    #[test]
    fn garbage_never_panics(body in proptest::collection::vec(any::<u8>(), 0..256)) {
        let mut bytes = vec![0x00, 0x01, 0x00, 0x00];
        bytes.extend_from_slice(&body);
        let _ = JointState::decode(&bytes);
        let _ = Image::decode(&bytes);
        let _ = CameraInfo::decode(&bytes);
        let _ = JointGroupCommand::decode(&bytes);
        let _ = JointSingleCommand::decode(&bytes);
    }

    /// Messages of random bytes and lengths past 4 KiB, any encapsulation header included: an
    /// error or a message, never a panic, and a decoded string is valid UTF-8.
    #[test]
    fn long_garbage_of_any_header_never_panics(
        bytes in proptest::collection::vec(any::<u8>(), 0..8192),
        prefix in proptest::collection::vec(any::<u8>(), 4..5),
    ) {
        let mut with_header = vec![0x00, 0x01, 0x00, 0x00];
        with_header.extend_from_slice(&bytes);
        for b in [&bytes, &with_header] {
            if let Ok(j) = JointState::decode(b) {
                prop_assert!(j.name.iter().all(|n| std::str::from_utf8(n.as_bytes()).is_ok()));
            }
            let _ = Image::decode(b);
            let _ = CameraInfo::decode(b);
            let _ = JointGroupCommand::decode(b);
        }
        let mut other = prefix.clone();
        other.extend_from_slice(&bytes);
        let _ = JointState::decode(&other);
    }
}

#[test]
fn a_string_that_is_not_utf8_is_an_error_naming_the_field() {
    let mut m = Vec::new();
    JointGroupCommand { name: "arm".into(), cmd: vec![1.0] }.encode(&mut m).unwrap();
    // The name's bytes follow the 4-byte header and its 4-byte length: make one invalid UTF-8.
    m[8] = 0xff;
    let err = JointGroupCommand::decode(&m).unwrap_err();
    assert!(err.to_string().contains("UTF-8"), "{err}");
}

#[test]
fn an_absurd_length_names_the_field() {
    // A JointState whose frame_id claims 4 GB.
    let mut bytes = vec![0x00, 0x01, 0x00, 0x00];
    bytes.extend_from_slice(&[0; 8]);
    bytes.extend_from_slice(&u32::MAX.to_le_bytes());
    let err = JointState::decode(&bytes).unwrap_err();
    assert!(matches!(err, CodecError::LengthTooLarge { field: "header.frame_id", .. }), "{err}");
    assert!(err.to_string().contains("sensor_msgs/msg/JointState"), "{err}");
    // An Image whose data claims more than the buffer holds.
    let mut img = Vec::new();
    Image { data: vec![1, 2, 3], ..Image::default() }.encode(&mut img).unwrap();
    let n = img.len();
    img[n - 7..n - 3].copy_from_slice(&1_000_000u32.to_le_bytes());
    let err = Image::decode(&img).unwrap_err();
    assert!(matches!(err, CodecError::LengthTooLarge { field: "data", length: 1_000_000, .. }), "{err}");
}

#[test]
fn truncation_names_the_field_and_offset() {
    let err = JointSingleCommand::decode(&[0x00, 0x01, 0x00, 0x00, 4, 0, 0, 0, b'a', b'b', b'c', 0, 1, 2]).unwrap_err();
    assert_eq!(
        err,
        CodecError::Truncated {
            message: "interbotix_xs_msgs/msg/JointSingleCommand",
            field: "cmd",
            offset: 12,
            needed: 4,
            available: 2
        }
    );
    assert!(matches!(JointState::decode(&[0x00]), Err(CodecError::Truncated { field: "encapsulation header", .. })));
}
