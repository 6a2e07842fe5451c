"""Scripted experts for transfer-cube and insertion (issue 8 item 3, Python first).

What it is for: demonstrations and a check of the whole joint interface. Each expert plans
tool-frame waypoints (the point between the fingertips, `ee_gripper_link`, as the bridge's FK)
from the object poses of the reset, interpolates them per 20 ms tick, turns each tool pose into
joint targets with a damped least-squares IK on the MuJoCo model (its own MjData, kinematics only),
and sends them as JointGroupCommand / JointSingleCommand exactly as the bridge would, either
straight to a `Scene` (fast, for development) or over Zenoh to the driver (`run_over_zenoh`).

The IK here is a stand-in for the bridge's (bridge/src/kinematics.rs): same tool frame, same
joint limits, checked against each other by bridge/tests/sim_fk.rs through the FK.

What it must never do: send a joint target outside the limits (the IK clamps every iterate into
them) or leave an IK failure unreported (`IkFailure`, counted per episode).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import mujoco
import numpy as np

from .scene import ARMS, START_ARM_POSE, Gripper, Scene

# gripper_link -> ee_gripper_link along x (URDF ee_arm + ee_bar + ee_gripper); bridge/tests/sim_fk.rs.
TOOL_OFFSET = 0.1072


def rot_y(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def rot_x(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def rot_z(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def _log(r):
    """Axis-angle vector of a rotation matrix."""
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, r.ravel())
    v = np.zeros(3)
    mujoco.mju_quat2Vel(v, q, 1.0)
    return v


def _slerp(r0, r1, t):
    return r0 @ _exp(t * _log(r0.T @ r1))


def _exp(v):
    q = np.zeros(4)
    a = np.linalg.norm(v)
    if a < 1e-12:
        return np.eye(3)
    mujoco.mju_axisAngle2Quat(q, v / a, a)
    r = np.zeros(9)
    mujoco.mju_quat2Mat(r, q)
    return r.reshape(3, 3)


class IkFailure(RuntimeError):
    pass


class Ik:
    """Damped least squares on MuJoCo's Jacobian of the tool point, per arm, warm-started."""

    def __init__(self, model: mujoco.MjModel):
        self.m = model
        self.d = mujoco.MjData(model)
        self.body, self.qadr, self.dof, self.lo, self.hi = {}, {}, {}, {}, {}
        names = ["waist", "shoulder", "elbow", "forearm_roll", "wrist_angle", "wrist_rotate"]
        for arm in ARMS:
            ids = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, f"vx300s_{arm}/{j}") for j in names]
            self.body[arm] = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, f"vx300s_{arm}/gripper_link")
            self.qadr[arm] = [int(model.jnt_qposadr[i]) for i in ids]
            self.dof[arm] = [int(model.jnt_dofadr[i]) for i in ids]
            self.lo[arm] = model.jnt_range[ids, 0] + 0.02
            self.hi[arm] = model.jnt_range[ids, 1] - 0.02
        self.jacp = np.zeros((3, model.nv))
        self.jacr = np.zeros((3, model.nv))

    def tool(self, arm, q):
        d = self.d
        d.qpos[self.qadr[arm]] = q
        mujoco.mj_kinematics(self.m, d)
        mujoco.mj_comPos(self.m, d)  # mj_jac reads the dof axes this computes
        b = self.body[arm]
        r = d.xmat[b].reshape(3, 3).copy()
        return d.xpos[b] + r[:, 0] * TOOL_OFFSET, r

    def solve(self, arm, pos, rot, q0, iterations=40, tol_p=5e-4, tol_r=5e-3):
        q = np.array(q0, dtype=np.float64)
        b = self.body[arm]
        for _ in range(iterations):
            p, r = self.tool(arm, q)
            ep = pos - p
            er = _log(rot @ r.T)
            if np.linalg.norm(ep) < tol_p and np.linalg.norm(er) < tol_r:
                return q
            mujoco.mj_jac(self.m, self.d, self.jacp, self.jacr, p, b)
            j = np.vstack([self.jacp[:, self.dof[arm]], 0.3 * self.jacr[:, self.dof[arm]]])
            e = np.concatenate([ep, 0.3 * er])
            lam = 1e-4
            dq = j.T @ np.linalg.solve(j @ j.T + lam * np.eye(6), e)
            step = np.abs(dq).max()
            if step > 0.3:
                dq *= 0.3 / step
            q = np.clip(q + dq, self.lo[arm], self.hi[arm])
        p, r = self.tool(arm, q)
        ep, er = np.linalg.norm(pos - p), np.linalg.norm(_log(rot @ r.T))
        if ep > 5e-3 or er > 0.05:
            raise IkFailure(f"{arm}: IK misses the target by {ep * 1000:.1f} mm, {er:.3f} rad")
        return q


@dataclass
class Waypoint:
    t: int          # tick
    pos: np.ndarray
    rot: np.ndarray
    gripper: float  # openness, 0 closed .. 1 open (ALOHA's normalisation)


def interpolate(wps: list[Waypoint], t: int):
    if t <= wps[0].t:
        w = wps[0]
        return w.pos, w.rot, w.gripper
    for a, b in zip(wps, wps[1:]):
        if t <= b.t:
            s = (t - a.t) / (b.t - a.t)
            return a.pos + s * (b.pos - a.pos), _slerp(a.rot, b.rot, s), a.gripper + s * (b.gripper - a.gripper)
    w = wps[-1]
    return w.pos, w.rot, w.gripper


# Orientations in the world: columns are the tool's x (pointing), y (finger opening), z axes.
def right_pick_rot(pitch):
    """Right arm pointing -x, tipped down by `pitch`."""
    return rot_z(math.pi) @ rot_y(pitch)


def left_side_rot(roll):
    """Left arm pointing +x, rolled by `roll` about its pointing axis."""
    return rot_x(roll)


class TransferCubeExpert:
    """The right arm picks the box and lifts it to a meeting point; the left arm takes it over.

    Open loop like ACT's scripted policy, except for one look at the box: the left arm's grasp is
    planned at tick `HANDOVER_PLAN` from where the box really is in the right gripper (how deep it
    sits between the fingers varies by a centimetre or two from grasp to grasp)."""

    HANDOVER_PLAN = 215

    def __init__(self, objects, start_tools, pitch=math.radians(60)):
        box = np.array(objects["red_box"][:3])
        box[2] = 0.02  # resting on the table (sampled at z = 0.05, it falls before the grasp)
        self.meet = meet = np.array([0.0, 0.5, 0.25])
        rp = right_pick_rot(pitch)
        self.lr = lr = left_side_rot(math.pi / 2)
        (lp0, lr0), (rp0, rr0) = start_tools["left"], start_tools["right"]
        # The fingers reach about 3.5 cm past the tool point: with the gripper tipped down, the tool
        # point stays about 2 cm above the box centre when the fingertips are near the table.
        grasp = box + np.array([0.0, 0.0, 0.022])
        self.right = [
            Waypoint(0, rp0, rr0, 0.0),
            Waypoint(60, grasp + np.array([0.0, 0, 0.10]), rp, 1.0),
            Waypoint(100, grasp + np.array([0.0, 0, 0.03]), rp, 1.0),
            Waypoint(125, grasp, rp, 1.0),
            Waypoint(150, grasp, rp, 0.0),
            Waypoint(210, meet, rp, 0.0),
            Waypoint(300, meet, rp, 0.0),
            Waypoint(320, meet, rp, 1.0),
            Waypoint(360, meet + np.array([0.1, 0, 0.05]), rp, 1.0),
            Waypoint(400, meet + np.array([0.1, 0, 0.05]), rp, 1.0),
        ]
        self.left_start = Waypoint(0, lp0, lr0, 0.0)
        self._plan_left(meet + np.array([0.0, 0.0, -0.028]))

    def _plan_left(self, box):
        lr = self.lr
        grasp = box + np.array([-0.015, 0.0, 0.0])
        self.left = [
            self.left_start,
            Waypoint(100, grasp + np.array([-0.12, 0, 0]), lr, 1.0),
            Waypoint(self.HANDOVER_PLAN, grasp + np.array([-0.12, 0, 0]), lr, 1.0),
            Waypoint(260, grasp, lr, 1.0),
            Waypoint(290, grasp, lr, 0.0),
            Waypoint(360, grasp + np.array([-0.1, 0, 0.0]), lr, 0.0),
            Waypoint(400, grasp + np.array([-0.1, 0, 0.0]), lr, 0.0),
        ]

    def observe(self, t, objects):
        if t == self.HANDOVER_PLAN:
            self._plan_left(np.array(objects["red_box"][:3]))

    def plan(self, t):
        return {"left": interpolate(self.left, t), "right": interpolate(self.right, t)}


def left_pick_rot(pitch):
    """Left arm pointing +x, tipped down by `pitch`."""
    return rot_y(pitch)


def quat_to_mat(q):
    r = np.zeros(9)
    mujoco.mju_quat2Mat(r, np.asarray(q, dtype=np.float64))
    return r.reshape(3, 3)


class InsertionExpert:
    """The left arm picks the socket, the right arm the peg; both lift them to face each other
    along x, and the right arm pushes the peg into the socket until it touches the pin.

    The approach is servoed on the object poses (as a motion-capture system would give them): from
    `SERVO_FROM` the right tool's target is where it puts the peg's centre on the socket's axis (the
    grip, tool minus peg, measured then and kept), blended in over `BLEND` ticks, then pushed along
    the axis to `FINAL_DEPTH`; a slow integral removes what is left of the sideways error. Only
    sideways errors are integrated: along the axis the peg stops at the pin, and integrating there
    would push the socket out of the left hand."""

    SERVO_FROM = 245
    BLEND = 30
    PUSH = 100
    SERVO_GAIN = 0.05
    # Depth of the peg's centre from the socket's centre along its axis: the peg's tip (0.06 from
    # its centre) touches the pin's end (0.04) at 0.10; 0.09 presses 1 cm further.
    FINAL_DEPTH = 0.09

    def __init__(self, objects, start_tools, pitch=math.radians(60)):
        peg = np.array(objects["red_peg"][:3])
        socket = np.array(objects["blue_socket"][:3])
        peg[2], socket[2] = 0.01, 0.022  # resting on the table
        self.meet = meet = np.array([0.0, 0.5, 0.15])
        rp, lp = right_pick_rot(pitch), left_pick_rot(pitch)
        (lp0, lr0), (rp0, rr0) = start_tools["left"], start_tools["right"]
        sg = socket + np.array([0.0, 0.0, 0.022])
        pg = peg + np.array([0.0, 0.0, 0.03])
        self.left = [
            Waypoint(0, lp0, lr0, 0.0),
            Waypoint(90, sg + np.array([0.0, 0, 0.12]), lp, 1.0),
            Waypoint(130, sg + np.array([0.0, 0, 0.03]), lp, 1.0),
            Waypoint(150, sg, lp, 1.0),
            Waypoint(175, sg, lp, 0.0),
            Waypoint(240, meet + np.array([-0.1, 0, 0.0]), lp, 0.0),
            Waypoint(400, meet + np.array([-0.1, 0, 0.0]), lp, 0.0),
        ]
        self.right = [
            Waypoint(0, rp0, rr0, 0.0),
            Waypoint(90, pg + np.array([0.0, 0, 0.12]), rp, 1.0),
            Waypoint(130, pg + np.array([0.0, 0, 0.03]), rp, 1.0),
            Waypoint(150, pg, rp, 1.0),
            Waypoint(175, pg, rp, 0.0),
            Waypoint(240, meet + np.array([0.12, 0, 0.02]), rp, 0.0),
            Waypoint(400, meet + np.array([0.12, 0, 0.02]), rp, 0.0),
        ]
        self.servo_target = None
        self.grip = None
        self.depth0 = None
        self.lateral = np.zeros(3)

    def observe(self, t, objects):
        if t < self.SERVO_FROM:
            return
        peg = np.array(objects["red_peg"][:3])
        socket = np.array(objects["blue_socket"][:3])
        axis = quat_to_mat(objects["blue_socket"][3:7])[:, 0]
        if self.grip is None:
            self.grip = interpolate(self.right, t)[0] - peg
            self.depth0 = float((peg - socket) @ axis)
        s = min(1.0, (t - self.SERVO_FROM) / self.PUSH)
        depth = self.depth0 + s * (self.FINAL_DEPTH - self.depth0)
        want = socket + depth * axis
        if t >= self.SERVO_FROM + self.BLEND:
            err = want - peg
            self.lateral += self.SERVO_GAIN * (err - axis * (err @ axis))
            n = np.linalg.norm(self.lateral)
            if n > 0.03:
                self.lateral *= 0.03 / n
        self.servo_target = want + self.grip + self.lateral

    def plan(self, t):
        pos, rot, g = interpolate(self.right, t)
        if self.servo_target is not None:
            b = min(1.0, (t - self.SERVO_FROM) / self.BLEND)
            pos = pos + b * (self.servo_target - pos)
        return {"left": interpolate(self.left, t), "right": (pos, rot, g)}


EXPERTS = {"transfer_cube": TransferCubeExpert, "insertion": InsertionExpert}


class ExpertDriver:
    """Per tick: interpolate, IK (warm-started from the last targets), joint and gripper commands."""

    def __init__(self, model, task, objects, gripper: Gripper | None = None, model_xml_task: str | None = None):
        if model is None:
            # Over Zenoh the expert has no Scene: it loads the same MuJoCo model for its IK.
            from gym_aloha import constants as aloha

            from .scene import TASKS

            model = mujoco.MjModel.from_xml_path(str(aloha.ASSETS_DIR / TASKS[model_xml_task or task]))
        self.ik = Ik(model)
        self.g = gripper or Gripper()
        self.q = {a: np.array(START_ARM_POSE, dtype=np.float64) for a in ARMS}
        start = {a: self.ik.tool(a, self.q[a]) for a in ARMS}
        self.expert = EXPERTS[task](objects, start)
        self.ik_failures = 0

    def commands(self, t, objects=None):
        """Joint and gripper targets of tick `t`; `objects` are the object poses now (the episode line)."""
        if objects is not None and hasattr(self.expert, "observe"):
            self.expert.observe(t, objects)
        out = {}
        for arm, (pos, rot, opening) in self.expert.plan(t).items():
            try:
                self.q[arm] = self.ik.solve(arm, pos, rot, self.q[arm])
            except IkFailure:
                self.ik_failures += 1
            angle = self.g.joint_close + opening * (self.g.joint_open - self.g.joint_close)
            out[arm] = (self.q[arm].tolist(), angle)
        return out


def run_in_scene(scene: Scene, seed: int, ticks: int = 400):
    """One episode straight on a Scene (no Zenoh): (success, highest reward, IK failures)."""
    scene.reset(seed)
    drv = ExpertDriver(scene.model, scene.task, scene.object_poses())
    for t in range(1, ticks + 1):
        for arm, (q, angle) in drv.commands(t, scene.object_poses()).items():
            scene.command_arm(arm, "arm", q)
            scene.command_gripper(arm, "gripper", angle)
        scene.step()
    return scene.success, scene.highest_reward, drv.ik_failures


def _objects(line: dict) -> dict:
    names = ("red_box",) if "red_box" in line else ("red_peg", "blue_socket")
    return {n: [float(x) for x in line[n].split(",")] for n in names}


def run_over_zenoh(client, task: str, seed: int, ticks: int = 400, timeout: float = 30.0):
    """One episode through the driver's joint interface (lockstep): (success, highest reward, IK
    failures). Each tick sends both arms' commands as the bridge does and waits for the sim's
    episode line of that tick, whose object poses feed the next tick's plan."""
    line = client.reset(seed)
    if line["task"] != task:
        raise RuntimeError(f"the simulator runs `{line['task']}`, not `{task}`")
    episode = line["episode"]
    drv = ExpertDriver(None, task, _objects(line), model_xml_task=task)
    for t in range(1, ticks + 1):
        for arm, (q, angle) in drv.commands(t, _objects(line)).items():
            client.command(arm, q, angle)
        client.wait_for(lambda t=t: client.episode.get("episode") == episode and int(client.episode["tick"]) == t,
                        timeout=timeout, what=f"tick {t} of episode {episode}")
        line = dict(client.episode)
    return line["success"] == "true", int(line["highest_reward"]), drv.ik_failures


def wilson(k: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """Wilson score interval of a success rate (95% by default)."""
    if n == 0:
        return 0.0, 1.0
    p = k / n
    d = 1 + z * z / n
    c = (p + z * z / (2 * n)) / d
    h = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / d
    return max(0.0, c - h), min(1.0, c + h)


def main(argv=None) -> int:
    """`python -m flowactor_sim.expert --task insertion --episodes 50`: runs the expert on seeded
    episodes through a simulator (started here on a free loopback port unless --connect is given)
    and prints the success rate with its 95% Wilson interval."""
    import argparse
    import socket
    import subprocess
    import sys
    import time
    from pathlib import Path

    from .client import SimClient
    from .scene import TASKS

    p = argparse.ArgumentParser(prog="python -m flowactor_sim.expert", description=main.__doc__.splitlines()[0])
    p.add_argument("--task", choices=sorted(TASKS), required=True)
    p.add_argument("--episodes", type=int, default=50)
    p.add_argument("--first-seed", type=int, default=0)
    p.add_argument("--connect", help="endpoint of a running lockstep simulator (default: start one)")
    p.add_argument("--direct", action="store_true", help="drive a Scene in this process, without Zenoh")
    a = p.parse_args(argv)
    seeds = range(a.first_seed, a.first_seed + a.episodes)
    results = []
    t0 = time.perf_counter()
    proc = client = None
    try:
        if a.direct:
            scene = Scene(a.task)
            run = lambda seed: run_in_scene(scene, seed)  # noqa: E731
        else:
            endpoint = a.connect
            if endpoint is None:
                with socket.socket() as s:
                    s.bind(("127.0.0.1", 0))
                    endpoint = f"tcp/127.0.0.1:{s.getsockname()[1]}"
                sim_dir = Path(__file__).resolve().parents[1]
                proc = subprocess.Popen(
                    [sys.executable, "-m", "flowactor_sim", "--task", a.task, "--lockstep", "--listen", endpoint,
                     "--camera-every", "1000000"], cwd=sim_dir, stderr=subprocess.DEVNULL)
            client = SimClient([endpoint])
            client.wait_for_sim(timeout=60)
            run = lambda seed: run_over_zenoh(client, a.task, seed)  # noqa: E731
        for seed in seeds:
            ok, reward, ik = run(seed)
            results.append(ok)
            print(f"seed {seed}: {'success' if ok else 'failure'} (highest reward {reward}, IK failures {ik})",
                  flush=True)
    finally:
        if client is not None:
            client.close()
        if proc is not None:
            proc.terminate()
            proc.wait(timeout=20)
    k, n = sum(results), len(results)
    lo, hi = wilson(k, n)
    via = "in-process Scene" if a.direct else "Zenoh, lockstep driver"
    print(f"{a.task}: {k}/{n} successes ({100 * k / n:.0f}%, 95% CI {100 * lo:.0f}-{100 * hi:.0f}%), seeds "
          f"{seeds.start}..{seeds.stop - 1}, via {via}, {time.perf_counter() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
