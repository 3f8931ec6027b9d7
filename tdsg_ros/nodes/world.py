"""What RViz needs of the sim world: /map (latched), /tf_static map -> odom, /tf odom -> base_link.

The sim bridge owns one `WorldPublisher`. /map and /tf_static are published once (neither changes
while the node runs); /tf after every state, from one reused message (it runs every step), and
only while a subscription listens (`body_out.listened`).
Without `tf2_msgs` (not among the ROS wheels; `make setup` builds it, tools/tf2_msgs/build.py)
there is no /tf and /tf_static, with one warning, and the bridge runs on.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from nav_msgs.msg import OccupancyGrid
from rclpy.node import Node

from tdsg_ros import topics as T
from tdsg_ros.bag import messages
from tdsg_ros.nodes.body_out import IDENTITY, listened, set_quat, set_stamp, set_xyz
from tdsg_ros.nodes.common import publisher


class WorldPublisher:
    """/map, /tf_static and /tf of one body in one maze, with the frames of `frames`."""

    def __init__(self, node: Node, frames: messages.Frames) -> None:
        self.node = node
        self.frames = frames
        self.pub_map = publisher(node, OccupancyGrid, T.MAP)
        self.pub_tf = self.pub_tf_static = self._tf = None
        try:
            from tf2_msgs.msg import TFMessage
        except ImportError:
            node.get_logger().warn(
                "tf2_msgs is not installed (`make setup` builds it with tools/tf2_msgs/build.py): "
                "no /tf and /tf_static"
            )
            return
        body = messages.transform(0, frames.odom, frames.base, np.zeros(3), IDENTITY)
        self._tf = messages.to_rclpy(T.TF.msgtype, messages.tf_message([body]))
        self.pub_tf = publisher(node, TFMessage, T.TF)
        self.pub_tf_static = publisher(node, TFMessage, T.TF_STATIC)

    def publish_static(self, maze, t_ns: int) -> None:
        """The maze as an OccupancyGrid in `map` and the map -> odom transform (`maze.odom_in_map`)."""
        grid = messages.occupancy_grid(maze, t_ns, self.frames.map)
        self.pub_map.publish(messages.to_rclpy(T.MAP.msgtype, grid))
        if self.pub_tf_static is not None:
            x, y = maze.odom_in_map
            f = self.frames
            static = messages.transform(t_ns, f.map, f.odom, np.array([x, y, 0.0]), IDENTITY)
            self.pub_tf_static.publish(messages.to_rclpy(T.TF_STATIC.msgtype, messages.tf_message([static])))

    def publish_tf(self, t_ns: int, env: Any) -> None:
        """odom -> base_link at `t_ns`: the body pose /odom carries (`env.body_pose()`), when listened to."""
        if self.pub_tf is None or not listened(self.pub_tf):
            return
        position, quat_xyzw = env.body_pose()
        tr = self._tf.transforms[0]
        set_stamp(tr.header.stamp, t_ns)
        set_xyz(tr.transform.translation, position)
        set_quat(tr.transform.rotation, quat_xyzw)
        self.pub_tf.publish(self._tf)
