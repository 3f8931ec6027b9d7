"""The one table of every tdsg topic (DESIGN §3): name, type, QoS, layout label, who records it.

rclpy-free on purpose: the bag tools (`tdsg_ros.bag`), the CLI and the tests read it
without a ROS graph; `tdsg_ros.nodes.qos` turns each row into an rclpy `QoSProfile`.

Names: `Topic.name` is the name in the root namespace (what a bag recorded without a
namespace contains, e.g. `/tdsg/observation`). Nodes create their endpoints with
`Topic.node_name`, which is relative (`tdsg/observation`) so `--ros-args -r __ns:=/robot1`
moves a node's whole interface; `/clock`, `/tf` and `/tf_static` stay global as ROS
conventions expect (`Topic.global_name`). `resolve(topic, namespace)` gives the absolute
name a topic has under a namespace.

Depths follow the DESIGN table (10 where it says so); other keep-last depths are chosen so
that a lockstep loop (one message in flight per topic) can never drop a sample, and latched
topics keep the last message only.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any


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


@dataclass(frozen=True)
class Topic:
    """One row of the table."""

    name: str  # name in the root namespace, e.g. "/tdsg/observation"
    msgtype: str  # ROS 2 type name, e.g. "std_msgs/msg/Float64MultiArray"
    comment: str  # what it carries, from whom to whom
    reliability: str = "reliable"  # "reliable" or "best_effort"
    durability: str = "volatile"  # "volatile" or "transient_local" (latched)
    depth: int = 10  # keep-last history depth the publisher offers
    label: str | None = None  # layout dim label of a MultiArray topic
    collect: bool = False  # `tdsg collect` writes it into its bags
    record: bool = False  # the recorder node records it by default
    global_name: bool = False  # stays global under a namespace (/clock, /tf, /tf_static)
    legged_only: bool = False  # only bodies with joints publish / record it

    @property
    def node_name(self) -> str:
        """The name nodes create their endpoint with: relative unless the topic stays global."""
        return self.name if self.global_name else self.name.lstrip("/")

    @property
    def latched(self) -> bool:
        return self.durability == "transient_local"

    @property
    def spec(self) -> TopicSpec:
        """The bag's view of this topic (offered QoS in metadata.yaml)."""
        return TopicSpec(self.name, self.msgtype, self.reliability, self.durability, self.depth)

    def resolve(self, namespace: str = "/") -> str:
        """The absolute name under `namespace` (e.g. "/robot1" -> "/robot1/tdsg/observation")."""
        return resolve(self.node_name, namespace)


def resolve(name: str, namespace: str = "/") -> str:
    """Absolute form of a topic or service name created relative to `namespace` ('~' not allowed)."""
    if name.startswith("/"):
        return name
    ns = "/" + namespace.strip("/") if namespace.strip("/") else ""
    return f"{ns}/{name}"


def normalize_namespace(namespace: str | None) -> str:
    """'' / None / '/' -> '/'; 'robot1' or '/robot1/' -> '/robot1' (clear error on bad names)."""
    ns = (namespace or "").strip()
    if ns in ("", "/"):
        return "/"
    parts = ns.strip("/").split("/")
    for p in parts:
        if not p or not (p[0].isalpha() or p[0] == "_") or not all(c.isalnum() or c == "_" for c in p):
            raise ValueError(
                f"namespace {namespace!r}: each part must start with a letter or '_' and hold only "
                "letters, digits and '_' (e.g. /robot1)"
            )
    return "/" + "/".join(parts)


LATCHED = "transient_local"

CLOCK = Topic("/clock", "rosgraph_msgs/msg/Clock", "sim time, once per step (sim_bridge)",
              collect=True, record=True, global_name=True)
OBSERVATION = Topic("/tdsg/observation", "std_msgs/msg/Float64MultiArray",
                    "flat observation vector (sim_bridge -> planner, controller)",
                    label="observation", collect=True, record=True)
ODOM = Topic("/odom", "nav_msgs/msg/Odometry", "body pose in odom, twist in base_link (sim_bridge)",
             collect=True, record=True)
JOINT_STATES = Topic("/joint_states", "sensor_msgs/msg/JointState", "leg joints, legged bodies (sim_bridge)",
                     collect=True, record=True, legged_only=True)
# Volatile on purpose: a goal clicked in RViz before a node started must not steer it later.
GOAL_POSE = Topic("/goal_pose", "geometry_msgs/msg/PoseStamped",
                  "RViz '2D Goal Pose' in map (user -> planner, sim_bridge; the collector's goals)",
                  collect=True)
# Latched, so a planner started after the reset still gets its goal.
GOAL = Topic("/tdsg/goal", "std_msgs/msg/Float64MultiArray",
             "full goal observation, on every reset and goal change (sim_bridge -> planner)",
             durability=LATCHED, depth=1, label="goal", record=True)
SUBGOAL = Topic("/tdsg/subgoal", "std_msgs/msg/Float32MultiArray",
                "low-level conditioning vector, one per observation; empty = none (planner -> controller)",
                label="subgoal", record=True)
COMMAND = Topic("/tdsg/command", "std_msgs/msg/Float64MultiArray",
                "action, ros2_control forward-command shape (controller -> sim_bridge)",
                label="command", collect=True, record=True)
CMD_VEL = Topic("/cmd_vel", "geometry_msgs/msg/Twist",
                "desired planar velocity of the point mass: tdsg/command as Twist (controller -> sim_bridge)",
                record=True)
# Latched so RViz opened late still shows the anchors and the last subgoal. The planner has two
# writers on this topic (anchors once, subgoal each step), each keeping its last message; a
# subscriber needs depth >= 2 to receive both histories when it joins (qos.MARKERS_SUBSCRIBER).
MARKERS = Topic("/tdsg/markers", "visualization_msgs/msg/MarkerArray",
                "RViz markers in map: anchors once, the current subgoal (planner)",
                durability=LATCHED, depth=1)
# Latched so a late subscriber (recorder, evaluator) learns the current episode index.
EPISODE = Topic("/tdsg/episode", "std_msgs/msg/UInt32", "episode index, on every reset (sim_bridge)",
                durability=LATCHED, depth=1, collect=True, record=True)
SUCCESS = Topic("/tdsg/success", "std_msgs/msg/Bool", "goal reached?, after every step (sim_bridge)",
                record=True)
# One message per lockstep episode, so an evaluator need not wake up on every step. Latched, so a
# reader that matched late still gets it; it carries the episode index to tell it from the last one.
EPISODE_END = Topic("/tdsg/episode_end", "std_msgs/msg/UInt32MultiArray",
                    "[episode, steps, success 0/1] once a lockstep episode has ended and its final "
                    "observation has been answered (sim_bridge)",
                    durability=LATCHED, depth=1, label="episode_end")
# Latched like map_server's: RViz and late nodes get the maze whenever they join.
MAP = Topic("/map", "nav_msgs/msg/OccupancyGrid", "the maze as an occupancy grid in map (sim_bridge)",
            durability=LATCHED, depth=1, record=True)
# tf2's QoS: /tf reliable volatile depth 100, /tf_static reliable transient local depth 1.
TF = Topic("/tf", "tf2_msgs/msg/TFMessage", "odom -> base_link, every step (sim_bridge)",
           depth=100, record=True, global_name=True)
TF_STATIC = Topic("/tf_static", "tf2_msgs/msg/TFMessage", "map -> odom, once (sim_bridge)",
                  durability=LATCHED, depth=1, record=True, global_name=True)

# The sim bridge's camera (parameter camera:=true; off by default): one frame per state, before
# the observation. Reliable so a lockstep loop that reads images never misses one; not recorded by
# default (a 64x64 frame is 12 KiB a step); `tdsg collect --camera` writes both.
CAMERA_IMAGE = Topic("/camera/image_raw", "sensor_msgs/msg/Image",
                     "rgb8 frame of the sim camera, once per state when camera:=true (sim_bridge)")
CAMERA_INFO = Topic("/camera/camera_info", "sensor_msgs/msg/CameraInfo",
                    "pinhole intrinsics of camera/image_raw, one per frame (sim_bridge)")

TABLE: tuple[Topic, ...] = (
    CLOCK, OBSERVATION, ODOM, JOINT_STATES, GOAL_POSE, GOAL, SUBGOAL, COMMAND, CMD_VEL, MARKERS, EPISODE,
    SUCCESS, EPISODE_END, MAP, TF, TF_STATIC, CAMERA_IMAGE, CAMERA_INFO,
)  # fmt: skip
BY_NAME: dict[str, Topic] = {t.name: t for t in TABLE}

# Services (relative like the topics: /sim_bridge/reset in the root namespace).
RESET_SERVICE = "~/reset"  # std_srvs/Trigger on the sim bridge: start the next episode
RESET_SERVICE_TYPE = "std_srvs/srv/Trigger"
SIM_BRIDGE = "sim_bridge"  # node name of the sim bridge (the reset service lives under it)


def reset_service(namespace: str = "/") -> str:
    """Absolute name of the sim bridge's reset service under `namespace`."""
    return resolve(f"{SIM_BRIDGE}/reset", namespace)


def collected(legged: bool, twist: bool = False, camera: bool = False) -> list[Topic]:
    """The topics `tdsg collect` writes for a body (with /joint_states only for legged ones);
    `twist`: the command as /cmd_vel instead of /tdsg/command; `camera`: the camera's two topics."""
    out = [t for t in TABLE if t.collect and (legged or not t.legged_only)]
    out = [CMD_VEL if (twist and t is COMMAND) else t for t in out]
    return out + ([CAMERA_IMAGE, CAMERA_INFO] if camera else [])


def recorded_by_default(camera: bool = False) -> list[Topic]:
    """The recorder's default topics: what the sim bridge publishes plus the loop's subgoal/command;
    `camera` (a loop whose bridge renders frames): camera/image_raw and camera_info too."""
    return [t for t in TABLE if t.record] + ([CAMERA_IMAGE, CAMERA_INFO] if camera else [])


def label_of(name: str) -> str:
    """The layout dim label of a MultiArray topic (KeyError for others)."""
    label = BY_NAME[name].label
    if label is None:
        raise KeyError(f"{name} carries no MultiArray layout label")
    return label


__all__ = [
    "BY_NAME", "CAMERA_IMAGE", "CAMERA_INFO", "CLOCK", "CMD_VEL", "COMMAND", "EPISODE", "GOAL", "GOAL_POSE",
    "JOINT_STATES", "MAP",
    "MARKERS", "OBSERVATION", "ODOM", "RESET_SERVICE", "SUBGOAL", "SUCCESS", "TABLE", "TF", "TF_STATIC",
    "Topic", "TopicSpec", "collected", "label_of", "normalize_namespace", "recorded_by_default",
    "reset_service", "resolve",
]  # fmt: skip
