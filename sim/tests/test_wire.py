"""flowactor_sim.wire against the `rosbags` library and the worked examples of docs/PROTOCOL.md.

The messages are the ones bridge/tests/cdr_reference.py builds for the Rust codecs' own rosbags
test (the same script is imported here), so both implementations are held to the same bytes.
"""

import importlib.util
import pathlib
import struct

import numpy as np
import pytest

from flowactor_sim import wire

ROOT = pathlib.Path(__file__).resolve().parents[2]


def _reference():
    spec = importlib.util.spec_from_file_location("cdr_reference", ROOT / "bridge/tests/cdr_reference.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


REF = _reference()
from rosbags.typesys import Stores  # noqa: E402  (after the reference, which reports a missing rosbags)


def _header(h):
    return wire.Header(wire.Time(h.stamp.sec, h.stamp.nanosec), h.frame_id)


def _ours(ros_type, m):
    """The rosbags message `m` as a wire dataclass."""
    if ros_type == "sensor_msgs/msg/JointState":
        return wire.JointState(_header(m.header), list(m.name), m.position.tolist(), m.velocity.tolist(),
                               m.effort.tolist())
    if ros_type == "sensor_msgs/msg/Image":
        return wire.Image(_header(m.header), m.height, m.width, m.encoding, m.is_bigendian, m.step,
                          bytes(m.data))
    if ros_type == "sensor_msgs/msg/CameraInfo":
        roi = wire.RegionOfInterest(m.roi.x_offset, m.roi.y_offset, m.roi.height, m.roi.width, m.roi.do_rectify)
        return wire.CameraInfo(_header(m.header), m.height, m.width, m.distortion_model, m.d.tolist(),
                               m.k.tolist(), m.r.tolist(), m.p.tolist(), m.binning_x, m.binning_y, roi)
    if ros_type == "interbotix_xs_msgs/msg/JointGroupCommand":
        return wire.JointGroupCommand(m.name, m.cmd.tolist())
    if ros_type == "interbotix_xs_msgs/msg/JointSingleCommand":
        return wire.JointSingleCommand(m.name, m.cmd)
    raise AssertionError(ros_type)


DECODERS = {c.ROS_TYPE: c for c in [wire.JointState, wire.Image, wire.CameraInfo, wire.JointGroupCommand,
                                      wire.JointSingleCommand]}
STORE = REF.store(Stores.ROS2_HUMBLE)
EXAMPLES = list(REF.examples(STORE))


@pytest.mark.parametrize("name,ros_type,msg", EXAMPLES, ids=[e[0] for e in EXAMPLES])
def test_bytes_equal_rosbags_and_decode_back(name, ros_type, msg):
    expected = bytes(STORE.serialize_cdr(msg, ros_type))
    ours = _ours(ros_type, msg)
    got = ours.encode()
    assert got.hex() == expected.hex(), name
    back = DECODERS[ros_type].decode(expected)
    if ros_type == "interbotix_xs_msgs/msg/JointSingleCommand":
        # float32 on the wire: compare at float32 precision.
        assert back.name == ours.name and back.cmd == struct.unpack("<f", struct.pack("<f", ours.cmd))[0]
    elif ros_type == "interbotix_xs_msgs/msg/JointGroupCommand":
        assert back.name == ours.name and np.array_equal(np.float32(back.cmd), np.float32(ours.cmd))
    else:
        assert back == ours, name
    # Every truncation is an error, never a wrong message.
    for cut in range(len(expected)):
        with pytest.raises(wire.WireError):
            DECODERS[ros_type].decode(expected[:cut])


def test_worked_example_of_protocol_md():
    b = wire.JointSingleCommand("gripper", 1.491).encode()
    assert b.hex(" ") == "00 01 00 00 08 00 00 00 67 72 69 70 70 65 72 00 17 d9 be 3f"
    assert wire.String("hold").encode() == bytes([0, 1, 0, 0, 5, 0, 0, 0]) + b"hold\x00"


def test_type_hashes_equal_rosbags_jazzy():
    jazzy = REF.store(Stores.ROS2_JAZZY)
    for ros_type, h in wire.TYPE_HASHES.items():
        assert jazzy.hash_rihs01(ros_type) == h, ros_type


def test_bad_bytes_are_refused():
    with pytest.raises(wire.WireError, match="not CDR little endian"):
        wire.JointSingleCommand.decode(b"\x00\x00\x00\x00" + b"\x00" * 16)
    # A huge sequence count is refused before anything is read or allocated.
    huge = wire.ENCAPSULATION + struct.pack("<I", 4) + b"arm\x00" + struct.pack("<I", 0xFFFFFFF0)
    with pytest.raises(wire.WireError, match="claims"):
        wire.JointGroupCommand.decode(huge)
    no_nul = wire.ENCAPSULATION + struct.pack("<I", 3) + b"arm" + b"\x00" * 8
    with pytest.raises(wire.WireError, match="NUL"):
        wire.JointGroupCommand.decode(no_nul)


def test_keys_and_attachment_mirror_the_rust_codecs():
    # The examples of bridge/src/codecs/keyexpr.rs and docs/PROTOCOL.md.
    assert wire.rmw_zenoh_key(0, "/robot/joint_states", "sensor_msgs/msg/JointState", "jazzy") == (
        "0/robot/joint_states/sensor_msgs::msg::dds_::JointState_/"
        "RIHS01_a13ee3a330e346c9d87b5aa18d24e11690752bd33a0350f11c5882bc9179260e")
    assert wire.rmw_zenoh_key(3, "/follower_left/commands/joint_group", "interbotix_xs_msgs/msg/JointGroupCommand",
                              "humble") == ("3/follower_left/commands/joint_group/"
                                            "interbotix_xs_msgs::msg::dds_::JointGroupCommand_/TypeHashNotSupported")
    assert wire.rmw_zenoh_key(0, "/cam_high/camera/color/image_rect_raw", "sensor_msgs/msg/Image", "any") == (
        "0/cam_high/camera/color/image_rect_raw/sensor_msgs::msg::dds_::Image_/*")
    assert wire.ros2dds_key("/follower_right/joint_states") == "follower_right/joint_states"
    for t in ["relative", "/", "/a//b", "/a/", "/a/*", "/a/$b", "/9lives", "/a b", "/a/**"]:
        with pytest.raises(wire.WireError):
            wire.ros2dds_key(t)
    a = wire.encode_attachment(1, 0x0102030405060708, b"\xab" * 16)
    assert a[:8] == bytes([1, 0, 0, 0, 0, 0, 0, 0]) and a[8:16] == bytes([8, 7, 6, 5, 4, 3, 2, 1])
    assert a[16] == 0x10 and a[17:] == b"\xab" * 16 and len(a) == 33
    assert wire.decode_attachment(a) == (1, 0x0102030405060708, b"\xab" * 16)
    with pytest.raises(wire.WireError, match="33 bytes"):
        wire.decode_attachment(b"\x00" * 32)
