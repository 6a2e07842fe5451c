#!/usr/bin/env python3
"""MuJoCo body poses for given arm joint vectors: the simulator's side of bridge/tests/sim_fk.rs.

Reads lines `<arm> q1 .. q6` (arm `left` or `right`, radians) on stdin; for each, sets that arm's six
joints in gym-aloha's transfer-cube scene (the other arm at START_ARM_POSE, fingers at their start
position), runs MuJoCo's forward kinematics (mj_kinematics) and prints, in the same order:

    pose <arm> <index> gripper_link <x y z r00 r01 .. r22> ee <x y z>

where `gripper_link` is that body's world pose (rotation row-major) and `ee` is the point between
the fingertips as the URDF's ee_gripper_link defines it: the sim has no body there, so it is the
midpoint of the two finger bodies (whose origin is the URDF's ee_bar, 0.0687 m ahead of
gripper_link) plus URDF ee_gripper's 0.0385 m along gripper_link's x axis. First it prints each
arm base body's world pose: `base <arm> <x y z r00 .. r22>`.

Runs with the sim venv's python (sim/setup.sh). Plain text, so the Rust side needs no JSON crate.
"""

import sys

import mujoco
import numpy as np
from gym_aloha import constants as aloha

# URDF ee_gripper joint origin (aloha-and-anchors.md section 2): ee_bar -> ee_gripper_link.
EE_GRIPPER_FROM_EE_BAR = 0.0385


def body(m, name):
    i = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, name)
    if i < 0:
        raise SystemExit(f"fk_poses.py: the scene has no body `{name}`")
    return i


def fmt(v):
    return " ".join(repr(float(x)) for x in np.ravel(v))


def main():
    m = mujoco.MjModel.from_xml_path(str(aloha.ASSETS_DIR / "bimanual_viperx_transfer_cube.xml"))
    d = mujoco.MjData(m)
    start = np.array(aloha.START_ARM_POSE)
    qadr = {}
    for arm in ("left", "right"):
        names = ["waist", "shoulder", "elbow", "forearm_roll", "wrist_angle", "wrist_rotate"]
        qadr[arm] = [int(m.jnt_qposadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, f"vx300s_{arm}/{j}")])
                     for j in names]
    d.qpos[:16] = start
    mujoco.mj_kinematics(m, d)
    for arm in ("left", "right"):
        b = body(m, f"vx300s_{arm}")
        print("base", arm, fmt(d.xpos[b]), fmt(d.xmat[b]))
    counts = {"left": 0, "right": 0}
    for line in sys.stdin:
        parts = line.split()
        if not parts:
            continue
        arm, q = parts[0], [float(x) for x in parts[1:]]
        if arm not in qadr or len(q) != 6:
            raise SystemExit(f"fk_poses.py: bad input line `{line.strip()}`: expected `left|right q1 .. q6`")
        d.qpos[:16] = start
        d.qpos[qadr[arm]] = q
        mujoco.mj_kinematics(m, d)
        g = body(m, f"vx300s_{arm}/gripper_link")
        lf, rf = body(m, f"vx300s_{arm}/left_finger_link"), body(m, f"vx300s_{arm}/right_finger_link")
        rot = d.xmat[g].reshape(3, 3)
        ee = 0.5 * (d.xpos[lf] + d.xpos[rf]) + EE_GRIPPER_FROM_EE_BAR * rot[:, 0]
        print("pose", arm, counts[arm], "gripper_link", fmt(d.xpos[g]), fmt(rot), "ee", fmt(ee))
        counts[arm] += 1


if __name__ == "__main__":
    main()
