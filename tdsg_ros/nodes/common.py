"""What every tdsg node shares: parameter declaration, policy loading, latency stats, `main()`.

Kept apart from the nodes so each node module stays a small `Node` subclass in
the style of the ros2/examples Jazzy nodes.
"""

from __future__ import annotations

import signal
import sys
import time
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import rclpy
from rcl_interfaces.msg import ParameterDescriptor
from rclpy.event_handler import PublisherEventCallbacks
from rclpy.exceptions import ParameterException
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.signals import SignalHandlerOptions

# Publishers without rclpy's default QoS-event handlers: each one is an entity the executor polls on
# every wait (the per-step cost grows with them). The subscriptions keep theirs, so a publisher
# offering incompatible QoS is still reported where it matters: at the node whose input it is.
PUBLISHER_EVENTS = PublisherEventCallbacks(use_default_callbacks=False)


def publisher(node: Node, msg_type: type, topic: Any):
    """A publisher on a row of the topic table (`tdsg_ros.topics`): its relative name and QoS profile,
    without default QoS-event handlers (`PUBLISHER_EVENTS`)."""
    from tdsg_ros.nodes import qos

    profile = qos.profile(topic)
    return node.create_publisher(msg_type, topic.node_name, profile, event_callbacks=PUBLISHER_EVENTS)


MATCH_TIMEOUT_S = 10.0  # longest wait for subscribers to match before a lockstep message goes anyway
MATCH_HELP = (
    "lockstep start-up: before the first {what}, wait up to 10 s until this many subscriptions have "
    "matched it (tdsg ros up sets it; 0: publish at once)"
)


def wait_for_subscribers(node: Node, pub: Any, count: int, timeout_s: float = MATCH_TIMEOUT_S) -> bool:
    """Block until `pub` has matched `count` subscriptions; False (with a warning) after `timeout_s`.

    Seeing every node on the graph (what `tdsg ros up` waits for) does not mean this publisher has
    matched its readers: a reliable, volatile message published before the match is dropped, and
    in a lockstep loop one dropped message stalls the loop for good. DDS matches endpoints on its
    own threads, so polling here, even inside a callback, sees the match happen."""
    if count <= 0 or pub.get_subscription_count() >= count:
        return True
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        time.sleep(0.005)
        if pub.get_subscription_count() >= count:
            return True
    node.get_logger().warn(
        f"{pub.topic_name}: {pub.get_subscription_count()} of {count} subscribers matched after "
        f"{timeout_s:.0f}s; publishing anyway"
    )
    return False


class StartupError(RuntimeError):
    """A node cannot start (bad parameter, missing run directory, unknown env); exits non-zero."""


_KINDS = {bool: "true or false", int: "an integer", float: "a number with a decimal point (e.g. 1.0)",
          str: "a string"}  # fmt: skip


def declare(node: Node, name: str, default: Any, description: str, read_only: bool = False) -> Any:
    """Declare one parameter with a descriptor and return its value.

    A value of the wrong type (`-p max_steps:=abc`) is a StartupError naming the parameter.
    """
    try:
        node.declare_parameter(
            name, default, ParameterDescriptor(description=description, read_only=read_only)
        )
    except ParameterException as exc:
        reason = str(exc.args[0] if exc.args else exc)
        kind = _KINDS.get(type(default), type(default).__name__)
        raise StartupError(f"{node.get_name()}: parameter '{name}': expected {kind} ({reason})") from None
    return node.get_parameter(name).value


FRAME_PREFIX_HELP = (
    "prefix of the TF frames map, odom, base_link ('': from the node's namespace, robot1/ under "
    "/robot1, none in the root namespace; '/': no prefix under any namespace)"
)


def frame_prefix(value: str, namespace: str) -> str:
    """The TF frame prefix a node uses: `value` when given, else its namespace's (`/fleet/robot1` ->
    `fleet/robot1/`); `/` forces none.

    Derived, so `-r __ns:=/robot1` and a launch `namespace:=` keep two robots' frames apart as
    `tdsg ros up --namespace` does: with one shared /tf and the plain names, RViz saw one body
    jumping between the robots and each robot's recorder stored the others' transforms as its own."""
    if value == "/":
        return ""
    if value:
        return value
    ns = namespace.strip("/")
    return f"{ns}/" if ns else ""


def declare_frame_prefix(node: Node) -> str:
    """Declare the read-only `frame_prefix` parameter and return the prefix in effect (`frame_prefix`)."""
    value = declare(node, "frame_prefix", "", FRAME_PREFIX_HELP, read_only=True)
    return frame_prefix(str(value), node.get_namespace())


def require(node_name: str, name: str, value: Any, ok: bool, need: str) -> None:
    """A StartupError naming the parameter unless `ok` (its value must be `need`)."""
    if not ok:
        raise StartupError(f"{node_name}: parameter '{name}' = {value!r}: must be {need}")


def load_policy(run: str, node_name: str, deploy: dict[str, Any] | None = None):
    """`tdsg_learning.agents.load_policy(run, deploy=deploy)` with errors that name the `run` parameter
    (and the `deploy.*` ones)."""
    from pathlib import Path

    if not run:
        raise StartupError(f"{node_name}: parameter 'run' is required (a run directory from `tdsg train`)")
    path = Path(run).expanduser()
    if not path.is_dir():
        raise StartupError(f"{node_name}: parameter 'run' = {run!r}: no such run directory")
    import torch

    # One observation per call: intra-op threads only add wake-up latency (and on a busy
    # machine their spin-waits slow the whole loop down ~10x).
    torch.set_num_threads(1)
    from tdsg_learning import agents

    try:
        return agents.load_policy(path, deploy=deploy)
    except Exception as exc:  # corrupt config, missing weights, unknown method, a bad deploy value
        given = ", ".join(f"{DEPLOY}{k}={v!r}" for k, v in (deploy or {}).items())
        what = f"parameter 'run' = {run!r}" + (f" with {given}" if given else "")
        raise StartupError(f"{node_name}: {what}: cannot load the run: {exc}") from exc


DEPLOY = "deploy."  # prefix of the deployment-setting parameters (deploy.direct_goal, ...)


def declare_deploy(node: Node, policy: Any, shared: bool = False) -> dict[str, Any]:
    """Declare the run's deployment settings (its method's DEPLOYMENT_FIELDS, what `tdsg eval --set`
    changes) as read-only parameters `deploy.<field>`, defaulting to the run's values; return those
    given a different value (the policy is then loaded with them).

    A `deploy.*` parameter the method has not is a StartupError naming it (rcl would otherwise keep it
    unused, and the loop would run the defaults unnoticed). `shared`: `policy` was loaded by another
    node of this process (the composed agent: the planner's), so a different value is refused, as for
    `run`."""
    record = getattr(policy, "record", None)  # test doubles carry none: no settings
    allowed: tuple[str, ...] = ()
    if record is not None:
        from tdsg_learning import agents

        allowed = tuple(getattr(agents.agent_module(record["method"]), "DEPLOYMENT_FIELDS", ()))
    # rclpy keeps -p / params-file values of undeclared names here (no public accessor).
    given = [n for n in getattr(node, "_parameter_overrides", {}) if n.startswith(DEPLOY)]
    for name in given:
        if name.removeprefix(DEPLOY) not in allowed:
            method = getattr(policy, "method", "this run")
            raise StartupError(
                f"{node.get_name()}: parameter '{name}': not a deployment setting of {method} "
                f"(those: {', '.join(DEPLOY + a for a in allowed) or 'none'})"
            )
    changed: dict[str, Any] = {}
    stored_values: dict[str, Any] = {}
    for key in allowed:
        # The loaded config, not the file: a run recorded before a setting existed has the value its
        # Policy gives it (TDSG's ego_pool: "anchors"), which config.json does not name.
        config = getattr(policy, "config", None)
        stored = stored_values[key] = getattr(config, key) if config is not None else record["config"][key]
        help_text = f"deployment setting of the run, as `tdsg eval --set {key}=...` (the run's: {stored!r})"
        if node.has_parameter(DEPLOY + key):  # configured again after a lifecycle cleanup
            value = node.get_parameter(DEPLOY + key).value
        else:
            value = declare(node, DEPLOY + key, stored, help_text, read_only=True)
        if value != stored:
            changed[key] = value
    if changed and shared:
        diff = ", ".join(
            f"'{DEPLOY}{k}' = {v!r} (the shared policy's: {stored_values[k]!r})" for k, v in changed.items()
        )
        raise StartupError(f"{node.get_name()}: parameter {diff}; the nodes of one process run one policy")
    return changed


def destroy_inputs(node: Node, entities: Sequence[Any]) -> None:
    """Destroy a node's subscriptions and timers (what a managed node drops on deactivation)."""
    from rclpy.timer import Timer

    for entity in entities:
        (node.destroy_timer if isinstance(entity, Timer) else node.destroy_subscription)(entity)


class LatencyStats:
    """Per-callback compute time, kept in a bounded ring so a long run does not grow memory.

    Two clocks per callback: wall time (what the loop waits for; includes being preempted on a
    busy machine) and the thread's CPU time (the compute itself)."""

    def __init__(self, capacity: int = 200_000) -> None:
        self._buf = np.zeros(capacity)
        self._cpu = np.zeros(capacity)
        self._n = 0

    def add(self, seconds: float, cpu_seconds: float = float("nan")) -> None:
        self._buf[self._n % self._buf.size] = seconds
        self._cpu[self._n % self._cpu.size] = cpu_seconds
        self._n += 1

    @property
    def count(self) -> int:
        return self._n

    def summary(self) -> dict[str, float]:
        """p50/p99/max in milliseconds over the retained samples (empty when none)."""
        if self._n == 0:
            return {}
        vals = self._buf[: min(self._n, self._buf.size)] * 1e3
        out = {
            "n": float(self._n),
            "p50_ms": float(np.percentile(vals, 50)),
            "p99_ms": float(np.percentile(vals, 99)),
            "max_ms": float(vals.max()),
        }
        cpu = self._cpu[: min(self._n, self._cpu.size)] * 1e3
        if np.isfinite(cpu).all():
            out.update(cpu_p50_ms=float(np.percentile(cpu, 50)), cpu_p99_ms=float(np.percentile(cpu, 99)))
        return out

    def line(self, name: str) -> str:
        """One machine-readable line for benchmarks/ros_loop.py: `LATENCY <name> n=.. p50_ms=.. ...`."""
        s = self.summary()
        return f"LATENCY {name} " + " ".join(f"{k}={v:.4f}" for k, v in s.items())


class Timer:
    """Context manager adding the elapsed perf_counter time to a LatencyStats."""

    def __init__(self, stats: LatencyStats) -> None:
        self._stats = stats
        self._t0 = self._c0 = 0.0

    def __enter__(self) -> Timer:
        self._t0, self._c0 = time.perf_counter(), time.thread_time()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stats.add(time.perf_counter() - self._t0, time.thread_time() - self._c0)


EXECUTORS = ("hot", "single", "events")


def make_executor(kind: str = "hot"):
    """The executor a node spins in: `hot` (the default), `single` or `events`.

    `hot` is a SingleThreadedExecutor whose node's subscriptions are dispatched by `hot_spin`'s
    lean loop (~3x less CPU per message; the executor still serves services, timers and events).
    `single` is the plain SingleThreadedExecutor.

    `events` (rclpy.experimental.EventsExecutor) dispatches from a C++ event queue instead of
    rebuilding a wait set of every entity in Python per message: in benchmarks/ros_loop.py it
    carried the 3-process lockstep loop ~1.7x faster on these loaded 2-core machines (242-289 vs
    91-177 steps/s, 2026-12-15). But in 5 evaluations of 7,500 steps one lockstep loop stalled
    (a message never handled; the single-threaded executor: 0 stalls in 5), so it is opt-in:
    TDSG_EXECUTOR=events. Its blocking spin() burns CPU while idle and does not return when a
    signal shuts the context down, so `spin` below drives it with spin_once(timeout) (idle ~0%
    CPU, SIGINT/SIGTERM stop it). It cannot deliver message-info callbacks (the recorder's stamps).
    """
    if kind == "events":
        from rclpy.experimental import EventsExecutor

        return EventsExecutor()
    if kind not in EXECUTORS:
        raise ValueError(f"executor must be one of {EXECUTORS}, got {kind!r}")
    from rclpy.executors import SingleThreadedExecutor

    return SingleThreadedExecutor()


def spin(executor, kind: str, nodes: Sequence[Node] = (), until: Callable[[], bool] = lambda: False) -> None:
    """Spin until the context shuts down (SIGTERM) or `until()` is true (a SIGINT flag)."""
    if kind == "hot" and nodes:
        from tdsg_ros.nodes.hot_spin import HotSpinner

        HotSpinner(executor, nodes).spin(until)
        return
    # events: its blocking spin() burns CPU while idle; single: spin() would not see `until`.
    while rclpy.ok() and not until():
        executor.spin_once(timeout_sec=0.1)


def freeze_startup_objects() -> None:
    """Move everything built at startup (torch, MuJoCo, the node) out of the garbage collector's view.

    A node's steady state allocates only short-lived objects, but each full collection would walk
    the ~170k objects of the loaded libraries: a pause of several ms in a per-step callback.
    `gc.freeze()` (the CPython idiom for a pre-forked/long-running steady state) removes it."""
    import gc

    gc.collect()
    gc.freeze()


def run_node(
    factory: Callable[[], Node | list[Node]], name: str, args: list[str] | None = None, executor: str = "hot"
) -> int:
    """Init rclpy, build the node(s), spin until SIGINT/SIGTERM, shut down; 0 on a clean stop.

    `factory` returns one node, or several that share this process and its executor (a composed
    process, `tdsg_ros.nodes.agent`). `executor`: the default (`make_executor`); the environment
    variable TDSG_EXECUTOR (hot|single|events) overrides it for every node, e.g.
    TDSG_EXECUTOR=single to rule the lean dispatch loop out."""
    import os

    from tdsg_learning.util.process import exit_with_parent

    exit_with_parent()  # started by `tdsg ros up` (child_env): SIGTERM when it dies, even by SIGKILL
    executor_kind = os.environ.get("TDSG_EXECUTOR", executor)
    if executor_kind not in EXECUTORS:
        print(f"{name}: TDSG_EXECUTOR={executor_kind!r}: expected one of {EXECUTORS}", file=sys.stderr)
        return 2
    if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
        # A shell without job control starts `node &` with SIGINT ignored; a node must still
        # stop on Ctrl-C / `kill -INT` like `ros2 run` does.
        signal.signal(signal.SIGINT, signal.default_int_handler)
    # rclpy handles SIGTERM (context shutdown); SIGINT stays Python's: KeyboardInterrupt while the
    # nodes are built, a flag once they spin (below). rclpy's own SIGINT handler, restored by
    # rclpy's shutdown, let a second Ctrl-C kill the process in its clean-up.
    rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.SIGTERM)
    try:
        built = factory()
    except StartupError as exc:
        print(str(exc), file=sys.stderr, flush=True)
        rclpy.try_shutdown()
        return 2
    except (KeyboardInterrupt, ExternalShutdownException):
        rclpy.try_shutdown()
        return 0
    nodes = [built] if isinstance(built, Node) else list(built)
    # From here SIGINT is a flag the spin loop checks: raised as KeyboardInterrupt it can land
    # inside an rclpy call (pybind then reports "Unable to convert call argument", exit 1), and
    # a second one (Ctrl-C reaches the whole process group, and `tdsg ros up` forwards one
    # more) would interrupt the clean-up, e.g. a recorder finalising its bag. So later SIGINTs
    # are ignored.
    from tdsg_learning.util.stop import StopRequest

    stop = StopRequest((signal.SIGINT,), ignore_repeats=True)
    executor = None
    try:
        # Inside the try: the nodes are on the graph already, so a SIGINT may come at any point now.
        stop.install()
        freeze_startup_objects()
        executor = make_executor(executor_kind)
        for node in nodes:
            executor.add_node(node)
        spin(executor, executor_kind, nodes, until=lambda: stop.signal is not None)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except RuntimeError as exc:
        # SIGTERM (launch's escalation after a SIGINT it did not forward) shuts the context down
        # under a running callback, whose next publish then fails (RCLError, "context is invalid"):
        # a stop, not a crash. Any other error, or one while the context is fine, is a real one.
        if rclpy.ok() or type(exc).__name__ != "RCLError":
            raise
    finally:
        for node in nodes:
            finish = getattr(node, "on_shutdown", None)
            if finish is not None:
                finish()
        if executor is not None:
            executor.shutdown()
        for node in nodes:
            node.destroy_node()
        rclpy.try_shutdown()
        # Python's exit resets a Python-handled SIGINT to the default (terminate) for the rest of
        # the teardown (DDS and torch take tens of ms), where a late second Ctrl-C gave exit 130.
        signal.signal(signal.SIGINT, signal.SIG_IGN)
    return 0
