"""The bringup's view of the ROS graph: is the lockstep loop wired, how many readers each lockstep
publisher waits for, and the reset call that starts an episode. Used by `bringup` and `ros_eval`."""

from __future__ import annotations

import subprocess
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import IO

from tdsg_ros import topics as T


@dataclass
class NodeProcess:
    """One started node process."""

    name: str  # module name: the node's name, or `agent` (the planner and controller composed)
    proc: subprocess.Popen  # the process
    log: IO[str] | None  # its log file, if any
    log_path: Path | None  # where its output goes, for error messages
    params_file: Path | None = None  # a params file made for this process (removed on stop)


def remove_params_files(nodes: Sequence[NodeProcess]) -> None:
    """Delete the temporary params files `bringup.start` wrote (rcl reads them once, at the node's init)."""
    for n in nodes:
        if n.params_file:
            n.params_file.unlink(missing_ok=True)


def subscriber_counts(
    mode: str, record: str | None, record_topics: Sequence[str] | None, twist: bool
) -> dict[str, int]:
    """`wait_for_subscribers` of each lockstep publisher: how many readers its topic has in this graph.

    In one executor (`up_in_process`) pass `record=None`: a blocked callback there would keep the
    recorder from creating its subscriptions (the other nodes' exist from construction on, and DDS
    matches them on its own threads, so waiting for those is safe)."""
    if mode != "lockstep":
        return {}
    names = record_topics or [t.node_name for t in T.recorded_by_default()]
    recorded = {n.lstrip("/") for n in names}

    def readers(topic: T.Topic, consumers: int) -> int:
        return consumers + int(bool(record) and topic.node_name in recorded)

    command = T.CMD_VEL if twist else T.COMMAND
    return {
        "sim_bridge": readers(T.OBSERVATION, 2),  # planner and controller
        "planner": readers(T.SUBGOAL, 1),  # controller
        "controller": readers(command, 1),  # sim bridge
    }


def graph_ready(node, record: bool, command: str = T.COMMAND.name) -> tuple[bool, str]:
    """Is the lockstep loop wired? Returns (ready, what is still missing).

    Topic names are the nodes' relative ones, so they resolve in `node`'s namespace: a probe
    created in the loop's namespace checks that loop only."""
    need = {
        ("sub", T.OBSERVATION.name): 3 if record else 2,  # planner, controller (+ recorder)
        ("pub", T.OBSERVATION.name): 1,
        ("sub", T.GOAL.name): 1,
        ("pub", T.SUBGOAL.name): 1,
        ("sub", T.SUBGOAL.name): 1,
        ("pub", command): 1,
        ("sub", command): 2 if record else 1,
    }
    if record:
        need[("sub", T.EPISODE.name)] = 1
        need[("sub", T.SUCCESS.name)] = 0
    for (kind, row), n in need.items():
        topic = T.resolve(T.BY_NAME[row].node_name, node.get_namespace())
        have = node.count_subscribers(topic) if kind == "sub" else node.count_publishers(topic)
        if have < n:
            return False, f"{topic}: {have} {'subscribers' if kind == 'sub' else 'publishers'} of {n}"
    return True, ""


def wait_ready(
    node,
    executor,
    record: bool,
    nodes: Sequence[NodeProcess],
    timeout: float = 120.0,
    settle: float = 0.5,
    command: str = T.COMMAND.name,
) -> None:
    """Spin `node` until the graph is wired and the reset service is up; raise naming what is missing."""
    from std_srvs.srv import Trigger

    client = node.create_client(Trigger, T.reset_service(node.get_namespace()))
    deadline = time.monotonic() + timeout
    missing = ""
    while time.monotonic() < deadline:
        check_alive(nodes)
        ok, missing = graph_ready(node, record, command)
        if ok and client.service_is_ready():
            break
        executor.spin_once(timeout_sec=0.1)
    else:
        what = missing or T.reset_service(node.get_namespace())
        raise TimeoutError(f"the tdsg graph was not wired after {timeout}s: {what}")
    # Discovery is seen here; give every endpoint pair a moment to match before the first message.
    end = time.monotonic() + settle
    while time.monotonic() < end:
        executor.spin_once(timeout_sec=0.05)
    node.destroy_client(client)


def call_reset(node, executor, timeout: float = 30.0) -> str:
    """Call /sim_bridge/reset and return its message; raise if it fails."""
    from std_srvs.srv import Trigger

    service = T.reset_service(node.get_namespace())
    client = node.create_client(Trigger, service)
    try:
        if not client.wait_for_service(timeout_sec=timeout):
            raise TimeoutError(f"{service} is not available")
        future = client.call_async(Trigger.Request())
        executor.spin_until_future_complete(future, timeout_sec=timeout)
        if not future.done():
            raise TimeoutError(f"{service} did not answer within {timeout}s")
        response = future.result()
        if not response.success:
            raise RuntimeError(f"{service} failed: {response.message}")
        return response.message
    finally:
        node.destroy_client(client)


def check_alive(nodes: Sequence[NodeProcess]) -> None:
    """Raise naming the first node process that has exited (with the tail of its log)."""
    for n in nodes:
        rc = n.proc.poll()
        if rc is not None:
            tail = ""
            if n.log_path and n.log_path.exists():
                if n.log:
                    n.log.flush()
                tail = "\n" + "\n".join(n.log_path.read_text().splitlines()[-10:])
            raise RuntimeError(f"node {n.name} exited with code {rc}{tail}")


def activate_managed(node, executor, nodes: Sequence[NodeProcess], timeout: float = 120.0) -> None:
    """Configure, then activate the managed planner and controller (`managed_agent`), as a lifecycle
    manager does (nav2's): through each node's `change_state` service, what `ros2 lifecycle set`
    calls. Raises naming the node and transition that failed (its log says why)."""
    from lifecycle_msgs.msg import Transition
    from lifecycle_msgs.srv import ChangeState

    for name in ("planner", "controller"):
        service = T.resolve(f"{name}/change_state", node.get_namespace())
        client = node.create_client(ChangeState, service)
        try:
            deadline = time.monotonic() + timeout
            while not client.service_is_ready():
                check_alive(nodes)
                if time.monotonic() > deadline:
                    raise TimeoutError(f"{service} is not available after {timeout}s")
                executor.spin_once(timeout_sec=0.1)
            for transition, label in ((Transition.TRANSITION_CONFIGURE, "configure"),
                                      (Transition.TRANSITION_ACTIVATE, "activate")):  # fmt: skip
                future = client.call_async(ChangeState.Request(transition=Transition(id=transition)))
                executor.spin_until_future_complete(future, timeout_sec=timeout)
                if not future.done() or not future.result().success:
                    raise RuntimeError(f"{service}: {label} failed (the node's log says why)")
        finally:
            node.destroy_client(client)
