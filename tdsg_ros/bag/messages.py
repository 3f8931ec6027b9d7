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
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from tdsg_ros import topics as T

# Re-exported: the fast CDR encoders of these contents (tdsg_ros.bag.cdr).
from tdsg_ros.bag.cdr import encode_cdr, encode_cdr_generic, has_fast_encoder
from tdsg_ros.topics import TopicSpec

OBSERVATION_LABEL = T.label_of(T.OBSERVATION.name)  # layout dim label of /tdsg/observation
COMMAND_LABEL = T.label_of(T.COMMAND.name)  # layout dim label of /tdsg/command
ODOM_FRAME = "odom"
BASE_FRAME = "base_link"
MAP_FRAME = "map"

Content = dict[str, Any]

# The contract of DESIGN §3 as bag specs, from the one table (tdsg_ros.topics).
TOPICS: dict[str, TopicSpec] = {t.name: t.spec for t in T.TABLE}


@dataclass(frozen=True)
class Frames:
    """The TF frame names of one robot: `map` -> `odom` -> `base_link`, with an optional prefix.

    Two robots on one /tf need distinct frames (`robot1/odom`, ...), as with `frame_prefix`
    in robot_state_publisher; the default is the plain REP 105 names.
    """

    prefix: str = ""  # e.g. "robot1/"

    @property
    def map(self) -> str:
        return self.prefix + MAP_FRAME

    @property
    def odom(self) -> str:
        return self.prefix + ODOM_FRAME

    @property
    def base(self) -> str:
        return self.prefix + BASE_FRAME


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


def twist(linear: np.ndarray, angular: np.ndarray | None = None) -> Content:
    """geometry_msgs/Twist (/cmd_vel): linear and angular velocity (m/s, rad/s) of the base."""
    return {"linear": _xyz(linear), "angular": _xyz(np.zeros(3) if angular is None else angular)}


def _xyz(v: np.ndarray) -> Content:
    return {"x": float(v[0]), "y": float(v[1]), "z": float(v[2])}


def odometry(
    t_ns: int,
    position: np.ndarray,
    quat_xyzw: np.ndarray,
    linear: np.ndarray,
    angular: np.ndarray,
    frames: Frames | None = None,
) -> Content:
    """nav_msgs/Odometry: pose in `odom`, twist in `base_link`, zero covariances."""
    q = quat_xyzw
    f = frames or Frames()
    return {
        "header": header(t_ns, f.odom),
        "child_frame_id": f.base,
        "pose": {
            "pose": {
                "position": _xyz(position),
                "orientation": {"x": float(q[0]), "y": float(q[1]), "z": float(q[2]), "w": float(q[3])},
            },
            "covariance": np.zeros(36),
        },
        "twist": {"twist": {"linear": _xyz(linear), "angular": _xyz(angular)}, "covariance": np.zeros(36)},
    }


def joint_states(
    t_ns: int, names: list[str], positions: np.ndarray, velocities: np.ndarray, frame: str = BASE_FRAME
) -> Content:
    """sensor_msgs/JointState (no efforts)."""
    return {
        "header": header(t_ns, frame),
        "name": list(names),
        "position": np.asarray(positions, dtype=np.float64),
        "velocity": np.asarray(velocities, dtype=np.float64),
        "effort": np.zeros(0),
    }


def transform(t_ns: int, parent: str, child: str, xyz: np.ndarray, quat_xyzw: np.ndarray) -> Content:
    """geometry_msgs/TransformStamped: `child`'s pose in `parent`."""
    q = quat_xyzw
    return {
        "header": header(t_ns, parent),
        "child_frame_id": child,
        "transform": {
            "translation": _xyz(xyz),
            "rotation": {"x": float(q[0]), "y": float(q[1]), "z": float(q[2]), "w": float(q[3])},
        },
    }


def tf_message(transforms: list[Content]) -> Content:
    """tf2_msgs/TFMessage (/tf, /tf_static)."""
    return {"transforms": list(transforms)}


def occupancy_grid(maze: Any, t_ns: int, frame: str = MAP_FRAME) -> Content:
    """nav_msgs/OccupancyGrid of a `MazeGeometry`: one grid cell per maze cell, 100 = wall, 0 = free.

    Grid row 0 is the bottom row (smallest y, at `info.origin`), so grid row i is maze row
    rows-1-i (maze row 0 is the top). The origin is the maze's lower-left corner in `map`.
    """
    free = np.asarray(maze.free_mask, dtype=bool)[::-1]
    ox, oy = maze.map_origin
    return {
        "header": header(t_ns, frame),
        "info": {
            "map_load_time": stamp(t_ns),
            "resolution": float(maze.scale),
            "width": int(free.shape[1]),
            "height": int(free.shape[0]),
            "origin": {
                "position": {"x": float(ox), "y": float(oy), "z": 0.0},
                "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0},
            },
        },
        "data": np.where(free, 0, 100).astype(np.int8).ravel(),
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


def image(t_ns: int, frame: str, rgb: np.ndarray) -> Content:
    """sensor_msgs/Image, rgb8, of a uint8 [height, width, 3] frame (rows top to bottom)."""
    rgb = np.ascontiguousarray(rgb, dtype=np.uint8)
    h, w = int(rgb.shape[0]), int(rgb.shape[1])
    return {"header": header(t_ns, frame), "height": h, "width": w, "encoding": "rgb8",
            "is_bigendian": 0, "step": 3 * w, "data": rgb.reshape(-1)}  # fmt: skip


def camera_info(t_ns: int, frame: str, width: int, height: int, intrinsics: tuple) -> Content:
    """sensor_msgs/CameraInfo of an ideal pinhole (no distortion) with `intrinsics` (fx, fy, cx, cy)."""
    fx, fy, cx, cy = (float(v) for v in intrinsics)
    return {
        "header": header(t_ns, frame), "height": int(height), "width": int(width),
        "distortion_model": "plumb_bob", "d": np.zeros(5),
        "k": np.array([fx, 0, cx, 0, fy, cy, 0, 0, 1], dtype=np.float64),
        "r": np.eye(3).ravel(),
        "p": np.array([fx, 0, cx, 0, 0, fy, cy, 0, 0, 0, 1, 0], dtype=np.float64),
        "binning_x": 0, "binning_y": 0,
        "roi": {"x_offset": 0, "y_offset": 0, "height": 0, "width": 0, "do_rectify": False},
    }  # fmt: skip


def state_messages(env: Any, t_ns: int, frames: Frames | None = None) -> list[tuple[str, Content]]:
    """Everything the sim bridge publishes about the body after each step, in publishing order.

    `env` is a `tdsg_learning.envs.MazeEnv`. /joint_states only for legged bodies. (/tf carries the
    same pose as /odom; the bridge builds it itself, on its fast path.)
    """
    pos, quat = env.body_pose()
    lin, ang = env.body_twist()
    out = [
        (T.CLOCK.name, clock(t_ns)),
        (T.OBSERVATION.name, observation(env.observation)),
        (T.ODOM.name, odometry(t_ns, pos, quat, lin, ang, frames)),
    ]
    names, jpos, jvel = env.joint_state()
    if names:
        out.append((T.JOINT_STATES.name, joint_states(t_ns, names, jpos, jvel, (frames or Frames()).base)))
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


__all__ = [
    "TOPICS", "Content", "Frames", "TopicSpec", "camera_info", "clock", "command", "encode_cdr",
    "encode_cdr_generic", "episode", "goal_pose", "has_fast_encoder", "image", "joint_states", "multi_array",
    "observation", "occupancy_grid", "odometry", "rclpy_class", "state_messages", "success", "tf_message",
    "to_rclpy", "to_rosbags", "transform", "twist",
]  # fmt: skip
