"""Camera frames into a camera run's nodes (issue 32 item 5): camera/image_raw -> checked frames, and the
planner's goal frames.

ROS glue only. A run trained with an image `encoder` (`Policy.image_shape` set) acts on the frame of
each state beside its observation; this module decodes sensor_msgs/Image (rgb8 as the sim bridge
sends it, or bgr8), checks it against the run's [H, W, 3] and pairs it with an observation:

- lockstep (`sync`): the bridge publishes one frame per state, before the state's observation, so the
  k-th frame belongs to the k-th observation. A command whose frame has not arrived yet waits for it
  (`defer`) up to `timeout` seconds of wall time (`expire`), then gets a zero command;
- real time: the latest frame, if it is younger than `timeout`.

A frame of another size or encoding is logged (throttled, naming what was expected) and its
observation gets a zero command: `frame` answers (True, None) for it. The node never raises on one.

`GoalFrames`: the planner renders a camera run's goal frame with the body standing at the goal (the
visual envs' 64x64 follow view), once per goal. Its camera is made by a timer right after activation,
on the executor's thread: an EGL context is current in one thread only, and making one takes ~1 s.
"""

from __future__ import annotations

import collections
import time
from collections.abc import Callable
from typing import Any

import numpy as np
from rclpy.node import Node
from sensor_msgs.msg import Image

from tdsg_ros import topics as T
from tdsg_ros.nodes import qos

WARN_PERIOD_S = 2.0
SYNC_HELP = "camera runs: pair the k-th camera frame with the k-th observation (lockstep); false: the latest"
TIMEOUT_HELP = "camera runs: seconds (wall time) an observation waits for its frame, then a zero answer"
ENCODINGS = ("rgb8", "bgr8")  # 3 channels, 8 bits: what a camera run reads (bgr8 reordered to rgb)
KEEP = 100  # lockstep frames kept for observations that have not come yet (bounded)


def decode_image(msg: Image, shape: tuple[int, ...]) -> tuple[np.ndarray | None, str]:
    """(uint8 [H, W, 3] rgb frame, "") or (None, why) for a frame the run cannot read."""
    h, w = int(msg.height), int(msg.width)
    if msg.encoding not in ENCODINGS:
        return None, f"encoding {msg.encoding!r} (expected {' or '.join(ENCODINGS)})"
    if (h, w, 3) != tuple(shape):
        return None, f"{h}x{w} frame (the run was trained on {shape[0]}x{shape[1]})"
    step = int(msg.step)
    data = np.frombuffer(bytes(msg.data), dtype=np.uint8)
    if step < 3 * w or data.size < step * h:
        return None, f"{data.size} bytes with step {step} for a {h}x{w} {msg.encoding} frame"
    frame = data[: step * h].reshape(h, step)[:, : 3 * w].reshape(h, w, 3)
    return np.ascontiguousarray(frame[:, :, ::-1] if msg.encoding == "bgr8" else frame), ""


class CameraInput:
    """The camera subscription of a camera run's node and the frame each observation is paired with."""

    def __init__(self, node: Node, shape: tuple[int, ...], sync: bool, timeout: float) -> None:
        self.node = node
        self.shape = tuple(int(v) for v in shape)
        self.sync = sync
        self.timeout = timeout
        self.bad_frames = 0
        self.reset()

    def reset(self) -> None:
        """Start pairing afresh (on activation)."""
        self._seen = 0  # lockstep: frames received
        self._observed = 0  # observations paired (`observe`)
        self._frames: dict[int, np.ndarray | None] = {}  # lockstep: frame k (None: a bad one)
        self._waiting: collections.OrderedDict[int, tuple[Callable[[np.ndarray | None], None], float]] = (
            collections.OrderedDict()
        )
        self._latest: np.ndarray | None = None  # real time
        self._latest_t = -np.inf

    def subscribe(self):
        """The camera/image_raw subscription (create it before the observation's: when a frame and
        its observation are both waiting, the executor takes the frame first)."""
        return self.node.create_subscription(Image, T.CAMERA_IMAGE.node_name, self._on_image,
                                             qos.profile(T.CAMERA_IMAGE))  # fmt: skip

    def inputs(self) -> list:
        """Start afresh; the subscription and the timer that expires waiting observations (activation)."""
        self.reset()
        return [self.subscribe(), self.node.create_timer(0.05, self.expire)]

    def observe(self, done: Callable[[np.ndarray | None], None]) -> None:
        """The next observation: done(its frame) now or when the frame comes (None: bad / timed out)."""
        k = self._observed
        self._observed += 1
        arrived, frame = self.frame(k if self.sync else None)
        if arrived:
            done(frame)
        else:
            self.defer(k, done)

    def _on_image(self, msg: Image) -> None:
        frame, why = decode_image(msg, self.shape)
        if frame is None:
            self.bad_frames += 1
            self.node.get_logger().warn(f"{T.CAMERA_IMAGE.name}: {why}: zero command",
                                        throttle_duration_sec=WARN_PERIOD_S)  # fmt: skip
        if not self.sync:
            self._latest, self._latest_t = frame, time.monotonic()
            return
        k = self._seen
        self._seen += 1
        if k in self._waiting:
            done, _ = self._waiting.pop(k)
            done(frame)
        else:
            self._frames[k] = frame
            for old in [i for i in self._frames if i < k - KEEP]:
                del self._frames[old]

    def frame(self, k: int | None) -> tuple[bool, np.ndarray | None]:
        """(arrived, frame) for observation k (lockstep) or the latest fresh frame (k None, real time).
        (True, None): the frame was bad or (real time) stale or missing: a zero command."""
        if not self.sync or k is None:
            fresh = time.monotonic() - self._latest_t <= self.timeout
            if not fresh:
                why = f"no {T.CAMERA_IMAGE.name} frame within {self.timeout}s: zero command"
                self.node.get_logger().warn(why, throttle_duration_sec=WARN_PERIOD_S)
            return True, self._latest if fresh else None
        if k in self._frames:
            return True, self._frames.pop(k)
        return k < self._seen - KEEP, None  # a frame dropped long ago counts as arrived (bad)

    def defer(self, k: int, done: Callable[[np.ndarray | None], None]) -> None:
        """Call done(frame k) when frame k arrives, or done(None) from `expire` after `timeout`."""
        self._waiting[k] = (done, time.monotonic())

    def expire(self) -> None:
        """Commands that waited longer than `timeout` for their frame: done(None) (a zero command)."""
        now = time.monotonic()
        while self._waiting:
            k, (done, t) = next(iter(self._waiting.items()))
            if now - t <= self.timeout:
                break
            del self._waiting[k]
            why = f"no {T.CAMERA_IMAGE.name} frame for observation {k} within {self.timeout}s: zero command"
            self.node.get_logger().warn(why, throttle_duration_sec=WARN_PERIOD_S)
            done(None)


class GoalFrames:
    """A camera run's goal frames on the planner's env (module docstring), cached per goal."""

    def __init__(self, env: Any) -> None:
        self.env = env
        self.camera: Any = None
        self._key: bytes | None = None
        self._frame: np.ndarray | None = None

    def start(self, node: Node) -> Any:
        """A one-shot timer that makes the camera on the node's executor thread (for `_inputs`)."""
        def make() -> None:
            timer.cancel()
            self.make()

        timer = node.create_timer(0.001, make)
        return timer

    def make(self) -> None:
        from tdsg_learning.envs.camera import Camera

        self.camera = self.camera or Camera(self.env)  # the visual envs' 64x64 follow view

    def frame(self, goal: np.ndarray) -> np.ndarray:
        """The frame of the body standing at goal's x, y."""
        key = np.asarray(goal, dtype=np.float64).tobytes()
        if self._frame is None or key != self._key:
            self.make()  # a no-op once the timer ran
            self.env.set_goal_xy(np.asarray(goal)[:2])
            self._key, self._frame = key, self.camera.render_goal()
        return self._frame
