"""Sim bridge node: one named MuJoCo maze env on the ROS graph.

Publishes /clock (sim time), /tdsg/observation, /odom, /joint_states (legged
bodies), /tdsg/episode (latched, on every reset), /tdsg/goal (latched full goal
observation, on every reset and goal change), /tdsg/success (after every
step), /tdsg/episode_end (latched; lockstep: once per episode, when the command
answering its final observation has arrived), and for RViz /map (latched
occupancy grid of the maze), /tf_static (map -> odom) and /tf (odom -> base_link
after every step); consumes /tdsg/command and /goal_pose (in `map` or `odom`);
serves ~/reset. With `camera:=true` also camera/image_raw and camera/camera_info
(`camera_out`). Names are relative (`__ns:=` moves them) except /clock, /tf,
/tf_static; `frame_prefix` prefixes the frames for several robots on one /tf.
The per-step topics (/clock, /odom, /joint_states, /tf, /tdsg/success) go out
only while a subscription listens (`body_out`: rclpy serialises a message even
for nobody, and a headless loop would pay for unread messages every step).

Modes (`mode` parameter):
- `lockstep`: one physics step per received command, then the next state is
  published. Deterministic (same seed and commands -> same trajectory as the
  env in process) and as fast as the loop can go. No episode runs until the
  first /sim_bridge/reset. An episode ends at the env's success signal or
  after `max_steps` steps; later commands are ignored until the next reset.
- `realtime`: a wall-clock timer steps the env at `rate_hz` with the last
  command held; a command older than `command_timeout` is replaced by zero.
  The episode starts at launch and the body keeps moving after success.

Resets: `task_id` 0 draws a random free start and goal cell; 1..5 is the
env's OGBench task. The reset seed is the `seed` parameter, which the bridge
then advances by one, so a sequence of resets is reproducible from one value
and a driver may also set `seed` (and `task_id`) before each reset.

A bad command (wrong length, NaN) is logged (throttled) and replaced by zero.
"""

from __future__ import annotations

import math
import sys
import time

import numpy as np
from geometry_msgs.msg import PoseStamped
from rcl_interfaces.msg import SetParametersResult
from rclpy.node import Node
from rclpy.parameter import Parameter
from std_msgs.msg import Bool, Float64MultiArray, UInt32, UInt32MultiArray
from std_srvs.srv import Trigger

from tdsg_ros import topics as T
from tdsg_ros.bag import messages
from tdsg_ros.nodes import qos
from tdsg_ros.nodes.body_out import BodyPublisher, listened
from tdsg_ros.nodes.camera_out import maybe_camera
from tdsg_ros.nodes.common import (
    MATCH_HELP,
    StartupError,
    declare,
    declare_frame_prefix,
    publisher,
    require,
    run_node,
    wait_for_subscribers,
)
from tdsg_ros.nodes.conversions import (
    EPISODE_END_LABEL,
    GOAL_LABEL,
    OBSERVATION_LABEL,
    from_array,
    goal_xy_in_odom,
    to_float64_array,
    to_uint32_array,
)
from tdsg_ros.nodes.world import WorldPublisher

WARN_PERIOD_S = 2.0  # throttle of repeated warnings
MODES = ("lockstep", "realtime")


class SimBridge(Node):
    """Steps a `tdsg_learning.envs.MazeEnv` from /tdsg/command and publishes its state."""

    def __init__(self, **kwargs) -> None:
        super().__init__("sim_bridge", **kwargs)
        env_name, map_file, max_steps, rate_hz = self._declare_parameters()
        env_name = self._make_env(env_name, map_file)
        self.max_steps = max_steps if max_steps > 0 else int(self.env.max_episode_steps)
        self.add_on_set_parameters_callback(self._check_parameters)

        self.episode = -1  # index of the current episode; -1 before the first reset
        self._reset_offset = 0.0  # seconds added to the env's sim time: one dt per reset
        self.steps = 0  # steps taken in the current episode
        self.active = False  # lockstep: commands are stepped only while an episode runs
        self.last_success = False
        self._end_pending = False  # lockstep: the episode ended; /tdsg/episode_end awaits the final answer
        self.zero = np.zeros(self.env.act_dim)
        self._command = self.zero
        self._command_t = -np.inf
        self._velocity: np.ndarray | None = None  # realtime: the held /cmd_vel (None: a force is held)

        self._open_interfaces()
        self.world.publish_static(self.env.maze, self._now_ns())
        if self.mode == "realtime":
            self._reset()
            period = 1.0 / rate_hz if rate_hz > 0 else self.env.dt
            self.create_timer(period, self._on_tick)
            self.get_logger().info(f"sim_bridge: {env_name} realtime at {1 / period:.1f} Hz")
        else:
            self.get_logger().info(f"sim_bridge: {env_name} lockstep; waiting for /sim_bridge/reset")

    def _declare_parameters(self) -> tuple[str, str, int, float]:
        """Declare and check the parameters; (env, map, max_steps, rate_hz) for the start-up."""
        env_name = declare(self, "env", "", "maze env to simulate, e.g. pointmaze-medium", read_only=True)
        map_file = declare(self, "map", "", "a ROS map (.yaml + image, or text grid) as the maze; env then "
                           "names the family", read_only=True)  # fmt: skip
        self.mode = declare(self, "mode", "lockstep", "lockstep (one step per command) or realtime "
                            "(fixed-rate timer, sample-and-hold)", read_only=True)  # fmt: skip
        declare(self, "seed", 0, "reset seed of the next episode; advanced by one after each reset")
        declare(self, "task_id", 0, "0: random start and goal cell; 1..5: the env's evaluation task")
        max_steps = int(declare(self, "max_steps", 0, "steps per episode (0: the env's evaluation limit)"))
        rate_hz = float(declare(self, "rate_hz", 0.0, "realtime step rate (0: 1/dt, i.e. sim time = wall "
                                "time)", read_only=True))  # fmt: skip
        self.command_timeout = float(declare(self, "command_timeout", 0.2, "realtime: seconds after which "
                                             "the last command is replaced by zero"))  # fmt: skip
        prefix = declare_frame_prefix(self)
        self.wait_subscribers = int(
            declare(self, "wait_for_subscribers", 0, MATCH_HELP.format(what="observation of an episode"))
        )
        self.frames = messages.Frames(prefix)
        from tdsg_learning.envs.velocity import VelocityLoop

        speed = declare(self, "max_speed", 1.0, "cmd_vel: speed limit per axis, m/s", read_only=True)
        gain = declare(self, "velocity_gain", 5.0, "cmd_vel: force per m/s of velocity error", read_only=True)
        self.loop = VelocityLoop(max_speed=float(speed), gain=float(gain))
        if self.mode not in MODES:
            raise StartupError(f"sim_bridge: parameter 'mode' = {self.mode!r}: expected one of {MODES}")
        seed = self.get_parameter("seed").value
        require("sim_bridge", "seed", seed, seed >= 0, ">= 0 (a reset seed)")
        require("sim_bridge", "max_steps", max_steps, max_steps >= 0, ">= 0 (0: the env's limit)")
        require("sim_bridge", "rate_hz", rate_hz, 0 <= rate_hz < math.inf, "a finite rate >= 0 (0: 1/dt)")
        require("sim_bridge", "command_timeout", self.command_timeout,
                0 < self.command_timeout < math.inf, "a finite time > 0 (seconds)")  # fmt: skip
        if not env_name:
            raise StartupError("sim_bridge: parameter 'env' is required, e.g. -p env:=pointmaze-medium")
        return env_name, map_file, max_steps, rate_hz

    def _make_env(self, env_name: str, map_file: str) -> str:
        """The simulated maze (self.env) and its evaluation suite; returns the env's full name."""
        from tdsg_learning import envs
        from tdsg_learning.envs import maps, registry, tasks

        try:
            env_name = registry.with_map(env_name, map_file)
            self.env = envs.make(env_name)
        except maps.MapError as exc:
            raise StartupError(f"sim_bridge: parameter 'map' = {map_file!r}: {exc}") from exc
        except ValueError as exc:
            raise StartupError(f"sim_bridge: parameter 'env' = {env_name!r}: {exc}") from exc
        self.suite = {t.task_id: t for t in tasks.suite(env_name)}
        task_id = self.get_parameter("task_id").value
        require("sim_bridge", "task_id", task_id, task_id == 0 or task_id in self.suite,
                f"0 (random start and goal) or a task of {env_name}: {sorted(self.suite)}")  # fmt: skip
        return env_name

    def _open_interfaces(self) -> None:
        """Publishers, subscriptions and the reset service (DESIGN §3)."""
        self.body = BodyPublisher(self, self.env, self.frames)  # /clock, /odom, /joint_states
        self.pub_obs = publisher(self, Float64MultiArray, T.OBSERVATION)
        self.pub_episode = publisher(self, UInt32, T.EPISODE)
        self.pub_goal = publisher(self, Float64MultiArray, T.GOAL)
        self.pub_success = publisher(self, Bool, T.SUCCESS)
        self.pub_episode_end = publisher(self, UInt32MultiArray, T.EPISODE_END)
        self.world = WorldPublisher(self, self.frames)  # /map, /tf_static, /tf for RViz
        self.camera = maybe_camera(self, self.env, self.frames, self.mode == "realtime")  # None: off
        self.create_subscription(Float64MultiArray, T.COMMAND.node_name, self._on_command, qos.COMMAND)
        if self.env.body == "point":  # a velocity interface needs a base that tracks velocity
            from geometry_msgs.msg import Twist

            self.create_subscription(Twist, T.CMD_VEL.node_name, self._on_cmd_vel, qos.CMD_VEL)
        self.create_subscription(PoseStamped, T.GOAL_POSE.node_name, self._on_goal_pose, qos.GOAL_POSE)
        self.create_service(Trigger, T.RESET_SERVICE, self._on_reset)

    # -- parameters ------------------------------------------------------------------------------
    def _check_parameters(self, params: list[Parameter]) -> SetParametersResult:
        for p in params:
            if p.name == "task_id" and p.value != 0 and p.value not in self.suite:
                return SetParametersResult(
                    successful=False,
                    reason=f"task_id {p.value}: expected 0 (random) or one of {sorted(self.suite)}",
                )
            if p.name == "command_timeout":
                self.command_timeout = float(p.value)
        return SetParametersResult(successful=True)

    # -- episodes --------------------------------------------------------------------------------
    def _reset(self) -> str:
        seed = int(self.get_parameter("seed").value)
        task_id = int(self.get_parameter("task_id").value)
        task = self.suite.get(task_id)
        start = task.start_cell if task else None
        goal = task.goal_cell if task else None
        self.env.reset(start_cell=start, goal_cell=goal, seed=seed)
        self.set_parameters([Parameter("seed", Parameter.Type.INTEGER, seed + 1)])
        if self.episode >= 0:
            # A reset takes one tick of sim time, so the new episode's first state is stamped
            # after the previous episode's last one (the env's own clock does not move on reset).
            self._reset_offset += self.env.dt
        self.episode += 1
        self.steps = 0
        self.active = True
        self.last_success = False
        self._end_pending = False
        self._command, self._command_t, self._velocity = self.zero, -np.inf, None
        self.body.publish_clock(self._now_ns())
        self.pub_episode.publish(UInt32(data=self.episode))
        self._publish_goal()
        if self.mode == "lockstep":
            wait_for_subscribers(self, self.pub_obs, self.wait_subscribers)
        self._publish_state(clock=False)
        where = f"task {task_id} {tuple(start)}->{tuple(goal)}" if task else "random start and goal"
        return f"episode {self.episode}: {where}, seed {seed}"

    def _on_reset(self, request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        try:
            response.message = self._reset()
            response.success = True
            self.get_logger().info(response.message)
        except Exception as exc:  # e.g. a task cell that is a wall in a modified map
            response.success = False
            response.message = f"reset failed: {exc}"
            self.get_logger().error(response.message)
        return response

    def _publish_goal(self) -> None:
        self.pub_goal.publish(to_float64_array(self.env.goal_observation(), GOAL_LABEL))

    def _on_goal_pose(self, msg: PoseStamped) -> None:
        dec = goal_xy_in_odom(msg, self.frames, self.env.maze.odom_in_map)
        if dec.value is None:
            self.get_logger().warn(f"/goal_pose rejected: {dec.error}", throttle_duration_sec=WARN_PERIOD_S)
            return
        cell = self.env.maze.xy_to_cell(*dec.value)
        if not self.env.maze.is_free(cell):
            self.get_logger().warn(
                f"/goal_pose ({dec.value[0]:.2f}, {dec.value[1]:.2f}) is outside the free "
                f"cells of {self.env.name} (cell {cell}); ignored",
                throttle_duration_sec=WARN_PERIOD_S,
            )
            return
        if self.episode < 0:
            self.get_logger().warn(
                "/goal_pose before the first /sim_bridge/reset; ignored", throttle_duration_sec=WARN_PERIOD_S
            )
            return
        self.env.set_goal_xy(dec.value)
        self._publish_goal()
        self.get_logger().info(f"new goal ({dec.value[0]:.2f}, {dec.value[1]:.2f}) in episode {self.episode}")
        if self.mode == "lockstep" and not self.active:
            # The episode had ended: carry on from the current state toward the new goal.
            self.steps, self.active, self.last_success = 0, True, False
            self._end_pending = False
            self._publish_state()

    # -- stepping --------------------------------------------------------------------------------
    def _decode_command(self, msg: Float64MultiArray) -> np.ndarray:
        dec = from_array(msg, self.env.act_dim, T.COMMAND.name)
        if dec.value is None:
            self.get_logger().warn(
                f"{dec.error}: stepping with a zero command", throttle_duration_sec=WARN_PERIOD_S
            )
            return self.zero
        return dec.value

    def _on_command(self, msg: Float64MultiArray) -> None:
        action = self._decode_command(msg)
        if self.mode == "realtime":
            self._command, self._command_t, self._velocity = action, time.monotonic(), None
            return
        if not self.active:
            self._answered_final()  # or a command before any reset
            return
        self._step(action)

    def _on_cmd_vel(self, msg) -> None:
        """/cmd_vel: the desired (vx, vy); the velocity loop turns it into the force (angular ignored)."""
        v = np.array([msg.linear.x, msg.linear.y], dtype=np.float64)
        if not np.all(np.isfinite(v)):
            self.get_logger().warn(
                f"/cmd_vel is not finite ({v[0]}, {v[1]}): commanding zero velocity",
                throttle_duration_sec=WARN_PERIOD_S,
            )
            v = np.zeros(2)
        if self.mode == "realtime":
            self._velocity, self._command_t = v, time.monotonic()
            return
        if self.active:
            self._step(self.loop.action(self.env.observation, v))
        else:
            self._answered_final()

    def _on_tick(self) -> None:
        if self._velocity is not None and time.monotonic() - self._command_t <= self.command_timeout:
            self._step(self.loop.action(self.env.observation, self._velocity))
            return
        if time.monotonic() - self._command_t > self.command_timeout:
            self._velocity = None
            if self._command_t > -np.inf:
                self.get_logger().warn(
                    f"no command for {self.command_timeout}s: holding zero",
                    throttle_duration_sec=WARN_PERIOD_S,
                )
            self._command = self.zero
        self._step(self._command)

    def _step(self, action: np.ndarray) -> None:
        result = self.env.step(action)
        self.steps += 1
        self.last_success = bool(result.success)
        if self.mode == "lockstep" and (result.success or self.steps >= self.max_steps):
            self.active, self._end_pending = False, True
        self._publish_state()
        if listened(self.pub_success):  # rclpy serialises even for nobody
            self.pub_success.publish(Bool(data=self.last_success))

    def _answered_final(self) -> None:
        """A command after the episode ended: the answer to its final observation. Only now is
        the episode over for a driver, which may reset without that answer reaching the new one."""
        if not self._end_pending:
            return
        self._end_pending = False
        end = np.array([self.episode, self.steps, int(self.last_success)])
        self.pub_episode_end.publish(to_uint32_array(end, EPISODE_END_LABEL))

    def _now_ns(self) -> int:
        """Sim time of the current state: the env's clock plus one tick per reset."""
        return int(round((self.env.sim_time + self._reset_offset) * 1e9))

    def _publish_state(self, clock: bool = True) -> None:
        """The content of `tdsg_ros.bag.messages.state_messages` (the collector's bag content).

        The observation goes last: it starts the next loop iteration, and the command answering
        it can be sent within ~100 µs. Every other message of this state (/clock, /odom,
        /joint_states, /tf) is sent before it, so a recorder stamping by send time files them
        all before that command (a bag converted with /odom as the observation pairs each
        /odom with the command that answers it). /clock goes first, so a recorder stamping
        with sim time stamps this state's messages with this state's time. The body's messages
        are filled in place, and only when someone listens (`body_out`).
        """
        env = self.env
        t_ns = self._now_ns()
        if clock:
            self.body.publish_clock(t_ns)
        self.body.publish_body(env, t_ns)
        self.world.publish_tf(t_ns, env)
        if self.camera is not None:  # before the observation, like every other message of the state
            self.camera.publish(t_ns)
        self.pub_obs.publish(to_float64_array(env.observation, OBSERVATION_LABEL))


def main(args: list[str] | None = None) -> int:
    from tdsg_learning import envs

    try:
        envs.simulator_class("point")  # MuJoCo loads before the node shows on the graph
    except KeyboardInterrupt:
        return 0
    return run_node(SimBridge, "sim_bridge", args)


if __name__ == "__main__":
    sys.exit(main())
