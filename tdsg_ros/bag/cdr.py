"""Fast little-endian CDR (XCDR1) encoding of the fixed tdsg message types, from message content.

The collector writes ~5 messages per simulated step; building rosbags objects
and running its generic serializer costs more than the simulation. These
encoders write the same bytes as rosbags (test_bag_writer checks them byte for
byte, and through rclpy's own deserializer). Content is what the builders in
`tdsg_ros.bag.messages` return.
"""

from __future__ import annotations

import struct
from collections.abc import Callable
from typing import Any

import numpy as np

Content = dict[str, Any]

_CDR_HEADER = b"\x00\x01\x00\x00"
_U32 = struct.Struct("<I")
_TIME = struct.Struct("<iI")
_D3 = struct.Struct("<3d")
_D4 = struct.Struct("<4d")


class _Cdr:
    """A growing CDR buffer; alignment counts from the end of the 4-byte encapsulation header."""

    __slots__ = ("buf",)

    def __init__(self) -> None:
        self.buf = bytearray(_CDR_HEADER)

    def align(self, n: int) -> None:
        pad = -(len(self.buf) - 4) % n
        if pad:
            self.buf += bytes(pad)

    def u32(self, v: int) -> None:
        self.align(4)
        self.buf += _U32.pack(v)

    def time(self, t: Content) -> None:
        self.align(4)
        self.buf += _TIME.pack(t["sec"], t["nanosec"])

    def string(self, s: str) -> None:
        raw = s.encode()
        self.u32(len(raw) + 1)
        self.buf += raw
        self.buf += b"\x00"

    def header(self, h: Content) -> None:
        self.time(h["stamp"])
        self.string(h["frame_id"])

    def f64_seq(self, values: np.ndarray) -> None:
        arr = np.asarray(values, dtype="<f8")
        self.u32(arr.size)
        if arr.size:
            self.align(8)
            self.buf += arr.tobytes()

    def f64_array(self, values: np.ndarray, n: int) -> None:
        arr = np.asarray(values, dtype="<f8")
        if arr.size != n:
            raise ValueError(f"expected {n} float64 values, got {arr.size}")
        self.align(8)
        self.buf += arr.tobytes()

    def xyz(self, v: Content) -> None:
        self.align(8)
        self.buf += _D3.pack(v["x"], v["y"], v["z"])

    def xyzw(self, q: Content) -> None:
        self.align(8)
        self.buf += _D4.pack(q["x"], q["y"], q["z"], q["w"])


def _enc_clock(c: Content, w: _Cdr) -> None:
    w.time(c["clock"])


# Hot-path encoders: whole messages from cached byte prefixes (same bytes as the _Cdr path; the
# string lengths fix every later alignment, so the prefix per (label, size) or frame pair is constant).
_F64_PREFIX: dict[tuple[str, int], bytes] = {}
_ODOM_FRAMES: dict[tuple[str, str], tuple[bytes, bytes]] = {}
_D7 = struct.Struct("<7d")
_D6 = struct.Struct("<6d")


def _hot_f64_multi(c: Content) -> bytes | None:
    layout = c["layout"]
    dims = layout["dim"]
    data = c["data"]
    if len(dims) != 1 or layout["data_offset"] != 0 or not isinstance(data, np.ndarray):
        return None
    d = dims[0]
    n = data.size
    if d["size"] != n or d["stride"] != n or n == 0:
        return None
    key = (d["label"], n)
    prefix = _F64_PREFIX.get(key)
    if prefix is None:
        w = _Cdr()
        _enc_layout(layout, w)
        w.u32(n)
        w.align(8)
        prefix = _F64_PREFIX[key] = bytes(w.buf)
    return prefix + data.astype("<f8", copy=False).tobytes()


def _hot_odometry(c: Content) -> bytes | None:
    h = c["header"]
    key = (h["frame_id"], c["child_frame_id"])
    frames = _ODOM_FRAMES.get(key)
    if frames is None:
        w = _Cdr()
        w.time({"sec": 0, "nanosec": 0})
        w.string(key[0])
        w.string(key[1])
        w.align(8)
        # (bytes before the stamp, bytes after it up to the pose)
        frames = _ODOM_FRAMES[key] = (bytes(w.buf[:4]), bytes(w.buf[12:]))
    st = h["stamp"]
    pose = c["pose"]
    twist = c["twist"]
    p, q = pose["pose"]["position"], pose["pose"]["orientation"]
    lin, ang = twist["twist"]["linear"], twist["twist"]["angular"]
    pcov = np.asarray(pose["covariance"], dtype="<f8")
    tcov = np.asarray(twist["covariance"], dtype="<f8")
    if pcov.size != 36 or tcov.size != 36:
        return None
    return b"".join(
        (
            frames[0],
            _TIME.pack(st["sec"], st["nanosec"]),
            frames[1],
            _D7.pack(p["x"], p["y"], p["z"], q["x"], q["y"], q["z"], q["w"]),
            pcov.tobytes(),
            _D6.pack(lin["x"], lin["y"], lin["z"], ang["x"], ang["y"], ang["z"]),
            tcov.tobytes(),
        )
    )


def _hot_clock(c: Content) -> bytes:
    t = c["clock"]
    return _CDR_HEADER + _TIME.pack(t["sec"], t["nanosec"])


_HOT: dict[str, Callable[[Content], bytes | None]] = {
    "std_msgs/msg/Float64MultiArray": _hot_f64_multi,
    "nav_msgs/msg/Odometry": _hot_odometry,
    "rosgraph_msgs/msg/Clock": _hot_clock,
}


def _enc_layout(layout: Content, w: _Cdr) -> None:
    w.u32(len(layout["dim"]))
    for d in layout["dim"]:
        w.string(d["label"])
        w.u32(d["size"])
        w.u32(d["stride"])
    w.u32(layout["data_offset"])


def _enc_f64_multi(c: Content, w: _Cdr) -> None:
    _enc_layout(c["layout"], w)
    w.f64_seq(c["data"])


def _enc_f32_multi(c: Content, w: _Cdr) -> None:
    _enc_layout(c["layout"], w)
    arr = np.asarray(c["data"], dtype="<f4")
    w.u32(arr.size)
    w.buf += arr.tobytes()  # 4-aligned after the count already


def _enc_pose(p: Content, w: _Cdr) -> None:
    w.xyz(p["position"])
    w.xyzw(p["orientation"])


def _enc_odometry(c: Content, w: _Cdr) -> None:
    w.header(c["header"])
    w.string(c["child_frame_id"])
    _enc_pose(c["pose"]["pose"], w)
    w.f64_array(c["pose"]["covariance"], 36)
    w.xyz(c["twist"]["twist"]["linear"])
    w.xyz(c["twist"]["twist"]["angular"])
    w.f64_array(c["twist"]["covariance"], 36)


def _enc_joint_state(c: Content, w: _Cdr) -> None:
    w.header(c["header"])
    w.u32(len(c["name"]))
    for name in c["name"]:
        w.string(name)
    w.f64_seq(c["position"])
    w.f64_seq(c["velocity"])
    w.f64_seq(c["effort"])


def _enc_pose_stamped(c: Content, w: _Cdr) -> None:
    w.header(c["header"])
    _enc_pose(c["pose"], w)


def _enc_uint32(c: Content, w: _Cdr) -> None:
    w.u32(c["data"])


def _enc_bool(c: Content, w: _Cdr) -> None:
    w.buf += b"\x01" if c["data"] else b"\x00"


_ENCODERS: dict[str, Callable[[Content, _Cdr], None]] = {
    "rosgraph_msgs/msg/Clock": _enc_clock,
    "std_msgs/msg/Float64MultiArray": _enc_f64_multi,
    "std_msgs/msg/Float32MultiArray": _enc_f32_multi,
    "nav_msgs/msg/Odometry": _enc_odometry,
    "sensor_msgs/msg/JointState": _enc_joint_state,
    "geometry_msgs/msg/PoseStamped": _enc_pose_stamped,
    "std_msgs/msg/UInt32": _enc_uint32,
    "std_msgs/msg/Bool": _enc_bool,
}


def has_fast_encoder(msgtype: str) -> bool:
    return msgtype in _ENCODERS


def encode_cdr(msgtype: str, content: Content) -> bytes:
    """CDR bytes (with encapsulation header) of content for one of the fixed tdsg types."""
    hot = _HOT.get(msgtype)
    if hot is not None:
        try:
            out = hot(content)
        except KeyError as exc:
            raise KeyError(f"{msgtype}: content lacks field {exc.args[0]!r}") from None
        if out is not None:
            return out
    return encode_cdr_generic(msgtype, content)


def encode_cdr_generic(msgtype: str, content: Content) -> bytes:
    """`encode_cdr` without the cached hot paths (the reference they are tested against)."""
    w = _Cdr()
    try:
        _ENCODERS[msgtype](content, w)
    except KeyError as exc:
        raise KeyError(f"{msgtype}: no fast encoder or content lacks field {exc.args[0]!r}") from None
    return bytes(w.buf)
