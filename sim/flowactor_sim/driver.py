"""The Zenoh node: the simulated ALOHA on the wire, as docs/PROTOCOL.md ("Simulator") specifies it.

What it is for: a stand-in for the real drivers (Interbotix xs_sdk for both follower arms, a
RealSense node for the `top` camera) that the bridge cannot tell apart from them by protocol:
the robot file's topics, its key style and domain, CDR payloads and the rmw_zenoh attachment
(all from `wire`). On top, the simulator's own control plane: seeded resets, explicit steps and
an episode status line.

Two modes:
- lockstep: physics advances only when told to, one control tick (`substeps` x 2 ms) at a time:
  after every arm has sent both its joint_group and its joint_single command since the last tick
  (the bridge's per-tick pattern), or on a `step` query. Each tick publishes the joint states, the
  episode line and, every `camera_every` ticks, a camera frame, all before the next command is read,
  so a run is a deterministic function of the seed and the commands.
- real-time: physics at 50 Hz of wall-clock time whatever the clients do; commands are applied at
  the next tick; frames are rendered at `camera_hz` on a worker thread from a snapshot of the state
  (rendering takes about 100-200 ms here, longer than a tick), and dropped when the worker is busy.

What it must never do: open Zenoh with its defaults (multicast scouting and a listener on every
interface): the session is a peer with exactly the given endpoints and multicast off. Nor block
forever on a client: every wait has a timeout and the node stops on SIGINT/SIGTERM.
"""

from __future__ import annotations

import json
import math
import queue
import sys
import threading
import time
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import zenoh

from . import wire
from .scene import (ARMS, JOINT_STATE_NAMES, MAX_REWARD, Camera, CommandError, Gripper, Scene, fovy_intrinsics,
                    intrinsics_fovy)

DEFAULT_ROBOT = Path(__file__).resolve().parents[2] / "configs" / "aloha-sim.toml"
DEPTH_ENCODINGS = {"f32_metres": "32FC1", "u16_millimetres": "16UC1"}
EPISODE_TOPIC = "/flowactor/sim/episode"


# ------------------------------------------------------------------------------------ options


@dataclass
class Options:
    task: str = "transfer_cube"
    lockstep: bool = True
    listen: list = field(default_factory=list)
    connect: list = field(default_factory=list)
    robot: Path = DEFAULT_ROBOT
    seed: int = 0
    width: int | None = None          # None: the robot file's camera size
    height: int | None = None
    depth: str | None = None          # "32FC1" or "16UC1"; None: the robot file's encoding
    substeps: int = 10
    camera_every: int = 5             # lockstep: a frame every this many ticks (10 Hz of sim time)
    camera_hz: float = 10.0           # real-time: frames per second at most
    max_ticks: int = 400              # gym-aloha's episode length; `done` after it
    hash_mode: str = "humble"         # type hash in published rmw_zenoh keys
    control: str = "flowactor/sim"    # prefix of the reset and step keys
    stamps: str | None = None         # "sim" or "wall"; None: sim in lockstep, wall in real-time
    advance_on: str = "commands"      # lockstep: "commands" (and step queries) or "step" (queries only)


@dataclass
class ArmTopics:
    name: str
    gripper: Gripper
    joint_states: str
    joint_group: str
    joint_single: str


@dataclass
class CameraSpec:
    name: str
    width: int
    height: int
    depth: str
    color: str
    depth_topic: str
    info: str
    intrinsics: dict


@dataclass
class Robot:
    arms: list
    cameras: list
    keys: wire.Keys


def load_robot(path: Path, hash_mode: str) -> Robot:
    """The parts of the robot file (runtime/src/config/robot.rs) the driver needs."""
    try:
        with open(path, "rb") as f:
            t = tomllib.load(f)
    except OSError as e:
        raise SystemExit(f"flowactor_sim: cannot read the robot file {path}: {e}") from None
    arms = []
    for a in t["arms"]:
        g, top = a["gripper"], a["topics"]
        arms.append(ArmTopics(a["name"], Gripper(g["position_open"], g["position_close"], g["joint_open"],
                                                 g["joint_close"]),
                              top["joint_states"], top["joint_group"], top["joint_single"]))
    if sorted(a.name for a in arms) != sorted(ARMS):
        raise SystemExit(f"flowactor_sim: {path}: the sim has arms {list(ARMS)}, the file lists "
                         f"{[a.name for a in arms]}")
    cams = []
    for c in t["cameras"]:
        top = c["topics"]
        cams.append(CameraSpec(c["name"], c["width"], c["height"], DEPTH_ENCODINGS[c["depth"]["encoding"]],
                               top["color"], top["depth"], top["info"], c["intrinsics"]))
    tr = t["transport"]
    return Robot(arms, cams, wire.Keys(tr["key_style"], int(tr["ros_domain_id"]), hash_mode))


def session_config(listen: list, connect: list) -> zenoh.Config:
    """Peer mode, exactly these endpoints (none means none), multicast scouting off."""
    c = zenoh.Config()
    c.insert_json5("mode", '"peer"')
    c.insert_json5("listen/endpoints", json.dumps(list(listen)))
    c.insert_json5("connect/endpoints", json.dumps(list(connect)))
    c.insert_json5("scouting/multicast/enabled", "false")
    return c


# ------------------------------------------------------------------------------------ publishing


class RosPublisher:
    """One topic: the key in the robot file's style, the attachment with its own sequence and GID."""

    def __init__(self, session: zenoh.Session, keys: wire.Keys, topic: str, ros_type: str, gid_prefix: bytes,
                 entity: int, block: bool):
        self.key = keys.publish(topic, ros_type)
        self.attach = keys.attachment
        cc = zenoh.CongestionControl.BLOCK if block else zenoh.CongestionControl.DROP
        self.pub = session.declare_publisher(self.key, congestion_control=cc)
        self.gid = gid_prefix + entity.to_bytes(4, "little")
        self.sequence = 0

    def put(self, payload: bytes) -> None:
        self.sequence += 1
        if self.attach:
            self.pub.put(payload, attachment=wire.encode_attachment(self.sequence, time.time_ns(), self.gid))
        else:
            self.pub.put(payload)


def _gid_prefix(session: zenoh.Session) -> bytes:
    # As the bridge: the session id's first 12 bytes, then a per-publisher counter.
    zid = int(str(session.info.zid()), 16)
    return zid.to_bytes(16, "little")[:12]


def camera_info(spec: CameraSpec, fovy: float, width: int, height: int, header: wire.Header) -> wire.CameraInfo:
    fx, fy, cx, cy = fovy_intrinsics(fovy, width, height)
    return wire.CameraInfo(header=header, height=height, width=width, distortion_model="plumb_bob",
                           d=[0.0] * 5, k=[fx, 0.0, cx, 0.0, fy, cy, 0.0, 0.0, 1.0],
                           r=[1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
                           p=[fx, 0.0, cx, 0.0, 0.0, fy, cy, 0.0, 0.0, 0.0, 1.0, 0.0])


def depth_bytes(depth: np.ndarray, encoding: str) -> tuple[bytes, int]:
    """(data, bytes per pixel): 32FC1 metres, or 16UC1 millimetres (0 = no return, also beyond 65.535 m)."""
    if encoding == "32FC1":
        return depth.astype("<f4").tobytes(), 4
    mm = np.rint(depth.astype(np.float64) * 1000.0)
    mm[(mm > 65535) | ~np.isfinite(mm)] = 0
    return mm.astype("<u2").tobytes(), 2


class CameraOut:
    """A camera's renderer and its three publishers (colour, depth, info)."""

    def __init__(self, spec: CameraSpec, scene: Scene, width: int, height: int, depth: str, make_pub):
        self.spec, self.width, self.height, self.depth = spec, width, height, depth
        self.fovy = scene.camera_fovy(spec.name)
        self.color = make_pub(spec.color, wire.Image.ROS_TYPE)
        self.depth_pub = make_pub(spec.depth_topic, wire.Image.ROS_TYPE)
        self.info = make_pub(spec.info, wire.CameraInfo.ROS_TYPE)
        self.frame_id = f"{spec.name}_color_optical_frame"
        self.renderer: Camera | None = None
        self.render_s: list = []

    def make_renderer(self, scene: Scene) -> None:
        """Must run on the thread that will render (the GL context is bound to it)."""
        self.renderer = Camera(scene.model, self.spec.name, self.width, self.height)

    def publish(self, data, stamp_ns: int) -> None:
        t0 = time.perf_counter()
        rgb, depth = self.renderer.render(data)
        self.render_s.append(time.perf_counter() - t0)
        # One stamp for colour, depth and info: the bridge pairs them by it.
        header = wire.Header(wire.Time.from_ns(stamp_ns), self.frame_id)
        self.color.put(wire.Image(header, self.height, self.width, "rgb8", 0, 3 * self.width, rgb.tobytes()).encode())
        d, bpp = depth_bytes(depth, self.depth)
        self.depth_pub.put(wire.Image(header, self.height, self.width, self.depth, 0, bpp * self.width, d).encode())
        self.info.put(camera_info(self.spec, self.fovy, self.width, self.height, header).encode())


# ------------------------------------------------------------------------------------ the node


class Driver:
    def __init__(self, opts: Options, log=None):
        self.opts = opts
        self.log = log or (lambda msg: print(f"flowactor_sim: {msg}", file=sys.stderr, flush=True))
        if opts.stamps is None:
            opts.stamps = "sim" if opts.lockstep else "wall"
        if opts.advance_on not in ("commands", "step"):
            raise ValueError(f"advance_on must be `commands` or `step`, got `{opts.advance_on}`")
        robot = load_robot(opts.robot, opts.hash_mode)
        self.robot = robot
        self.scene = Scene(opts.task, opts.substeps, {a.name: a.gripper for a in robot.arms})
        # The robot file states each camera's lens; the sim renders that lens (a zoom of the
        # scene's camera), so frames, CameraInfo and the file agree whatever the file says.
        for spec in robot.cameras:
            try:
                fovy = intrinsics_fovy(spec.intrinsics, spec.width, spec.height)
                if abs(fovy - self.scene.camera_fovy(spec.name)) > 1e-9:
                    self.log(f"camera `{spec.name}`: fovy {self.scene.camera_fovy(spec.name):.4f} -> {fovy:.4f} "
                             f"degrees, the robot file's intrinsics {spec.intrinsics}")
                    self.scene.set_camera_fovy(spec.name, fovy)
            except ValueError as e:
                raise SystemExit(f"flowactor_sim: {opts.robot}: camera `{spec.name}`: {e}") from None
        self.scene.reset(opts.seed)
        self.episode = 1
        self.rejected = 0
        self.clock_ns = 0  # sim stamps: simulated time since start, never reset
        self.events: queue.Queue = queue.Queue()
        self.stop_event = threading.Event()
        self.tick_s: list = []
        self.worker = None  # real time: the frame worker, the only thread that renders

        self.session = zenoh.open(session_config(opts.listen, opts.connect))
        gid = _gid_prefix(self.session)
        entity = iter(range(1, 1 << 30))
        block = opts.lockstep
        keys = robot.keys

        def make_pub(topic, ros_type):
            return RosPublisher(self.session, keys, topic, ros_type, gid, next(entity), block)

        self.joint_pubs = {a.name: make_pub(a.joint_states, wire.JointState.ROS_TYPE) for a in robot.arms}
        self.episode_pub = make_pub(EPISODE_TOPIC, wire.String.ROS_TYPE)
        self.cameras = []
        for spec in robot.cameras:
            w, h = opts.width or spec.width, opts.height or spec.height
            depth = opts.depth or spec.depth
            cam = CameraOut(spec, self.scene, w, h, depth, make_pub)
            self._check_intrinsics(cam)
            self.cameras.append(cam)
        self.subs = []
        for a in robot.arms:
            for kind, topic, ros_type in [("group", a.joint_group, wire.JointGroupCommand.ROS_TYPE),
                                          ("single", a.joint_single, wire.JointSingleCommand.ROS_TYPE)]:
                self.subs.append(self.session.declare_subscriber(
                    keys.subscribe(topic, ros_type),
                    lambda s, kind=kind, arm=a.name: self.events.put((kind, arm, s.payload.to_bytes()))))
        self.reset_key = f"{opts.control}/reset"
        self.step_key = f"{opts.control}/step"
        self.subs.append(self.session.declare_queryable(self.reset_key, lambda q: self.events.put(("reset", q))))
        self.subs.append(self.session.declare_queryable(self.step_key, lambda q: self.events.put(("step", q))))
        self.subs.append(self.session.declare_subscriber(
            self.reset_key, lambda s: self.events.put(("reset_put", s.payload.to_bytes()))))
        self.pending = {a: set() for a in ARMS}

    def _check_intrinsics(self, cam: CameraOut) -> None:
        fx, fy, cx, cy = fovy_intrinsics(cam.fovy, cam.width, cam.height)
        k = cam.spec.intrinsics
        if (cam.width, cam.height) != (cam.spec.width, cam.spec.height):
            self.log(f"camera `{cam.spec.name}`: publishing {cam.width}x{cam.height}, the robot file says "
                     f"{cam.spec.width}x{cam.spec.height}: the bridge refuses frames of another size")
        elif max(abs(fx - k["fx"]), abs(fy - k["fy"]), abs(cx - k["cx"]), abs(cy - k["cy"])) > 1e-3:
            self.log(f"camera `{cam.spec.name}`: the robot file's intrinsics {k} disagree with MuJoCo's fovy "
                     f"{cam.fovy}: fx=fy={fx:.6f}, cx={cx}, cy={cy}")

    # -------------------------------------------------------------------------------- outputs

    def stamp_ns(self) -> int:
        return self.clock_ns if self.opts.stamps == "sim" else time.time_ns()

    def publish_joint_states(self, stamp_ns: int) -> None:
        header = wire.Header(wire.Time.from_ns(stamp_ns), "")
        for arm, pub in self.joint_pubs.items():
            pos, vel = self.scene.joint_state(arm)
            # Effort stays empty: the sim has no motor currents (the drivers' effort is in mA).
            pub.put(wire.JointState(header, JOINT_STATE_NAMES, pos, vel, []).encode())

    def episode_line(self, stamp_ns: int) -> str:
        s = self.scene
        fields = [
            f"episode={self.episode}", f"task={s.task}", f"seed={s.seed}", f"tick={s.tick}",
            f"sim_time_ns={s.sim_time_ns}", f"stamp_ns={stamp_ns}", f"reward={s.reward()}",
            f"highest_reward={s.highest_reward}", f"max_reward={MAX_REWARD}",
            f"success={str(s.success).lower()}", f"done={str(s.tick >= self.opts.max_ticks).lower()}",
            f"rejected_commands={self.rejected}",
        ]
        for name, pose in s.object_poses().items():
            fields.append(f"{name}=" + ",".join(f"{x:.6f}" for x in pose))
        return " ".join(fields)

    def publish_all(self, frame: bool) -> str:
        stamp = self.stamp_ns()
        self.publish_joint_states(stamp)
        if frame:
            for cam in self.cameras:
                cam.publish(self.scene.data, stamp)
        line = self.episode_line(stamp)
        self.episode_pub.put(wire.String(line).encode())
        return line

    # -------------------------------------------------------------------------------- inputs

    def apply_command(self, kind: str, arm: str, payload: bytes) -> bool:
        """Decodes and applies one command; False (and counted) when refused."""
        try:
            if kind == "group":
                m = wire.JointGroupCommand.decode(payload)
                self.scene.command_arm(arm, m.name, m.cmd)
            else:
                m = wire.JointSingleCommand.decode(payload)
                self.scene.command_gripper(arm, m.name, m.cmd)
            return True
        except (wire.WireError, CommandError) as e:
            self.rejected += 1
            self.log(f"refused a command: {e}")
            return False

    def do_reset(self, seed: int | None) -> str:
        seed = self.scene.seed + 1 if seed is None else seed
        self.scene.reset(seed)
        self.episode += 1
        self.pending = {a: set() for a in ARMS}
        # A new stamp for the new state, so nothing pairs it with the previous episode's.
        self.clock_ns += int(round(self.scene.dt * 1e9))
        if self.worker is None:
            return self.publish_all(frame=True)
        # Real time: only the frame worker's thread holds a GL context; it renders the new state.
        stamp = self.stamp_ns()
        self.publish_joint_states(stamp)
        self.worker.offer(self.scene.data.qpos.copy(), stamp)
        line = self.episode_line(stamp)
        self.episode_pub.put(wire.String(line).encode())
        return line

    @staticmethod
    def _int_param(q, name: str, default):
        v = q.parameters.get(name)
        if v is None or v == "":
            return default
        try:
            return int(v)
        except ValueError:
            raise ValueError(f"`{name}={v}` is not an integer") from None

    def advance(self) -> str:
        t0 = time.perf_counter()
        self.scene.step()
        self.clock_ns += int(round(self.scene.dt * 1e9))
        self.pending = {a: set() for a in ARMS}
        line = self.publish_all(frame=self.scene.tick % self.opts.camera_every == 0)
        self.tick_s.append(time.perf_counter() - t0)
        return line

    # -------------------------------------------------------------------------------- loops

    def handle(self, ev) -> None:
        kind = ev[0]
        if kind in ("group", "single"):
            _, arm, payload = ev
            if self.apply_command(kind, arm, payload) and self.opts.lockstep and self.opts.advance_on == "commands":
                self.pending[arm].add(kind)
                if all(p == {"group", "single"} for p in self.pending.values()):
                    self.advance()
        elif kind == "reset":
            q = ev[1]
            try:
                line = self.do_reset(self._int_param(q, "seed", None))
                q.reply(self.reset_key, line)
            except ValueError as e:
                q.reply_err(f"reset refused: {e}")
            q.drop()
        elif kind == "reset_put":
            text = ev[1].decode("utf-8", "replace").strip()
            try:
                seed = int(text.removeprefix("seed=")) if text else None
            except ValueError:
                self.log(f"reset refused: payload `{text}` is not `seed=<int>`")
                return
            self.do_reset(seed)
        elif kind == "step":
            q = ev[1]
            try:
                if not self.opts.lockstep:
                    raise ValueError("the sim runs in real time and steps itself")
                n = self._int_param(q, "ticks", 1)
                if not 1 <= n <= 100_000:
                    raise ValueError(f"`ticks={n}` must be in 1..100000")
                line = ""
                for _ in range(n):
                    line = self.advance()
                q.reply(self.step_key, line)
            except ValueError as e:
                q.reply_err(f"step refused: {e}")
            q.drop()
        elif kind == "stop":
            self.stop_event.set()

    def run(self) -> None:
        self.log(f"{self.opts.task}, {'lockstep' if self.opts.lockstep else 'real-time'}, listen "
                 f"{self.opts.listen}, connect {self.opts.connect}; reset `{self.reset_key}?seed=N`, "
                 f"step `{self.step_key}?ticks=N`")
        try:
            if self.opts.lockstep:
                self._run_lockstep()
            else:
                self._run_realtime()
        finally:
            self.close()

    def _run_lockstep(self) -> None:
        for cam in self.cameras:
            cam.make_renderer(self.scene)
        self.publish_all(frame=True)
        while not self.stop_event.is_set():
            try:
                ev = self.events.get(timeout=0.1)
            except queue.Empty:
                continue
            self.handle(ev)

    def _run_realtime(self) -> None:
        worker = _FrameWorker(self) if self.cameras else None
        self.worker = worker
        dt = self.scene.dt
        frame_period = 1.0 / self.opts.camera_hz if self.opts.camera_hz > 0 else math.inf
        next_tick = time.monotonic()
        next_frame = next_tick
        self.overruns = 0
        self.publish_joint_states(self.stamp_ns())
        while not self.stop_event.is_set():
            while True:
                try:
                    self.handle(self.events.get_nowait())
                except queue.Empty:
                    break
            t0 = time.perf_counter()
            self.scene.step()
            self.clock_ns += int(round(dt * 1e9))
            stamp = self.stamp_ns()
            self.publish_joint_states(stamp)
            self.episode_pub.put(wire.String(self.episode_line(stamp)).encode())
            now = time.monotonic()
            if worker and now >= next_frame:
                worker.offer(self.scene.data.qpos.copy(), stamp)
                next_frame += frame_period
                if next_frame < now:
                    next_frame = now + frame_period
            self.tick_s.append(time.perf_counter() - t0)
            next_tick += dt
            delay = next_tick - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            elif delay < -dt:
                # More than a tick behind: count it and start the schedule again from now.
                self.overruns += 1
                next_tick = time.monotonic()
        if worker:
            worker.stop()

    def stop(self) -> None:
        self.events.put(("stop",))

    def close(self) -> None:
        for s in self.subs:
            try:
                s.undeclare()
            except Exception:  # noqa: BLE001 - closing anyway
                pass
        self.session.close()

    def timings(self) -> str:
        def stats(name, xs):
            if not xs:
                return f"{name}: none"
            a = np.asarray(xs) * 1e3
            return f"{name}: n={len(a)} mean={a.mean():.2f} ms p50={np.median(a):.2f} ms max={a.max():.2f} ms"
        parts = [stats("tick (physics + publish)", self.tick_s)]
        for cam in self.cameras:
            parts.append(stats(f"render {cam.spec.name} {cam.width}x{cam.height} rgb+depth", cam.render_s))
        return "; ".join(parts)


class _FrameWorker:
    """Real-time mode: renders snapshots of the state on its own thread (and GL context); a
    snapshot offered while the previous one is still rendering replaces it, so frames are dropped,
    never queued."""

    def __init__(self, driver: Driver):
        import mujoco

        self.driver = driver
        self.data = mujoco.MjData(driver.scene.model)
        self.slot = None
        self.cond = threading.Condition()
        self.running = True
        self.dropped = 0
        self.ready = threading.Event()
        self.thread = threading.Thread(target=self._run, name="flowactor-sim-frames", daemon=True)
        self.thread.start()
        self.ready.wait(timeout=30)

    def offer(self, qpos, stamp_ns: int) -> None:
        with self.cond:
            if self.slot is not None:
                self.dropped += 1
            self.slot = (qpos, stamp_ns)
            self.cond.notify()

    def stop(self) -> None:
        with self.cond:
            self.running = False
            self.cond.notify()
        self.thread.join(timeout=5)

    def _run(self) -> None:
        import mujoco

        d = self.driver
        for cam in d.cameras:
            cam.make_renderer(d.scene)
        self.ready.set()
        while True:
            with self.cond:
                while self.running and self.slot is None:
                    self.cond.wait()
                if not self.running:
                    return
                qpos, stamp = self.slot
                self.slot = None
            self.data.qpos[:] = qpos
            mujoco.mj_forward(d.scene.model, self.data)
            for cam in d.cameras:
                cam.publish(self.data, stamp)
