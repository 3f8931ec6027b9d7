"""Helpers for the ROS tests: an rclpy graph spun in a background thread, probes, node processes.

Everything runs over real DDS (FastDDS, LOCALHOST discovery, the per-process
ROS_DOMAIN_ID from conftest.py).
"""

from __future__ import annotations

import os
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import rclpy
from rclpy.node import Node

REPO = Path(__file__).resolve().parents[1]


def wait_for(cond: Callable[[], bool], timeout: float, what: str, poll: float = 0.01) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if cond():
            return
        time.sleep(poll)
    raise AssertionError(f"timed out after {timeout}s waiting for {what}")


def node_endpoints(
    get_info: Callable[[str], list], topic: str, node: str, count: int = 1, timeout: float = 10.0
) -> list:
    """The `count` endpoints of `node` on `topic` (e.g. `probe.get_publishers_info_by_topic`).

    Waits because Fast DDS can report an endpoint before the ROS node-name mapping of its
    participant arrives: a matched publisher does not yet mean `node_name == node` in the graph.
    """
    found: list = []

    def named() -> bool:
        found[:] = [i for i in get_info(topic) if i.node_name == node]
        return len(found) == count

    wait_for(named, timeout, f"{count} endpoint(s) of {node} on {topic}")
    return found


class Graph:
    """rclpy initialised for the test, nodes spun by a SingleThreadedExecutor in a background thread."""

    def __init__(self) -> None:
        from rclpy.executors import SingleThreadedExecutor

        rclpy.init()
        self.executor = SingleThreadedExecutor()
        self.nodes: list[Node] = []
        self._thread = threading.Thread(target=self._spin, daemon=True)
        self._thread.start()

    def _spin(self) -> None:
        try:
            self.executor.spin()
        except Exception:  # shutdown of the context ends the spin
            pass

    def add(self, node: Node) -> Node:
        self.nodes.append(node)
        self.executor.add_node(node)
        return node

    def close(self) -> None:
        self.executor.shutdown()
        for n in self.nodes:
            n.destroy_node()
        rclpy.try_shutdown()
        self._thread.join(timeout=5)


class Probe(Node):
    """A test node that records what it receives and publishes what it is told."""

    def __init__(self, name: str = "probe") -> None:
        super().__init__(name)
        self.received: dict[str, list] = {}

    def listen(self, topic: str, msg_type, qos) -> list:
        box: list = []
        self.received[topic] = box
        self.create_subscription(msg_type, topic, box.append, qos)
        return box


class OraclePolicy:
    """A flat policy with the `tdsg_learning.training.policy.Policy` protocol, driven by the BFS+PD oracle.

    cond = the goal observation; act = the noise-free oracle action toward cond's (x, y).
    Lets the planner/controller loop be tested before (and independently of) a trained run.
    """

    method = "oracle"

    def __init__(self, env_name: str = "pointmaze-medium") -> None:
        from tdsg_learning import envs
        from tdsg_learning.envs.oracle import WaypointOracle

        self.env_name = env_name
        self._env = envs.make(env_name)
        self._env.reset(seed=0)
        self._oracle = WaypointOracle(self._env, noise=0.0)
        self.obs_dim = self._env.obs_dim
        self.act_dim = self._env.act_dim
        self.cond_dim = self._env.obs_dim
        self.observation_fields = list(self._env.observation_fields)
        cells = self._env.maze.free_cells()[:6]
        self.anchor_observations = np.array([[*self._env.maze.cell_to_xy(*c), 0.0, 0.0] for c in cells])

    def subgoal(self, obs: np.ndarray, goal: np.ndarray) -> np.ndarray:
        return np.asarray(goal, dtype=np.float64).copy()

    def act(self, obs: np.ndarray, cond: np.ndarray) -> np.ndarray:
        self._env.set_goal_xy(np.asarray(cond)[:2])
        return self._oracle.clean_action(np.asarray(obs))

    def __call__(self, obs: np.ndarray, goal: np.ndarray) -> np.ndarray:
        return self.act(obs, self.subgoal(obs, goal))

    def subgoal_observation(self, obs: np.ndarray, goal: np.ndarray) -> np.ndarray:
        return np.asarray(goal, dtype=np.float64).copy()


def start_node(module: str, params: dict[str, object], extra: list[str] | None = None) -> subprocess.Popen:
    """A node as its own process: `python -m tdsg_ros.nodes.<module> --ros-args -p k:=v ...`."""
    args = [sys.executable, "-m", f"tdsg_ros.nodes.{module}", "--ros-args"]
    for k, v in params.items():
        value = str(v).lower() if isinstance(v, bool) else str(v)
        args += ["-p", f"{k}:={value}"]
    args += extra or []
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    return subprocess.Popen(
        args, cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True
    )


def stop_node(proc: subprocess.Popen, timeout: float = 20) -> tuple[int, str]:
    """SIGINT, wait; returns (exit code, output)."""
    import signal

    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
    try:
        out, _ = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, _ = proc.communicate()
    return proc.returncode, out


def train_tiny_run(out: Path, env_name: str = "pointmaze-medium") -> Path:
    """A real TDSG run with the `tiny` preset on a small oracle dataset (~10 s on 2 cores)."""
    import torch
    from tdsg_fixtures import maze_dataset

    from tdsg_learning.agents import tdsg
    from tdsg_learning.training import trainer

    torch.set_num_threads(1)
    data = maze_dataset(env_name, trajectories=10, steps=200, seed=2)
    cfg = tdsg.config_for("tiny", env_name, anchor_delta=3.0)
    options = trainer.TrainOptions(progress=False, tensorboard=False, log_every=50)
    trainer.train(out, tdsg, cfg, data, env_name, "tiny", options=options)
    return out


def ros_msg_pose(x: float, y: float):
    """geometry_msgs/PoseStamped in `map` at (x, y) (what RViz's 2D Goal Pose sends)."""
    from geometry_msgs.msg import PoseStamped

    msg = PoseStamped()
    msg.header.frame_id = "map"
    msg.pose.position.x, msg.pose.position.y = float(x), float(y)
    msg.pose.orientation.w = 1.0
    return msg
