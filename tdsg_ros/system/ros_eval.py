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

import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from tdsg_learning.util.atomic import write_json


@dataclass
class RosEvalConfig:
    """One `tdsg ros eval` invocation."""

    run: str  # run directory
    env: str | None = None  # env name (default: the run's env)
    episodes: int = 10  # episodes per task of the suite
    seed: int = 0  # seed of the reset noise (same meaning as `tdsg eval --seed`)
    max_steps: int | None = None  # step limit (default: the env's evaluation limit)
    record: str | None = None  # bag directory (default: RUN/ros-eval-bag; "" disables recording)
    out: str | None = None  # JSON path (default: RUN/eval-ros.json)
    log_dir: str | None = None  # node logs (default: RUN/ros-eval-logs)
    stall_timeout: float = 20.0  # seconds beyond limit / MIN_STEPS_PER_S before an episode is stalled
    progress: bool = True  # tqdm bar over episodes
    report_latency: bool = False  # planner/controller write latency percentiles into their logs
    node_params: dict[str, dict[str, Any]] | None = None  # extra -p parameters per node (bench options)
    namespace: str = "/"  # namespace of the evaluated graph (`-r __ns:=`), e.g. /robot1
    command_interface: str = "auto"  # array | twist | auto (twist if the run learned /cmd_vel)
    compose: bool = True  # planner + controller in one `agent` process (False: a process each)


# The slowest loop an episode is waited for (steps/s), 1/20 of the 400 the deployed loop targets.
MIN_STEPS_PER_S = 20.0


def evaluate(cfg: RosEvalConfig) -> dict[str, Any]:
    """Run the evaluation; returns the summary that is also written to `out`."""
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.parameter import Parameter
    from rclpy.parameter_client import AsyncParameterClient
    from std_msgs.msg import UInt32, UInt32MultiArray
    from tqdm import tqdm

    from tdsg_learning.envs import registry, tasks
    from tdsg_learning.evaluation import rollouts, stats
    from tdsg_ros import topics as T
    from tdsg_ros.nodes import qos
    from tdsg_ros.nodes.hot_spin import HotSpinner
    from tdsg_ros.system import bringup, graph

    run = Path(cfg.run)
    config = json.loads((run / "config.json").read_text()) if (run / "config.json").is_file() else {}
    from tdsg_learning.envs import map_runs

    trained = config.get("env")
    env_name = cfg.env or trained
    if not env_name:
        raise ValueError(f"--env is required: {run}/config.json names no env")
    if trained:  # the run's own copy of its map; another maze is refused, naming both
        map_runs.check_run_env(run, trained, env_name)
        env_name = map_runs.env_for_run(run, env_name) if env_name == trained else env_name
    limit = int(cfg.max_steps or tasks.max_steps(env_name))
    specs = rollouts.episode_specs(env_name, "suite", cfg.episodes, cfg.seed)
    record = str(run / "ros-eval-bag") if cfg.record is None else (cfg.record or None)
    if record and Path(record).exists():
        raise FileExistsError(f"bag {record} already exists (pass --record NEW_DIR)")
    out = Path(cfg.out) if cfg.out else run / "eval-ros.json"
    bcfg = bringup.BringupConfig(
        run=str(run),
        env=env_name,
        mode="lockstep",
        max_steps=limit,
        record=record,
        log_dir=cfg.log_dir or str(run / "ros-eval-logs"),
        report_latency=cfg.report_latency,
        # No RViz in an evaluation: the per-step subgoal marker would cost ~1 ms of planner time.
        extra={"planner": {"markers": False}, **(cfg.node_params or {})},
        namespace=cfg.namespace,
        command_interface=cfg.command_interface,
        compose=cfg.compose,
    )
    nodes = bringup.start(bcfg)
    rclpy.init()
    driver = rclpy.create_node("tdsg_ros_eval", namespace=bcfg.namespace)
    executor = SingleThreadedExecutor()
    executor.add_node(driver)
    spinner = HotSpinner(executor, driver)
    episode = [-1]  # the bridge's index of the current episode (latched /tdsg/episode)
    ends: dict[int, tuple[int, bool]] = {}  # episode index -> (steps, success)

    def on_end(msg: Any) -> None:
        if len(msg.data) == 3:
            ends[int(msg.data[0])] = (int(msg.data[1]), bool(msg.data[2]))

    def on_episode(msg: Any) -> None:
        episode[0] = int(msg.data)

    driver.create_subscription(UInt32, T.EPISODE.node_name, on_episode, qos.EPISODE)
    driver.create_subscription(UInt32MultiArray, T.EPISODE_END.node_name, on_end, qos.EPISODE_END)
    commands = [0]  # commands seen this episode (counted only while recording)
    if record:

        def on_command(msg: Any) -> None:
            commands[0] += 1

        if bcfg.command_interface == "twist":
            from geometry_msgs.msg import Twist

            driver.create_subscription(Twist, T.CMD_VEL.node_name, on_command, qos.CMD_VEL)
        else:
            from std_msgs.msg import Float64MultiArray

            driver.create_subscription(Float64MultiArray, T.COMMAND.node_name, on_command, qos.COMMAND)
    params = AsyncParameterClient(driver, T.resolve(T.SIM_BRIDGE, bcfg.namespace))
    results = []
    t_loop, steps_total = 0.0, 0
    try:
        graph.wait_ready(driver, executor, bool(record), nodes, command=bringup.command_topic(bcfg))
        if not params.wait_for_services(timeout_sec=30):
            raise TimeoutError("the sim bridge's parameter services are not available")
        bar = tqdm(specs, desc=f"ros eval {registry.label(env_name)}", unit="ep", disable=not cfg.progress)
        for spec in bar:
            future = params.set_parameters(
                [Parameter("task_id", value=spec.task_id), Parameter("seed", value=spec.seed)]
            )
            executor.spin_until_future_complete(future, timeout_sec=30)
            if not future.done() or not all(r.successful for r in future.result().results):
                raise RuntimeError(f"setting task_id={spec.task_id}, seed={spec.seed} on sim_bridge failed")
            before = episode[0]
            commands[0] = 0
            t0 = time.perf_counter()
            graph.call_reset(driver, executor)
            # The bridge publishes the new index before it answers the reset; it may land a spin later.
            end = time.monotonic() + cfg.stall_timeout
            while episode[0] == before and time.monotonic() < end:
                spinner.spin_once(0.05)
            if episode[0] == before:
                raise TimeoutError(f"episode {spec.index}: no /tdsg/episode after the reset")
            current = episode[0]
            wait = cfg.stall_timeout + limit / MIN_STEPS_PER_S
            end = time.monotonic() + wait
            while current not in ends and time.monotonic() < end:
                spinner.spin_once(0.1)
                graph.check_alive(nodes)
            if current not in ends:
                raise TimeoutError(
                    f"episode {spec.index}: no /tdsg/episode_end within {wait:.0f}s of the reset "
                    f"(limit {limit} steps; the controller must also answer the final observation; "
                    f"node logs in {bcfg.log_dir})"
                )
            steps, ok = ends.pop(current)
            end = time.monotonic() + cfg.stall_timeout
            while record and commands[0] < steps + 1 and time.monotonic() < end:
                spinner.spin_once(0.05)
            if record and commands[0] < steps + 1:
                raise TimeoutError(
                    f"episode {spec.index}: the final command did not reach the evaluator within "
                    f"{cfg.stall_timeout}s ({commands[0]} of {steps + 1}; logs in {bcfg.log_dir})"
                )
            t_loop += time.perf_counter() - t0
            steps_total += steps
            results.append(
                {
                    "index": spec.index,
                    "task_id": spec.task_id,
                    "start_cell": list(spec.start_cell),
                    "goal_cell": list(spec.goal_cell),
                    "seed": spec.seed,
                    "success": ok,
                    "steps": steps,
                }
            )
            bar.set_postfix(success=f"{sum(r['success'] for r in results)}/{len(results)}")
        bar.close()
    finally:
        driver.destroy_node()
        rclpy.try_shutdown()
        codes = bringup.stop(nodes)
    bad = {k: v for k, v in codes.items() if v != 0}
    if bad:
        raise RuntimeError(f"nodes exited with non-zero codes {bad} (logs in {bcfg.log_dir})")

    def rate(rows: list[dict[str, Any]]) -> dict[str, Any]:
        k = sum(r["success"] for r in rows)
        lo, hi = stats.wilson_interval(k, len(rows))
        return {"success_rate": k / max(len(rows), 1), "ci95": [lo, hi], "episodes": len(rows)}

    per_task = {
        str(t): rate([r for r in results if r["task_id"] == t])
        for t in sorted({r["task_id"] for r in results})
    }
    summary = {
        "run": str(run),
        "env": env_name,
        "method": config.get("method"),
        "seed": cfg.seed,
        "episodes_per_task": cfg.episodes,
        "max_steps": limit,
        "transport": "ros2-dds-lockstep",
        "command_interface": bcfg.command_interface,
        "overall": rate(results),
        "per_task": per_task,
        "episodes": results,
        "steps": steps_total,
        "steps_per_s": steps_total / t_loop if t_loop > 0 else 0.0,
        "bag": record,
        "config": asdict(cfg),
    }
    write_json(out, summary, sort_keys=False)
    summary["out"] = str(out)
    return summary
