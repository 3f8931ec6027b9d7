"""Message content for every tdsg topic (DESIGN §3), shared by the bag collector and the live sim bridge.

Builders return the *content* of a message as nested plain dicts keyed by ROS
field names (sequences of messages are lists of dicts, numeric sequences are
numpy arrays). `to_rosbags` turns content into a rosbags message (for bags,
no rclpy needed) and `to_rclpy` into an rclpy message (for the nodes), so a
bag written by `tdsg collect` and one recorded from the live bridge carry the
same fields, frames and layouts.

Frames: `/odom` header frame `odom`, child `base_link`, twist in `base_link`;
`/goal_pose` frame `map`; `/joint_states` frame `base_link`. Layout dim labels:
`observation` on `/tdsg/observation`, `command` on `/tdsg/command`.
"""

from __future__ import annotations

import importlib
import struct
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

OBSERVATION_LABEL = "observation"  # layout dim label of /tdsg/observation
COMMAND_LABEL = "command"  # layout dim label of /tdsg/command
ODOM_FRAME = "odom"
BASE_FRAME = "base_link"
MAP_FRAME = "map"

Content = dict[str, Any]


@dataclass(frozen=True)
class TopicSpec:
    """One topic of a bag: name, type and the QoS its publisher offers (recorded in metadata.yaml)."""

    name: str  # topic name, e.g. "/odom"
    msgtype: str  # ROS 2 type name, e.g. "nav_msgs/msg/Odometry"
    reliability: str = "reliable"  # "reliable" or "best_effort" (or "system_default", "unknown", ...)
    durability: str = "volatile"  # "volatile" or "transient_local" (or "system_default", "unknown", ...)
    depth: int = 10  # keep-last history depth (0 when read from the graph: discovery does not carry it)
    history: str = "keep_last"  # "keep_last" or "keep_all" (or "unknown" when read from the graph)

    @classmethod
    def from_qos(cls, name: str, msgtype: str, profile: Any) -> TopicSpec:
        """From an rclpy `QoSProfile` (e.g. a publisher's offered profile from the graph).

        Duck-typed (reads `.reliability.name` etc.), so this module needs no rclpy import.
        """

        def policy(value: Any) -> str:
            return getattr(value, "name", str(value)).lower()

        # Kept as reported: DDS discovery carries no history depth, so profiles read from the
        # graph say depth 0 (history often "unknown"), and rosbag2 Jazzy records exactly that.
        return cls(
            name=name,
            msgtype=msgtype,
            reliability=policy(profile.reliability),
            durability=policy(profile.durability),
            depth=int(profile.depth),
            history=policy(profile.history),
        )


# The contract of DESIGN §3 in rclpy-free form; mirrors tdsg_ros/qos.py (a test checks they agree).
TOPICS: dict[str, TopicSpec] = {
    spec.name: spec
    for spec in (
        TopicSpec("/clock", "rosgraph_msgs/msg/Clock"),
        TopicSpec("/tdsg/observation", "std_msgs/msg/Float64MultiArray"),
        TopicSpec("/odom", "nav_msgs/msg/Odometry"),
        TopicSpec("/joint_states", "sensor_msgs/msg/JointState"),
        TopicSpec("/goal_pose", "geometry_msgs/msg/PoseStamped"),
        TopicSpec("/tdsg/goal", "std_msgs/msg/Float64MultiArray", durability="transient_local", depth=1),
        TopicSpec("/tdsg/subgoal", "std_msgs/msg/Float32MultiArray"),
        TopicSpec("/tdsg/command", "std_msgs/msg/Float64MultiArray"),
        TopicSpec(
            "/tdsg/markers", "visualization_msgs/msg/MarkerArray", durability="transient_local", depth=1
        ),
        TopicSpec("/tdsg/episode", "std_msgs/msg/UInt32", durability="transient_local", depth=1),
        TopicSpec("/tdsg/success", "std_msgs/msg/Bool"),
    )
}


# -- builders --------------------------------------------------------------------------------------
def stamp(t_ns: int) -> Content:
    """builtin_interfaces/Time of `t_ns` nanoseconds."""
    t_ns = int(t_ns)
    return {"sec": t_ns // 1_000_000_000, "nanosec": t_ns % 1_000_000_000}


def header(t_ns: int, frame_id: str) -> Content:
    return {"stamp": stamp(t_ns), "frame_id": frame_id}


def clock(t_ns: int) -> Content:
    """rosgraph_msgs/Clock."""
    return {"clock": stamp(t_ns)}


def multi_array(values: np.ndarray, label: str, dtype: type = np.float64) -> Content:
    """std_msgs/Float64MultiArray (or Float32 with dtype=np.float32): one dim named `label`."""
    data = np.ascontiguousarray(values, dtype=dtype).ravel()
    n = int(data.size)
    return {"layout": {"dim": [{"label": label, "size": n, "stride": n}], "data_offset": 0}, "data": data}


def observation(obs: np.ndarray) -> Content:
    """/tdsg/observation: the flat float64 observation."""
    return multi_array(obs, OBSERVATION_LABEL)


def command(action: np.ndarray) -> Content:
    """/tdsg/command: the action, ros2_control forward-command shape."""
    return multi_array(action, COMMAND_LABEL)


def _xyz(v: np.ndarray) -> Content:
    return {"x": float(v[0]), "y": float(v[1]), "z": float(v[2])}


def odometry(
    t_ns: int, position: np.ndarray, quat_xyzw: np.ndarray, linear: np.ndarray, angular: np.ndarray
) -> Content:
    """nav_msgs/Odometry: pose in `odom`, twist in `base_link`, zero covariances."""
    q = quat_xyzw
    return {
        "header": header(t_ns, ODOM_FRAME),
        "child_frame_id": BASE_FRAME,
        "pose": {
            "pose": {
                "position": _xyz(position),
                "orientation": {"x": float(q[0]), "y": float(q[1]), "z": float(q[2]), "w": float(q[3])},
            },
            "covariance": np.zeros(36),
        },
        "twist": {"twist": {"linear": _xyz(linear), "angular": _xyz(angular)}, "covariance": np.zeros(36)},
    }


def joint_states(t_ns: int, names: list[str], positions: np.ndarray, velocities: np.ndarray) -> Content:
    """sensor_msgs/JointState (no efforts)."""
    return {
        "header": header(t_ns, BASE_FRAME),
        "name": list(names),
        "position": np.asarray(positions, dtype=np.float64),
        "velocity": np.asarray(velocities, dtype=np.float64),
        "effort": np.zeros(0),
    }


def goal_pose(t_ns: int, xy: np.ndarray) -> Content:
    """geometry_msgs/PoseStamped in `map` at (x, y, 0), identity orientation (RViz "2D Goal Pose")."""
    return {
        "header": header(t_ns, MAP_FRAME),
        "pose": {
            "position": {"x": float(xy[0]), "y": float(xy[1]), "z": 0.0},
            "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0},
        },
    }


def episode(index: int) -> Content:
    """std_msgs/UInt32: the episode index, published on every reset."""
    return {"data": int(index)}


def success(flag: bool) -> Content:
    """std_msgs/Bool."""
    return {"data": bool(flag)}


def state_messages(env: Any, t_ns: int) -> list[tuple[str, Content]]:
    """Everything the sim bridge publishes about the body after each step, in publishing order.

    `env` is a `tdsg_learning.envs.MazeEnv`. /joint_states only for legged bodies.
    """
    pos, quat = env.body_pose()
    lin, ang = env.body_twist()
    out = [
        ("/clock", clock(t_ns)),
        ("/tdsg/observation", observation(env.observation)),
        ("/odom", odometry(t_ns, pos, quat, lin, ang)),
    ]
    names, jpos, jvel = env.joint_state()
    if names:
        out.append(("/joint_states", joint_states(t_ns, names, jpos, jvel)))
    return out


# -- content -> message objects --------------------------------------------------------------------
def _compile(
    msgtype: str, cls_of: Callable[[str], type], fielddefs: dict, lists: bool, cache: dict
) -> Callable[[Content], Any]:
    """A function content -> message object of `msgtype`, recursing into nested message fields.

    Compiled once per type (the collector builds ~5 messages per step, so per-call
    introspection of the type tree would dominate). `lists`: pass numeric sequences as
    Python lists (rclpy's setters reject numpy float32 items).
    """
    key = (msgtype, id(cls_of), lists)
    if key in cache:
        return cache[key]
    cls = cls_of(msgtype)
    plan: list[tuple[str, int, Callable | None]] = []
    for name, (node, spec) in fielddefs[msgtype][1]:
        if node == 2:  # nested message
            plan.append((name, 1, _compile(spec, cls_of, fielddefs, lists, cache)))
        elif node == 4 and spec[0][0] == 2:  # sequence of messages
            plan.append((name, 2, _compile(spec[0][1], cls_of, fielddefs, lists, cache)))
        elif node == 4 and lists:
            plan.append((name, 3, None))
        else:
            plan.append((name, 0, None))

    def build(content: Content) -> Any:
        kwargs = {}
        try:
            for name, kind, sub in plan:
                value = content[name]
                if kind == 1:
                    value = sub(value)
                elif kind == 2:
                    value = [sub(v) for v in value]
                elif kind == 3 and isinstance(value, np.ndarray):
                    value = value.tolist()
                kwargs[name] = value
        except KeyError as exc:
            raise KeyError(f"{msgtype}: content has no field {exc.args[0]!r}") from None
        return cls(**kwargs)

    cache[key] = build
    return build


_CACHE: dict = {}


def to_rosbags(typestore: Any, msgtype: str, content: Content) -> Any:
    """A rosbags message object of `msgtype` (from a rosbags typestore) with this content."""
    cls_of = typestore.types.__getitem__
    key = (msgtype, id(typestore))
    build = _CACHE.get(key)
    if build is None:
        build = _CACHE[key] = _compile(msgtype, cls_of, typestore.fielddefs, False, {})
    return build(content)


_JAZZY_FIELDDEFS: dict | None = None


def rclpy_class(msgtype: str) -> type:
    """The generated rclpy message class of 'pkg/msg/Name'."""
    pkg, _, name = msgtype.split("/")
    return getattr(importlib.import_module(f"{pkg}.msg"), name)


def to_rclpy(msgtype: str, content: Content) -> Any:
    """An rclpy message of `msgtype` with this content (needs the ROS message packages)."""
    global _JAZZY_FIELDDEFS
    key = (msgtype, "rclpy")
    build = _CACHE.get(key)
    if build is None:
        if _JAZZY_FIELDDEFS is None:
            from rosbags.typesys import Stores, get_typestore

            _JAZZY_FIELDDEFS = get_typestore(Stores.ROS2_JAZZY).fielddefs
        build = _CACHE[key] = _compile(msgtype, rclpy_class, _JAZZY_FIELDDEFS, True, {})
    return build(content)


# -- fast CDR encoding of the fixed tdsg types -----------------------------------------------------
# The collector writes ~5 messages per simulated step; building rosbags objects and running its
# generic serializer costs more than the simulation. These encoders write the same bytes
# (little-endian XCDR1, as rmw and rosbags do; test_bag_writer checks them byte for byte).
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
