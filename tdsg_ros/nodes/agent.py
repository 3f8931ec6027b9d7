"""The planner and the controller composed in one process: `ros2 run tdsg_ros agent --ros-args -p run:=RUN`.

Composition is ROS 2's way to cut the cost of a message between two nodes (rclcpp's component
container): nodes that talk on every step share a process. Here the planner's subgoal reaches
the controller without leaving the process: the planner publishes it, DDS hands it to the
controller's reader on the same thread, and the lean dispatch loop (`hot_spin`) takes it on
its next turn without sleeping. A lockstep step then wakes two processes instead of three.
On the 2-core VM (`benchmarks/ros_loop.py --compare-layouts`, interleaved trials) that ran
the loop 1.3x faster than the planner and controller as separate processes when idle, and 2x
with one core busy (README, "The deployed loop over DDS").

Both nodes keep their names (/planner, /controller), topics, parameters, QoS and log lines;
nothing on the graph tells a composed agent from two processes. One policy object serves both
levels, loaded once from the planner's `run`. Parameters:
- `-p run:=RUN` (no node name) goes to both nodes;
- a params file's `/**/planner` and `/**/controller` sections (config/tdsg.yaml) go to one node
  each, in any namespace, as for separate processes;
- `-p planner:markers:=false` goes to one node too, but only in the root namespace (rcl matches
  the node name of such a rule against /planner alone).
A controller `run` that differs from the planner's is refused: one agent serves one run.
"""

from __future__ import annotations

import sys
from pathlib import Path

from rclpy.node import Node

from tdsg_ros.nodes.common import StartupError, run_node
from tdsg_ros.nodes.controller import Controller
from tdsg_ros.nodes.planner import Planner


def build() -> list[Node]:
    """The two nodes, the planner first: the lean loop takes its subscriptions first."""
    planner = Planner()
    controller = Controller(policy=planner.policy)
    # The controller declared `run` but did not load it: it must be the planner's (or unset).
    own = str(controller.get_parameter("run").value)
    run = str(planner.get_parameter("run").value)
    if own and Path(own).expanduser().resolve() != Path(run).expanduser().resolve():
        raise StartupError(
            f"agent: controller parameter 'run' = {own!r} differs from the planner's {run!r}; "
            "one agent serves one run (start separate planner and controller processes for two)"
        )
    return [planner, controller]


def main(args: list[str] | None = None) -> int:
    return run_node(build, "agent", args)


if __name__ == "__main__":
    sys.exit(main())
