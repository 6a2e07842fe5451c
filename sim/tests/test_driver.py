"""The driver over Zenoh on 127.0.0.1, through the same protocol the bridge uses (flowactor_sim.client).

Rendering costs about 0.1-0.2 s per 256x256 RGB-D frame here, so these tests render only at resets
(`--camera-every` large) except where frames are the point.
"""

import time

import numpy as np
import pytest
from gym_aloha.utils import sample_box_pose

from flowactor_sim import wire
from flowactor_sim.driver import depth_bytes
from flowactor_sim.scene import JOINT_STATE_NAMES, START_ARM_POSE, Gripper

COLOR = "/cam_high/camera/color/image_rect_raw"
DEPTH = "/cam_high/camera/depth/image_rect_raw"
INFO = "/cam_high/camera/color/camera_info"


def _all_at(c, stamp):
    return (all(c.joint_states.get(a) is not None and c.joint_states[a].header.stamp.to_ns() == stamp
                for a in ("left", "right"))
            and all(t in c.images and c.images[t].header.stamp.to_ns() == stamp for t in (COLOR, DEPTH))
            and INFO in c.infos and c.infos[INFO].header.stamp.to_ns() == stamp)


def _states_current(c):
    """Both arms' joint states carry the stamp of the last episode line. Samples on different keys
    may be delivered in any order, so a test waits for each one it reads."""
    stamp = int(c.episode["stamp_ns"])
    return all(a in c.joint_states and c.joint_states[a].header.stamp.to_ns() == stamp for a in ("left", "right"))


def _tick(c, n, left, left_gripper, right, right_gripper):
    """Sends one tick of commands (as the bridge does) and waits for the sim to advance to tick n."""
    c.command("left", left, left_gripper)
    c.command("right", right, right_gripper)
    episode = c.last_reset.get("episode")
    c.wait_for(lambda: int(c.episode.get("tick", -1)) == n and c.episode.get("episode") == episode, what=f"tick {n}")


def test_lockstep_episode(sim_factory):
    _, c = sim_factory("--task", "transfer_cube", "--lockstep", "--camera-every", "1000")
    r = c.reset(11)
    assert (r["seed"], r["tick"], r["done"], r["success"]) == ("11", "0", "false", "false")
    assert np.allclose([float(x) for x in r["red_box"].split(",")], sample_box_pose(11), atol=1e-6)
    stamp = int(r["stamp_ns"])
    c.wait_for(lambda: _all_at(c, stamp), what="the reset's joint states and frame")

    # Frames: the configured size and encodings, one stamp, intrinsics from the MuJoCo camera.
    color, depth, info = c.images[COLOR], c.images[DEPTH], c.infos[INFO]
    assert (color.width, color.height, color.encoding, color.step, len(color.data)) == (256, 256, "rgb8", 768, 196608)
    assert (depth.encoding, depth.step, len(depth.data), depth.is_bigendian) == ("32FC1", 1024, 262144, 0)
    d = np.frombuffer(depth.data, "<f4").reshape(256, 256)
    assert abs(d[60, 20] - 0.8) < 2e-3  # the table top, 0.8 m below the camera
    assert info.k == pytest.approx([309.019336, 0, 127.5, 0, 309.019336, 127.5, 0, 0, 1], abs=1e-6)
    assert info.distortion_model == "plumb_bob" and info.d == [0.0] * 5

    # Joint states in the driver's order and units.
    g = Gripper()
    for arm in ("left", "right"):
        js = c.joint_states[arm]
        assert js.name == JOINT_STATE_NAMES and len(js.position) == len(js.velocity) == 9
        assert js.position[:6] == pytest.approx(START_ARM_POSE, abs=1e-9)
        assert js.position[7] == pytest.approx(0.02239) and js.position[8] == pytest.approx(-0.02239)
        assert js.position[6] == pytest.approx(g.joint_from_finger(0.02239))
    # rmw_zenoh attachments on every sample.
    assert c.attachments and all(a is not None and len(a) == 33 for a in c.attachments)
    seqs = [wire.decode_attachment(a)[0] for a in c.attachments]
    assert min(seqs) >= 1

    # Commands move the joints toward the target; the gripper command opens the left fingers.
    start = np.array(c.joint_states["left"].position[:6])
    target = start + np.array([0.3, 0.2, -0.2, 0.1, 0.2, 0.1])
    for n in range(1, 26):
        _tick(c, n, target.tolist(), g.joint_open, START_ARM_POSE, g.joint_close)
    c.wait_for(lambda: _states_current(c), what="the joint states of the last tick")
    now = np.array(c.joint_states["left"].position[:6])
    assert np.abs(now - target).max() < 0.2 * np.abs(start - target).max(), (now, target)
    assert c.joint_states["left"].position[7] > 0.04 and c.joint_states["right"].position[7] < 0.0225
    assert c.episode["rejected_commands"] == "0" and int(c.episode["sim_time_ns"]) == 25 * 20_000_000


def test_lockstep_is_deterministic_and_refuses_bad_input(sim_factory):
    _, c = sim_factory("--task", "insertion", "--lockstep", "--camera-every", "1000")

    def episode(seed):
        c.reset(seed)
        for n in range(1, 16):
            q = [0.02 * n, -0.96 + 0.01 * n, 1.16, 0.0, -0.3, 0.0]
            _tick(c, n, q, 1.0 - 0.1 * n, START_ARM_POSE, 0.5)
        c.wait_for(lambda: _states_current(c), what="the joint states of the last tick")
        return c.joint_states["left"].position, c.joint_states["right"].position, c.episode["red_peg"]

    first, second = episode(4), episode(4)
    assert first == second  # bit for bit
    assert episode(5)[2] != first[2]

    # A malformed command is refused and counted, and the tick does not complete without it: the
    # good left group sent after it (same key, so delivered after it) completes the tick.
    tick = int(c.reset(4)["tick"])
    left = next(a for a in c.robot.arms if a.name == "left")
    c._put(left.joint_group, wire.JointGroupCommand("wrong", [0.0] * 6).encode())
    c._put(left.joint_single, wire.JointSingleCommand("gripper", 0.0).encode())
    c.command("right", START_ARM_POSE, 0.0)
    c._put(left.joint_group, wire.JointGroupCommand("arm", START_ARM_POSE).encode())
    episode = c.last_reset["episode"]
    c.wait_for(lambda: c.episode["episode"] == episode and int(c.episode["tick"]) == tick + 1, what="the tick")
    assert c.episode["rejected_commands"] == "1"
    assert int(c.step(1)["tick"]) == tick + 2
    with pytest.raises(RuntimeError, match="ticks=0"):
        c.step(0)
    with pytest.raises(RuntimeError, match="not an integer"):
        c._query("flowactor/sim/reset?seed=abc", 10)


def test_configurable_size_and_16uc1_depth(sim_factory):
    _, c = sim_factory("--lockstep", "--width", "128", "--height", "96", "--depth", "16UC1", "--camera-every", "2")
    r = c.reset(0)
    c.step(2)  # a frame at tick 2 as well
    c.wait_for(lambda: c.images.get(DEPTH) is not None and c.images[DEPTH].header.stamp.to_ns()
               == int(r["stamp_ns"]) + 2 * 20_000_000, what="the tick-2 frame")
    depth, info = c.images[DEPTH], c.infos[INFO]
    assert (depth.width, depth.height, depth.encoding, depth.step) == (128, 96, "16UC1", 256)
    mm = np.frombuffer(depth.data, "<u2").reshape(96, 128)
    assert abs(int(mm[30, 40]) - 800) <= 2  # the table top, in millimetres
    fy = 48 / np.tan(np.radians(45) / 2)  # the robot file's lens, whatever the size
    assert info.k == pytest.approx([fy, 0, 63.5, 0, fy, 47.5, 0, 0, 1])


def test_depth_encodings():
    d = np.array([[0.0, 0.5], [1.2344, 70.0]], dtype=np.float32)
    b, bpp = depth_bytes(d, "16UC1")
    assert bpp == 2 and np.frombuffer(b, "<u2").tolist() == [0, 500, 1234, 0]  # past 65.535 m: no return
    b, bpp = depth_bytes(d, "32FC1")
    assert bpp == 4 and np.frombuffer(b, "<f4").tolist() == d.ravel().tolist()


def test_realtime_mode(sim_factory):
    _, c = sim_factory("--realtime", "--camera-hz", "5")
    c.wait_for(lambda: "tick" in c.episode, what="the episode line")
    t0, n0 = time.monotonic(), int(c.episode["tick"])
    time.sleep(1.5)
    rate = (int(c.episode["tick"]) - n0) / (time.monotonic() - t0)
    assert 25 <= rate <= 55, f"{rate:.1f} ticks per second, expected about 50"
    c.wait_for(lambda: COLOR in c.images, timeout=10, what="a frame")
    # Wall-clock stamps, and commands apply without any step request.
    assert abs(c.joint_states["left"].header.stamp.to_ns() - time.time_ns()) < 2e9
    with pytest.raises(RuntimeError, match="real time"):
        c.step(1)
    target = [0.4, -0.96, 1.16, 0.0, -0.3, 0.0]
    deadline = time.monotonic() + 10
    while abs(c.joint_states["left"].position[0] - 0.4) > 0.02:
        assert time.monotonic() < deadline, "the left waist did not reach its target"
        c.command("left", target, 0.0)
        time.sleep(0.02)
