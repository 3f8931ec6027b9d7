"""numpy <-> ROS message conversion for the tdsg topics, with the validation the nodes rely on.

Decoders never raise on bad content: they return a `Decoded` with `value=None`
and a reason the node can log, because a node must keep running on a bad
message (a zero command is published instead where one is due).
"""

from __future__ import annotations

import array
from dataclasses import dataclass

import numpy as np
from std_msgs.msg import Float32MultiArray, Float64MultiArray, MultiArrayDimension, UInt32MultiArray

from tdsg_ros import topics as T

OBSERVATION_LABEL = T.label_of(T.OBSERVATION.name)  # layout dim labels, from the topic table
GOAL_LABEL = T.label_of(T.GOAL.name)
SUBGOAL_LABEL = T.label_of(T.SUBGOAL.name)
COMMAND_LABEL = T.label_of(T.COMMAND.name)
EPISODE_END_LABEL = T.label_of(T.EPISODE_END.name)


@dataclass(frozen=True)
class Decoded:
    """The result of decoding one message: `value` is None when the message was rejected."""

    value: np.ndarray | None  # float64 vector, or None on error
    error: str = ""  # why the message was rejected, for a log line


def _layout(msg: Float64MultiArray | Float32MultiArray, label: str, n: int) -> None:
    dim = MultiArrayDimension()
    dim.label = label
    dim.size = n
    dim.stride = n
    msg.layout.dim = [dim]
    msg.layout.data_offset = 0


def _to_array(cls: type, typecode: str, dtype: type, values: np.ndarray, label: str):
    vec = np.ascontiguousarray(values, dtype=dtype).ravel()
    msg = cls()
    _layout(msg, label, vec.size)
    msg.data = array.array(typecode, vec.tobytes())
    return msg


def to_float64_array(values: np.ndarray, label: str) -> Float64MultiArray:
    """A 1-D float64 vector as Float64MultiArray with one layout dim named `label`."""
    return _to_array(Float64MultiArray, "d", np.float64, values, label)


def to_float32_array(values: np.ndarray, label: str) -> Float32MultiArray:
    """A 1-D vector as Float32MultiArray (the subgoal direction) with one layout dim named `label`."""
    return _to_array(Float32MultiArray, "f", np.float32, values, label)


def to_uint32_array(values: np.ndarray, label: str) -> UInt32MultiArray:
    """A 1-D vector of non-negative integers as UInt32MultiArray (/tdsg/episode_end)."""
    return _to_array(UInt32MultiArray, "I", np.uint32, values, label)


def from_array(msg: Float64MultiArray | Float32MultiArray, expected_len: int, what: str) -> Decoded:
    """Decode a multi-array into a float64 vector of `expected_len` finite values, or say why not."""
    data = msg.data
    dtype = np.float32 if isinstance(data, array.array) and data.typecode == "f" else np.float64
    if isinstance(data, array.array):
        vec = np.frombuffer(data, dtype=dtype).astype(np.float64)
    else:
        vec = np.asarray(data, dtype=np.float64)
    if vec.size != expected_len:
        return Decoded(None, f"{what} has {vec.size} values, expected {expected_len}")
    if not np.all(np.isfinite(vec)):
        return Decoded(None, f"{what} contains NaN or Inf: {np.array2string(vec, precision=3)}")
    return Decoded(vec)


def pose_xy(pose_msg) -> Decoded:
    """The (x, y) of a geometry_msgs/PoseStamped, rejecting NaN/Inf."""
    p = pose_msg.pose.position
    xy = np.array([p.x, p.y], dtype=np.float64)
    if not np.all(np.isfinite(xy)):
        return Decoded(None, f"goal pose position is not finite: ({p.x}, {p.y})")
    return Decoded(xy)


def goal_xy_in_odom(pose_msg, frames, odom_in_map: tuple[float, float]) -> Decoded:
    """The (x, y) of a goal PoseStamped in the sim's `odom` frame (where observations live).

    A pose in `map` (or with an empty frame_id, as tools that know only one frame send it) is
    shifted by the map -> odom translation; a pose already in `odom` is taken as is; any other
    frame is rejected (there is no TF listener here to transform it)."""
    dec = pose_xy(pose_msg)
    if dec.value is None:
        return dec
    frame = pose_msg.header.frame_id.lstrip("/")
    if frame in ("", frames.map):
        return Decoded(dec.value - np.asarray(odom_in_map, dtype=np.float64))
    if frame == frames.odom:
        return dec
    return Decoded(None, f"goal pose in frame {frame!r}: expected {frames.map!r} or {frames.odom!r}")
