"""A Python client of the simulator, speaking the same protocol as the bridge: for tests and scripts.

What it is for: sim/tests and the scripted experts drive the simulator through the wire exactly as
the bridge would (the robot file's topics, CDR, attachments), plus the simulator's control plane
(reset and step queries, the episode line). It decodes everything it receives with `wire`, so a
test that passes here also checks the driver's bytes.

What it must never do: wait without a timeout.
"""

from __future__ import annotations

import threading
import time
from pathlib import Path

import zenoh

from . import wire
from .driver import DEFAULT_ROBOT, EPISODE_TOPIC, load_robot, session_config


def parse_line(line: str) -> dict[str, str]:
    """`key=value key=value ...` (the episode line) as a dict."""
    return dict(kv.split("=", 1) for kv in line.split())


class SimClient:
    def __init__(self, connect: list[str], robot: Path = DEFAULT_ROBOT, control: str = "flowactor/sim",
                 hash_mode: str = "humble"):
        self.robot = load_robot(robot, hash_mode)
        self.control = control
        self.session = zenoh.open(session_config([], connect))
        keys = self.robot.keys
        self.cond = threading.Condition()
        self.joint_states: dict[str, wire.JointState] = {}
        self.images: dict[str, wire.Image] = {}
        self.infos: dict[str, wire.CameraInfo] = {}
        self.episode: dict[str, str] = {}
        self.attachments: list[bytes | None] = []
        self.received = 0
        self.last_reset: dict[str, str] = {}
        self.subs = []

        def sub(topic, ros_type, on):
            def cb(s):
                a = s.attachment
                msg = on(s.payload.to_bytes())
                with self.cond:
                    self.attachments.append(a.to_bytes() if a is not None else None)
                    self.received += 1
                    msg()
                    self.cond.notify_all()
            self.subs.append(self.session.declare_subscriber(keys.subscribe(topic, ros_type), cb))

        for a in self.robot.arms:
            def js(b, arm=a.name):
                m = wire.JointState.decode(b)
                return lambda: self.joint_states.__setitem__(arm, m)
            sub(a.joint_states, wire.JointState.ROS_TYPE, js)
        for c in self.robot.cameras:
            for topic in (c.color, c.depth_topic):
                def img(b, topic=topic):
                    m = wire.Image.decode(b)
                    return lambda: self.images.__setitem__(topic, m)
                sub(topic, wire.Image.ROS_TYPE, img)

            def info(b, topic=c.info):
                m = wire.CameraInfo.decode(b)
                return lambda: self.infos.__setitem__(topic, m)
            sub(c.info, wire.CameraInfo.ROS_TYPE, info)

        def ep(b):
            m = parse_line(wire.String.decode(b).data)
            return lambda: self.episode.update(m)
        sub(EPISODE_TOPIC, wire.String.ROS_TYPE, ep)

        seq = iter(range(1, 1 << 62))
        self.pubs = {}
        for a in self.robot.arms:
            for topic, ros_type in [(a.joint_group, wire.JointGroupCommand.ROS_TYPE),
                                    (a.joint_single, wire.JointSingleCommand.ROS_TYPE)]:
                self.pubs[topic] = self.session.declare_publisher(
                    keys.publish(topic, ros_type), congestion_control=zenoh.CongestionControl.BLOCK)
        self._seq = seq
        self._gid = bytes(16)

    # ------------------------------------------------------------------------------ waiting

    def wait_for(self, predicate, timeout: float = 10.0, what: str = "a condition"):
        deadline = time.monotonic() + timeout
        with self.cond:
            while not predicate():
                left = deadline - time.monotonic()
                if left <= 0:
                    raise TimeoutError(f"timed out after {timeout} s waiting for {what}")
                self.cond.wait(left)

    def wait_for_sim(self, timeout: float = 30.0) -> None:
        """Until the sim answers a (refused) step query: it is up and connected."""
        deadline = time.monotonic() + timeout
        while not self._matching_queryable():
            if time.monotonic() > deadline:
                raise TimeoutError(f"no simulator answered on `{self.control}` within {timeout} s")
            time.sleep(0.1)

    def _matching_queryable(self) -> bool:
        # A `step` query with ticks=0 is refused by the sim without stepping; any reply (an error
        # included) shows that it is there and connected.
        for _ in self.session.get(f"{self.control}/step?ticks=0", timeout=1.0):
            return True
        return False

    # ------------------------------------------------------------------------------ control plane

    def _query(self, key: str, timeout: float) -> dict[str, str]:
        for r in self.session.get(key, timeout=timeout):
            if r.ok is not None:
                return parse_line(r.ok.payload.to_string())
            raise RuntimeError(f"`{key}`: {r.err.payload.to_string()}")
        raise TimeoutError(f"`{key}`: no reply within {timeout} s")

    def reset(self, seed: int, timeout: float = 30.0) -> dict[str, str]:
        """A new episode; its line is kept as `last_reset` (its `episode` tells its samples apart)."""
        self.last_reset = self._query(f"{self.control}/reset?seed={seed}", timeout)
        return self.last_reset

    def step(self, ticks: int = 1, timeout: float = 60.0) -> dict[str, str]:
        return self._query(f"{self.control}/step?ticks={ticks}", timeout)

    # ------------------------------------------------------------------------------ commands

    def _put(self, topic: str, payload: bytes) -> None:
        att = wire.encode_attachment(next(self._seq), time.time_ns(), self._gid) if self.robot.keys.attachment else None
        self.pubs[topic].put(payload, attachment=att)

    def command(self, arm: str, joints: list[float], gripper: float) -> None:
        """One arm's tick, as the bridge sends it: joint_group (`arm`) then joint_single (`gripper`)."""
        a = next(x for x in self.robot.arms if x.name == arm)
        self._put(a.joint_group, wire.JointGroupCommand("arm", list(joints)).encode())
        self._put(a.joint_single, wire.JointSingleCommand("gripper", gripper).encode())

    def close(self) -> None:
        for s in self.subs:
            s.undeclare()
        self.session.close()
