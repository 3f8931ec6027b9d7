"""QoS profiles of every tdsg topic (DESIGN §3), in one place.

Nodes, the recorder and the tests all take their profiles from here, so a
change of contract is one edit. Depths follow the table: depth 10 where the
table says so; other keep-last depths are chosen so that a lockstep loop
(one message in flight per topic) can never drop a sample.
"""

from __future__ import annotations

from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy


def _reliable(depth: int, latched: bool = False) -> QoSProfile:
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST,
        depth=depth,
        reliability=ReliabilityPolicy.RELIABLE,
        durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE,
    )


CLOCK = _reliable(10)
OBSERVATION = _reliable(10)
ODOM = _reliable(10)
JOINT_STATES = _reliable(10)
# Volatile on purpose: a goal clicked in RViz before a node started must not steer it later.
GOAL_POSE = _reliable(10)
SUBGOAL = _reliable(10)
COMMAND = _reliable(10)
# Latched so RViz opened late still shows the anchors and the last subgoal. The planner has two
# writers on this topic (anchors once, subgoal each step), each keeping its last message; a
# subscriber needs depth >= 2 to receive both histories when it joins (MARKERS_SUBSCRIBER).
MARKERS = _reliable(1, latched=True)
MARKERS_SUBSCRIBER = _reliable(10, latched=True)
# Latched so a late subscriber (recorder, evaluator) learns the current episode index.
EPISODE = _reliable(1, latched=True)
SUCCESS = _reliable(10)
# Not in the DESIGN table: the full goal observation of the current episode, from the sim
# bridge to the planner. Latched, so a planner started after the reset still gets its goal.
GOAL = _reliable(1, latched=True)

# Default topic names (every one is remappable with --ros-args -r).
TOPICS: dict[str, tuple[str, QoSProfile]] = {
    "/clock": ("rosgraph_msgs/msg/Clock", CLOCK),
    "/tdsg/observation": ("std_msgs/msg/Float64MultiArray", OBSERVATION),
    "/odom": ("nav_msgs/msg/Odometry", ODOM),
    "/joint_states": ("sensor_msgs/msg/JointState", JOINT_STATES),
    "/goal_pose": ("geometry_msgs/msg/PoseStamped", GOAL_POSE),
    "/tdsg/goal": ("std_msgs/msg/Float64MultiArray", GOAL),
    "/tdsg/subgoal": ("std_msgs/msg/Float32MultiArray", SUBGOAL),
    "/tdsg/command": ("std_msgs/msg/Float64MultiArray", COMMAND),
    "/tdsg/markers": ("visualization_msgs/msg/MarkerArray", MARKERS),
    "/tdsg/episode": ("std_msgs/msg/UInt32", EPISODE),
    "/tdsg/success": ("std_msgs/msg/Bool", SUCCESS),
}


def profile_for(topic: str) -> QoSProfile:
    """The contract profile of a default topic name; reliable depth 10 for any other topic."""
    entry = TOPICS.get(topic)
    return entry[1] if entry else _reliable(10)
