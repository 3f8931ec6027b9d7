"""Low-level controller node: (observation, subgoal direction) -> /tdsg/command.

All math is the run's `Policy.act(obs, cond)`; the node only pairs messages,
validates them and keeps the command stream alive:

- `sync: true` (lockstep; default): the planner answers every observation with
  exactly one subgoal message (empty when it has none), so the k-th subgoal
  belongs to the k-th observation. One command per pair: deterministic, no
  lag. If the planner does not answer within `subgoal_timeout` seconds (wall
  time) the observation gets a zero command, and its late answer is dropped.
- `sync: false` (real time): every observation gets a command from the latest
  subgoal if it is younger than `subgoal_timeout`, else a zero command.

Bad input (observation or subgoal of the wrong length, NaN, an empty
subgoal) gives a zero command and a throttled warning; the node keeps running.

A camera run (trained with an image `encoder`) also reads camera/image_raw: each observation is
paired with its state's frame (`camera_in`: the k-th frame in lockstep, the latest in real time); a
frame of another size or encoding, or none within `subgoal_timeout`, gives a zero command.

`command_interface`: `array` publishes the action on tdsg/command (Float64MultiArray, the
force of the point / the ant's torques); `twist` publishes it on cmd_vel as
geometry_msgs/Twist (linear.x, linear.y = the action's 2 values, a desired velocity), for
runs trained on /cmd_vel logs (config/bag_map_cmd_vel.yaml); a zero command is zero velocity.
"""

from __future__ import annotations

import collections
import math
import sys
import time

import numpy as np
from geometry_msgs.msg import Twist
from rclpy.node import Node
from std_msgs.msg import Float32MultiArray, Float64MultiArray

from tdsg_ros import topics as T
from tdsg_ros.nodes import qos
from tdsg_ros.nodes.camera_in import CameraInput
from tdsg_ros.nodes.common import (
    MATCH_HELP,
    LatencyStats,
    StartupError,
    Timer,
    declare,
    declare_deploy,
    destroy_inputs,
    load_policy,
    publisher,
    require,
    run_node,
    wait_for_subscribers,
)
from tdsg_ros.nodes.conversions import COMMAND_LABEL, from_array, to_float64_array

WARN_PERIOD_S = 2.0  # throttle of repeated warnings
INTERFACES = ("array", "twist")


class Controller(Node):
    """Publishes `Policy.act(observation, subgoal)` on /tdsg/command."""

    def __init__(self, policy=None, **kwargs) -> None:
        super().__init__("controller", **kwargs)
        self._declare_parameters()
        self._configure(policy)
        self._activate()

    # -- the stages a managed node (tdsg_ros.nodes.managed_agent) runs as lifecycle transitions ----------
    def _declare_parameters(self) -> None:
        """Every parameter but the deployment settings (those depend on the run's method)."""
        self._run = declare(
            self, "run", "", "run directory (from `tdsg train`) whose low-level policy acts", read_only=True
        )
        self.sync = bool(
            declare(
                self,
                "sync",
                True,
                "pair the k-th subgoal with the k-th observation (lockstep); false: "
                "use the latest fresh subgoal (real time)",
                read_only=True,
            )
        )
        self.subgoal_timeout = float(
            declare(
                self,
                "subgoal_timeout",
                0.5,
                "seconds (wall time) after which a subgoal is stale and a zero command is sent",
            )
        )
        self.report_latency = bool(
            declare(self, "report_latency", False, "print per-step compute latency percentiles on shutdown")
        )
        self.wait_subscribers = int(
            declare(self, "wait_for_subscribers", 0, MATCH_HELP.format(what="command"))
        )
        timeout = self.subgoal_timeout
        require("controller", "subgoal_timeout", timeout, 0 < timeout < math.inf, "a finite time > 0 (s)")
        self.interface = declare(
            self, "command_interface", "array",
            "array: the action on tdsg/command; twist: as a Twist (desired vx, vy) on cmd_vel",
            read_only=True,
        )  # fmt: skip
        if self.interface not in INTERFACES:
            raise StartupError(
                f"controller: parameter 'command_interface' = {self.interface!r}: "
                f"expected one of {INTERFACES}"
            )
        self.latency = LatencyStats()
        self._inputs: list = []  # subscriptions and the watchdog: created on activation

    def _configure(self, policy=None) -> None:
        """Load the run (and its deployment settings); create the command publisher."""
        run = self._run
        self.policy = policy if policy is not None else load_policy(run, "controller")
        self.deploy = declare_deploy(self, self.policy, shared=policy is not None)
        if self.deploy:  # the run's policy with these settings (agents.load_policy checks the values)
            self.policy = load_policy(run, "controller", self.deploy)
        self.obs_dim = int(self.policy.obs_dim)
        self.cond_dim = int(self.policy.cond_dim)
        self.zero = np.zeros(int(self.policy.act_dim))
        shape = getattr(self.policy, "image_shape", None)  # a camera run: frames from camera/image_raw
        self.camera = CameraInput(self, shape, self.sync, self.subgoal_timeout) if shape else None
        self.commands_sent = 0
        self.zero_commands = 0

        # sync mode: observations waiting for their subgoal, and subgoals that came first.
        self._obs_seen = 0
        self._sub_seen = 0
        self._pending: collections.deque[tuple[int, np.ndarray | None, float]] = collections.deque()
        self._early: dict[int, np.ndarray | None] = {}
        # real-time mode: the latest subgoal and when it arrived.
        self._latest: np.ndarray | None = None
        self._latest_t = -np.inf

        if self.interface == "twist":
            if self.zero.size != 2:
                raise StartupError(
                    f"controller: parameter 'command_interface' = 'twist' needs a 2-d action "
                    f"(desired vx, vy); the run acts in {self.zero.size} dimensions"
                )
            self.pub = publisher(self, Twist, T.CMD_VEL)
        else:
            self.pub = publisher(self, Float64MultiArray, T.COMMAND)
        self.get_logger().info(
            f"controller: {self.policy.method} run, obs_dim {self.obs_dim}, cond_dim {self.cond_dim}, "
            f"{'sync' if self.sync else 'latest-subgoal'} pairing"
        )

    def _activate(self) -> None:
        """Subscribe: from here on every observation gets a command. The pairing starts afresh."""
        self._obs_seen = self._sub_seen = 0
        self._pending.clear()
        self._early.clear()
        self._latest, self._latest_t = None, -np.inf
        frames = []  # a camera run's frames: subscribed first, so a waiting frame is taken before its obs
        if self.camera is not None:
            self.camera.reset()
            frames.append(self.camera.subscribe())
        self._inputs = frames + [
            self.create_subscription(
                Float64MultiArray, T.OBSERVATION.node_name, self._on_observation, qos.OBSERVATION
            ),
            self.create_subscription(Float32MultiArray, T.SUBGOAL.node_name, self._on_subgoal, qos.SUBGOAL),
        ]
        if self.sync:
            self._inputs.append(self.create_timer(max(self.subgoal_timeout / 4, 0.005), self._watchdog))

    def _deactivate(self) -> None:
        """Stop commanding: the subscriptions and the watchdog go (the publisher stays)."""
        destroy_inputs(self, self._inputs)
        self._inputs = []

    def _cleanup(self) -> None:
        """Drop the publisher and the policy (the state after `_declare_parameters`)."""
        self.destroy_publisher(self.pub)
        self.policy = None

    # -- helpers ---------------------------------------------------------------------------------
    def _decode_subgoal(self, msg: Float32MultiArray) -> np.ndarray | None:
        if len(msg.data) == 0:
            self.get_logger().warn(
                "planner sent no subgoal (no goal or bad observation): zero command",
                throttle_duration_sec=WARN_PERIOD_S,
            )
            return None
        dec = from_array(msg, self.cond_dim, T.SUBGOAL.name)
        if dec.value is None:
            self.get_logger().warn(f"{dec.error}: zero command", throttle_duration_sec=WARN_PERIOD_S)
        return dec.value

    def _decode_observation(self, msg: Float64MultiArray) -> np.ndarray | None:
        dec = from_array(msg, self.obs_dim, T.OBSERVATION.name)
        if dec.value is None:
            self.get_logger().warn(
                f"{dec.error} (run trained on {self.policy.observation_fields}): zero command",
                throttle_duration_sec=WARN_PERIOD_S,
            )
        return dec.value

    def _command_k(self, obs: np.ndarray | None, cond: np.ndarray | None, k: int | None) -> None:
        """`_command` for observation k (None: real time); a camera run's command waits for its frame."""
        if self.camera is None or obs is None or cond is None:
            self._command(obs, cond)
            return
        arrived, image = self.camera.frame(k)
        if not arrived and k is not None:
            self.camera.defer(k, lambda f: self._command(obs, cond if f is not None else None, f))
            return
        self._command(obs, cond if image is not None else None, image)

    def _command(
        self, obs: np.ndarray | None, cond: np.ndarray | None, image: np.ndarray | None = None
    ) -> None:
        action = self.zero
        if obs is not None and cond is not None:
            try:
                frame = {} if image is None else {"image": image}  # a camera run's frame of this state
                action = np.asarray(self.policy.act(obs, cond, **frame), dtype=np.float64)
                action = action.reshape(self.zero.shape)
                if not np.all(np.isfinite(action)):
                    raise ValueError(f"policy returned a non-finite action {action}")
            except Exception as exc:  # a broken run must not take the command stream down
                self.get_logger().error(
                    f"low-level policy failed: {exc}: zero command", throttle_duration_sec=WARN_PERIOD_S
                )
                action = self.zero
        if action is self.zero:
            self.zero_commands += 1
        if self.wait_subscribers:
            wait_for_subscribers(self, self.pub, self.wait_subscribers)
            self.wait_subscribers = 0
        if self.interface == "twist":
            msg = Twist()
            msg.linear.x, msg.linear.y = float(action[0]), float(action[1])
            self.pub.publish(msg)
        else:
            self.pub.publish(to_float64_array(action, COMMAND_LABEL))
        self.commands_sent += 1

    # -- callbacks -------------------------------------------------------------------------------
    def _on_observation(self, msg: Float64MultiArray) -> None:
        with Timer(self.latency):
            obs = self._decode_observation(msg)
            if not self.sync:
                fresh = time.monotonic() - self._latest_t <= self.subgoal_timeout
                if obs is not None and not fresh:
                    self.get_logger().warn(
                        f"subgoal older than subgoal_timeout={self.subgoal_timeout}s: zero command",
                        throttle_duration_sec=WARN_PERIOD_S,
                    )
                self._command_k(obs, self._latest if fresh else None, None)
                return
            k = self._obs_seen
            self._obs_seen += 1
            if k in self._early:
                self._command_k(obs, self._early.pop(k), k)
            else:
                self._pending.append((k, obs, time.monotonic()))

    def _on_subgoal(self, msg: Float32MultiArray) -> None:
        with Timer(self.latency):
            cond = self._decode_subgoal(msg)
            if not self.sync:
                self._latest, self._latest_t = cond, time.monotonic()
                return
            k = self._sub_seen
            self._sub_seen += 1
            while self._pending and self._pending[0][0] < k:
                self._pending.popleft()  # already answered by the watchdog
            if self._pending and self._pending[0][0] == k:
                _, obs, _ = self._pending.popleft()
                self._command_k(obs, cond, k)
            elif k >= self._obs_seen:
                self._early[k] = cond  # the planner was faster than our copy of the observation
            # else: the watchdog already answered observation k; its late subgoal is dropped.

    def _watchdog(self) -> None:
        if self.camera is not None:
            self.camera.expire()  # commands whose frame did not come: zero commands
        now = time.monotonic()
        while self._pending and now - self._pending[0][2] > self.subgoal_timeout:
            k, obs, _ = self._pending.popleft()
            self.get_logger().warn(
                f"no subgoal for observation {k} within subgoal_timeout="
                f"{self.subgoal_timeout}s: zero command",
                throttle_duration_sec=WARN_PERIOD_S,
            )
            self._command(obs, None)
        # Early subgoals whose observation was lost cannot be paired; keep the dict bounded.
        if len(self._early) > 100:
            for key in sorted(self._early)[:-100]:
                del self._early[key]

    def on_shutdown(self) -> None:
        if self.report_latency:
            print(self.latency.line("controller"), flush=True)


def main(args: list[str] | None = None) -> int:
    return run_node(Controller, "controller", args)


if __name__ == "__main__":
    sys.exit(main())
