"""Subgoal planner node: observation + current goal -> /tdsg/subgoal (and RViz markers).

All math is the run's `Policy.subgoal(obs, goal)` (TDSG: the unit direction in
TD space of Eq. 12/18; flat methods: the goal itself). The goal comes from
`/goal_pose` (x, y converted to a goal observation with the env's own
`goal_observation()`), or as a full goal observation on `/tdsg/goal` (the sim
bridge publishes it on every reset). The latest of the two wins.

The planner answers every observation with exactly one subgoal message; when
it has no subgoal (bad observation, no goal yet, policy failure) the message
is empty, so the controller can pair answers with observations in lockstep.
An observation that arrives before any goal is held up to `goal_wait` seconds
(wall time) and planned for as soon as a goal arrives: the bridge publishes a
reset's goal before its first observation, but on two topics, and DDS may
deliver them the other way round (without the wait, the first step of such an
episode was a zero command).

Markers (in `map`, the sim bridge's map -> odom shift applied): the run's anchors
once (latched), and at `marker_rate_hz` (wall time, off the per-step callback, so a
lockstep loop does not pay for RViz) the observation-space point that stands for the
current subgoal. /goal_pose may be in `map` (RViz) or `odom`.

A camera run (trained with an image `encoder`) plans with the goal's frame, rendered at the goal on
the planner's env (`camera_in.GoalFrames`); a hierarchical one (`Policy.subgoal_frames`: HIQL) also
with its state's camera/image_raw frame (`camera_in.CameraInput`; a bad or missing one: empty answer).
"""

from __future__ import annotations

import sys

import numpy as np
from geometry_msgs.msg import Point, PoseStamped
from rclpy.node import Node
from std_msgs.msg import Float32MultiArray, Float64MultiArray
from visualization_msgs.msg import Marker, MarkerArray

from tdsg_ros import topics as T
from tdsg_ros.bag import messages
from tdsg_ros.nodes import camera_in, qos
from tdsg_ros.nodes.common import (
    MATCH_HELP,
    LatencyStats,
    StartupError,
    Timer,
    declare,
    declare_deploy,
    declare_frame_prefix,
    destroy_inputs,
    load_policy,
    publisher,
    require,
    run_node,
    wait_for_subscribers,
)
from tdsg_ros.nodes.conversions import SUBGOAL_LABEL, from_array, goal_xy_in_odom, to_float32_array

WARN_PERIOD_S = 2.0  # throttle of repeated warnings
EMPTY = np.zeros(0, dtype=np.float32)


def _marker(ns: str, mtype: int, frame: str, scale: float, rgba: tuple[float, float, float, float]) -> Marker:
    m = Marker()
    m.header.frame_id = frame
    m.ns = ns
    m.id = 0
    m.type = mtype
    m.action = Marker.ADD
    m.pose.orientation.w = 1.0
    m.scale.x = m.scale.y = m.scale.z = scale
    m.color.r, m.color.g, m.color.b, m.color.a = rgba
    return m


class Planner(Node):
    """Publishes `Policy.subgoal(observation, goal)` on /tdsg/subgoal."""

    def __init__(self, policy=None, **kwargs) -> None:
        super().__init__("planner", **kwargs)
        self._declare_parameters()
        self._configure(policy)
        self._activate()

    # -- the stages a managed node (tdsg_ros.nodes.managed_agent) runs as lifecycle transitions ----------
    def _declare_parameters(self) -> None:
        """Every parameter but the deployment settings (those depend on the run's method)."""
        self._run = declare(
            self, "run", "", "run directory (from `tdsg train`) whose high-level policy plans", read_only=True
        )
        self._env_name = declare(
            self,
            "env",
            "",
            "maze env for /goal_pose conversion and checks (default: the env the run was trained on)",
            read_only=True,
        )
        prefix = declare_frame_prefix(self)
        self.frames = messages.Frames(prefix)
        self.frame_id = declare(self, "frame_id", "", "frame of the markers (default: <frame_prefix>map)")
        self.frame_id = self.frame_id or self.frames.map
        self.markers = bool(declare(self, "markers", True, "publish RViz markers on /tdsg/markers"))
        rate_help = "subgoal marker rate, Hz of wall time, off the step (0: every marker_every steps)"
        self.marker_rate_hz = float(declare(self, "marker_rate_hz", 10.0, rate_help))
        every_help = "with marker_rate_hz 0: publish the subgoal marker every N steps"
        self.marker_every = int(declare(self, "marker_every", 1, every_help))
        self._marker_obs: np.ndarray | None = None  # the latest planned observation, for the marker timer
        require("planner", "marker_every", self.marker_every, self.marker_every >= 0, ">= 0 (0: never)")
        require("planner", "marker_rate_hz", self.marker_rate_hz, self.marker_rate_hz >= 0, ">= 0 (0: off)")
        self.report_latency = bool(
            declare(self, "report_latency", False, "print per-step compute latency percentiles on shutdown")
        )
        self.wait_subscribers = int(
            declare(self, "wait_for_subscribers", 0, MATCH_HELP.format(what="subgoal"))
        )
        wait_help = "seconds (wall time) an observation that comes before any goal waits for one (0: none)"
        self.goal_wait = float(declare(self, "goal_wait", 0.5, wait_help))
        require("planner", "goal_wait", self.goal_wait, 0 <= self.goal_wait < 60, "in [0, 60) seconds")
        self.sync = bool(declare(self, "sync", True, camera_in.SYNC_HELP, read_only=True))
        self.frame_timeout = float(declare(self, "frame_timeout", 0.5, camera_in.TIMEOUT_HELP))
        require("planner", "frame_timeout", self.frame_timeout, 0 < self.frame_timeout < 60, "in (0, 60) s")
        self.latency = LatencyStats()
        self._inputs: list = []  # subscriptions and the marker timer: created on activation
        self._held: np.ndarray | None = None  # an observation that came before any goal
        self._hold_timer = None  # answers the held observation empty after goal_wait

    def _configure(self, policy=None) -> None:
        """Load the run (and its deployment settings) and the map; create the publishers."""
        run = self._run
        self.policy = policy if policy is not None else load_policy(run, "planner")
        self.deploy = declare_deploy(self, self.policy, shared=policy is not None)
        if self.deploy:  # the run's policy with these settings (agents.load_policy checks the values)
            self.policy = load_policy(run, "planner", self.deploy)
        self.env = self._make_env(self._env_name, run)
        # Markers are in `map`; observations (anchors, subgoals) in the sim's `odom`: map -> odom shift.
        self._offset = self.env.maze.odom_in_map
        self.obs_dim = int(self.policy.obs_dim)
        self.cond_dim = int(self.policy.cond_dim)
        self.goal: np.ndarray | None = None
        self.steps = 0
        self.empty_answers = 0
        shape = getattr(self.policy, "image_shape", None)  # a camera run: goal frames, maybe state frames
        self.goal_frames = camera_in.GoalFrames(self.env) if shape else None
        reads = bool(shape) and getattr(self.policy, "subgoal_frames", False)
        self.camera = camera_in.CameraInput(self, shape, self.sync, self.frame_timeout) if reads else None
        self._frame = None  # a hierarchical camera run: the frame of the observation planned for

        self.pub = publisher(self, Float32MultiArray, T.SUBGOAL)
        # Two latched publishers on one topic: anchors once, the current subgoal each step, so a
        # late RViz gets both and the per-step message stays small.
        self.anchor_pub = publisher(self, MarkerArray, T.MARKERS)
        self.subgoal_marker_pub = publisher(self, MarkerArray, T.MARKERS)
        self._subgoal_marker = _marker("subgoal", Marker.SPHERE, self.frame_id, 0.3, (1.0, 0.3, 0.1, 1.0))
        anchors = self.policy.anchor_observations
        self.get_logger().info(
            f"planner: {self.policy.method} run for {self.policy.env_name}, cond_dim {self.cond_dim}, "
            f"{0 if anchors is None else len(anchors)} anchors"
            + "".join(f", {k}={v!r}" for k, v in self.deploy.items())
        )

    def _activate(self) -> None:
        """Subscribe (from here on every observation is answered) and publish the markers."""
        frames = [] if self.camera is None else self.camera.inputs()  # before the observation's subscription
        self._inputs = frames + [
            self.create_subscription(PoseStamped, T.GOAL_POSE.node_name, self._on_goal_pose, qos.GOAL_POSE),
            self.create_subscription(Float64MultiArray, T.GOAL.node_name, self._on_goal, qos.GOAL),
            # Created after the goal subscriptions on purpose: when a reset's goal and first
            # observation are both waiting, the executor takes ready subscriptions in creation order,
            # so the new goal is in place before the observation it belongs to is planned for.
            self.create_subscription(
                Float64MultiArray, T.OBSERVATION.node_name, self._on_observation, qos.OBSERVATION
            ),
        ]
        if self.goal_frames is not None:  # its camera made at once, on the executor's thread
            self._inputs.append(self.goal_frames.start(self))
        if self.markers:
            self._publish_anchors()
            if self.marker_rate_hz > 0:
                from rclpy.clock import Clock, ClockType

                steady = Clock(clock_type=ClockType.STEADY_TIME)  # runs with sim time paused, too
                self._inputs.append(
                    self.create_timer(1.0 / self.marker_rate_hz, self._on_marker_timer, clock=steady)
                )

    def _deactivate(self) -> None:
        """Stop answering: the subscriptions and the marker timer go (the publishers stay)."""
        destroy_inputs(self, self._inputs)
        self._inputs = []
        if self._hold_timer is not None:
            self.destroy_timer(self._hold_timer)
        self._held = self._hold_timer = None

    def _cleanup(self) -> None:
        """Drop the publishers, the policy and the env (the state after `_declare_parameters`)."""
        for pub in (self.pub, self.anchor_pub, self.subgoal_marker_pub):
            self.destroy_publisher(pub)
        close = getattr(self.env, "close", None)
        if close is not None:
            close()
        self.policy = self.env = None

    def _make_env(self, name: str, run: str):
        """The env for /goal_pose checks: `env`, else the run's (a map: the run's own copy of it).

        A run trained on a map refuses another maze (StartupError naming both)."""
        from tdsg_learning import envs
        from tdsg_learning.envs import map_runs

        trained = self.policy.env_name
        try:
            if run and trained:
                if name:
                    map_runs.check_run_env(run, trained, name)
                trained = map_runs.env_for_run(run, trained)
            name = name or trained
            env = envs.make(name)
        except ValueError as exc:
            raise StartupError(f"planner: parameter 'env' = {name!r}: {exc}") from exc
        fields = list(self.policy.observation_fields)
        if fields != list(env.observation_fields):
            raise StartupError(
                f"planner: parameter 'run' was trained on observation fields {fields}, but env "
                f"{name!r} observes {env.observation_fields}"
            )
        env.reset(seed=0)  # goal_observation() needs a built episode
        return env

    def _publish_anchors(self) -> None:
        anchors = self.policy.anchor_observations
        if anchors is None or len(anchors) == 0:
            return
        m = _marker("anchors", Marker.SPHERE_LIST, self.frame_id, 0.15, (0.2, 0.6, 1.0, 0.8))
        ox, oy = self._offset
        m.points = [Point(x=float(a[0]) + ox, y=float(a[1]) + oy, z=0.0) for a in np.asarray(anchors)]
        m.header.stamp = self.get_clock().now().to_msg()
        self.anchor_pub.publish(MarkerArray(markers=[m]))

    # -- goals -----------------------------------------------------------------------------------
    def _on_goal_pose(self, msg: PoseStamped) -> None:
        maze = self.env.maze
        dec = goal_xy_in_odom(msg, self.frames, maze.odom_in_map)
        if dec.value is None:
            self.get_logger().warn(f"/goal_pose rejected: {dec.error}", throttle_duration_sec=WARN_PERIOD_S)
            return
        cell = maze.xy_to_cell(*dec.value)
        if not maze.is_free(cell):
            self.get_logger().warn(
                f"/goal_pose ({dec.value[0]:.2f}, {dec.value[1]:.2f}) is outside the free cells of "
                f"{self.env.name} (cell {cell}); keeping the previous goal",
                throttle_duration_sec=WARN_PERIOD_S,
            )
            return
        self.env.set_goal_xy(dec.value)
        self.goal = self.env.goal_observation()
        self.get_logger().info(f"goal from /goal_pose: ({dec.value[0]:.2f}, {dec.value[1]:.2f})")
        self._release_held()

    def _on_goal(self, msg: Float64MultiArray) -> None:
        dec = from_array(msg, self.obs_dim, T.GOAL.name)
        if dec.value is None:
            self.get_logger().warn(f"/tdsg/goal rejected: {dec.error}", throttle_duration_sec=WARN_PERIOD_S)
            return
        self.goal = dec.value
        self._release_held()

    # -- an observation before any goal ------------------------------------------------------------
    def _hold(self, obs: np.ndarray) -> None:
        if self._held is not None:  # a newer observation (realtime): the older one gets its empty answer
            self._answer_no_goal()
        self._held = obs
        if self._hold_timer is None:
            from rclpy.clock import Clock, ClockType

            steady = Clock(clock_type=ClockType.STEADY_TIME)  # sim time stands still in lockstep
            self._hold_timer = self.create_timer(self.goal_wait, self._on_hold_timeout, clock=steady)
        else:
            self._hold_timer.reset()

    def _on_hold_timeout(self) -> None:
        self._hold_timer.cancel()
        if self._held is not None:
            self._held = None
            self._answer_no_goal()

    def _release_held(self) -> None:
        """A goal arrived: plan for the observation that waited for it."""
        if self._held is None:
            return
        obs, self._held = self._held, None
        self._hold_timer.cancel()
        with Timer(self.latency):
            self._plan(obs)

    def _answer_no_goal(self) -> None:
        self.get_logger().warn(
            "no goal yet (publish /goal_pose or /tdsg/goal)", throttle_duration_sec=WARN_PERIOD_S
        )
        self._answer(EMPTY)

    # -- per step --------------------------------------------------------------------------------
    def _answer(self, cond: np.ndarray) -> None:
        if cond.size == 0:
            self.empty_answers += 1
        if self.wait_subscribers:
            wait_for_subscribers(self, self.pub, self.wait_subscribers)
            self.wait_subscribers = 0  # matched once, the controller stays matched
        self.pub.publish(to_float32_array(cond, SUBGOAL_LABEL))

    def _on_observation(self, msg: Float64MultiArray, frame_ready: bool = False) -> None:
        if self.camera is not None and not frame_ready:  # planned for once the state's frame is in
            self.camera.observe(lambda f: self._with_frame(msg, f))
            return
        with Timer(self.latency):
            self.steps += 1
            dec = from_array(msg, self.obs_dim, T.OBSERVATION.name)
            if dec.value is None:
                self.get_logger().warn(
                    f"{dec.error} (run trained on {self.policy.observation_fields})",
                    throttle_duration_sec=WARN_PERIOD_S,
                )
                self._answer(EMPTY)
                return
            if self.goal is None:
                if self.goal_wait > 0:
                    self._hold(dec.value)
                else:
                    self._answer_no_goal()
                return
            self._plan(dec.value)

    def _with_frame(self, msg: Float64MultiArray, frame: np.ndarray | None) -> None:
        """An observation of a camera run with its state's frame (None: bad or missing, logged)."""
        self._frame = frame
        if frame is None:
            self.steps += 1
            self._answer(EMPTY)
            return
        self._on_observation(msg, frame_ready=True)

    def _plan(self, obs: np.ndarray) -> None:
        """Answer `obs` with the policy's subgoal for the current goal (empty if the policy fails)."""
        try:
            frame = {} if self.goal_frames is None else {"goal_image": self.goal_frames.frame(self.goal)}
            if self.camera is not None:
                frame["image"] = self._frame  # and, hierarchical, the state's
            cond = np.asarray(self.policy.subgoal(obs, self.goal, **frame), dtype=np.float64).ravel()
            if cond.size != self.cond_dim or not np.all(np.isfinite(cond)):
                raise ValueError(f"policy returned {cond.size} values (expected {self.cond_dim}) or NaN")
        except Exception as exc:  # a broken run must not take the loop down
            self.get_logger().error(f"high-level policy failed: {exc}", throttle_duration_sec=WARN_PERIOD_S)
            self._answer(EMPTY)
            return
        self._answer(cond)
        if not self.markers:
            return
        if self.marker_rate_hz > 0:
            self._marker_obs = obs  # the timer publishes it: RViz needs ~10 Hz, not every step
        elif self.marker_every > 0 and self.steps % self.marker_every == 0:
            self._publish_subgoal_marker(obs)

    def _on_marker_timer(self) -> None:
        obs, self._marker_obs = self._marker_obs, None
        if obs is not None and self.goal is not None:
            self._publish_subgoal_marker(obs)

    def _publish_subgoal_marker(self, obs: np.ndarray) -> None:
        try:
            point = self.policy.subgoal_observation(obs, self.goal)
        except Exception as exc:
            self.get_logger().warn(f"subgoal_observation failed: {exc}", throttle_duration_sec=WARN_PERIOD_S)
            return
        if point is None:
            return
        m = self._subgoal_marker
        ox, oy = self._offset
        m.pose.position.x, m.pose.position.y = float(point[0]) + ox, float(point[1]) + oy
        m.header.stamp = self.get_clock().now().to_msg()
        self.subgoal_marker_pub.publish(MarkerArray(markers=[m]))

    def on_shutdown(self) -> None:
        if self.report_latency:
            print(self.latency.line("planner"), flush=True)


def main(args: list[str] | None = None) -> int:
    return run_node(Planner, "planner", args)


if __name__ == "__main__":
    sys.exit(main())
