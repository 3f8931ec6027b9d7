"""Namespaces: `__ns:=/robotN` moves a node's whole interface; two loops share one DDS domain."""

from __future__ import annotations

import time

import numpy as np
import pytest
from ros_harness import REPO, Graph, OraclePolicy, Probe, start_node, stop_node, wait_for

from tdsg_ros import topics as T
from tdsg_ros.nodes import qos

pytestmark = pytest.mark.ros
ENV = "pointmaze-medium"
ROBOTS = {"/robot1": 3, "/robot2": 5}  # namespace -> suite task (task 3 and 5 are both short)


@pytest.fixture
def graph():
    g = Graph()
    yield g
    g.close()


def test_two_namespaced_closed_loops_reach_their_goals_at_once(graph):
    """Two sim bridges (own processes, `-r __ns:=`) and two planner/controller pairs in one domain."""
    from std_msgs.msg import Bool, Float64MultiArray
    from std_srvs.srv import Trigger

    from tdsg_learning import envs
    from tdsg_learning.envs import tasks
    from tdsg_ros.nodes.controller import Controller
    from tdsg_ros.nodes.planner import Planner

    steps = 200
    # No -p env: it comes from config/tdsg.yaml, whose `/**/sim_bridge` keys apply under a namespace.
    params_file = str(REPO / "config" / "tdsg.yaml")
    procs = {
        ns: start_node(
            "sim_bridge",
            {},  # the file first: later -p values override it
            ["--params-file", params_file, "-r", f"__ns:={ns}"]
            + ["-p", "seed:=4", "-p", f"task_id:={task}", "-p", f"max_steps:={steps}"],
        )
        for ns, task in ROBOTS.items()
    }
    try:
        loops = {}
        for ns in ROBOTS:
            policy = OraclePolicy(ENV)
            controller = graph.add(Controller(policy=policy, namespace=ns))
            graph.add(Planner(policy=policy, namespace=ns, parameter_overrides=[]))
            probe = graph.add(Probe(f"probe_{ns.strip('/')}"))
            loops[ns] = {
                "controller": controller,
                "obs": probe.listen(T.OBSERVATION.resolve(ns), Float64MultiArray, qos.OBSERVATION),
                "success": probe.listen(T.SUCCESS.resolve(ns), Bool, qos.SUCCESS),
                "client": probe.create_client(Trigger, T.reset_service(ns)),
                "probe": probe,
            }
        root = loops["/robot1"]["probe"]
        for ns, loop in loops.items():
            assert loop["client"].wait_for_service(timeout_sec=30), f"{T.reset_service(ns)} never appeared"
            obs_topic = T.OBSERVATION.resolve(ns)
            wait_for(lambda t=obs_topic: root.count_subscribers(t) >= 3, 20, f"subscribers of {obs_topic}")
            goal_topic = T.GOAL.resolve(ns)
            wait_for(lambda t=goal_topic: root.count_subscribers(t) >= 1, 20, f"the planner on {goal_topic}")
        # Nothing of either loop is left in the root namespace; /clock stays global (two writers).
        names = dict(root.get_topic_names_and_types())
        assert "/tdsg/observation" not in names and "/tdsg/command" not in names
        expected = {"/robot1/tdsg/command", "/robot2/tdsg/subgoal", "/robot1/odom", "/robot2/goal_pose"}
        assert expected <= set(names)
        assert root.count_publishers("/clock") == 2
        services = {n for n, _ in root.get_service_names_and_types()}
        assert {"/robot1/sim_bridge/reset", "/robot2/sim_bridge/reset"} <= services
        assert "/sim_bridge/reset" not in services
        time.sleep(0.3)

        futures = {ns: loop["client"].call_async(Trigger.Request()) for ns, loop in loops.items()}
        for ns, future in futures.items():
            wait_for(future.done, 20, f"the reset of {ns}")
            assert future.result().success, future.result().message
        for ns, loop in loops.items():
            box = loop["success"]
            wait_for(lambda b=box: len(b) >= steps or (b and b[-1].data), 90, f"the end of {ns}'s episode")
        time.sleep(0.2)

        # Each loop drove its own bridge: its own task's trajectory, bit for bit, to its own goal.
        for ns, task_id in ROBOTS.items():
            loop = loops[ns]
            assert loop["success"][-1].data, f"{ns} did not reach task {task_id}'s goal in {steps} steps"
            task = {t.task_id: t for t in tasks.suite(ENV)}[task_id]
            env = envs.make(ENV)
            o = env.reset(start_cell=task.start_cell, goal_cell=task.goal_cell, seed=4)
            oracle = OraclePolicy(ENV)
            ref = [o]
            for _ in range(len(loop["obs"]) - 1):
                # The subgoal travels as Float32MultiArray: the controller acts on its float32 copy.
                cond = oracle.subgoal(o, env.goal_observation()).astype(np.float32)
                o = env.step(oracle.act(o, cond)).obs
                ref.append(o)
            np.testing.assert_array_equal(np.array([m.data for m in loop["obs"]]), np.array(ref))
            assert len(loop["success"]) == len(loop["obs"]) - 1
            assert loop["controller"].zero_commands == 0
    finally:
        outs = {ns: stop_node(p) for ns, p in procs.items()}
    for ns, (rc, out) in outs.items():
        assert rc == 0, f"{ns}: {out}"


def test_namespaced_recorder_records_its_namespace(graph, tmp_path):
    """The recorder's default topics are relative: under /robot1 it records /robot1/... and /clock."""
    from std_msgs.msg import Float64MultiArray

    from tdsg_ros.bag.read import resolve
    from tdsg_ros.nodes.recorder import Recorder

    rec = graph.add(Recorder(output=str(tmp_path / "bag"), namespace="/robot1"))
    assert T.OBSERVATION.resolve("/robot1") in rec.wanted and "/clock" in rec.wanted
    assert "/tdsg/observation" not in rec.wanted
    probe = graph.add(Probe())
    mine = probe.create_publisher(Float64MultiArray, T.OBSERVATION.resolve("/robot1"), qos.OBSERVATION)
    other = probe.create_publisher(Float64MultiArray, T.OBSERVATION.resolve("/robot2"), qos.OBSERVATION)
    wait_for(lambda: T.OBSERVATION.resolve("/robot1") in rec.subscribed, 20, "the recorder's subscription")
    wait_for(lambda: mine.get_subscription_count() >= 1, 20, "the match")
    time.sleep(0.3)
    for k in range(5):
        mine.publish(Float64MultiArray(data=[float(k)]))
        other.publish(Float64MultiArray(data=[-1.0]))
    wait_for(lambda: rec.counts.get(T.OBSERVATION.resolve("/robot1"), 0) == 5, 20, "5 recorded messages")
    rec.close()
    assert set(rec.subscribed) == {"/robot1/tdsg/observation"}
    assert (resolve(tmp_path / "bag").path / "metadata.yaml").is_file()
