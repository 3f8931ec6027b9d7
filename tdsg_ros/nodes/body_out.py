"""The sim bridge's per-step body messages: /clock, /odom, /joint_states, filled in place.

Every step the bridge publishes the body's state. Building an Odometry afresh through the generic
content -> message path (`bag.messages.to_rclpy`) costs ~120 µs on the 2-core VM, more than the
physics step itself. So each message here is built once and only its changing fields are set per
step. The content is that of `bag.messages.state_messages`, the collector's bag content; a test
checks that the two agree field by field.

A message that no subscription listens to is neither filled nor published: rclpy converts and
serialises a message even with no subscriber, and a headless loop (no recorder, no RViz, no node
on sim time) would pay for three messages that nobody reads. A subscriber that appears later is
counted on the next step, just as it would miss the messages published before it was discovered.
"""

from __future__ import annotations

import array
from typing import Any

import numpy as np
from nav_msgs.msg import Odometry
from rclpy.node import Node
from rclpy.publisher import Publisher
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState

from tdsg_ros import topics as T
from tdsg_ros.bag import messages
from tdsg_ros.nodes.common import publisher

NS_PER_S = 1_000_000_000
_ZERO3 = np.zeros(3)
IDENTITY = np.array([0.0, 0.0, 0.0, 1.0])  # quaternion x y z w


def listened(pub: Publisher) -> bool:
    """Does any matched subscription read this publisher? (~2 µs: rcl's cached match count.)"""
    return pub.get_subscription_count() > 0


def set_stamp(stamp: Any, t_ns: int) -> None:
    stamp.sec, stamp.nanosec = divmod(int(t_ns), NS_PER_S)


def set_xyz(v: Any, xyz: np.ndarray) -> None:
    v.x, v.y, v.z = float(xyz[0]), float(xyz[1]), float(xyz[2])


def set_quat(q: Any, xyzw: np.ndarray) -> None:
    q.x, q.y, q.z, q.w = float(xyzw[0]), float(xyzw[1]), float(xyzw[2]), float(xyzw[3])


class BodyPublisher:
    """/clock, /odom and (legged bodies) /joint_states of one env, from reused messages."""

    def __init__(self, node: Node, env: Any, frames: messages.Frames) -> None:
        self.pub_clock = publisher(node, Clock, T.CLOCK)
        self.pub_odom = publisher(node, Odometry, T.ODOM)
        names = env.joint_state()[0]
        self.pub_joints = publisher(node, JointState, T.JOINT_STATES) if names else None
        self._clock = Clock()
        odom = messages.odometry(0, _ZERO3, IDENTITY, _ZERO3, _ZERO3, frames)
        self._odom = messages.to_rclpy(T.ODOM.msgtype, odom)
        self._joints = None
        if names:
            n = len(names)
            joints = messages.joint_states(0, names, np.zeros(n), np.zeros(n), frames.base)
            self._joints = messages.to_rclpy(T.JOINT_STATES.msgtype, joints)

    def publish_clock(self, t_ns: int) -> None:
        if listened(self.pub_clock):
            set_stamp(self._clock.clock, t_ns)
            self.pub_clock.publish(self._clock)

    def publish_body(self, env: Any, t_ns: int) -> None:
        """/odom (pose in odom, twist in base_link) and /joint_states at `t_ns`."""
        if listened(self.pub_odom):
            pos, quat = env.body_pose()
            lin, ang = env.body_twist()
            m = self._odom
            set_stamp(m.header.stamp, t_ns)
            pose = m.pose.pose
            set_xyz(pose.position, pos)
            set_quat(pose.orientation, quat)
            set_xyz(m.twist.twist.linear, lin)
            set_xyz(m.twist.twist.angular, ang)
            self.pub_odom.publish(m)
        if self.pub_joints is not None and listened(self.pub_joints):
            _, jpos, jvel = env.joint_state()
            j = self._joints
            set_stamp(j.header.stamp, t_ns)
            j.position = array.array("d", np.ascontiguousarray(jpos, dtype=np.float64).tobytes())
            j.velocity = array.array("d", np.ascontiguousarray(jvel, dtype=np.float64).tobytes())
            self.pub_joints.publish(j)
