"""rclpy QoS profiles of every tdsg topic, derived from the one table in `tdsg_ros.topics`.

Nodes, the recorder and the tests take their profiles from here; the contract itself
(reliability, durability, depth per topic) lives in the table, so a change is one edit.
The one profile that is not a publisher's: `MARKERS_SUBSCRIBER` (see below).
"""

from __future__ import annotations

from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from tdsg_ros import topics as T


def profile(topic: T.Topic) -> QoSProfile:
    """The QoS profile a row of the table prescribes (keep-last history)."""
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST,
        depth=topic.depth,
        reliability=ReliabilityPolicy[topic.reliability.upper()],
        durability=DurabilityPolicy[topic.durability.upper()],
    )


CLOCK = profile(T.CLOCK)
OBSERVATION = profile(T.OBSERVATION)
ODOM = profile(T.ODOM)
JOINT_STATES = profile(T.JOINT_STATES)
GOAL_POSE = profile(T.GOAL_POSE)
GOAL = profile(T.GOAL)
SUBGOAL = profile(T.SUBGOAL)
COMMAND = profile(T.COMMAND)
CMD_VEL = profile(T.CMD_VEL)
MARKERS = profile(T.MARKERS)
EPISODE = profile(T.EPISODE)
SUCCESS = profile(T.SUCCESS)
EPISODE_END = profile(T.EPISODE_END)
MAP = profile(T.MAP)
TF = profile(T.TF)
TF_STATIC = profile(T.TF_STATIC)
# The planner has two latched writers on /tdsg/markers (anchors once, the subgoal each step), each
# keeping its last message: a subscriber needs depth >= 2 to receive both histories when it joins.
MARKERS_SUBSCRIBER = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=10,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.TRANSIENT_LOCAL,
)

# Default topic names (in the root namespace) -> (type, profile); every one is remappable.
TOPICS: dict[str, tuple[str, QoSProfile]] = {t.name: (t.msgtype, profile(t)) for t in T.TABLE}
_DEFAULT = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=10,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.VOLATILE,
)


def profile_for(topic: str) -> QoSProfile:
    """The contract profile of a default topic name; reliable depth 10 for any other topic."""
    entry = TOPICS.get(topic)
    return entry[1] if entry else _DEFAULT
