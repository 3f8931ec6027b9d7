"""The sim bridge's camera on the graph: parameters, and camera/image_raw + camera/camera_info.

ROS glue only: the frames come from `tdsg_learning.envs.camera.Camera`. Off unless the bridge's
`camera` parameter is true, so a bridge without it renders nothing and pays nothing. Lockstep
publishes one frame per state; realtime at most `camera_rate_hz` frames per second of sim time
(0: every step). Frames are in `base_link` for the follow view (the camera rides above the body)
and in `odom` for the fixed overview.
"""

from __future__ import annotations

from typing import Any

from rclpy.node import Node
from sensor_msgs.msg import CameraInfo, Image

from tdsg_ros import topics as T
from tdsg_ros.bag import messages
from tdsg_ros.nodes.common import StartupError, declare, publisher, require


class CameraPublisher:
    """Renders the env after each step and publishes the frame and its intrinsics."""

    def __init__(self, node: Node, env: Any, frames: messages.Frames, realtime: bool) -> None:
        from tdsg_learning.envs.camera import Camera, CameraConfig

        name = node.get_name()
        view = declare(node, "camera_view", "follow", "camera: follow (top-down on the body) or overview",
                       read_only=True)  # fmt: skip
        width = declare(node, "camera_width", 64, "camera: image width, pixels", read_only=True)
        height = declare(node, "camera_height", 64, "camera: image height, pixels", read_only=True)
        cells = declare(node, "camera_follow_cells", 3.0, "camera: maze cells across the follow view",
                        read_only=True)  # fmt: skip
        rate = float(declare(node, "camera_rate_hz", 0.0, "camera, realtime mode: frames per second "
                             "(0: every step)", read_only=True))  # fmt: skip
        require(name, "camera_rate_hz", rate, 0 <= rate < float("inf"), "a finite rate >= 0 (0: every step)")
        try:
            cfg = CameraConfig(width=width, height=height, view=str(view), follow_cells=float(cells))
            self.camera = Camera(env, cfg.check())
        except (ValueError, RuntimeError) as exc:
            raise StartupError(f"{name}: parameter 'camera': {exc}") from None
        self.period_ns = int(1e9 / rate) if (realtime and rate > 0) else 0
        self._last_ns: int | None = None
        self.frame = frames.base if cfg.view == "follow" else frames.odom
        self.pub_image = publisher(node, Image, T.CAMERA_IMAGE)
        self.pub_info = publisher(node, CameraInfo, T.CAMERA_INFO)
        info = messages.camera_info(0, self.frame, cfg.width, cfg.height, self.camera.intrinsics())
        self._info = messages.to_rclpy(T.CAMERA_INFO.msgtype, info)
        self._image = Image(height=cfg.height, width=cfg.width, encoding="rgb8", is_bigendian=0,
                            step=3 * cfg.width)  # fmt: skip
        self._image.header.frame_id = self.frame

    def publish(self, t_ns: int) -> None:
        """The frame of the env's state at sim time `t_ns` (skipped in realtime above the rate)."""
        if self.period_ns and self._last_ns is not None and t_ns - self._last_ns < self.period_ns:
            return
        self._last_ns = t_ns
        rgb = self.camera.render()
        stamp = self._image.header.stamp
        stamp.sec, stamp.nanosec = t_ns // 1_000_000_000, t_ns % 1_000_000_000
        self._image.data = rgb.tobytes()  # bytes: rclpy copies it at C speed (a list is ~100x slower)
        self._info.header.stamp = stamp
        self.pub_info.publish(self._info)
        self.pub_image.publish(self._image)


def maybe_camera(node: Node, env: Any, frames: messages.Frames, realtime: bool) -> CameraPublisher | None:
    """The bridge's camera when its `camera` parameter is true, else None (and no camera_* parameter)."""
    on = declare(node, "camera", False, "publish camera/image_raw and camera/camera_info (rgb8 frames)",
                 read_only=True)  # fmt: skip
    if not isinstance(on, bool):
        raise StartupError(f"{node.get_name()}: parameter 'camera' = {on!r}: expected true or false")
    return CameraPublisher(node, env, frames, realtime) if on else None
