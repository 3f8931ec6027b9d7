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

rclpy has no public API for this loop: it builds rclpy's C wait set (`_rclpy.WaitSet`) and takes
messages as `Executor._take_subscription` does (`handle.take_message`, `_callback_type`). So the
lean path is pinned to the rclpy that was checked (`TESTED_RCLPY`, pinned in requirements.txt):
`lean_path_ok` compares the pybind signatures of the C methods used (`PYBIND_SIGNATURES`) and
the source of the executor method it mirrors (`MIRRORED_SHA256`). With another rclpy that
differs, a HotSpinner warns once and hands every turn to the executor (correct, ~3x the CPU per
message), and `test/system/test_pinned_surfaces.py` fails, naming what changed.
"""

from __future__ import annotations

import functools
import inspect
import time
from collections.abc import Callable, Sequence

from rclpy.executors import ExternalShutdownException
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.node import Node
from rclpy.subscription import Subscription

from tdsg_ros import pinned

FULL_EVERY_S = 0.02  # the longest a parameter call or an event waits behind a stream of messages
ENTITY_KINDS = ("subscriptions", "services", "timers")  # a change in one means a new snapshot

TESTED_RCLPY = "7.1.6"  # ros-jazzy-rclpy, the version requirements.txt pins
# First docstring line (pybind11's signature) of each C method the lean path calls, in TESTED_RCLPY.
PYBIND_SIGNATURES = {  # "rclpy._rclpy_pybind11." written "_rclpy."
    "WaitSet.__init__": (
        "__init__(self: _rclpy.WaitSet, arg0: typing.SupportsInt, arg1: typing.SupportsInt, "
        "arg2: typing.SupportsInt, arg3: typing.SupportsInt, arg4: typing.SupportsInt, "
        "arg5: typing.SupportsInt, arg6: _rclpy.Context) -> None"
    ),
    "WaitSet.clear_entities": "clear_entities(self: _rclpy.WaitSet) -> None",
    "WaitSet.add_subscription": "add_subscription(self: _rclpy.WaitSet, arg0: _rclpy.Subscription) -> int",
    "WaitSet.add_service": "add_service(self: _rclpy.WaitSet, arg0: _rclpy.Service) -> int",
    "WaitSet.add_timer": "add_timer(self: _rclpy.WaitSet, arg0: _rclpy.Timer) -> int",
    "WaitSet.wait": "wait(self: _rclpy.WaitSet, arg0: typing.SupportsInt) -> None",
    "WaitSet.get_ready_entities": "get_ready_entities(self: _rclpy.WaitSet, arg0: str) -> list",
    "Subscription.take_message": (
        "take_message(self: _rclpy.Subscription, arg0: object, arg1: bool) -> object"
    ),
}
# `module:qualname` -> SHA-256 of its source (`tdsg_ros.pinned`): the take-and-call `spin_once` repeats.
MIRRORED_SHA256 = {
    "rclpy.executors:Executor._take_subscription": (
        "d9315567752f4df7ff3a0b0d73df60fd6816e2503257d52120f234d15dbcbc68"
    ),
}


def pybind_signature(name: str) -> str | None:
    """The installed signature line of `_rclpy.<name>`; None when the method is gone."""
    obj = _rclpy
    for part in name.split("."):
        obj = getattr(obj, part, None)
    doc = getattr(obj, "__doc__", None) if obj is not None else None
    if not doc or not doc.strip():
        return None
    return doc.strip().splitlines()[0].replace("rclpy._rclpy_pybind11.", "_rclpy.")


def changed_surfaces() -> list[str]:
    """The private rclpy surfaces the lean path uses that differ from TESTED_RCLPY's."""
    changed = [f"_rclpy.{n}" for n, sig in PYBIND_SIGNATURES.items() if pybind_signature(n) != sig]
    changed += pinned.changed(MIRRORED_SHA256)
    if getattr(getattr(Subscription, "CallbackType", None), "MessageOnly", None) is None:
        changed.append("rclpy.subscription.Subscription.CallbackType.MessageOnly")
    return changed


@functools.cache
def lean_path_ok() -> bool:
    """May the lean path run on the installed rclpy? Checked once per process; warns when not."""
    changed = changed_surfaces()
    if changed:
        fallback = "HotSpinner falls back to the executor (correct, slower)"
        pinned.warn_changed("ros-jazzy-rclpy", TESTED_RCLPY, changed, fallback, "tdsg_ros/nodes/hot_spin.py")
    return not changed


class HotSpinner:
    """spin_once/spin for the node(s) in `executor`, with their subscriptions on the lean path."""

    def __init__(
        self,
        executor,
        node: Node | Sequence[Node],
        full_every_s: float = FULL_EVERY_S,
        lean: bool | None = None,
    ) -> None:
        self.executor = executor
        self.nodes = [node] if isinstance(node, Node) else list(node)
        self.full_every_s = full_every_s
        self.context = self.nodes[0].context
        # lean=None: the lean path where the installed rclpy is the one it was checked against.
        self.lean = lean_path_ok() if lean is None else lean
        self._last_full = -float("inf")
        if self.lean:
            self._snapshot()

    def _counts(self) -> tuple[int, ...]:
        # Node's public generators (a few hundred ns per turn against ~190 µs per message).
        return tuple(sum(1 for n in self.nodes for _ in getattr(n, kind)) for kind in ENTITY_KINDS)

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
        if not self.lean:  # another rclpy: the executor does everything
            self.executor.spin_once(timeout_sec=min(max(timeout_sec, 0.0), self.full_every_s))
            return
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
