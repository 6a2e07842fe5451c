"""The simulated ALOHA itself: gym-aloha's MuJoCo scene, without Zenoh.

What it is for: everything the driver needs from the physics, in the drivers' units and order.
- Loads the joint-position actuated scene of gym-aloha 0.1.5 (`bimanual_viperx_transfer_cube.xml`
  or `bimanual_viperx_insertion.xml`): per arm 6 arm joints and 2 finger slides, position
  actuators with the XML's gains. Physics steps of 2 ms; one control tick is `substeps` of them
  (10 by default: DT = 20 ms, as gym-aloha's `control_timestep`).
- Seeded resets exactly as gym-aloha's `AlohaEnv.reset(seed)`: object poses from
  `gym_aloha.utils.sample_box_pose(seed)` / `sample_insertion_pose(seed)`, arms at START_ARM_POSE.
- Joint states in the vx300s driver order (6 arm joints, gripper, left_finger, right_finger). The sim
  has no gripper motor, only the two finger slides, so the `gripper` entry is the motor angle that
  the left finger position implies through ALOHA's linear calibration (aloha-and-anchors.md section 3:
  normalise the finger position with POSITION_OPEN/CLOSE, unnormalise with JOINT_OPEN/CLOSE). A
  gripper command (motor radians) goes the other way: angle -> openness -> left finger position,
  right finger = -left, exactly as gym-aloha's `before_step` drives the slides.
- Rendering (RGB and metric z-depth) through mujoco.Renderer on OSMesa, and the pinhole
  intrinsics implied by the MuJoCo camera's fovy (which the driver sets from the robot file).
- The task reward of gym_aloha/tasks/sim.py (contact pairs, 0..4; 4 is success).

What it must never do: let a malformed command reach the actuators (wrong length, wrong name or a
non-finite value is refused and counted), or render without OSMesa (`configure_gl` sets it first).
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass


def configure_gl() -> None:
    """OSMesa for offscreen rendering on a CPU: both variables must be set before mujoco loads GL."""
    os.environ.setdefault("MUJOCO_GL", "osmesa")
    os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")


configure_gl()

import mujoco  # noqa: E402  (after the GL configuration)
import numpy as np  # noqa: E402
from gym_aloha import constants as aloha  # noqa: E402
from gym_aloha.utils import sample_box_pose, sample_insertion_pose  # noqa: E402

TASKS = {
    "transfer_cube": "bimanual_viperx_transfer_cube.xml",
    "insertion": "bimanual_viperx_insertion.xml",
}
ARMS = ("left", "right")
ARM_JOINTS = ("waist", "shoulder", "elbow", "forearm_roll", "wrist_angle", "wrist_rotate")
# The vx300s JointState order of the Interbotix driver (docs/PROTOCOL.md, "JointState").
JOINT_STATE_NAMES = list(ARM_JOINTS) + ["gripper", "left_finger", "right_finger"]
START_ARM_POSE = list(aloha.START_ARM_POSE[:6])
START_FINGER = aloha.START_ARM_POSE[6]
# gym-aloha's success: reward 4 of 4 (env.py: `is_success = reward == 4`).
MAX_REWARD = 4


@dataclass(frozen=True)
class Gripper:
    """ALOHA's gripper calibration (configs/aloha-sim.toml `[arms.gripper]`, gym_aloha/constants.py)."""

    position_open: float = aloha.PUPPET_GRIPPER_POSITION_OPEN
    position_close: float = aloha.PUPPET_GRIPPER_POSITION_CLOSE
    joint_open: float = aloha.PUPPET_GRIPPER_JOINT_OPEN
    joint_close: float = aloha.PUPPET_GRIPPER_JOINT_CLOSE

    def joint_from_finger(self, finger: float) -> float:
        o = (finger - self.position_close) / (self.position_open - self.position_close)
        return self.joint_close + o * (self.joint_open - self.joint_close)

    def finger_from_joint(self, joint: float) -> float:
        o = (joint - self.joint_close) / (self.joint_open - self.joint_close)
        return self.position_close + o * (self.position_open - self.position_close)

    def joint_velocity_from_finger(self, finger_velocity: float) -> float:
        return finger_velocity * (self.joint_open - self.joint_close) / (self.position_open - self.position_close)


def fovy_intrinsics(fovy_deg: float, width: int, height: int) -> tuple[float, float, float, float]:
    """(fx, fy, cx, cy) of a MuJoCo camera: square pixels, fy = (H/2)/tan(fovy/2), the centre of
    the top-left pixel at (0, 0) so the principal point is ((W-1)/2, (H-1)/2)."""
    fy = (height / 2.0) / math.tan(math.radians(fovy_deg) / 2.0)
    return fy, fy, (width - 1) / 2.0, (height - 1) / 2.0


def intrinsics_fovy(k: dict, width: int, height: int) -> float:
    """The MuJoCo fovy (degrees) that renders the pinhole `k` (fx, fy, cx, cy) at width x height,
    the inverse of `fovy_intrinsics`. MuJoCo's cameras have square pixels and a centred principal
    point, so other intrinsics are refused, naming what differs."""
    fx, fy, cx, cy = (float(k[n]) for n in ("fx", "fy", "cx", "cy"))
    if not (fy > 0.0 and abs(fx - fy) <= 1e-6 * fy):
        raise ValueError(f"intrinsics {k}: the sim renders square pixels only (fx = fy > 0)")
    if abs(cx - (width - 1) / 2.0) > 1e-6 or abs(cy - (height - 1) / 2.0) > 1e-6:
        raise ValueError(f"intrinsics {k}: the sim renders a centred principal point only "
                         f"(cx = {(width - 1) / 2.0}, cy = {(height - 1) / 2.0} at {width}x{height})")
    return math.degrees(2.0 * math.atan((height / 2.0) / fy))


class CommandError(ValueError):
    """A command the driver refuses (and counts), naming what was wrong."""


class Scene:
    """One task's MuJoCo model and state."""

    def __init__(self, task: str, substeps: int = 10, grippers: dict[str, Gripper] | None = None):
        if task not in TASKS:
            raise ValueError(f"unknown task `{task}`; expected one of {sorted(TASKS)}")
        if substeps < 1:
            raise ValueError(f"substeps must be at least 1, got {substeps}")
        self.task = task
        self.substeps = substeps
        self.grippers = grippers or {a: Gripper() for a in ARMS}
        self.model = mujoco.MjModel.from_xml_path(str(aloha.ASSETS_DIR / TASKS[task]))
        self.data = mujoco.MjData(self.model)
        m = self.model
        jid = lambda n: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, n)  # noqa: E731
        aid = {}
        for i in range(m.nu):
            aid[mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_JOINT, m.actuator_trnid[i, 0])] = i
        self.qpos_index, self.qvel_index, self.ctrl_index = {}, {}, {}
        for arm in ARMS:
            names = [f"vx300s_{arm}/{j}" for j in list(ARM_JOINTS) + ["left_finger", "right_finger"]]
            ids = [jid(n) for n in names]
            if min(ids) < 0:
                raise RuntimeError(f"{TASKS[task]}: joints {names} not all found")
            self.qpos_index[arm] = [int(m.jnt_qposadr[i]) for i in ids]
            self.qvel_index[arm] = [int(m.jnt_dofadr[i]) for i in ids]
            self.ctrl_index[arm] = [aid[n] for n in names]
        self.ctrl_range = m.actuator_ctrlrange.copy()
        self.geom_names = [mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, i) for i in range(m.ngeom)]
        self.seed: int | None = None
        self.tick = 0
        self.highest_reward = 0
        self.reset(0)

    # ---------------------------------------------------------------------------- episode

    @property
    def dt(self) -> float:
        """Simulated seconds per control tick."""
        return self.substeps * self.model.opt.timestep

    def object_poses(self) -> dict[str, list[float]]:
        """Free-body poses as gym-aloha's qpos stores them: x, y, z, qw, qx, qy, qz."""
        q = self.data.qpos
        if self.task == "transfer_cube":
            return {"red_box": q[16:23].tolist()}
        return {"red_peg": q[16:23].tolist(), "blue_socket": q[23:30].tolist()}

    def reset(self, seed: int) -> None:
        """gym-aloha's reset: sample the objects with `seed`, arms and controls at START_ARM_POSE."""
        if self.task == "transfer_cube":
            objects = sample_box_pose(seed)
        else:
            objects = np.concatenate(sample_insertion_pose(seed))
        m, d = self.model, self.data
        mujoco.mj_resetData(m, d)
        d.qpos[:16] = aloha.START_ARM_POSE
        d.ctrl[:] = aloha.START_ARM_POSE
        d.qpos[16:] = objects
        mujoco.mj_forward(m, d)
        self.seed = seed
        self.tick = 0
        self.highest_reward = self.reward()

    def step(self) -> None:
        """One control tick: `substeps` physics steps with the latched actuator targets."""
        mujoco.mj_step(self.model, self.data, nstep=self.substeps)
        self.tick += 1
        self.highest_reward = max(self.highest_reward, self.reward())

    @property
    def sim_time_ns(self) -> int:
        return int(round(self.data.time * 1e9))

    # ---------------------------------------------------------------------------- joints

    def joint_state(self, arm: str) -> tuple[list[float], list[float]]:
        """(position, velocity) in JOINT_STATE_NAMES order, driver units (rad, m; rad/s, m/s)."""
        q = self.data.qpos[self.qpos_index[arm]]
        v = self.data.qvel[self.qvel_index[arm]]
        g = self.grippers[arm]
        pos = q[:6].tolist() + [g.joint_from_finger(q[6]), q[6], q[7]]
        vel = v[:6].tolist() + [g.joint_velocity_from_finger(v[6]), v[6], v[7]]
        return pos, vel

    def command_arm(self, arm: str, name: str, cmd: list[float]) -> None:
        """A JointGroupCommand: group `arm`, six joint targets in radians (clamped to the actuators'
        ranges, which are the vx300s joint limits, as the servos would stop at them)."""
        if name != "arm":
            raise CommandError(f"{arm}: joint_group name `{name}` is not `arm`")
        if len(cmd) != 6:
            raise CommandError(f"{arm}: joint_group `arm` needs 6 positions, got {len(cmd)}")
        if not all(math.isfinite(x) for x in cmd):
            raise CommandError(f"{arm}: joint_group `arm` contains a non-finite value")
        idx = self.ctrl_index[arm][:6]
        lo, hi = self.ctrl_range[idx, 0], self.ctrl_range[idx, 1]
        self.data.ctrl[idx] = np.clip(np.asarray(cmd, dtype=np.float64), lo, hi)

    def command_gripper(self, arm: str, name: str, cmd: float) -> None:
        """A JointSingleCommand: `gripper`, motor angle in radians -> finger slide targets."""
        if name != "gripper":
            raise CommandError(f"{arm}: joint_single name `{name}` is not `gripper`")
        if not math.isfinite(cmd):
            raise CommandError(f"{arm}: joint_single `gripper` is not finite")
        finger = self.grippers[arm].finger_from_joint(cmd)
        left, right = self.ctrl_index[arm][6:]
        self.data.ctrl[left] = np.clip(finger, *self.ctrl_range[left])
        self.data.ctrl[right] = np.clip(-finger, *self.ctrl_range[right])

    # ---------------------------------------------------------------------------- reward

    def contact_pairs(self) -> set[tuple[str, str]]:
        c = self.data.contact
        n = self.geom_names
        return {(n[a], n[b]) for a, b in zip(c.geom1.tolist(), c.geom2.tolist())}

    def reward(self) -> int:
        """gym_aloha/tasks/sim.py get_reward, on the same ordered contact pairs."""
        p = self.contact_pairs()
        if self.task == "transfer_cube":
            touch_left = ("red_box", "vx300s_left/10_left_gripper_finger") in p
            touch_right = ("red_box", "vx300s_right/10_right_gripper_finger") in p
            touch_table = ("red_box", "table") in p
            r = 0
            if touch_right:
                r = 1
            if touch_right and not touch_table:
                r = 2
            if touch_left:
                r = 3
            if touch_left and not touch_table:
                r = 4
            return r
        sockets = [f"socket-{i}" for i in range(1, 5)]
        touch_right = ("red_peg", "vx300s_right/10_right_gripper_finger") in p
        touch_left = any((s, "vx300s_left/10_left_gripper_finger") in p for s in sockets)
        peg_table = ("red_peg", "table") in p
        socket_table = any((s, "table") in p for s in sockets)
        peg_socket = any(("red_peg", s) in p for s in sockets)
        r = 0
        if touch_left and touch_right:
            r = 1
        if touch_left and touch_right and not peg_table and not socket_table:
            r = 2
        if peg_socket and not peg_table and not socket_table:
            r = 3
        if ("red_peg", "pin") in p:
            r = 4
        return r

    @property
    def success(self) -> bool:
        """ACT's and gym-aloha's criterion: the episode reached the maximum reward at some tick."""
        return self.highest_reward == MAX_REWARD

    # ---------------------------------------------------------------------------- cameras

    def camera_fovy(self, camera: str) -> float:
        cid = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_CAMERA, camera)
        if cid < 0:
            raise ValueError(f"the scene has no camera `{camera}`")
        return float(self.model.cam_fovy[cid])

    def set_camera_fovy(self, camera: str, fovy_deg: float) -> None:
        """Change a camera's lens (its vertical field of view), as a zoom: renderers made before
        read the new value at their next frame."""
        if not 1.0 <= fovy_deg <= 170.0:
            raise ValueError(f"camera `{camera}`: fovy {fovy_deg} degrees is outside 1..170")
        cid = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_CAMERA, camera)
        if cid < 0:
            raise ValueError(f"the scene has no camera `{camera}`")
        self.model.cam_fovy[cid] = fovy_deg

    def camera_pose(self, camera: str) -> tuple[np.ndarray, np.ndarray]:
        """(position, rotation) of the camera in the world, OpenCV axes (x right, y down, z forward):
        MuJoCo's camera frame looks along -z with y up, so y and z are negated."""
        cid = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_CAMERA, camera)
        r = self.data.cam_xmat[cid].reshape(3, 3) @ np.diag([1.0, -1.0, -1.0])
        return self.data.cam_xpos[cid].copy(), r


class Camera:
    """An offscreen renderer for one MuJoCo camera: RGB (uint8 HxWx3) and metric z-depth (float32 HxW).

    Its GL context belongs to the thread that made it: render only from that thread.
    """

    def __init__(self, model: mujoco.MjModel, name: str, width: int, height: int):
        # The offscreen buffer must hold the image; the XML's default is 640x480.
        model.vis.global_.offwidth = max(model.vis.global_.offwidth, width)
        model.vis.global_.offheight = max(model.vis.global_.offheight, height)
        self.name, self.width, self.height = name, width, height
        self.renderer = mujoco.Renderer(model, height, width)
        # Depth at or beyond this is the far clipping plane, i.e. nothing was hit.
        self.far = float(model.vis.map.zfar * model.stat.extent) * 0.999

    def render(self, data: mujoco.MjData) -> tuple[np.ndarray, np.ndarray]:
        r = self.renderer
        r.update_scene(data, camera=self.name)
        rgb = r.render().copy()
        r.enable_depth_rendering()
        try:
            r.update_scene(data, camera=self.name)
            depth = r.render().astype(np.float32, copy=True)
        finally:
            r.disable_depth_rendering()
        # No return reads 0, as on a RealSense (and as docs/PROTOCOL.md's depth images mean it).
        depth[depth >= self.far] = 0.0
        return rgb, depth

    def close(self) -> None:
        self.renderer.close()
