"""The drivers' wire format, in Python: CDR messages, rmw_zenoh key expressions and the attachment.

What it is for: the simulator publishes and reads exactly the bytes the real ALOHA drivers do, as
docs/PROTOCOL.md specifies them and as the bridge's Rust codecs (bridge/src/codecs/) write them.
Every byte the simulator puts on the wire is made here and nowhere else, so that one test
(sim/tests/test_wire.py, against the `rosbags` library and the worked examples of PROTOCOL.md)
covers all of it.

Encoding rules (PROTOCOL.md, "CDR encoding"): XCDR1 little endian, header `00 01 00 00`, every
primitive aligned to its own size counted from the first byte after the header, strings as a u32
length that includes the NUL, sequences as a u32 count then the elements, fixed arrays without a
count, no padding after the last field.

What it must never do: decode past the end of a buffer or trust a length from the network
(a truncated or inconsistent message raises `WireError` naming the message and the field).
"""

from __future__ import annotations

import re
import struct
from dataclasses import dataclass, field

ENCAPSULATION = b"\x00\x01\x00\x00"

# REP-2011 hashes of the Jazzy definitions, copied from bridge/src/codecs/messages.rs (which the
# Rust tests check against rosbags); test_wire.py checks them against rosbags too.
TYPE_HASHES = {
    "sensor_msgs/msg/JointState": "RIHS01_a13ee3a330e346c9d87b5aa18d24e11690752bd33a0350f11c5882bc9179260e",
    "sensor_msgs/msg/Image": "RIHS01_d31d41a9a4c4bc8eae9be757b0beed306564f7526c88ea6a4588fb9582527d47",
    "sensor_msgs/msg/CameraInfo": "RIHS01_b3dfd68ff46c9d56c80fd3bd4ed22c7a4ddce8c8348f2f59c299e73118e7e275",
    "interbotix_xs_msgs/msg/JointGroupCommand":
        "RIHS01_c43821d89bd439eeca1db1f2b48778277e465bde9daad1b0839077bcfbdb3e3b",
    "interbotix_xs_msgs/msg/JointSingleCommand":
        "RIHS01_ed9575e22584aa1f25c9e13a546641d38066caa37454ced810f165d66d842e4d",
    "std_msgs/msg/String": "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18",
    "std_msgs/msg/Bool": "RIHS01_feb91e995ff9ebd09c0cb3d2aed18b11077585839fb5db80193b62d74528f6c9",
}

ATTACHMENT_LEN = 33


class WireError(ValueError):
    """Bytes that are not the expected message, or a name that cannot become a key."""


# --------------------------------------------------------------------------------------------
# CDR writer and reader


class _Writer:
    def __init__(self) -> None:
        self.buf = bytearray(ENCAPSULATION)

    def _align(self, n: int) -> None:
        # Alignment counts from after the 4-byte header.
        pad = (-(len(self.buf) - 4)) % n
        self.buf.extend(b"\x00" * pad)

    def prim(self, fmt: str, value) -> None:
        size = struct.calcsize(fmt)
        self._align(size)
        self.buf.extend(struct.pack("<" + fmt, value))

    def string(self, s: str) -> None:
        b = s.encode("utf-8")
        self.prim("I", len(b) + 1)
        self.buf.extend(b)
        self.buf.append(0)

    def string_seq(self, v) -> None:
        self.prim("I", len(v))
        for s in v:
            self.string(s)

    def seq(self, fmt: str, v) -> None:
        self.prim("I", len(v))
        if len(v):
            self._align(struct.calcsize(fmt))
            self.buf.extend(struct.pack(f"<{len(v)}{fmt}", *v))

    def array(self, fmt: str, v, n: int) -> None:
        if len(v) != n:
            raise WireError(f"fixed array needs {n} elements, got {len(v)}")
        self._align(struct.calcsize(fmt))
        self.buf.extend(struct.pack(f"<{n}{fmt}", *v))

    def raw_bytes(self, data) -> None:
        self.prim("I", len(data))
        self.buf.extend(data)


class _Reader:
    def __init__(self, data: bytes, message: str) -> None:
        self.data = memoryview(data)
        self.message = message
        if len(data) < 4:
            raise WireError(f"{message}: {len(data)} bytes, shorter than the encapsulation header")
        if bytes(data[:2]) != b"\x00\x01":
            raise WireError(f"{message}: encapsulation header {bytes(data[:2]).hex()} is not CDR little endian (0001)")
        self.pos = 4

    def _need(self, name: str, n: int) -> None:
        if self.pos + n > len(self.data):
            raise WireError(
                f"{self.message}: truncated at `{name}`: needs {n} bytes at offset {self.pos - 4}, "
                f"{len(self.data) - self.pos} left"
            )

    def _align(self, name: str, n: int) -> None:
        pad = (-(self.pos - 4)) % n
        self._need(name, pad)
        self.pos += pad

    def prim(self, name: str, fmt: str):
        size = struct.calcsize(fmt)
        self._align(name, size)
        self._need(name, size)
        (v,) = struct.unpack_from("<" + fmt, self.data, self.pos)
        self.pos += size
        return v

    def _count(self, name: str, elem_size: int) -> int:
        n = self.prim(name, "I")
        if n * elem_size > len(self.data) - self.pos:
            raise WireError(
                f"{self.message}: `{name}` claims {n} elements of {elem_size} bytes, "
                f"only {len(self.data) - self.pos} bytes left"
            )
        return n

    def string(self, name: str) -> str:
        n = self._count(name, 1)
        if n == 0:
            return ""
        raw = bytes(self.data[self.pos : self.pos + n])
        self.pos += n
        if raw[-1] != 0:
            raise WireError(f"{self.message}: string `{name}` is not NUL-terminated")
        try:
            return raw[:-1].decode("utf-8")
        except UnicodeDecodeError as e:
            raise WireError(f"{self.message}: string `{name}` is not UTF-8 ({e})") from None

    def string_seq(self, name: str) -> list[str]:
        # Each string takes at least its 4-byte length.
        return [self.string(name) for _ in range(self._count(name, 4))]

    def seq(self, name: str, fmt: str) -> list:
        size = struct.calcsize(fmt)
        n = self._count(name, size)
        if n == 0:
            return []
        self._align(name, size)
        self._need(name, n * size)
        v = list(struct.unpack_from(f"<{n}{fmt}", self.data, self.pos))
        self.pos += n * size
        return v

    def array(self, name: str, fmt: str, n: int) -> list:
        size = struct.calcsize(fmt)
        self._align(name, size)
        self._need(name, n * size)
        v = list(struct.unpack_from(f"<{n}{fmt}", self.data, self.pos))
        self.pos += n * size
        return v

    def raw_bytes(self, name: str) -> bytes:
        n = self._count(name, 1)
        b = bytes(self.data[self.pos : self.pos + n])
        self.pos += n
        return b


# --------------------------------------------------------------------------------------------
# Messages (field order is wire order: ROS 2 Humble/Jazzy and interbotix_xs_msgs)


@dataclass
class Time:
    sec: int = 0
    nanosec: int = 0

    @staticmethod
    def from_ns(ns: int) -> "Time":
        return Time(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)

    def to_ns(self) -> int:
        return self.sec * 1_000_000_000 + self.nanosec


@dataclass
class Header:
    stamp: Time = field(default_factory=Time)
    frame_id: str = ""


def _write_header(w: _Writer, h: Header) -> None:
    w.prim("i", h.stamp.sec)
    w.prim("I", h.stamp.nanosec)
    w.string(h.frame_id)


def _read_header(r: _Reader) -> Header:
    sec = r.prim("header.stamp.sec", "i")
    nanosec = r.prim("header.stamp.nanosec", "I")
    return Header(Time(sec, nanosec), r.string("header.frame_id"))


@dataclass
class JointState:
    ROS_TYPE = "sensor_msgs/msg/JointState"
    header: Header = field(default_factory=Header)
    name: list = field(default_factory=list)
    position: list = field(default_factory=list)
    velocity: list = field(default_factory=list)
    effort: list = field(default_factory=list)

    def encode(self) -> bytes:
        w = _Writer()
        _write_header(w, self.header)
        w.string_seq(self.name)
        w.seq("d", self.position)
        w.seq("d", self.velocity)
        w.seq("d", self.effort)
        return bytes(w.buf)

    @classmethod
    def decode(cls, data: bytes) -> "JointState":
        r = _Reader(data, cls.ROS_TYPE)
        return cls(_read_header(r), r.string_seq("name"), r.seq("position", "d"), r.seq("velocity", "d"),
                   r.seq("effort", "d"))


@dataclass
class Image:
    ROS_TYPE = "sensor_msgs/msg/Image"
    header: Header = field(default_factory=Header)
    height: int = 0
    width: int = 0
    encoding: str = ""
    is_bigendian: int = 0
    step: int = 0
    data: bytes = b""

    def encode(self) -> bytes:
        w = _Writer()
        _write_header(w, self.header)
        w.prim("I", self.height)
        w.prim("I", self.width)
        w.string(self.encoding)
        w.prim("B", self.is_bigendian)
        w.prim("I", self.step)
        w.raw_bytes(self.data)
        return bytes(w.buf)

    @classmethod
    def decode(cls, data: bytes) -> "Image":
        r = _Reader(data, cls.ROS_TYPE)
        return cls(_read_header(r), r.prim("height", "I"), r.prim("width", "I"), r.string("encoding"),
                   r.prim("is_bigendian", "B"), r.prim("step", "I"), r.raw_bytes("data"))


@dataclass
class RegionOfInterest:
    x_offset: int = 0
    y_offset: int = 0
    height: int = 0
    width: int = 0
    do_rectify: bool = False


@dataclass
class CameraInfo:
    ROS_TYPE = "sensor_msgs/msg/CameraInfo"
    header: Header = field(default_factory=Header)
    height: int = 0
    width: int = 0
    distortion_model: str = ""
    d: list = field(default_factory=list)
    k: list = field(default_factory=lambda: [0.0] * 9)
    r: list = field(default_factory=lambda: [0.0] * 9)
    p: list = field(default_factory=lambda: [0.0] * 12)
    binning_x: int = 0
    binning_y: int = 0
    roi: RegionOfInterest = field(default_factory=RegionOfInterest)

    def encode(self) -> bytes:
        w = _Writer()
        _write_header(w, self.header)
        w.prim("I", self.height)
        w.prim("I", self.width)
        w.string(self.distortion_model)
        w.seq("d", self.d)
        w.array("d", self.k, 9)
        w.array("d", self.r, 9)
        w.array("d", self.p, 12)
        w.prim("I", self.binning_x)
        w.prim("I", self.binning_y)
        w.prim("I", self.roi.x_offset)
        w.prim("I", self.roi.y_offset)
        w.prim("I", self.roi.height)
        w.prim("I", self.roi.width)
        w.prim("?", self.roi.do_rectify)
        return bytes(w.buf)

    @classmethod
    def decode(cls, data: bytes) -> "CameraInfo":
        r = _Reader(data, cls.ROS_TYPE)
        m = cls(_read_header(r), r.prim("height", "I"), r.prim("width", "I"), r.string("distortion_model"),
                r.seq("d", "d"), r.array("k", "d", 9), r.array("r", "d", 9), r.array("p", "d", 12),
                r.prim("binning_x", "I"), r.prim("binning_y", "I"))
        m.roi = RegionOfInterest(r.prim("roi.x_offset", "I"), r.prim("roi.y_offset", "I"),
                                 r.prim("roi.height", "I"), r.prim("roi.width", "I"),
                                 bool(r.prim("roi.do_rectify", "B")))
        return m


@dataclass
class JointGroupCommand:
    ROS_TYPE = "interbotix_xs_msgs/msg/JointGroupCommand"
    name: str = ""
    cmd: list = field(default_factory=list)

    def encode(self) -> bytes:
        w = _Writer()
        w.string(self.name)
        w.seq("f", self.cmd)
        return bytes(w.buf)

    @classmethod
    def decode(cls, data: bytes) -> "JointGroupCommand":
        r = _Reader(data, cls.ROS_TYPE)
        return cls(r.string("name"), r.seq("cmd", "f"))


@dataclass
class JointSingleCommand:
    ROS_TYPE = "interbotix_xs_msgs/msg/JointSingleCommand"
    name: str = ""
    cmd: float = 0.0

    def encode(self) -> bytes:
        w = _Writer()
        w.string(self.name)
        w.prim("f", self.cmd)
        return bytes(w.buf)

    @classmethod
    def decode(cls, data: bytes) -> "JointSingleCommand":
        r = _Reader(data, cls.ROS_TYPE)
        return cls(r.string("name"), r.prim("cmd", "f"))


@dataclass
class String:
    ROS_TYPE = "std_msgs/msg/String"
    data: str = ""

    def encode(self) -> bytes:
        w = _Writer()
        w.string(self.data)
        return bytes(w.buf)

    @classmethod
    def decode(cls, data: bytes) -> "String":
        return cls(_Reader(data, cls.ROS_TYPE).string("data"))


# --------------------------------------------------------------------------------------------
# Key expressions (bridge/src/codecs/keyexpr.rs)

_TOKEN = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")
_TYPE = re.compile(r"^([A-Za-z0-9_]+)/([A-Za-z0-9_]+)/([A-Za-z0-9_]+)$")


def check_topic(topic: str) -> str:
    """An absolute ROS 2 topic name without its leading '/'; anything else is a WireError."""
    if not topic.startswith("/") or topic == "/":
        raise WireError(f"topic `{topic}` must be absolute and non-empty (start with `/`)")
    rest = topic[1:]
    for token in rest.split("/"):
        if not _TOKEN.match(token):
            raise WireError(f"topic `{topic}`: token `{token}` must be ASCII letters, digits and `_`, "
                            "not empty and not starting with a digit")
    return rest


def dds_type_name(ros_type: str) -> str:
    """`pkg/msg/Type` -> `pkg::msg::dds_::Type_`."""
    m = _TYPE.match(ros_type)
    if not m:
        raise WireError(f"ROS type `{ros_type}` is not of the form `package/msg/Type`")
    return f"{m[1]}::{m[2]}::dds_::{m[3]}_"


HASH_MODES = ("humble", "jazzy", "any")


def rmw_zenoh_key(domain: int, topic: str, ros_type: str, mode: str) -> str:
    """The rmw_zenoh data key. `mode`: humble (TypeHashNotSupported), jazzy (RIHS01), any (`*`)."""
    name = check_topic(topic)
    if mode == "humble":
        h = "TypeHashNotSupported"
    elif mode == "jazzy":
        h = TYPE_HASHES[ros_type]
    elif mode == "any":
        h = "*"
    else:
        raise WireError(f"type hash mode `{mode}` is not one of {HASH_MODES}")
    return f"{domain}/{name}/{dds_type_name(ros_type)}/{h}"


def ros2dds_key(topic: str) -> str:
    """The zenoh-bridge-ros2dds key: the topic without its leading '/'."""
    return check_topic(topic)


@dataclass(frozen=True)
class Keys:
    """How topics become keys: `style` is `rmw_zenoh` or `ros2dds` (the robot file's key_style)."""

    style: str = "rmw_zenoh"
    domain: int = 0
    hash_mode: str = "humble"

    def publish(self, topic: str, ros_type: str) -> str:
        if self.style == "rmw_zenoh":
            return rmw_zenoh_key(self.domain, topic, ros_type, self.hash_mode)
        if self.style == "ros2dds":
            return ros2dds_key(topic)
        raise WireError(f"key style `{self.style}` is not rmw_zenoh or ros2dds")

    def subscribe(self, topic: str, ros_type: str) -> str:
        # Subscriptions accept Humble and Jazzy publishers alike, as the bridge's do.
        if self.style == "rmw_zenoh":
            return rmw_zenoh_key(self.domain, topic, ros_type, "any")
        return self.publish(topic, ros_type)

    @property
    def attachment(self) -> bool:
        """rmw_zenoh subscribers drop samples without the attachment; ros2dds carries none."""
        return self.style == "rmw_zenoh"


# --------------------------------------------------------------------------------------------
# The rmw_zenoh attachment (bridge/src/codecs/attachment.rs)


def encode_attachment(sequence_number: int, source_timestamp_ns: int, gid: bytes) -> bytes:
    """33 bytes: seq i64 LE, timestamp i64 LE, 0x10 (LEB128 length of the GID), 16 GID bytes."""
    if len(gid) != 16:
        raise WireError(f"a GID is 16 bytes, got {len(gid)}")
    return struct.pack("<qqB", sequence_number, source_timestamp_ns, 16) + bytes(gid)


def decode_attachment(b: bytes) -> tuple[int, int, bytes]:
    if len(b) != ATTACHMENT_LEN:
        raise WireError(f"rmw_zenoh attachment: expected 33 bytes (got {len(b)} bytes)")
    seq, ts, n = struct.unpack_from("<qqB", b)
    if n != 16:
        raise WireError(f"rmw_zenoh attachment: the GID length prefix is {n}, not 16")
    return seq, ts, bytes(b[17:])
