"""Managed (lifecycle) planner and controller: `ros2 run tdsg_ros managed_agent --ros-args -p run:=RUN`.

The way nav2 runs its servers: the process starts with /planner and /controller unconfigured
(parameters declared, nothing loaded, no topic); each then follows the ROS 2 lifecycle, driven
by `ros2 lifecycle set /planner configure` (or a lifecycle manager calling
`/planner/change_state`):
- configure: load the run (its deployment settings `deploy.*` included) and, for the planner, the
  map/env; create the publishers. A bad `run`/`env`/`deploy.*` fails the transition (the node
  stays unconfigured, the error is logged naming the parameter) instead of ending the process.
- activate: subscribe; from here every observation is answered (planner: markers published).
- deactivate: the subscriptions and timers go, so nothing is answered or published; the
  controller's lockstep pairing starts afresh on the next activation (in lockstep, call the sim
  bridge's reset after it, since the bridge waits for the command of an observation no one saw).
- cleanup: the publishers and the policy go (back to unconfigured); shutdown: cleanup, finalized.

The transitions are the unmanaged nodes' own start-up stages (`_declare_parameters`,
`_configure`, `_activate`, plus `_deactivate`, `_cleanup`), so a managed node behaves like the
plain one once active. Each node loads the run itself at configure (the composed `agent` shares
one policy object; here the two nodes' lifecycles are independent). SIGINT/SIGTERM stop the
process as for every node.
"""

from __future__ import annotations

import sys
from typing import Any

from rclpy.lifecycle import LifecycleNodeMixin, LifecycleState, TransitionCallbackReturn
from rclpy.node import Node

from tdsg_ros.nodes.common import StartupError, run_node
from tdsg_ros.nodes.controller import Controller
from tdsg_ros.nodes.planner import Planner


class _Managed(LifecycleNodeMixin):
    """The lifecycle callbacks over a node's start-up stages (mixed in before Planner/Controller)."""

    _configured = False
    _plain: type  # the unmanaged class (Planner or Controller) whose stages these are

    def _managed_init(self, name: str, **kwargs: Any) -> None:
        Node.__init__(self, name, **kwargs)
        LifecycleNodeMixin.__init__(self)
        self._declare_parameters()

    def on_configure(self, state: LifecycleState) -> TransitionCallbackReturn:
        try:
            self._configure(None)
        except StartupError as exc:  # the node stays unconfigured; a corrected launch can retry
            self.get_logger().error(f"configure failed: {exc}")
            return TransitionCallbackReturn.FAILURE
        self._configured = True
        return super().on_configure(state)

    def on_activate(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._activate()
        return super().on_activate(state)

    def on_deactivate(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._deactivate()
        return super().on_deactivate(state)

    def on_cleanup(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._cleanup()
        self._configured = False
        return super().on_cleanup(state)

    def on_shutdown(self, state: LifecycleState | None = None) -> TransitionCallbackReturn:
        """The lifecycle's shutdown transition, and also (state None) `run_node`'s exit hook, the
        unmanaged nodes' `on_shutdown()` (the latency report), which this name shadows."""
        if state is None:
            self._plain.on_shutdown(self)
            return TransitionCallbackReturn.SUCCESS
        if self._inputs:
            self._deactivate()
        if self._configured:
            self._cleanup()
            self._configured = False
        return super().on_shutdown(state)


class ManagedPlanner(_Managed, Planner):
    """The planner as a lifecycle node (/planner)."""

    _plain = Planner

    def __init__(self, **kwargs: Any) -> None:
        self._managed_init("planner", **kwargs)


class ManagedController(_Managed, Controller):
    """The controller as a lifecycle node (/controller)."""

    _plain = Controller

    def __init__(self, **kwargs: Any) -> None:
        self._managed_init("controller", **kwargs)


def build() -> list[Node]:
    return [ManagedPlanner(), ManagedController()]


def main(args: list[str] | None = None) -> int:
    return run_node(build, "managed_agent", args)


if __name__ == "__main__":
    sys.exit(main())
