"""What `launch/tdsg.launch.py` starts, decided before it starts anything.

The launch file declares `ARGUMENTS` and hands their values to `plan()`, which checks every one
of them (and the run, the env, the map, the bag directory) and returns each process's
parameters: the same `bringup.node_params` that `tdsg ros up` uses, so the two bring-ups start
the same graph. A bad argument is a `LaunchArgumentError` raised before the first node starts:
evaluated lazily, as launch conditions are, `compose:=maybe` failed only when the launch reached
the agent, with the sim bridge already running (and left running, orphaned, after the error).

No `launch` import here: this module is tested without ROS's launch packages (they have no
wheels), and the launch file stays a thin translation of `LaunchPlan.processes()` into `Node`s.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from tdsg_ros import topics as T
from tdsg_ros.system import bringup, preflight


class LaunchArgumentError(ValueError):
    """A launch argument (or what it names) is unusable; the message names the argument."""


@dataclass(frozen=True)
class Argument:
    name: str
    default: str | None  # None: required
    description: str


# Defaults as `tdsg ros up`'s: lockstep, task 1, the run's env, the command interface the run learned.
ARGUMENTS: tuple[Argument, ...] = (
    Argument("run", None, "run directory from `tdsg train` (required)"),
    Argument("env", "", "maze env (empty: the run's; with map: the family, pointmaze or antmaze)"),
    Argument("map", "", "a ROS map YAML or text grid as the maze (must be the run's map)"),
    Argument("mode", "lockstep", "lockstep (waits for the ~/reset call, one step per command) or realtime"),
    Argument("task", "1", "first episode: task 1..5 of the env, 0 = random start and goal"),
    Argument("seed", "0", "reset seed of the first episode (advanced by one per reset)"),
    Argument("max_steps", "0", "steps per episode (0: 2000 on giant mazes, 1000 elsewhere)"),
    Argument("record", "", "record into this new bag directory (empty: no recorder)"),
    Argument("namespace", "", "namespace of every node, e.g. robot1 (/clock and /tf stay global)"),
    Argument("frame_prefix", "", "TF frame prefix (empty: from the namespace, robot1/; '/': none)"),
    Argument("command_interface", "auto", "array, twist (cmd_vel) or auto: twist if the run learned cmd_vel"),
    Argument("compose", "true", "planner and controller in one agent process (false: a process each)"),
    Argument("managed", "false", "planner and controller as lifecycle nodes (managed_agent): they start "
             "unconfigured; ros2 lifecycle set /planner configure, then activate (each node)"),
    Argument("deploy", "", "deployment settings KEY=VALUE[,KEY=VALUE] (JSON values), as tdsg eval "
             "--set, e.g. direct_goal=false: the nodes' deploy.KEY parameters"),
)
_TRUE, _FALSE = ("true", "1"), ("false", "0")  # what launch's IfCondition accepts, any case


@dataclass(frozen=True)
class Process:
    executable: str
    name: str | None  # node-name remap; None for the agent (a remap would rename both its nodes)
    parameters: dict[str, Any]


@dataclass(frozen=True)
class LaunchPlan:
    namespace: str  # normalized, "/" for the root
    compose: bool
    params: dict[str, dict[str, Any]]  # node -> parameters (bringup.node_params)
    managed: bool = False  # the lifecycle pair (managed_agent) in place of the agent

    def processes(self) -> list[Process]:
        """The processes in start order: the recorder first (it misses nothing), then the bridge."""
        out = [Process("recorder", "recorder", self.params["recorder"])] if "recorder" in self.params else []
        out.append(Process("sim_bridge", "sim_bridge", self.params["sim_bridge"]))
        if self.compose or self.managed:
            exe = "managed_agent" if self.managed else "agent"
            out.append(Process(exe, None, _merged(self.params["planner"], self.params["controller"])))
        else:
            out += [Process(n, n, self.params[n]) for n in ("planner", "controller")]
        return out


def _merged(planner: dict[str, Any], controller: dict[str, Any]) -> dict[str, Any]:
    """One dict for the composed agent: launch_ros gives it to every node of the process, and each
    node takes the keys it declares. A key both nodes take must then mean the same to both."""
    clash = {k for k in planner.keys() & controller.keys() if planner[k] != controller[k]}
    if clash:  # a bug in node_params, not a user error
        raise AssertionError(f"planner and controller parameters differ on {sorted(clash)}")
    return {**planner, **controller}


def _bool(name: str, value: str) -> bool:
    if value.strip().lower() in _TRUE:
        return True
    if value.strip().lower() in _FALSE:
        return False
    raise LaunchArgumentError(f"launch argument '{name}' = {value!r}: expected true or false")


def _int(name: str, value: str, low: int, high: int | None = None) -> int:
    try:
        number = int(value.strip())
    except ValueError:
        number = None
    if number is None or number < low or (high is not None and number > high):
        span = f"{low}..{high}" if high is not None else f">= {low}"
        raise LaunchArgumentError(f"launch argument '{name}' = {value!r}: expected an integer {span}")
    return number


def _choice(name: str, value: str, choices: tuple[str, ...]) -> str:
    if value not in choices:
        expected = ", ".join(choices)
        raise LaunchArgumentError(f"launch argument '{name}' = {value!r}: expected one of {expected}")
    return value


def _deploy(value: str) -> dict[str, Any]:
    """`direct_goal=false,ego_pool=window` -> {'direct_goal': False, 'ego_pool': 'window'} (JSON values,
    bare strings as they are, as `tdsg eval --set` reads them)."""
    import json

    out: dict[str, Any] = {}
    for item in filter(None, (i.strip() for i in value.split(","))):
        key, eq, raw = item.partition("=")
        if not eq or not key.strip():
            raise LaunchArgumentError(f"launch argument 'deploy' = {value!r}: expected KEY=VALUE[,KEY=VALUE]")
        try:
            out[key.strip()] = json.loads(raw)
        except json.JSONDecodeError:
            out[key.strip()] = raw
    return out


def plan(values: Mapping[str, str]) -> LaunchPlan:
    """Check every launch argument and return what to start; LaunchArgumentError on the first bad one.

    `values`: argument name -> its string value (missing ones take `ARGUMENTS`' defaults)."""
    from tdsg_ros.nodes.controller import INTERFACES
    from tdsg_ros.nodes.sim_bridge import MODES

    v = {a.name: a.default for a in ARGUMENTS} | dict(values)
    unknown = sorted(set(v) - {a.name for a in ARGUMENTS})
    if unknown:
        raise LaunchArgumentError(f"unknown launch argument(s) {unknown}")
    if not v["run"]:
        raise LaunchArgumentError("launch argument 'run' is required (a run directory from `tdsg train`)")
    compose, managed = _bool("compose", v["compose"]), _bool("managed", v["managed"])
    if managed and not compose:
        raise LaunchArgumentError("launch arguments managed:=true and compose:=false exclude each other")
    deploy = _deploy(v["deploy"])
    mode = _choice("mode", v["mode"], MODES)
    interface = _choice("command_interface", v["command_interface"], ("auto", *INTERFACES))
    task, seed = _int("task", v["task"], 0, 5), _int("seed", v["seed"], 0)
    max_steps = _int("max_steps", v["max_steps"], 0)
    try:
        namespace = T.normalize_namespace(v["namespace"])
    except ValueError as exc:
        raise LaunchArgumentError(f"launch argument 'namespace': {exc}") from None
    try:
        env = preflight.resolve_env(v["run"], v["env"] or None, v["map"] or None)
        preflight.check_weights(v["run"])
    except (ValueError, OSError) as exc:
        raise LaunchArgumentError(f"launch arguments run/env/map: {exc}") from None
    try:
        preflight.check_deploy(v["run"], deploy)
    except ValueError as exc:
        raise LaunchArgumentError(f"launch argument 'deploy': {exc}") from None
    record = v["record"]
    if record and Path(record).exists():
        raise LaunchArgumentError(f"launch argument 'record' = {record!r}: exists (bags are not overwritten)")
    cfg = bringup.BringupConfig.for_run(
        run=v["run"], env=env, mode=mode, seed=seed, task_id=task, max_steps=max_steps,
        record=record or None, namespace=namespace, command_interface=interface, compose=compose,
        deploy=deploy,
    )  # fmt: skip
    params = bringup.node_params(cfg)
    if v["frame_prefix"]:  # else each node derives it from its namespace
        for node in ("sim_bridge", "planner"):
            params[node]["frame_prefix"] = v["frame_prefix"]
    return LaunchPlan(namespace=namespace, compose=compose, params=params, managed=managed)
