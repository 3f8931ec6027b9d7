"""Planner and controller nodes over real DDS: contract, markers, lockstep pairing, watchdog, bad input,
startup errors, and a closed loop with the sim bridge in its own process."""

from __future__ import annotations

import json
import time

import numpy as np
import pytest
from ros_harness import (
    Graph,
    OraclePolicy,
    Probe,
    node_endpoints,
    ros_msg_pose,
    start_node,
    stop_node,
    train_tiny_run,
    wait_for,
)

from tdsg_ros.nodes import qos

pytestmark = pytest.mark.ros
ENV = "pointmaze-medium"


@pytest.fixture
def graph():
    g = Graph()
    yield g
    g.close()


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    return train_tiny_run(tmp_path_factory.mktemp("runs") / "tiny")


def _nodes(graph: Graph, **controller_params):
    from rclpy.parameter import Parameter

    from tdsg_ros.nodes.controller import Controller
    from tdsg_ros.nodes.planner import Planner

    policy = OraclePolicy(ENV)
    overrides = [Parameter(k, value=v) for k, v in controller_params.items()]
    planner = graph.add(Planner(policy=policy))
    controller = graph.add(Controller(policy=policy, parameter_overrides=overrides))
    return policy, planner, controller


def _probe(graph: Graph):
    from geometry_msgs.msg import PoseStamped
    from std_msgs.msg import Float32MultiArray, Float64MultiArray

    probe = graph.add(Probe())
    commands = probe.listen("/tdsg/command", Float64MultiArray, qos.COMMAND)
    subgoals = probe.listen("/tdsg/subgoal", Float32MultiArray, qos.SUBGOAL)
    obs_pub = probe.create_publisher(Float64MultiArray, "/tdsg/observation", qos.OBSERVATION)
    goal_pub = probe.create_publisher(Float64MultiArray, "/tdsg/goal", qos.GOAL)
    pose_pub = probe.create_publisher(PoseStamped, "/goal_pose", qos.GOAL_POSE)
    for pub, n in ((obs_pub, 2), (goal_pub, 1), (pose_pub, 1)):
        wait_for(
            lambda pub=pub, n=n: pub.get_subscription_count() >= n, 20, f"subscribers on {pub.topic_name}"
        )
    wait_for(lambda: probe.count_publishers("/tdsg/command") >= 1, 20, "the command publisher")
    time.sleep(0.2)
    return probe, commands, subgoals, obs_pub, goal_pub, pose_pub


def test_contract_types_qos_and_markers(graph):
    from rclpy.qos import DurabilityPolicy, ReliabilityPolicy
    from visualization_msgs.msg import MarkerArray

    from tdsg_ros.nodes.conversions import to_float64_array

    policy, planner, controller = _nodes(graph)
    probe, commands, subgoals, obs_pub, goal_pub, _ = _probe(graph)
    expected_pubs = {
        "planner": {"/tdsg/subgoal": 1, "/tdsg/markers": 2},
        "controller": {"/tdsg/command": 1},
    }
    for node, topics in expected_pubs.items():
        for topic, count in topics.items():
            infos = node_endpoints(probe.get_publishers_info_by_topic, topic, node, count)
            for info in infos:
                assert info.topic_type == qos.TOPICS[topic][0]
                assert info.qos_profile.reliability == ReliabilityPolicy.RELIABLE
                assert info.qos_profile.durability == qos.TOPICS[topic][1].durability
    expected_subs = {
        "planner": ["/tdsg/observation", "/goal_pose", "/tdsg/goal"],
        "controller": ["/tdsg/observation", "/tdsg/subgoal"],
    }
    for node, topics in expected_subs.items():
        for topic in topics:
            infos = node_endpoints(probe.get_subscriptions_info_by_topic, topic, node)
            assert infos[0].topic_type == qos.TOPICS[topic][0], (node, topic)
            assert infos[0].qos_profile.durability == qos.TOPICS[topic][1].durability, (node, topic)

    # One step: the goal, an observation -> one subgoal (the goal, for the oracle) and its command.
    goal = np.array([*planner.env.maze.cell_to_xy(6, 6), 0.0, 0.0])
    obs = np.array([*planner.env.maze.cell_to_xy(1, 1), 0.1, -0.2])
    goal_pub.publish(to_float64_array(goal, "goal"))
    time.sleep(0.2)
    obs_pub.publish(to_float64_array(obs, "observation"))
    wait_for(lambda: len(commands) == 1, 10, "a command")
    assert subgoals[0].layout.dim[0].label == "subgoal"
    np.testing.assert_allclose(np.asarray(subgoals[0].data), goal, rtol=1e-6)
    assert commands[0].layout.dim[0].label == "command"
    np.testing.assert_allclose(
        np.asarray(commands[0].data), policy.act(obs, goal.astype(np.float32)), atol=1e-6
    )

    # A late RViz (transient local) still gets the anchors and the last subgoal marker.
    late = graph.add(Probe("late_rviz"))
    markers = late.listen("/tdsg/markers", MarkerArray, qos.MARKERS_SUBSCRIBER)
    wait_for(lambda: len(markers) >= 2, 10, "latched markers")
    by_ns = {m.markers[0].ns: m.markers[0] for m in markers}
    assert set(by_ns) == {"anchors", "subgoal"}
    assert len(by_ns["anchors"].points) == len(policy.anchor_observations)
    np.testing.assert_allclose(
        [by_ns["anchors"].points[0].x, by_ns["anchors"].points[0].y], policy.anchor_observations[0, :2]
    )
    assert (by_ns["subgoal"].pose.position.x, by_ns["subgoal"].pose.position.y) == pytest.approx(
        tuple(goal[:2])
    )
    assert by_ns["anchors"].header.frame_id == "map"
    assert qos.MARKERS.durability == DurabilityPolicy.TRANSIENT_LOCAL


def test_bad_input_gives_zero_commands_and_the_nodes_keep_running(graph):
    from tdsg_ros.nodes.conversions import to_float64_array

    policy, planner, controller = _nodes(graph)
    probe, commands, subgoals, obs_pub, goal_pub, pose_pub = _probe(graph)
    maze = planner.env.maze
    obs = np.array([*maze.cell_to_xy(1, 1), 0.0, 0.0])

    def step(msg) -> np.ndarray:
        n = len(commands)
        obs_pub.publish(msg)
        wait_for(lambda: len(commands) == n + 1, 10, "a command")
        return np.asarray(commands[-1].data)

    # No goal yet: the planner answers empty, the controller sends zero.
    np.testing.assert_array_equal(step(to_float64_array(obs, "observation")), [0.0, 0.0])
    assert len(subgoals[-1].data) == 0
    # A goal inside a wall and a NaN goal are ignored.
    pose_pub.publish(ros_msg_pose(*maze.cell_to_xy(0, 0)))
    pose_pub.publish(ros_msg_pose(float("nan"), 1.0))
    time.sleep(0.2)
    np.testing.assert_array_equal(step(to_float64_array(obs, "observation")), [0.0, 0.0])
    # A free-cell goal pose is converted with the env's goal observation: a real command.
    goal_xy = maze.cell_to_xy(1, 6)
    pose_pub.publish(ros_msg_pose(*goal_xy))
    wait_for(lambda: planner.goal is not None, 10, "the goal pose")
    np.testing.assert_allclose(planner.goal, [goal_xy[0], goal_xy[1], 0.0, 0.0])
    cmd = step(to_float64_array(obs, "observation"))
    np.testing.assert_allclose(cmd, policy.act(obs, planner.goal.astype(np.float32)), atol=1e-6)
    assert np.abs(cmd).max() > 0.5
    # Wrong length (a run trained for another layout sees the same) and NaN: zero, no crash.
    np.testing.assert_array_equal(step(to_float64_array(np.zeros(29), "observation")), [0.0, 0.0])
    np.testing.assert_array_equal(
        step(to_float64_array(np.array([np.nan, 0, 0, 0]), "observation")), [0.0, 0.0]
    )
    # A wrong-length /tdsg/goal is rejected; the previous goal stays.
    goal_pub.publish(to_float64_array(np.zeros(3), "goal"))
    time.sleep(0.2)
    np.testing.assert_allclose(planner.goal, [goal_xy[0], goal_xy[1], 0.0, 0.0])
    # And the pairing is still in step: a good observation gets its own command.
    obs2 = np.array([*maze.cell_to_xy(5, 3), 0.3, 0.0])
    np.testing.assert_allclose(
        step(to_float64_array(obs2, "observation")),
        policy.act(obs2, planner.goal.astype(np.float32)),
        atol=1e-6,
    )
    assert controller.commands_sent == len(commands) == planner.steps


def test_an_observation_before_the_first_goal_waits_for_it(graph):
    """A reset's goal and first observation travel on two topics; the observation may come first.
    It is planned for with the goal once that arrives (one answer, not an empty one)."""
    from tdsg_ros.nodes.conversions import to_float64_array

    policy, planner, _ = _nodes(graph)
    probe, commands, subgoals, obs_pub, goal_pub, _ = _probe(graph)
    maze = planner.env.maze
    obs = np.array([*maze.cell_to_xy(1, 1), 0.0, 0.0])
    goal = np.array([*maze.cell_to_xy(1, 6), 0.0, 0.0])
    obs_pub.publish(to_float64_array(obs, "observation"))
    wait_for(lambda: planner.steps == 1, 10, "the observation at the planner")
    time.sleep(0.1)
    assert len(commands) == 0 and len(subgoals) == 0  # held, not answered
    goal_pub.publish(to_float64_array(goal, "goal"))
    wait_for(lambda: len(commands) == 1, 10, "the command")
    np.testing.assert_allclose(commands[0].data, policy.act(obs, goal.astype(np.float32)), atol=1e-6)
    assert len(subgoals) == 1 and len(subgoals[0].data) > 0 and planner.empty_answers == 0
    time.sleep(planner.goal_wait + 0.2)  # the wait's timer does not answer it a second time
    assert len(commands) == 1 and len(subgoals) == 1


def test_controller_watchdog_zero_command_without_a_planner(graph):
    """Sync: no subgoal in subgoal_timeout -> zero, its late subgoal dropped. Realtime: stale -> zero."""
    from rclpy.parameter import Parameter
    from std_msgs.msg import Float32MultiArray, Float64MultiArray

    from tdsg_ros.nodes.controller import Controller
    from tdsg_ros.nodes.conversions import to_float32_array, to_float64_array

    policy = OraclePolicy(ENV)
    sync = graph.add(Controller(policy=policy, parameter_overrides=[Parameter("subgoal_timeout", value=0.3)]))
    probe = graph.add(Probe())
    commands = probe.listen("/tdsg/command", Float64MultiArray, qos.COMMAND)
    obs_pub = probe.create_publisher(Float64MultiArray, "/tdsg/observation", qos.OBSERVATION)
    sub_pub = probe.create_publisher(Float32MultiArray, "/tdsg/subgoal", qos.SUBGOAL)
    wait_for(
        lambda: obs_pub.get_subscription_count() >= 1 and sub_pub.get_subscription_count() >= 1,
        20,
        "the controller's subscriptions",
    )
    wait_for(lambda: probe.count_publishers("/tdsg/command") >= 1, 20, "the command publisher")
    time.sleep(0.2)
    maze = OraclePolicy(ENV)._env.maze
    obs = np.array([*maze.cell_to_xy(1, 1), 0.0, 0.0])
    goal = np.array([*maze.cell_to_xy(6, 6), 0.0, 0.0])

    t0 = time.monotonic()
    obs_pub.publish(to_float64_array(obs, "observation"))
    wait_for(lambda: len(commands) == 1, 5, "the watchdog's zero command")
    assert time.monotonic() - t0 >= 0.3
    np.testing.assert_array_equal(commands[0].data, [0.0, 0.0])
    sub_pub.publish(to_float32_array(goal, "subgoal"))  # late answer to observation 0: dropped
    time.sleep(0.2)
    assert len(commands) == 1
    # The next pair (observation 1, subgoal 1) still works, in either arrival order.
    sub_pub.publish(to_float32_array(goal, "subgoal"))
    time.sleep(0.1)
    obs_pub.publish(to_float64_array(obs, "observation"))
    wait_for(lambda: len(commands) == 2, 5, "a paired command")
    np.testing.assert_allclose(commands[1].data, policy.act(obs, goal.astype(np.float32)), atol=1e-6)
    assert sync.zero_commands == 1

    # Realtime pairing: the latest subgoal while fresh, zero once older than subgoal_timeout.
    graph.executor.remove_node(sync)
    sync.destroy_node()
    graph.nodes.remove(sync)
    latest = graph.add(
        Controller(
            policy=policy,
            parameter_overrides=[Parameter("sync", value=False), Parameter("subgoal_timeout", value=0.3)],
        )
    )
    wait_for(
        lambda: probe.count_publishers("/tdsg/command") >= 1 and obs_pub.get_subscription_count() >= 1,
        20,
        "the realtime controller",
    )
    time.sleep(0.2)
    n = len(commands)
    sub_pub.publish(to_float32_array(goal, "subgoal"))
    time.sleep(0.05)
    obs_pub.publish(to_float64_array(obs, "observation"))
    wait_for(lambda: len(commands) == n + 1, 5, "a fresh-subgoal command")
    assert np.abs(np.asarray(commands[-1].data)).max() > 0.5
    time.sleep(0.4)
    obs_pub.publish(to_float64_array(obs, "observation"))
    wait_for(lambda: len(commands) == n + 2, 5, "a stale-subgoal command")
    np.testing.assert_array_equal(commands[-1].data, [0.0, 0.0])
    assert latest.zero_commands == 1


def test_closed_loop_with_bridge_process_matches_in_process_rollout(graph):
    """Bridge (own process, lockstep) + planner + controller: bit-identical to the in-process loop."""
    from std_msgs.msg import Bool, Float64MultiArray
    from std_srvs.srv import Trigger

    from tdsg_learning import envs
    from tdsg_learning.envs import tasks

    steps = 150
    proc = start_node("sim_bridge", {"env": ENV, "seed": 11, "task_id": 3, "max_steps": steps})
    try:
        policy, planner, controller = _nodes(graph)
        probe = graph.add(Probe())
        obs_box = probe.listen("/tdsg/observation", Float64MultiArray, qos.OBSERVATION)
        success = probe.listen("/tdsg/success", Bool, qos.SUCCESS)
        client = probe.create_client(Trigger, "/sim_bridge/reset")
        assert client.wait_for_service(timeout_sec=30)
        wait_for(lambda: probe.count_subscribers("/tdsg/observation") >= 3, 20, "observation subscribers")
        wait_for(lambda: probe.count_subscribers("/tdsg/goal") >= 1, 20, "the planner's goal subscription")
        time.sleep(0.3)
        future = client.call_async(Trigger.Request())
        wait_for(future.done, 20, "the reset")
        wait_for(lambda: len(success) >= steps or (success and success[-1].data), 60, "the episode's end")
        time.sleep(0.2)
        dds = np.array([m.data for m in obs_box])

        task = {t.task_id: t for t in tasks.suite(ENV)}[3]
        env = envs.make(ENV)
        o = env.reset(start_cell=task.start_cell, goal_cell=task.goal_cell, seed=11)
        goal = env.goal_observation()
        ref, ok = [o], False
        for _ in range(steps):
            r = env.step(policy.act(o, policy.subgoal(o, goal).astype(np.float32)))
            o = r.obs
            ref.append(o)
            if r.success:
                ok = True
                break
        np.testing.assert_array_equal(dds, np.array(ref))
        assert ok and success[-1].data, "the oracle loop must reach task 3's goal within 150 steps"
        assert controller.zero_commands == 0
    finally:
        rc, out = stop_node(proc)
    assert rc == 0, out


@pytest.mark.parametrize("module", ["planner", "controller", "agent"])
def test_startup_errors_name_the_parameter(module, tmp_path, tiny_run):
    cases = [
        ({}, "parameter 'run' is required"),
        ({"run": str(tmp_path / "missing")}, "no such run directory"),
    ]
    corrupt = tmp_path / "corrupt"
    corrupt.mkdir()
    (corrupt / "config.json").write_text("{not json")
    cases.append(({"run": str(corrupt)}, f"parameter 'run' = '{corrupt}'"))
    if module in ("planner", "agent"):
        cases.append(({"run": str(tiny_run), "env": "antmaze-medium"}, "observation fields"))
    if module == "agent":  # one agent, one run: a second run for its controller is refused
        cases.append(({"run": str(tiny_run), "controller:run": str(corrupt)}, "differs from the planner's"))
    for params, needle in cases:
        proc = start_node(module, params)
        out, _ = proc.communicate(timeout=90)
        assert proc.returncode != 0, (params, out)
        assert needle in out, (params, out)
    assert json.loads((tiny_run / "config.json").read_text())["env"] == ENV


def test_agent_composes_both_nodes_with_their_own_parameters_under_a_namespace(tmp_path, tiny_run):
    """`python -m tdsg_ros.nodes.agent`: /robot1/planner and /robot1/controller in one process, each
    with its section of a params file, a plain -p reaching both, and the loop answering in it."""
    from rclpy.parameter_client import AsyncParameterClient
    from std_msgs.msg import Float64MultiArray

    from tdsg_learning import envs
    from tdsg_ros.nodes.conversions import from_array, to_float64_array

    params = tmp_path / "agent.yaml"
    params.write_text(
        "/**/planner:\n  ros__parameters:\n    markers: false\n    marker_every: 3\n"
        "/**/controller:\n  ros__parameters:\n    subgoal_timeout: 0.25\n"
    )
    proc = start_node("agent", {"run": str(tiny_run)}, ["-r", "__ns:=/robot1", "--params-file", str(params)])
    graph = Graph()
    try:
        probe = graph.add(Probe())
        wait_for(
            lambda: {"/robot1/planner", "/robot1/controller"} <= set(probe.get_fully_qualified_node_names())
            or proc.poll() is not None, 60, "both nodes of the agent",
        )  # fmt: skip
        assert proc.poll() is None, proc.communicate()[0]
        got = {}
        for node, names in (("planner", ["markers", "marker_every", "run"]),
                            ("controller", ["subgoal_timeout", "run"])):  # fmt: skip
            client = AsyncParameterClient(probe, f"/robot1/{node}")
            assert client.wait_for_services(timeout_sec=20), node
            future = client.get_parameters(names)
            wait_for(future.done, 20, f"{node}'s parameters")
            got[node] = dict(zip(names, future.result().values, strict=True))
        assert got["planner"]["markers"].bool_value is False
        assert got["planner"]["marker_every"].integer_value == 3
        assert got["controller"]["subgoal_timeout"].double_value == 0.25
        assert got["planner"]["run"].string_value == got["controller"]["run"].string_value == str(tiny_run)

        # One observation and goal in, one command out: the subgoal went from planner to controller
        # inside the process, and the command is the policy's.
        commands = probe.listen("/robot1/tdsg/command", Float64MultiArray, qos.COMMAND)
        obs_pub = probe.create_publisher(Float64MultiArray, "/robot1/tdsg/observation", qos.OBSERVATION)
        goal_pub = probe.create_publisher(Float64MultiArray, "/robot1/tdsg/goal", qos.GOAL)
        wait_for(lambda: obs_pub.get_subscription_count() >= 2 and goal_pub.get_subscription_count() >= 1,
                 20, "the agent's subscriptions")  # fmt: skip
        wait_for(lambda: probe.count_publishers("/robot1/tdsg/command") >= 1, 20, "the command publisher")
        env = envs.make(ENV)
        obs = env.reset(seed=1)
        goal = env.goal_observation()
        goal_pub.publish(to_float64_array(goal, "goal"))
        time.sleep(0.3)
        obs_pub.publish(to_float64_array(obs, "observation"))
        wait_for(lambda: len(commands) >= 1, 20, "a command")
        from tdsg_learning import agents

        policy = agents.load_policy(tiny_run)
        expected = policy.act(obs, policy.subgoal(obs, goal))
        np.testing.assert_allclose(from_array(commands[0], len(expected), "cmd").value, expected, atol=1e-5)
    finally:
        graph.close()
        rc, out = stop_node(proc)
    assert rc == 0, out
