"""Closed-loop evaluation over DDS: `tdsg ros eval --run RUN --env NAME --episodes K`.

The same episodes as `tdsg eval` (`tdsg_learning.evaluation.rollouts.episode_specs`: the
env's 5 tasks, K episodes each, episode k with reset seed `seed·100003 + k`), but run
through the deployed graph: sim bridge (lockstep), the planner and controller (composed in
one `agent` process unless `compose` is off), and a recorder writing every episode into
one bag (episodes delimited by /tdsg/episode, which `tdsg bag convert` splits on). A
driver node sets the bridge's `task_id`/`seed` parameters, calls /sim_bridge/reset, and
waits for the bridge's /tdsg/episode_end (once per episode, after the controller has
answered the final observation). Without a recording it takes no per-step message, so only
the sim bridge and the agent wake on each step. With one, it also counts the commands until
the final answer has reached it, so that the final answer is out on the graph before the
next reset. The recorder stamps each message with its send time and writes in that order,
so the reset cannot overtake that answer in the bag even when it reaches the recorder late.

Output: `RUN/eval-ros.json` (per-episode results, per-task and overall success
with 95% Wilson intervals, loop rate) unless told otherwise, written atomically.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from tdsg_learning.util.atomic import write_json
from tdsg_ros.system.bringup import BringupConfig, GraphOptions, graph_options

COUNTING_DEPTH = 100_000  # commands the evaluator's reader holds: more than any episode has


def counting_qos(topic: Any) -> Any:
    """The evaluator's profile for counting a command topic: the topic's, with a history deep
    enough to hold a whole episode. With the topic's depth (10) the DDS reader drops the oldest
    commands whenever the evaluator is descheduled for more than 10 steps (a loaded machine), the
    count never reaches the episode's steps, and the episode times out although nothing was lost
    on the graph (`tdsg demo --fast` under load 5 on 2 cores: 994 of 1001)."""
    from rclpy.qos import HistoryPolicy

    from tdsg_ros.nodes import qos

    profile = qos.profile(topic)
    profile.history = HistoryPolicy.KEEP_LAST
    profile.depth = COUNTING_DEPTH
    return profile


@dataclass(kw_only=True)
class RosEvalConfig(GraphOptions):
    """One `tdsg ros eval` invocation: `tdsg ros up`'s graph options (run, report_latency,
    node_params, namespace, command_interface, compose, deploy, managed) and the evaluation's own
    fields."""

    env: str | None = None  # env name (default: the run's env)
    episodes: int = 10  # episodes per task of the suite
    seed: int = 0  # seed of the reset noise (same meaning as `tdsg eval --seed`)
    max_steps: int | None = None  # step limit (default: the env's evaluation limit)
    record: str | None = None  # bag directory (default: RUN/ros-eval-bag; "" disables recording)
    out: str | None = None  # JSON path (default: RUN/eval-ros.json)
    log_dir: str | None = None  # node logs (default: RUN/ros-eval-logs)
    stall_timeout: float = 20.0  # seconds beyond limit / MIN_STEPS_PER_S before an episode is stalled
    progress: bool = True  # progress over episodes (util.progress)


# The slowest loop an episode is waited for (steps/s), 1/20 of the 400 the deployed loop targets.
MIN_STEPS_PER_S = 20.0


@dataclass
class _Plan:
    """What an evaluation runs, settled before any node starts."""

    run: Path
    method: str | None  # the run's method, as its record names it
    env: str
    limit: int  # steps per episode
    specs: list[Any]  # rollouts.EpisodeSpec of every episode, in order
    record: str | None  # bag directory, None: no recording
    out: Path
    graph: BringupConfig


def _plan(cfg: RosEvalConfig) -> _Plan:
    from tdsg_learning.envs import map_runs, tasks
    from tdsg_learning.evaluation import rollouts
    from tdsg_learning.training import rundir

    run = Path(cfg.run)
    config = rundir.read_record(run) if (run / rundir.CONFIG).is_file() else {}
    trained = config.get("env")
    env_name = cfg.env or trained
    if not env_name:
        raise ValueError(f"--env is required: {run}/{rundir.CONFIG} names no env")
    if trained:  # the run's own copy of its map; another maze is refused, naming both
        map_runs.check_run_env(run, trained, env_name)
        env_name = map_runs.env_for_run(run, env_name) if env_name == trained else env_name
    limit = int(cfg.max_steps or tasks.max_steps(env_name))
    specs = rollouts.episode_specs(env_name, "suite", cfg.episodes, cfg.seed)
    record = str(run / "ros-eval-bag") if cfg.record is None else (cfg.record or None)
    if record and Path(record).exists():
        raise FileExistsError(f"bag {record} already exists (pass --record NEW_DIR)")
    out = Path(cfg.out) if cfg.out else run / "eval-ros.json"
    graph = BringupConfig.for_run(
        **{
            **graph_options(cfg),
            # No RViz in an evaluation: the per-step subgoal marker would cost ~1 ms of planner time.
            "node_params": {"planner": {"markers": False}, **(cfg.node_params or {})},
        },
        env=env_name,
        mode="lockstep",
        max_steps=limit,
        record=record,
        log_dir=cfg.log_dir or str(run / "ros-eval-logs"),
    )
    return _Plan(run, config.get("method"), env_name, limit, specs, record, out, graph)


class _Driver:
    """The evaluator's node: sets each episode's task and seed on the bridge, resets it, and waits
    for the episode's end (and, recording, for its final command)."""

    def __init__(self, graph: BringupConfig, nodes: list[Any], stall_timeout: float) -> None:
        import rclpy
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.parameter_client import AsyncParameterClient
        from std_msgs.msg import UInt32, UInt32MultiArray

        from tdsg_ros import topics as T
        from tdsg_ros.nodes import qos
        from tdsg_ros.nodes.hot_spin import HotSpinner

        self.graph, self.nodes, self.stall_timeout = graph, nodes, stall_timeout
        self.record = bool(graph.record)
        self.node = rclpy.create_node("tdsg_ros_eval", namespace=graph.namespace)
        self.executor = SingleThreadedExecutor()
        self.executor.add_node(self.node)
        self.spinner = HotSpinner(self.executor, self.node)
        self.episode = -1  # the bridge's index of the current episode (latched /tdsg/episode)
        self.ends: dict[int, tuple[int, bool]] = {}  # episode index -> (steps, success)
        self.commands = 0  # commands seen this episode (counted only while recording)
        self.node.create_subscription(UInt32, T.EPISODE.node_name, self._on_episode, qos.EPISODE)
        self.node.create_subscription(
            UInt32MultiArray, T.EPISODE_END.node_name, self._on_end, qos.EPISODE_END
        )
        if self.record:
            self._count_commands()
        self.params = AsyncParameterClient(self.node, T.resolve(T.SIM_BRIDGE, graph.namespace))

    def _on_end(self, msg: Any) -> None:
        if len(msg.data) == 3:
            self.ends[int(msg.data[0])] = (int(msg.data[1]), bool(msg.data[2]))

    def _on_episode(self, msg: Any) -> None:
        self.episode = int(msg.data)

    def _on_command(self, msg: Any) -> None:
        self.commands += 1

    def _count_commands(self) -> None:
        from tdsg_ros import topics as T

        if self.graph.command_interface == "twist":
            from geometry_msgs.msg import Twist

            self.node.create_subscription(
                Twist, T.CMD_VEL.node_name, self._on_command, counting_qos(T.CMD_VEL)
            )
        else:
            from std_msgs.msg import Float64MultiArray

            self.node.create_subscription(
                Float64MultiArray, T.COMMAND.node_name, self._on_command, counting_qos(T.COMMAND)
            )

    def wait_ready(self) -> None:
        from tdsg_ros.system import bringup, graph

        if self.graph.managed:  # the lifecycle manager's part: configure and activate both nodes
            graph.activate_managed(self.node, self.executor, self.nodes)
        graph.wait_ready(
            self.node, self.executor, self.record, self.nodes, command=bringup.command_topic(self.graph)
        )
        if not self.params.wait_for_services(timeout_sec=30):
            raise TimeoutError("the sim bridge's parameter services are not available")

    def _spin_while(self, busy: Callable[[], bool], seconds: float, step: float, alive: bool = False) -> None:
        """Spin while `busy()` and for at most `seconds` (checking the node processes if `alive`)."""
        from tdsg_ros.system import graph

        end = time.monotonic() + seconds
        while busy() and time.monotonic() < end:
            self.spinner.spin_once(step)
            if alive:
                graph.check_alive(self.nodes)

    def _set_task(self, spec: Any) -> None:
        from rclpy.parameter import Parameter

        future = self.params.set_parameters(
            [Parameter("task_id", value=spec.task_id), Parameter("seed", value=spec.seed)]
        )
        self.executor.spin_until_future_complete(future, timeout_sec=30)
        if not future.done() or not all(r.successful for r in future.result().results):
            raise RuntimeError(f"setting task_id={spec.task_id}, seed={spec.seed} on sim_bridge failed")

    def run_episode(self, spec: Any, limit: int) -> tuple[int, bool, float]:
        """One episode: (steps, success, seconds from the reset to its final command)."""
        from tdsg_ros.system import graph, preflight

        other = preflight.second_writer(self.node)  # a loop started with ours, unseen before it
        if other:
            raise RuntimeError(f"episode {spec.index}: another loop appeared in this namespace: {other}")
        self._set_task(spec)
        before = self.episode
        self.commands = 0
        t0 = time.perf_counter()
        graph.call_reset(self.node, self.executor)
        # The bridge publishes the new index before it answers the reset; it may land a spin later.
        self._spin_while(lambda: self.episode == before, self.stall_timeout, 0.05)
        if self.episode == before:
            raise TimeoutError(f"episode {spec.index}: no /tdsg/episode after the reset")
        current = self.episode
        wait = self.stall_timeout + limit / MIN_STEPS_PER_S
        self._spin_while(lambda: current not in self.ends, wait, 0.1, alive=True)
        if current not in self.ends:
            raise TimeoutError(
                f"episode {spec.index}: no /tdsg/episode_end within {wait:.0f}s of the reset "
                f"(limit {limit} steps; the controller must also answer the final observation; "
                f"node logs in {self.graph.log_dir})"
            )
        steps, ok = self.ends.pop(current)
        self._spin_while(lambda: self.record and self.commands < steps + 1, self.stall_timeout, 0.05)
        if self.record and self.commands < steps + 1:
            raise TimeoutError(
                f"episode {spec.index}: the final command did not reach the evaluator within "
                f"{self.stall_timeout}s ({self.commands} of {steps + 1}; logs in {self.graph.log_dir})"
            )
        return steps, ok, time.perf_counter() - t0

    def close(self) -> None:
        self.node.destroy_node()


def evaluate(cfg: RosEvalConfig) -> dict[str, Any]:
    """Run the evaluation; returns the summary that is also written to `out`."""
    import rclpy

    from tdsg_learning.envs import registry
    from tdsg_learning.util import progress
    from tdsg_ros.system import bringup, preflight

    plan = _plan(cfg)
    rclpy.init()
    driver = _Driver(plan.graph, [], cfg.stall_timeout)
    try:  # before the recorder starts: a second loop in this namespace would share its bag
        preflight.check_graph_free(driver.node, driver.executor)
    except preflight.GraphBusy:
        driver.close()
        rclpy.try_shutdown()
        raise
    nodes = driver.nodes = bringup.start(plan.graph)
    results: list[dict[str, Any]] = []
    t_loop = 0.0
    busy = False
    try:
        driver.wait_ready()
        preflight.check_wired(driver.node)
        bar = progress.bar(
            plan.specs, desc=f"ros eval {registry.label(plan.env)}", unit="ep", enabled=cfg.progress
        )
        for spec in bar:
            steps, ok, seconds = driver.run_episode(spec, plan.limit)
            t_loop += seconds
            results.append(_episode_row(spec, ok, steps))
            bar.set_postfix(success=f"{sum(r['success'] for r in results)}/{len(results)}")
        bar.close()
    except preflight.GraphBusy:
        busy = True
        raise
    finally:
        driver.close()
        rclpy.try_shutdown()
        codes = bringup.stop(nodes)
        if busy and plan.record:  # found late: no episode ran, the new bag holds only the other loop's
            import shutil

            shutil.rmtree(plan.record, ignore_errors=True)
    bad = {k: v for k, v in codes.items() if v != 0}
    if bad:
        raise RuntimeError(f"nodes exited with non-zero codes {bad} (logs in {plan.graph.log_dir})")
    summary = _summary(cfg, plan, results, t_loop)
    write_json(plan.out, summary, sort_keys=False)
    summary["out"] = str(plan.out)
    return summary


def _episode_row(spec: Any, ok: bool, steps: int) -> dict[str, Any]:
    return {
        "index": spec.index,
        "task_id": spec.task_id,
        "start_cell": list(spec.start_cell),
        "goal_cell": list(spec.goal_cell),
        "seed": spec.seed,
        "success": ok,
        "steps": steps,
    }


def _rate(rows: list[dict[str, Any]]) -> dict[str, Any]:
    from tdsg_learning.evaluation import stats

    k = sum(r["success"] for r in rows)
    lo, hi = stats.wilson_interval(k, len(rows))
    return {"success_rate": k / max(len(rows), 1), "ci95": [lo, hi], "episodes": len(rows)}


def _summary(cfg: RosEvalConfig, plan: _Plan, results: list[dict[str, Any]], t_loop: float) -> dict[str, Any]:
    steps_total = sum(r["steps"] for r in results)
    per_task = {
        str(t): _rate([r for r in results if r["task_id"] == t])
        for t in sorted({r["task_id"] for r in results})
    }
    return {
        "run": str(plan.run),
        "env": plan.env,
        "method": plan.method,
        "seed": cfg.seed,
        "episodes_per_task": cfg.episodes,
        "max_steps": plan.limit,
        "transport": "ros2-dds-lockstep",
        "command_interface": plan.graph.command_interface,
        "deploy": dict(cfg.deploy or {}),  # the deployment settings changed, as in `tdsg eval`'s JSON
        "overall": _rate(results),
        "per_task": per_task,
        "episodes": results,
        "steps": steps_total,
        "steps_per_s": steps_total / t_loop if t_loop > 0 else 0.0,
        "bag": plan.record,
        "config": asdict(cfg),
    }
