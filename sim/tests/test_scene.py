"""The MuJoCo side without Zenoh: seeded resets as gym-aloha's, the camera model the robot file
states, the gripper mapping, the task reward at rest."""

import tomllib

import numpy as np
import pytest
from gym_aloha.utils import sample_box_pose, sample_insertion_pose

from flowactor_sim.driver import DEFAULT_ROBOT
from flowactor_sim.scene import Camera, Gripper, Scene, fovy_intrinsics, intrinsics_fovy

ROBOT = tomllib.loads(DEFAULT_ROBOT.read_text())
TOP = next(c for c in ROBOT["cameras"] if c["name"] == "top")


@pytest.fixture(scope="module")
def cube():
    return Scene("transfer_cube")


def test_resets_sample_objects_as_gym_aloha(cube):
    for seed in (0, 1, 42):
        cube.reset(seed)
        assert np.allclose(cube.object_poses()["red_box"], sample_box_pose(seed), atol=0, rtol=0)
        assert cube.tick == 0 and cube.reward() == 0 and not cube.success
    ins = Scene("insertion")
    ins.reset(9)
    peg, socket = sample_insertion_pose(9)
    assert ins.object_poses()["red_peg"] == list(peg) and ins.object_poses()["blue_socket"] == list(socket)


def test_robot_file_camera_is_mujocos_top_camera(cube):
    """configs/aloha-sim.toml's intrinsics and extrinsics of `top`, checked three ways: against the
    fovy formula once the sim has set the file's lens, against MuJoCo's camera pose, and by
    projecting the box into a rendered image."""
    cube.reset(3)
    xml_fovy = cube.camera_fovy("top")
    # The XML's own lens (78 degrees) sees past the table: nothing there reads 0 (no return).
    cam = Camera(cube.model, "top", TOP["width"], TOP["height"])
    _, depth = cam.render(cube.data)
    assert xml_fovy == pytest.approx(78.0) and depth[10, 128] == 0.0 and abs(depth[60, 20] - 0.8) < 2e-3
    cube.set_camera_fovy("top", intrinsics_fovy(TOP["intrinsics"], TOP["width"], TOP["height"]))
    fx, fy, cx, cy = fovy_intrinsics(cube.camera_fovy("top"), TOP["width"], TOP["height"])
    k = TOP["intrinsics"]
    assert abs(fx - k["fx"]) < 1e-6 and abs(fy - k["fy"]) < 1e-6 and (cx, cy) == (k["cx"], k["cy"])
    pos, rot = cube.camera_pose("top")
    ext = TOP["camera_to_mount"]
    assert np.allclose(pos, ext["translation"], atol=1e-9) and np.allclose(rot, ext["rotation"], atol=1e-9)

    rgb, depth = cam.render(cube.data)
    box = np.array(cube.object_poses()["red_box"][:3]) + [0, 0, 0.02]  # centre of the top face
    p = np.array(ext["rotation"]).T @ (box - np.array(ext["translation"]))
    u, v = k["fx"] * p[0] / p[2] + k["cx"], k["fy"] * p[1] / p[2] + k["cy"]
    red = (rgb[..., 0] > 150) & (rgb[..., 1] < 60) & (rgb[..., 2] < 60)
    ys, xs = np.nonzero(red)
    assert red.sum() > 20, "the box is not visible in the top camera"
    assert abs(xs.mean() - u) < 1.0 and abs(ys.mean() - v) < 1.0, (xs.mean(), ys.mean(), u, v)
    # Depth is metric z (along the optical axis), not the length of the ray: the box's top face
    # reads its height below the camera.
    assert abs(depth[int(round(v)), int(round(u))] - p[2]) < 2e-3
    # Off-centre table pixels read 0.8 m too (the table top is z = 0): z-depth, not range. With
    # the file's 45 degree lens the table fills the image.
    assert abs(depth[60, 20] - 0.8) < 2e-3 and abs(depth[10, 128] - 0.8) < 2e-3, (depth[60, 20], depth[10, 128])
    cam.close()
    cube.set_camera_fovy("top", xml_fovy)


def test_lenses_the_sim_cannot_render_are_refused():
    k = TOP["intrinsics"]
    assert intrinsics_fovy(k, TOP["width"], TOP["height"]) == pytest.approx(45.0, abs=1e-5)
    with pytest.raises(ValueError, match="square pixels"):
        intrinsics_fovy({**k, "fx": k["fy"] * 1.1}, TOP["width"], TOP["height"])
    with pytest.raises(ValueError, match="centred principal point"):
        intrinsics_fovy({**k, "cx": 100.0}, TOP["width"], TOP["height"])


def test_gripper_mapping_follows_the_calibration(cube):
    g = Gripper()
    assert g.finger_from_joint(g.joint_open) == pytest.approx(g.position_open)
    assert g.finger_from_joint(g.joint_close) == pytest.approx(g.position_close)
    for x in (0.021, 0.03, 0.057):
        assert g.finger_from_joint(g.joint_from_finger(x)) == pytest.approx(x)
    cube.reset(0)
    cube.command_gripper("left", "gripper", g.joint_open)
    left, right = cube.ctrl_index["left"][6:]
    # The slides stop at their range (0.021..0.057), as gym-aloha's actuators clamp the same values.
    assert cube.data.ctrl[left] == pytest.approx(0.057) and cube.data.ctrl[right] == pytest.approx(-0.057)
    for _ in range(50):
        cube.step()
    pos, _ = cube.joint_state("left")
    assert pos[7] > 0.05 and pos[8] == pytest.approx(-pos[7], abs=1e-3)
    assert pos[6] == pytest.approx(g.joint_from_finger(pos[7]))


def test_bad_commands_are_refused(cube):
    from flowactor_sim.scene import CommandError

    with pytest.raises(CommandError, match="not `arm`"):
        cube.command_arm("left", "gripper", [0.0] * 6)
    with pytest.raises(CommandError, match="6 positions"):
        cube.command_arm("left", "arm", [0.0] * 5)
    with pytest.raises(CommandError, match="non-finite"):
        cube.command_arm("left", "arm", [0.0] * 5 + [float("nan")])
    with pytest.raises(CommandError, match="not finite"):
        cube.command_gripper("right", "gripper", float("inf"))
