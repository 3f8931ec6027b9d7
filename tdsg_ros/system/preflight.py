"""What `tdsg ros up`, `tdsg ros eval` and the launch file refuse before any node starts.

A node refuses a bad run or env seconds after the others started (the bridge then loops on
alone, a recorder has begun its bag): the same checks here fail at once, with exit 2 and one
line. `resolve_env` and `check_weights` read files only; `check_graph_free` looks at the ROS
graph for another tdsg graph in the namespace, since two loops on one domain and namespace
silently record, pair and convert each other's messages (1,491 observations against 769
commands in one bag).
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

from tdsg_ros import topics as T

# The namespaced topics our nodes publish: any other publisher on them is a second loop (or a bag
# being played into ours). /goal_pose is left out: RViz and users publish it by design; /clock and
# /tf stay global, shared by namespaced robots by design.
OWN_TOPICS: tuple[T.Topic, ...] = (
    T.OBSERVATION, T.ODOM, T.JOINT_STATES, T.GOAL, T.SUBGOAL, T.COMMAND, T.CMD_VEL, T.MARKERS,
    T.EPISODE, T.SUCCESS, T.EPISODE_END, T.MAP,
)  # fmt: skip
NODE_NAMES = ("sim_bridge", "planner", "controller", "recorder")
# One publisher each in our own running graph: more is a foreign loop appearing mid-run.
SINGLE_WRITER: tuple[T.Topic, ...] = (T.OBSERVATION, T.COMMAND, T.CMD_VEL)
# How long a fresh participant listens for the graph before it is judged free: a busy lockstep loop on
# the loaded 2-core VM answered a newcomer's discovery only after 2 s in 1 of 4 trials.
DISCOVERY_S = 3.0
UNNAMED = "a node not yet named"  # a publisher whose participant's node name has not arrived


class GraphBusy(ValueError):
    """Another tdsg graph (or a publisher on its topics) is on this domain and namespace."""


def resolve_env(run: str, env: str | None = None, map_path: str | None = None) -> str:
    """The env to run `run` on: `env` (+ `map_path`), else the run's own (a map: its copy in the run).

    Checked before any node starts: the run's config.json, the env's name, that the env observes
    what the run was trained on (an ant run on a point maze: the planner refuses it), and for a map
    that it is the maze the run was trained on. ValueError/OSError naming the run or the env."""
    from tdsg_learning.envs import map_runs, registry
    from tdsg_learning.training import env_check, rundir

    try:
        record = rundir.read_record(run)
    except (ValueError, OSError) as exc:
        raise ValueError(f"run {run}: {exc}") from None
    trained = record["env"]
    if map_path:
        env = registry.with_map(env or trained, map_path)
    if env:
        env_check.check_env(env)
        check_fields(run, record, env)
        check_camera(run, record, env)
        map_runs.check_run_env(run, trained, env)
        return registry.canonical(env)
    return map_runs.env_for_run(run, trained)


def check_camera(run: str, record: dict[str, Any], env: str) -> None:
    """ValueError unless a camera run (one trained with an image encoder) gets a camera env whose
    frames have its size: on a state env no frame would come and every command would be a zero
    one after a timeout (1 step/s), on another size every frame would be refused."""
    from tdsg_learning.envs import registry
    from tdsg_learning.envs.camera import CameraConfig

    shape = (record.get("config") or {}).get("image_shape")
    if not shape:
        return
    if not registry.is_visual(env):
        raise ValueError(
            f"run {run} reads camera frames ({record.get('method')}, frames {list(shape)}); run it on a "
            f"camera env ({', '.join(registry.VISUAL_ENV_NAMES)}), not {env!r}"
        )
    cam = CameraConfig()
    if tuple(shape) != (cam.height, cam.width, 3):
        raise ValueError(
            f"run {run} was trained on {list(shape)} frames, but {env}'s camera gives "
            f"{[cam.height, cam.width, 3]}"
        )


def check_fields(run: str, record: dict[str, Any], env: str) -> None:
    """ValueError unless `env` observes the fields the run was trained on (the planner's own check)."""
    from tdsg_learning.envs import registry
    from tdsg_learning.envs.env import ANT_FIELDS, POINT_FIELDS

    fields = list(record.get("observation_fields") or [])
    observed = list(POINT_FIELDS if registry.parse_name(env)[0] == "point" else ANT_FIELDS)
    if fields and fields != observed:
        raise ValueError(
            f"run {run} was trained on observation fields {fields}, but env {env!r} observes {observed}"
        )


def check_weights(run: str) -> None:
    """The run's weights file exists: without it the planner exits seconds after the bridge started
    (FileNotFoundError, the message `tdsg eval` gives for the same run)."""
    from tdsg_learning.training import rundir

    weights = Path(run) / rundir.WEIGHTS
    if not weights.is_file():
        raise FileNotFoundError(f"{weights}: no weights (training did not finish?)")


def check_deploy(run: str, deploy: dict[str, Any]) -> None:
    """ValueError unless every `--set` key is a deployment setting of the run's method with a valid
    value (`agents.load_policy`'s check, without loading the weights)."""
    if not deploy:
        return
    from tdsg_learning import agents
    from tdsg_learning.training import config_check

    record = agents.read_record(run)
    agent = agents.agent_module(record["method"])
    allowed = tuple(getattr(agent, "DEPLOYMENT_FIELDS", ()))
    for key in deploy:
        if key not in allowed:
            can = ", ".join(allowed) or "none"
            raise ValueError(f"--set {key}: not a deployment setting of {record['method']} (those: {can})")
    values = config_check.check_overrides(agent.Config, deploy, "--set")
    try:  # a field's choices are its Config's own __post_init__ checks
        agent.Config(**{**record["config"], **values})
    except (TypeError, ValueError) as exc:
        raise ValueError(f"--set {', '.join(f'{k}={v!r}' for k, v in deploy.items())}: {exc}") from None


def foreign(node: Any, topics: tuple[T.Topic, ...] = OWN_TOPICS, limit: int = 0) -> list[str]:
    """'topic (by /ns/node)' for each of `topics` in `node`'s namespace with more than `limit`
    publishers, and '/ns/name (node)' for each tdsg node name already there when `limit` is 0."""
    ns = node.get_namespace()
    found = []
    for topic in topics:
        name = topic.resolve(ns)
        pubs = node.get_publishers_info_by_topic(name)
        if len(pubs) > limit:
            # Fast DDS may report an endpoint before the node name of its participant arrives.
            who = sorted(
                {T.resolve(p.node_name, p.node_namespace) for p in pubs if "_UNKNOWN_" not in p.node_name}
            )
            found.append(f"{name} (published by {', '.join(who) or UNNAMED})")
    if limit == 0:
        there = {T.resolve(n, s) for n, s in node.get_node_names_and_namespaces()}
        found += [f"{T.resolve(n, ns)} (node)" for n in NODE_NAMES if T.resolve(n, ns) in there]
    return found


def _unnamed(found: list[str]) -> bool:
    """Whether a publisher in `foreign`'s findings still waits for its node's name."""
    return any(UNNAMED in f for f in found)


def check_graph_free(node: Any, executor: Any, window_s: float = DISCOVERY_S) -> None:
    """GraphBusy naming what is there if another tdsg graph or a publisher on our topics is found in
    `node`'s namespace within `window_s` of listening (discovery on one host takes well under 1 s
    when idle). TDSG_DISCOVERY_S overrides the window (0: skip, leaving it to `check_wired`)."""
    import os

    window_s = float(os.environ.get("TDSG_DISCOVERY_S", window_s))
    if window_s <= 0:
        return
    end = time.monotonic() + window_s
    while True:
        executor.spin_once(timeout_sec=0.1)
        found = foreign(node)
        if found or time.monotonic() >= end:
            break
    if not found:
        return
    # Discovery arrives piecemeal (a participant, then its endpoints, then node names): report once
    # nothing new came for half a second and every publisher found has its node name, or after 3 s
    # (under load a name can trail its endpoints by more than half a second).
    last, quiet, give_up = found, time.monotonic() + 0.5, time.monotonic() + 3.0
    while time.monotonic() < give_up and (time.monotonic() < quiet or _unnamed(found)):
        executor.spin_once(timeout_sec=0.1)
        found = foreign(node) or found
        if found != last:
            last, quiet = found, time.monotonic() + 0.5
    rest = [f.split(" (")[0] for f in found[1:]]
    raise GraphBusy(
        f"namespace {node.get_namespace()} on ROS_DOMAIN_ID {_domain()} already has tdsg topics or "
        f"nodes: {found[0]}{', and ' + ', '.join(rest) if rest else ''}; stop that graph, or use "
        "another --namespace or ROS_DOMAIN_ID (two loops would record and pair each other's messages)"
    )


def second_writer(node: Any) -> str:
    """'' while each single-writer topic has at most one publisher, else what has more (mid-run)."""
    return "; ".join(foreign(node, SINGLE_WRITER, limit=1))


class Watch:
    """Mid-run: a second writer on the observation or command topic. A graph started beside ours
    that missed us in its first window sees us once its own nodes are up and withdraws (`check_wired`),
    so one is only reported at first; one that stays PERSIST_S (a loop that started at the same
    moment, a bag played into ours) stops the graph before the bag mixes two robots."""

    PERIOD_S = 1.0
    PERSIST_S = 15.0

    def __init__(self, probe: Any) -> None:
        self.probe, self.next = probe, time.monotonic() + self.PERIOD_S
        self.since: float | None = None  # when the second writer was first seen

    def check(self) -> None:
        now = time.monotonic()
        if now < self.next:
            return
        self.next = now + self.PERIOD_S
        found = second_writer(self.probe)
        if not found:
            self.since = None
            return
        if self.since is None:
            self.since = now
            print(f"tdsg ros up: warning: another loop appeared in this namespace: {found}", flush=True)
        elif now - self.since >= self.PERSIST_S:
            raise RuntimeError(
                f"another loop stayed in this namespace for {self.PERSIST_S:.0f} s: {found}; stopping"
            )


def check_wired(node: Any) -> None:
    """After our nodes are wired and before any episode: GraphBusy if another loop writes our
    observation or command topic (one that `check_graph_free` missed: discovery on a loaded host
    can take longer than its window; by now our nodes' start-up gave it seconds more)."""
    found = second_writer(node)
    if found:
        raise GraphBusy(
            f"namespace {node.get_namespace()} on ROS_DOMAIN_ID {_domain()}: another loop writes our "
            f"topics: {found}; stop that graph, or use another --namespace or ROS_DOMAIN_ID"
        )


def _domain() -> str:
    import os

    return os.environ.get("ROS_DOMAIN_ID", "0") or "0"
