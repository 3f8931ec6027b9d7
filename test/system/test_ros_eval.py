"""Closed loop across separate processes with a trained run: `tdsg ros eval` and `tdsg ros up`."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from ros_harness import REPO, Graph, Probe, train_tiny_run, wait_for

from tdsg_ros.nodes import qos

pytestmark = pytest.mark.ros
ENV = "pointmaze-medium"
MAX_STEPS = 120


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    return train_tiny_run(tmp_path_factory.mktemp("runs") / "tiny")


def _reference_episode(policy, spec, limit: int) -> tuple[np.ndarray, np.ndarray, bool]:
    """The in-process loop the nodes implement: act(obs, subgoal(obs, goal)), one step per call.
    Returns the observations, the action answering each (the final one's too) and success."""
    from tdsg_learning import envs

    env = envs.make(ENV)
    o = env.reset(start_cell=spec.start_cell, goal_cell=spec.goal_cell, seed=spec.seed)
    goal = env.goal_observation()
    obs, acts, ok = [o], [], False
    for _ in range(limit):
        acts.append(policy.act(o, policy.subgoal(o, goal)))
        r = env.step(acts[-1])
        o = r.obs
        obs.append(o)
        if r.success:
            ok = True
            break
    acts.append(policy.act(o, policy.subgoal(o, goal)))
    return np.array(obs), np.array(acts), ok


def test_ros_eval_matches_in_process_and_offline_eval_and_bag_round_trips(tiny_run, tmp_path):
    from tdsg_learning import agents
    from tdsg_learning.data.dataset import load, trajectory_bounds
    from tdsg_learning.evaluation import rollouts, stats
    from tdsg_ros.bag.convert import convert
    from tdsg_ros.system import ros_eval

    bag = tmp_path / "bag"
    cfg = ros_eval.RosEvalConfig(
        run=str(tiny_run),
        episodes=1,
        seed=3,
        max_steps=MAX_STEPS,
        record=str(bag),
        out=str(tmp_path / "eval-ros.json"),
        progress=False,
    )
    summary = ros_eval.evaluate(cfg)
    on_disk = json.loads((tmp_path / "eval-ros.json").read_text())
    assert on_disk["overall"] == summary["overall"] and len(on_disk["episodes"]) == 5
    specs = rollouts.episode_specs(ENV, "suite", 1, 3)
    assert [(e["task_id"], e["seed"]) for e in summary["episodes"]] == [(s.task_id, s.seed) for s in specs]

    # Each DDS episode is the in-process rollout, step for step.
    policy = agents.load_policy(tiny_run)
    refs = [_reference_episode(policy, s, MAX_STEPS) for s in specs]
    for e, (obs, _, ok) in zip(summary["episodes"], refs, strict=True):
        assert e["success"] == ok and e["steps"] == len(obs) - 1, (e, len(obs), ok)

    # The recorded bag converts back into one trajectory per episode with exactly those observations.
    # Stamps are receive times; on a loaded 2-core machine a command can take longer than the
    # default 0.1 s staleness to follow its observation, so the map allows more (order is causal).
    from tdsg_ros.bag.fields import DEFAULT_MAP

    report = convert(bag, tmp_path / "ds.npz", topic_map=dict(DEFAULT_MAP, staleness=5.0, gap=10.0))
    assert not report.dropped, report.dropped
    ds = load(tmp_path / "ds.npz")
    starts, ends = trajectory_bounds(ds.terminals)
    assert report.trajectories == len(specs)
    for (s, e), (obs, acts, _) in zip(zip(starts, ends, strict=True), refs, strict=True):
        np.testing.assert_array_equal(ds.observations[s : e + 1], obs.astype(np.float32))
        # And each row's action is the command that answered that observation (send-time order).
        np.testing.assert_allclose(ds.actions[s : e + 1], acts.astype(np.float32), atol=1e-5)

    # And the success rate agrees with the offline evaluator (batched policy calls) within noise.
    offline_results = rollouts.run_episodes(policy, ENV, specs, max_steps=MAX_STEPS)
    k_off = sum(r.success for r in offline_results)
    k_ros = sum(e["success"] for e in summary["episodes"])
    lo, hi = stats.wilson_interval(k_off, len(specs))
    assert lo <= k_ros / len(specs) <= hi, (k_ros, k_off)
    assert summary["steps_per_s"] > 20


def _tdsg(*args: str) -> subprocess.Popen:
    exe = [sys.executable, "-m", "tdsg_ros.cli", *args]
    return subprocess.Popen(
        exe,
        cwd=REPO,
        env=dict(os.environ, PYTHONUNBUFFERED="1"),
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        start_new_session=True,  # its own process group, as a shell job has
    )


@pytest.mark.parametrize("layout", ["agent", "separate", "in-process"])
def test_ros_up_runs_the_loop_records_and_stops_cleanly(tiny_run, tmp_path, layout):
    from std_msgs.msg import Bool, Float64MultiArray

    from tdsg_ros import topics as T

    bag = tmp_path / "up-bag"
    # The process layouts run under a namespace (`-r __ns:=/robot1` on every process); the bag then
    # holds /robot1/tdsg/... and converts with the default map all the same.
    in_process = layout == "in-process"
    ns = "/" if in_process else "/robot1"
    args = ["ros", "up", "--run", str(tiny_run), "--record", str(bag), "--task", "2", "--namespace", ns]
    flags = {"agent": [], "separate": ["--separate"], "in-process": ["--in-process"]}[layout]
    proc = _tdsg(*args, *flags)
    graph = Graph()
    problem: AssertionError | None = None  # reported with the process's output, once it stopped
    try:
        probe = graph.add(Probe())
        success = probe.listen(T.SUCCESS.resolve(ns), Bool, qos.SUCCESS)
        commands = probe.listen(T.COMMAND.resolve(ns), Float64MultiArray, qos.COMMAND)
        wait_for(lambda: len(success) >= 50 or proc.poll() is not None, 90, "50 lockstep steps")
        assert proc.poll() is None, proc.communicate()[0]
        # Composed or not, the graph shows the same two nodes under the namespace (node names
        # come with DDS discovery, which may trail the data by a moment).
        want = {f"{ns.rstrip('/')}/planner", f"{ns.rstrip('/')}/controller"}
        wait_for(lambda: want <= set(probe.get_fully_qualified_node_names()), 20, f"nodes {want}")
        assert any(np.abs(np.asarray(c.data)).max() > 0 for c in commands), "only zero commands"
    except AssertionError as exc:
        problem = exc
    finally:
        graph.close()
        time.sleep(0.2)
        if layout == "agent":
            # Ctrl-C in a terminal: SIGINT to the whole process group, so every node gets one
            # directly and another when `tdsg ros up` stops it. Both must end in a clean stop.
            os.killpg(proc.pid, signal.SIGINT)
        else:
            proc.send_signal(signal.SIGINT)
        try:
            out, _ = proc.communicate(timeout=60)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)  # a hung stop must not outlive the test
            out, _ = proc.communicate()
            pytest.fail(f"tdsg ros up did not stop within 60 s of SIGINT:\n{out}")
    if problem is not None:
        pytest.fail(f"{problem}\n--- tdsg ros up's output ---\n{out}")
    assert proc.returncode == 0, out
    assert f"bag written to {bag}" in out, out
    assert (bag / "metadata.yaml").is_file(), out
    from tdsg_ros.bag.convert import convert

    report = convert(bag, tmp_path / "up.npz")
    assert report.rows >= 50
    from tdsg_ros.bag.read import resolve

    recorded = {t["topic_metadata"]["name"] for t in resolve(bag).metadata["topics_with_message_count"]}
    assert T.OBSERVATION.resolve(ns) in recorded and "/clock" in recorded
    stopped = {"agent": "agent, sim_bridge", "separate": "controller, planner, sim_bridge"}
    if layout in stopped:
        assert f"stopped {stopped[layout]}, recorder" in out, out


def test_the_evaluators_command_count_survives_a_reader_that_does_not_spin():
    """`ros eval` counts an episode's commands to know its final answer is out. A reader with the
    topic's depth (10) keeps only the last 10 commands while its process is descheduled; the
    evaluator's profile (`ros_eval.counting_qos`) keeps a whole episode's."""
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from std_msgs.msg import Float64MultiArray

    from tdsg_ros import topics as T
    from tdsg_ros.system.ros_eval import counting_qos

    rclpy.init()
    try:
        pub_node = rclpy.create_node("controller_stand_in")
        sub_node = rclpy.create_node("evaluator_stand_in")  # not spun while the commands arrive
        counts = {"counting": 0, "plain": 0}

        def counter(key: str):
            def on_msg(_msg) -> None:
                counts[key] += 1

            return on_msg

        sub_node.create_subscription(
            Float64MultiArray, "/tdsg/command", counter("counting"), counting_qos(T.COMMAND)
        )
        sub_node.create_subscription(Float64MultiArray, "/tdsg/command", counter("plain"), qos.COMMAND)
        pub = pub_node.create_publisher(Float64MultiArray, "/tdsg/command", qos.COMMAND)
        wait_for(lambda: pub.get_subscription_count() == 2, 20, "both readers matched")
        n = 300
        for k in range(n):  # a lockstep loop's pace, 200 steps/s
            pub.publish(Float64MultiArray(data=[float(k), 0.0]))
            time.sleep(0.005)
        time.sleep(0.5)
        executor = SingleThreadedExecutor()
        executor.add_node(sub_node)
        end = time.monotonic() + 10
        while counts["counting"] < n and time.monotonic() < end:
            executor.spin_once(timeout_sec=0.05)
        for _ in range(20):  # whatever the plain reader still holds
            executor.spin_once(timeout_sec=0.01)
        assert counts["counting"] == n
        assert counts["plain"] <= qos.COMMAND.depth < n  # what the evaluator saw before: the last 10
        executor.shutdown()
        pub_node.destroy_node()
        sub_node.destroy_node()
    finally:
        rclpy.try_shutdown()
