"""Bringup without `launch`: the four tdsg nodes as processes (default) or in one executor.

`launch` / `launch_ros` are not obtainable here (DESIGN §2); users with a full
ROS install can use `launch/tdsg.launch.py` instead. This module starts each
node as `python -m tdsg_ros.nodes.<node> --ros-args -p ...`, the planner and the
controller composed in one `agent` process unless `compose` is off (the subgoal
then stays inside that process: `tdsg_ros.nodes.agent`), waits until the graph is
wired (every subscription the lockstep loop needs has its publisher), kicks the
first episode in lockstep mode, and stops everything with SIGINT (then
SIGTERM, then SIGKILL for a process that hangs).

Long module: the config, the node parameters it becomes (camera and recorded topics included) and
the two ways up (processes, one executor) all read the same BringupConfig fields, so they change
together.
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import tempfile
from collections.abc import Callable, Sequence
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

from tdsg_learning.util.stop import StopRequest
from tdsg_ros import topics as T
from tdsg_ros.system import preflight
from tdsg_ros.system.graph import (
    NodeProcess,
    activate_managed,
    call_reset,
    check_alive,
    remove_params_files,
    subscriber_counts,
    wait_ready,
)


@dataclass(kw_only=True)
class GraphOptions:
    """What `tdsg ros up` and `tdsg ros eval` share: the run and how its graph is laid out.

    `RosEvalConfig` extends this with the evaluation's own fields; the ones both have but read
    differently (env, max_steps, record, log_dir: the evaluation defaults them from the run)
    are declared by each."""

    run: str  # run directory (planner and controller load its policy)
    report_latency: bool = False  # planner/controller print latency percentiles on exit
    node_params: dict[str, dict[str, Any]] | None = None  # more -p params per node
    namespace: str = "/"  # every node's namespace (`-r __ns:=`); /clock stays global
    command_interface: str = "auto"  # array | twist (cmd_vel) | auto: twist if the run learned /cmd_vel
    compose: bool = True  # planner + controller in one `agent` process (False: a process each)
    deploy: dict[str, Any] | None = None  # deployment settings (`tdsg eval --set`): deploy.<key> params
    managed: bool = False  # planner + controller as lifecycle nodes (`managed_agent`), activated here


def graph_options(opts: GraphOptions) -> dict[str, Any]:
    """The shared fields of `opts` as keyword arguments (for a `BringupConfig` built from them)."""
    return {f.name: getattr(opts, f.name) for f in fields(GraphOptions)}


@dataclass(kw_only=True)
class BringupConfig(GraphOptions):
    """What `tdsg ros up` / `tdsg ros eval` start. Build it with `for_run` to settle `auto`."""

    env: str  # maze env of the sim bridge, e.g. pointmaze-medium or pointmaze@maps/office.yaml
    mode: str = "lockstep"  # sim bridge mode: lockstep or realtime
    seed: int = 0  # reset seed of the first episode (advanced by one per reset)
    task_id: int = 0  # 0: random start and goal; 1..5: the env's evaluation task
    max_steps: int = 0  # steps per episode (0: the env's evaluation limit)
    record: str | None = None  # bag directory to record into (None: no recorder)
    record_topics: list[str] | None = None  # topics to record (None: the recorder's default list)
    params_file: str | None = None  # a ROS params YAML (config/tdsg.yaml) passed to every node
    log_dir: str | None = None  # where each node's stdout/stderr goes (None: inherit the terminal)

    def __post_init__(self) -> None:
        self.namespace = T.normalize_namespace(self.namespace)

    @classmethod
    def for_run(cls, **kw: Any) -> BringupConfig:
        """The config, its command_interface `auto` settled by `command_interface_of` (the run's dataset)."""
        cfg = cls(**kw)
        if cfg.command_interface == "auto":
            cfg.command_interface = command_interface_of(cfg.run)
        return cfg


def _interface(cfg: BringupConfig) -> str:
    if cfg.command_interface == "auto":  # a programming error: the nodes take array or twist only
        raise ValueError("BringupConfig.command_interface 'auto' is not settled: build it with for_run")
    return cfg.command_interface


def command_topic(cfg: BringupConfig) -> str:
    """The topic the controller commands the sim bridge on (root-namespace name)."""
    return T.CMD_VEL.name if _interface(cfg) == "twist" else T.COMMAND.name


def command_interface_of(run: str | Path) -> str:
    """`twist` if the run's dataset was converted with /cmd_vel as its action topic, else `array`.

    Read from the dataset's embedded metadata (its topic map), the dataset the run's record names."""
    from tdsg_learning.training import rundir

    try:
        meta = rundir.dataset_metadata(run) or {}
    except (OSError, ValueError, KeyError):
        return "array"
    action = ((meta.get("topic_map") or {}).get("action") or {}).get("topic", "")
    return "twist" if action.rstrip("/").endswith(T.CMD_VEL.node_name) else "array"


def _value(v: Any) -> str:
    if isinstance(v, bool):
        return str(v).lower()
    if isinstance(v, list | tuple):
        return "[" + ", ".join(f"'{x}'" for x in v) + "]"
    return str(v)


def camera_on(cfg: BringupConfig) -> bool:
    """Does this graph's sim bridge render camera frames (a camera env)?"""
    return cfg.env.startswith("visual-")


def recorded_topics(cfg: BringupConfig) -> list[str] | None:
    """The recorder's topics: `record_topics`, else for a camera env the default ones plus the camera's
    (so its bag converts back into frames: `tdsg bag convert --camera`), else None (its default)."""
    if cfg.record_topics:
        return list(cfg.record_topics)
    return [t.node_name for t in T.recorded_by_default(camera=True)] if camera_on(cfg) else None


def node_params(cfg: BringupConfig) -> dict[str, dict[str, Any]]:
    """The -p parameters of each node for this configuration."""
    params: dict[str, dict[str, Any]] = {
        "sim_bridge": {
            "env": cfg.env,
            "mode": cfg.mode,
            "seed": cfg.seed,
            "task_id": cfg.task_id,
            "max_steps": cfg.max_steps,
            **({"camera": True} if camera_on(cfg) else {}),  # a camera env renders frames
        },
        "planner": {"run": cfg.run, "report_latency": cfg.report_latency, "env": cfg.env,  # env: checked
                    "sync": cfg.mode == "lockstep"},  # against the run; sync: camera frame pairing
        "controller": {
            "run": cfg.run,
            "sync": cfg.mode == "lockstep",
            "report_latency": cfg.report_latency,
            "command_interface": _interface(cfg),
        },
    }
    if "@" in cfg.env:  # a map env: the sim bridge's `env` names the family, `map` the file
        family, _, path = cfg.env.partition("@")
        params["sim_bridge"].update(env=family, map=str(Path(path).resolve()))
    # No frame_prefix: under a namespace the nodes derive it from their own (robot1/odom, ...), as
    # they do under `ros2 run ... -r __ns:=` and the launch file's `namespace:=`.
    if cfg.record:
        # Source-time stamps (the recorder's default, system time): on one host that is causal
        # order (observation k, its command k, observation k+1), which the converter pairs on.
        # Sim-time stamps are not used: /clock for step k+1 and command k are sent by different
        # processes, and sim time cannot order a command within its step.
        params["recorder"] = {"output": cfg.record, "use_sim_time": False}
        topics = recorded_topics(cfg)
        if topics:
            params["recorder"]["topics"] = topics
    for key, value in (cfg.deploy or {}).items():  # both levels load the policy with them
        for node in ("planner", "controller"):
            params[node][f"deploy.{key}"] = value
    for node, extra in (cfg.node_params or {}).items():
        params.setdefault(node, {}).update(extra)
    return params


def command_line(
    node: str, params: dict[str, Any], params_files: Sequence[str] = (), namespace: str = "/"
) -> list[str]:
    from tdsg_learning.util.process import python_module  # -P: nothing from the caller's directory

    args = [*python_module(f"tdsg_ros.nodes.{node}"), "--ros-args"]
    if namespace != "/":
        args += ["-r", f"__ns:={namespace}"]
    for path in params_files:  # a later file overrides an earlier one
        args += ["--params-file", path]
    for k, v in params.items():
        args += ["-p", f"{k}:={_value(v)}"]
    return args


def agent_params_file(params: dict[str, dict[str, Any]], path: Path) -> Path:
    """The composed agent's parameters as a ROS params file: a section per node.

    Not `-p planner:markers:=false`: rcl targets such a rule at a node of the root namespace
    only, so under `__ns:=/robot1` it would reach no node. `/**/planner` matches in any."""
    import yaml

    sections = {f"/**/{node}": {"ros__parameters": dict(params[node])} for node in ("planner", "controller")}
    path.write_text(yaml.safe_dump(sections, sort_keys=False))
    return path


def with_wait_counts(params: dict[str, dict[str, Any]], cfg: BringupConfig, recorder: bool) -> dict:
    """`params` plus each lockstep publisher's `wait_for_subscribers` (the recorder's reader counted
    only if `recorder`: in one executor it cannot be waited for)."""
    record = cfg.record if recorder else None
    counts = subscriber_counts(cfg.mode, record, recorded_topics(cfg), _interface(cfg) == "twist")
    for name, count in counts.items():
        params[name].setdefault("wait_for_subscribers", count)
    return params


def start(cfg: BringupConfig) -> list[NodeProcess]:
    """Start every process of `cfg`, recorder first (so it misses nothing), each with its log file
    in `cfg.log_dir`. Composed, the planner and controller are one `agent` process whose
    parameters go in a params file (`agent_params_file`), after the user's `params_file`."""
    params = with_wait_counts(node_params(cfg), cfg, recorder=True)
    names = (["recorder"] if "recorder" in params else []) + ["sim_bridge"]
    names += ["managed_agent"] if cfg.managed else ["agent"] if cfg.compose else ["planner", "controller"]
    from tdsg_learning.util.process import child_env

    # child_env: each node dies with this process (run_node's exit_with_parent), so a SIGKILLed
    # `tdsg ros up` leaves no node looping and a recorder finalises its bag. PYTHONSAFEPATH: as -P,
    # for anything the nodes start in turn.
    env = child_env(dict(os.environ, PYTHONUNBUFFERED="1", PYTHONSAFEPATH="1"))
    env.setdefault("MUJOCO_GL", "egl")
    user_files = [cfg.params_file] if cfg.params_file else []
    out: list[NodeProcess] = []
    for name in names:
        log, path, own_file = None, None, None
        if cfg.log_dir:
            Path(cfg.log_dir).mkdir(parents=True, exist_ok=True)
            path = Path(cfg.log_dir) / f"{name}.log"
            log = open(path, "w")  # noqa: SIM115 - closed in stop()
        if name in ("agent", "managed_agent"):
            fd, tmp = tempfile.mkstemp(prefix="tdsg-agent-", suffix=".yaml")
            os.close(fd)
            own_file = agent_params_file(params, Path(tmp))
            args = command_line(name, {}, [*user_files, str(own_file)], cfg.namespace)
        else:
            args = command_line(name, params[name], user_files, cfg.namespace)
        err = subprocess.STDOUT if log else None
        proc = subprocess.Popen(args, env=env, stdout=log, stderr=err, text=True)
        out.append(NodeProcess(name, proc, log, path, own_file))
    return out


def stop(nodes: Sequence[NodeProcess], timeout: float = 15.0) -> dict[str, int]:
    """SIGINT every process (controller or agent first, recorder last, so it records the end), escalate
    if needed."""
    codes: dict[str, int] = {}
    for n in reversed(nodes):  # reverse start order: the recorder stops last
        if n.proc.poll() is None:
            n.proc.send_signal(signal.SIGINT)
        for sig in (None, signal.SIGTERM, signal.SIGKILL):
            if sig is not None and n.proc.poll() is None:
                n.proc.send_signal(sig)
            try:
                n.proc.wait(timeout=timeout)
                break
            except subprocess.TimeoutExpired:
                continue
        codes[n.name] = n.proc.returncode
        if n.log:
            n.log.close()
    remove_params_files(nodes)
    return codes


def up(cfg: BringupConfig, in_process: bool = False, until: Callable[[], bool] | None = None) -> int:
    """`tdsg ros up`: start the nodes, kick the first episode (lockstep), run until Ctrl-C or `until()`."""
    if in_process:
        return up_in_process(cfg, until)
    import rclpy
    from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
    from rclpy.signals import SignalHandlerOptions

    rclpy.init(signal_handler_options=SignalHandlerOptions.SIGTERM)  # SIGINT: Python's (see below)
    probe = rclpy.create_node("tdsg_bringup", namespace=cfg.namespace)
    executor = SingleThreadedExecutor()
    executor.add_node(probe)
    try:  # before the recorder starts: a second loop in this namespace would share its bag
        preflight.check_graph_free(probe, executor)
    except preflight.GraphBusy as exc:
        print(f"tdsg ros up: error: {exc}", file=sys.stderr, flush=True)
        probe.destroy_node()
        rclpy.try_shutdown()
        return 2
    nodes = start(cfg)
    rc = 0
    # Running, Ctrl-C is a flag the loop checks (a KeyboardInterrupt inside an rclpy call once left
    # this process spinning in FastDDS's participant teardown); later ones are ignored.
    interrupt = StopRequest((signal.SIGINT,), ignore_repeats=True)
    try:
        if cfg.managed:  # the lifecycle manager's part: configure and activate both nodes
            activate_managed(probe, executor, nodes)
        wait_ready(probe, executor, bool(cfg.record), nodes, command=command_topic(cfg))
        remove_params_files(nodes)  # read at the nodes' start: gone even if this process is killed
        preflight.check_wired(probe)
        if cfg.mode == "lockstep":
            print(f"tdsg ros up: {call_reset(probe, executor)}", flush=True)
        print("tdsg ros up: running (Ctrl-C stops all nodes)", flush=True)
        interrupt.install()
        watch = preflight.Watch(probe)
        while interrupt.signal is None and (until is None or not until()):
            check_alive(nodes)
            watch.check()
            executor.spin_once(timeout_sec=0.2)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except (RuntimeError, TimeoutError) as exc:
        print(f"tdsg ros up: {exc}", file=sys.stderr, flush=True)
        rc = 1
    except preflight.GraphBusy as exc:  # found late: no episode ran, the new bag holds only theirs
        print(f"tdsg ros up: error: {exc}", file=sys.stderr, flush=True)
        rc = 2
    finally:
        codes = stop(nodes)  # first: the nodes stop even if this process's own teardown hangs
        probe.destroy_node()
        rclpy.try_shutdown()
        interrupt.restore()
        bad = {k: v for k, v in codes.items() if v != 0}
        print(
            f"tdsg ros up: stopped {', '.join(codes)}" + (f" (non-zero exits: {bad})" if bad else ""),
            flush=True,
        )
        if cfg.record and rc == 2:
            shutil.rmtree(cfg.record, ignore_errors=True)  # made by this run's recorder, moments ago
        elif cfg.record:
            print(f"bag written to {cfg.record}", flush=True)
        if bad and rc == 0:
            rc = 1
    return rc


def up_in_process(cfg: BringupConfig, until: Callable[[], bool] | None = None) -> int:
    """All four nodes in one process and one executor (no DDS hop saved, but one interpreter)."""
    import rclpy
    from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
    from rclpy.parameter import Parameter

    from tdsg_ros.nodes.controller import Controller
    from tdsg_ros.nodes.planner import Planner
    from tdsg_ros.nodes.sim_bridge import SimBridge

    params = with_wait_counts(node_params(cfg), cfg, recorder=False)  # see subscriber_counts
    rclpy.init()
    executor = SingleThreadedExecutor()
    probe = rclpy.create_node("tdsg_bringup", namespace=cfg.namespace)
    executor.add_node(probe)
    built = []
    rc = 0
    try:
        preflight.check_graph_free(probe, executor)

        def overrides(name: str) -> list[Parameter]:
            return [Parameter(k, value=v) for k, v in params[name].items() if name != "recorder"]

        ns = cfg.namespace
        built.append(SimBridge(parameter_overrides=overrides("sim_bridge"), namespace=ns))
        from tdsg_ros.nodes.common import load_policy

        policy = load_policy(cfg.run, "planner", cfg.deploy)  # one policy object serves both levels
        built.append(Planner(policy=policy, parameter_overrides=overrides("planner"), namespace=ns))
        built.append(Controller(policy=policy, parameter_overrides=overrides("controller"), namespace=ns))
        if cfg.record:
            from tdsg_ros.nodes.recorder import Recorder

            sim_time = Parameter("use_sim_time", value=bool(params["recorder"]["use_sim_time"]))
            built.append(
                Recorder(output=cfg.record, topics=recorded_topics(cfg), parameter_overrides=[sim_time],
                         namespace=ns)  # fmt: skip
            )
        for n in built:
            executor.add_node(n)
        from tdsg_ros.nodes.common import freeze_startup_objects

        freeze_startup_objects()
        wait_ready(probe, executor, bool(cfg.record), [], command=command_topic(cfg))
        if cfg.mode == "lockstep":
            print(f"tdsg ros up: {call_reset(probe, executor)}", flush=True)
        print("tdsg ros up: running in one process (Ctrl-C stops)", flush=True)
        # From here Ctrl-C is a flag the loop checks between spins: raised as KeyboardInterrupt
        # inside an rclpy call, it made a clean stop exit 1 (see util.stop).
        stop = StopRequest((signal.SIGINT,))
        stop.install()
        watch = preflight.Watch(probe)
        try:
            while stop.signal is None and (until is None or not until()):
                watch.check()
                executor.spin_once(timeout_sec=0.2)
        finally:
            stop.restore()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except preflight.GraphBusy as exc:
        print(f"tdsg ros up: error: {exc}", file=sys.stderr, flush=True)
        rc = 2
    except Exception as exc:
        print(f"tdsg ros up: {exc}", file=sys.stderr, flush=True)
        rc = 1
    finally:
        for n in [*reversed(built), probe]:
            finish = getattr(n, "close", None) or getattr(n, "on_shutdown", None)
            if finish is not None:
                finish()
            n.destroy_node()
        executor.shutdown()
        rclpy.try_shutdown()
        if cfg.record:
            print(f"bag written to {cfg.record}", flush=True)
    return rc
