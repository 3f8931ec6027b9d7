"""A lean dispatch loop for nodes that handle a message every control step.

rclpy's SingleThreadedExecutor rebuilds its wait set for every callback, in Python, from every
entity of the node (parameter services, QoS event waitables, timers, guard conditions). On the
2-core development VM that costs ~600 µs of CPU per message: a ping-pong of two processes ran
1,650 round trips/s. A lockstep step takes 4-5 such callbacks across the processes, so this
overhead, not the policy, set the loop's rate. Waiting on a wait set built once per iteration
from the node's subscriptions, services and timers, and taking each ready message directly,
costs ~190 µs per message (3,100 round trips/s; measured 2026-12-17, rclpy Jazzy, FastDDS).

`HotSpinner.spin_once` does that:
- Ready subscription messages are taken and handed to their callbacks directly, in the order the
  node created its subscriptions (the order the executor uses, which the planner relies on: a
  reset's goal is taken before the observation it belongs to).
- When a service or timer is ready, or at least every `full_every_s`, the executor itself spins
  once without waiting. So everything else the node owns (parameter services, QoS events, timers
  and services created after start-up) is served as before, within `full_every_s`.
Async (coroutine) callbacks and nodes without subscriptions go through the executor unchanged.

Several nodes of one process (`tdsg_ros.nodes.agent`: the planner and the controller) share
one spinner: on the lean path their subscriptions are taken node by node, in the order the
nodes are given; the executor's own turn may take one message in its order, so nodes must not
depend on the order between them (the controller pairs by counting, not by arrival order).
"""

from __future__ import annotations

import inspect
import time
from collections.abc import Callable, Sequence

from rclpy.executors import ExternalShutdownException
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.node import Node
from rclpy.subscription import Subscription

FULL_EVERY_S = 0.02  # the longest a parameter call or an event waits behind a stream of messages
ENTITY_LISTS = ("_subscriptions", "_services", "_timers")  # a change in one means a new snapshot


class HotSpinner:
    """spin_once/spin for the node(s) in `executor`, with their subscriptions on the lean path."""

    def __init__(self, executor, node: Node | Sequence[Node], full_every_s: float = FULL_EVERY_S) -> None:
        self.executor = executor
        self.nodes = [node] if isinstance(node, Node) else list(node)
        self.full_every_s = full_every_s
        self.context = self.nodes[0].context
        self._last_full = -float("inf")
        self._snapshot()

    def _counts(self) -> tuple[int, int, int]:
        # rclpy's Node keeps these lists (its properties are generators over them).
        return tuple(sum(len(getattr(n, kind)) for n in self.nodes) for kind in ENTITY_LISTS)

    def _snapshot(self) -> None:
        """The nodes' entities now (again whenever a node creates or destroys one)."""
        nodes = self.nodes
        self._seen = self._counts()
        self.subs = [s for n in nodes for s in n.subscriptions if not inspect.iscoroutinefunction(s.callback)]
        # Entities whose readiness hands the turn to the executor.
        self.services = [srv for n in nodes for srv in n.services]
        self.timers = [t for n in nodes for t in n.timers]
        self._wait_set = _rclpy.WaitSet(
            len(self.subs), 0, len(self.timers), 0, len(self.services), 0, self.context.handle
        )

    def _full(self) -> None:
        self._last_full = time.monotonic()
        self.executor.spin_once(timeout_sec=0)

    def spin_once(self, timeout_sec: float) -> None:
        """Handle what is ready within `timeout_sec` (at most `full_every_s` of waiting)."""
        if not self.context.ok():
            raise ExternalShutdownException()
        if time.monotonic() - self._last_full >= self.full_every_s or not self.subs:
            self._full()
        if self._counts() != self._seen:
            self._snapshot()
        ws = self._wait_set
        ws.clear_entities()
        for s in self.subs:
            ws.add_subscription(s.handle)
        for srv in self.services:
            ws.add_service(srv.handle)
        for tmr in self.timers:
            ws.add_timer(tmr.handle)
        ws.wait(int(min(max(timeout_sec, 0.0), self.full_every_s) * 1e9))
        if not self.context.ok():
            raise ExternalShutdownException()
        ready = ws.get_ready_entities("subscription")
        for s in self.subs:
            if s.handle.pointer not in ready:
                continue
            with s.handle:
                taken = s.handle.take_message(s.msg_type, s.raw)
            if taken is None:
                continue
            if s._callback_type is Subscription.CallbackType.MessageOnly:
                s.callback(taken[0])
            else:
                s.callback(*taken)
        if ws.get_ready_entities("service") or ws.get_ready_entities("timer"):
            self._full()

    def spin(self, until: Callable[[], bool] | None = None) -> None:
        """Until the context shuts down (SIGTERM), or `until()` is true (checked every turn)."""
        while until is None or not until():
            self.spin_once(self.full_every_s)
