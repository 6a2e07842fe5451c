#!/usr/bin/env python3
"""Reference CDR bytes for bridge/tests/cdr_rosbags.rs, produced by the `rosbags` library.

Serialises a fixed set of example messages (the same values the Rust test builds) with rosbags'
ROS 2 Humble type store, plus the two interbotix_xs_msgs types registered from their .msg text,
and prints one line per message: `msg <name> <ros type> <hex of the CDR bytes, header included>`.
It also prints the REP-2011 type hashes from the Jazzy store: `hash <ros type> RIHS01_...`.

Exit status 3 with a message naming `pip install rosbags` when rosbags is missing: the Rust test
turns that into a failure, never a skip.
"""

import sys

try:
    import numpy as np
    from rosbags.typesys import Stores, get_typestore, get_types_from_msg
except ImportError as e:  # pragma: no cover - the message is the point
    print(f"rosbags is not importable ({e}); install it with: pip install rosbags", file=sys.stderr)
    sys.exit(3)

# interbotix_xs_msgs, from Interbotix/interbotix_ros_core:
# interbotix_ros_xseries/interbotix_xs_msgs/msg/JointGroupCommand.msg and JointSingleCommand.msg.
JOINT_GROUP_COMMAND = """
string name
float32[] cmd
"""
JOINT_SINGLE_COMMAND = """
string name
float32 cmd
"""
INTERBOTIX = {
    "interbotix_xs_msgs/msg/JointGroupCommand": JOINT_GROUP_COMMAND,
    "interbotix_xs_msgs/msg/JointSingleCommand": JOINT_SINGLE_COMMAND,
}


def store(which):
    ts = get_typestore(which)
    types = {}
    for name, text in INTERBOTIX.items():
        types.update(get_types_from_msg(text, name))
    ts.register(types)
    return ts


def examples(ts):
    t = ts.types
    Time = t["builtin_interfaces/msg/Time"]
    Header = t["std_msgs/msg/Header"]
    JointState = t["sensor_msgs/msg/JointState"]
    Image = t["sensor_msgs/msg/Image"]
    CameraInfo = t["sensor_msgs/msg/CameraInfo"]
    Roi = t["sensor_msgs/msg/RegionOfInterest"]
    Group = t["interbotix_xs_msgs/msg/JointGroupCommand"]
    Single = t["interbotix_xs_msgs/msg/JointSingleCommand"]

    def header(sec, nanosec, frame):
        return Header(stamp=Time(sec=sec, nanosec=nanosec), frame_id=frame)

    names = ["waist", "shoulder", "elbow", "forearm_roll", "wrist_angle", "wrist_rotate", "gripper",
             "left_finger", "right_finger"]
    pos = np.array([0.0, -0.96, 1.16, 0.0, -0.3, 0.0, 1.491, 0.058, -0.058], dtype=np.float64)
    vel = np.array([0.1, -0.2, 0.3, -0.4, 0.5, -0.6, 0.7, 0.0, 0.0], dtype=np.float64)
    eff = np.array([10.0, -20.0, 30.0, -40.0, 50.0, -60.0, 70.0, 0.0, 0.0], dtype=np.float64)
    yield "joint_state", "sensor_msgs/msg/JointState", JointState(
        header=header(1700000000, 123456789, ""), name=names, position=pos, velocity=vel, effort=eff)
    # Odd lengths everywhere, so that alignment padding shows up.
    yield "joint_state_odd", "sensor_msgs/msg/JointState", JointState(
        header=header(-5, 7, "base"), name=["a", "bc", "def"], position=np.array([1.5], dtype=np.float64),
        velocity=np.array([], dtype=np.float64), effort=np.array([-2.25, 3.0], dtype=np.float64))
    yield "joint_state_empty", "sensor_msgs/msg/JointState", JointState(
        header=header(0, 0, ""), name=[], position=np.array([], dtype=np.float64),
        velocity=np.array([], dtype=np.float64), effort=np.array([], dtype=np.float64))
    yield "image_rgb8", "sensor_msgs/msg/Image", Image(
        header=header(12, 34, "cam_high_color_optical_frame"), height=2, width=3, encoding="rgb8",
        is_bigendian=0, step=9, data=np.arange(18, dtype=np.uint8))
    yield "image_16uc1", "sensor_msgs/msg/Image", Image(
        header=header(56, 78, "cam_high_depth_optical_frame"), height=2, width=2, encoding="16UC1",
        is_bigendian=0, step=4, data=np.array([0xE8, 0x03, 0x00, 0x00, 0xFF, 0xFF, 0x34, 0x12], dtype=np.uint8))
    yield "image_32fc1", "sensor_msgs/msg/Image", Image(
        header=header(9, 10, "d"), height=1, width=2, encoding="32FC1", is_bigendian=0, step=8,
        data=np.frombuffer(np.array([0.5, 1.25], dtype="<f4").tobytes(), dtype=np.uint8).copy())
    yield "camera_info", "sensor_msgs/msg/CameraInfo", CameraInfo(
        header=header(1, 2, "cam_high_color_optical_frame"), height=480, width=640,
        distortion_model="plumb_bob", d=np.array([0.1, -0.2, 0.001, 0.002, 0.0], dtype=np.float64),
        k=np.array([615.0, 0.0, 319.5, 0.0, 615.5, 239.5, 0.0, 0.0, 1.0], dtype=np.float64),
        r=np.array([1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0], dtype=np.float64),
        p=np.array([615.0, 0.0, 319.5, 0.0, 0.0, 615.5, 239.5, 0.0, 0.0, 0.0, 1.0, 0.0], dtype=np.float64),
        binning_x=0, binning_y=2, roi=Roi(x_offset=1, y_offset=2, height=3, width=4, do_rectify=True))
    yield "joint_group_command", "interbotix_xs_msgs/msg/JointGroupCommand", Group(
        name="arm", cmd=np.array([0.0, -0.96, 1.16, 0.0, -0.3, 0.0], dtype=np.float32))
    yield "joint_group_command_empty", "interbotix_xs_msgs/msg/JointGroupCommand", Group(
        name="", cmd=np.array([], dtype=np.float32))
    yield "joint_single_command", "interbotix_xs_msgs/msg/JointSingleCommand", Single(name="gripper", cmd=1.491)


def main():
    humble = store(Stores.ROS2_HUMBLE)
    for name, ros_type, msg in examples(humble):
        print("msg", name, ros_type, humble.serialize_cdr(msg, ros_type).hex())
    jazzy = store(Stores.ROS2_JAZZY)
    for ros_type in ["sensor_msgs/msg/JointState", "sensor_msgs/msg/Image", "sensor_msgs/msg/CameraInfo",
                     "interbotix_xs_msgs/msg/JointGroupCommand", "interbotix_xs_msgs/msg/JointSingleCommand"]:
        print("hash", ros_type, jazzy.hash_rihs01(ros_type))


if __name__ == "__main__":
    main()
