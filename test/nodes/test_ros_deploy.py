"""Deployment settings (`tdsg eval --set`, e.g. TDSG's direct_goal) as node parameters `deploy.KEY`.

Over real DDS: a composed agent started the way `tdsg ros up --set direct_goal=false` starts it
answers with the policy loaded with that setting (checked against `agents.load_policy(...,
deploy=...)` and against the default, which must differ here), and shows the setting as a
read-only parameter. Bad settings stop a node at start with exit 2 and one line naming the
parameter; `tdsg ros eval --set` writes its settings into the JSON and refuses bad ones before any
node starts.
"""

from __future__ import annotations

import json
import time

import numpy as np
import pytest

pytest.importorskip("rclpy")

from cli_harness import error_line, run_cli  # noqa: E402
from ros_harness import Graph, Probe, start_node, stop_node, train_tiny_run, wait_for  # noqa: E402

from tdsg_ros.nodes import qos  # noqa: E402

pytestmark = pytest.mark.ros

ENV = "pointmaze-medium"


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    return train_tiny_run(tmp_path_factory.mktemp("runs") / "tiny", ENV)


def _near_goal():
    """A goal and an observation 0.05 from it: within TDSG's subgoal distance d, where direct_goal
    decides between heading for the goal itself and the high-level policy's subgoal."""
    from tdsg_learning import envs

    env = envs.make(ENV)
    env.reset(seed=3)
    goal = env.goal_observation()
    obs = goal + np.array([0.05, -0.03, 0.1, 0.0])
    return obs, goal


def test_agent_runs_the_policy_with_its_deploy_parameters(tmp_path, tiny_run):
    from rcl_interfaces.msg import ParameterType
    from rclpy.parameter_client import AsyncParameterClient
    from std_msgs.msg import Float32MultiArray, Float64MultiArray

    from tdsg_learning import agents
    from tdsg_ros.nodes.conversions import from_array, to_float64_array
    from tdsg_ros.system import bringup

    obs, goal = _near_goal()
    policies = {v: agents.load_policy(tiny_run, deploy={"direct_goal": v}) for v in (False, True)}
    subgoals = {v: p.subgoal(obs, goal) for v, p in policies.items()}
    assert not np.allclose(subgoals[False], subgoals[True], atol=1e-3), "the setting must matter here"

    cfg = bringup.BringupConfig.for_run(run=str(tiny_run), env=ENV, deploy={"direct_goal": False})
    params = bringup.agent_params_file(bringup.node_params(cfg), tmp_path / "agent.yaml")
    proc = start_node("agent", {}, ["--params-file", str(params)])
    graph = Graph()
    try:
        probe = graph.add(Probe())
        wait_for(lambda: {"/planner", "/controller"} <= set(probe.get_fully_qualified_node_names())
                 or proc.poll() is not None, 60, "both nodes of the agent")  # fmt: skip
        assert proc.poll() is None, proc.communicate()[0]
        for node in ("planner", "controller"):
            client = AsyncParameterClient(probe, f"/{node}")
            assert client.wait_for_services(timeout_sec=20), node
            got = client.get_parameters(["deploy.direct_goal", "deploy.ego_pool"])
            described = client.describe_parameters(["deploy.direct_goal"])
            wait_for(lambda g=got, d=described: g.done() and d.done(), 20, f"{node}'s deploy parameters")
            direct, pool = got.result().values
            assert (direct.type, direct.bool_value) == (ParameterType.PARAMETER_BOOL, False), node
            assert pool.string_value == policies[True].config.ego_pool, node  # the run's own value
            assert described.result().descriptors[0].read_only, node

        subs = probe.listen("/tdsg/subgoal", Float32MultiArray, qos.SUBGOAL)
        commands = probe.listen("/tdsg/command", Float64MultiArray, qos.COMMAND)
        obs_pub = probe.create_publisher(Float64MultiArray, "/tdsg/observation", qos.OBSERVATION)
        goal_pub = probe.create_publisher(Float64MultiArray, "/tdsg/goal", qos.GOAL)
        wait_for(lambda: obs_pub.get_subscription_count() >= 2 and goal_pub.get_subscription_count() >= 1
                 and probe.count_publishers("/tdsg/command") >= 1, 20, "the agent's endpoints")  # fmt: skip
        goal_pub.publish(to_float64_array(goal, "goal"))
        time.sleep(0.3)
        obs_pub.publish(to_float64_array(obs, "observation"))
        wait_for(lambda: len(commands) >= 1 and len(subs) >= 1, 20, "a subgoal and a command")
    finally:
        graph.close()
        rc, out = stop_node(proc)
    assert rc == 0, out
    np.testing.assert_allclose(np.asarray(subs[0].data), subgoals[False], atol=1e-5)
    p = policies[False]
    expected = p.act(obs, p.subgoal(obs, goal))
    np.testing.assert_allclose(from_array(commands[0], len(expected), "cmd").value, expected, atol=1e-5)
    assert "direct_goal=False" in out, out  # the planner's start-up line names the changed setting


@pytest.mark.parametrize(
    ("module", "params", "pattern"),
    [
        ("planner", {"deploy.nope": 1}, r"^planner: parameter 'deploy.nope': not a deployment setting of "
                                        r"tdsg \(those: deploy.direct_goal, deploy.ego_pool\)"),
        ("controller", {"deploy.direct_goal": 3}, r"^controller: parameter 'deploy.direct_goal': expected "
                                                  r"true or false"),
        ("planner", {"deploy.ego_pool": "nonsense"}, r"^planner: parameter 'run' = .* with "
                                                     r"deploy.ego_pool='nonsense': cannot load the run"),
        ("agent", {"controller:deploy.direct_goal": False}, r"^controller: parameter 'deploy.direct_goal' "
                                                            r"= False \(the shared policy's: True\)"),
    ],
)  # fmt: skip
def test_bad_deploy_parameters_stop_the_node_at_start(tiny_run, module, params, pattern):
    import re

    proc = start_node(module, {"run": str(tiny_run), **params})
    out, _ = proc.communicate(timeout=120)
    assert proc.returncode == 2, out
    assert any(re.search(pattern, line) for line in out.splitlines()), out
    assert "Traceback" not in out, out


def test_ros_eval_set_reaches_the_nodes_and_its_json(tiny_run, tmp_path):
    out = tmp_path / "eval-ros.json"
    res = run_cli("ros", "eval", "--run", str(tiny_run), "--episodes", "1", "--max-steps", "5",
                  "--record", "", "--out", str(out), "--set", "direct_goal=false", timeout=300)  # fmt: skip
    assert res.returncode == 0, res.stderr + res.stdout
    summary = json.loads(out.read_text())
    assert summary["deploy"] == summary["config"]["deploy"] == {"direct_goal": False}
    assert "direct_goal=False" in (tiny_run / "ros-eval-logs" / "agent.log").read_text()
    for argv, pattern in (
        (["eval", "--set", "nope=1"], r"^tdsg ros eval: error: --set nope: not a deployment setting of tdsg"),
        (["eval", "--set", "direct_goal=3"], r"^tdsg ros eval: error: --set: config field 'direct_goal' = 3"),
        (["up", "--set", "ego_pool=nonsense"], r"^tdsg ros up: error: --set ego_pool='nonsense': "),
    ):
        t0 = time.monotonic()
        error_line(run_cli("ros", *argv, "--run", str(tiny_run), timeout=120), 2, pattern)
        assert time.monotonic() - t0 < 60  # refused before any node started


def test_a_run_recorded_before_a_setting_existed_starts_with_its_policys_value(tiny_run, tmp_path):
    """config.json of an older run does not name ego_pool; the node shows what the Policy deploys."""
    import shutil

    from rclpy.parameter_client import AsyncParameterClient

    from tdsg_learning import agents
    from tdsg_learning.training import rundir

    old = tmp_path / "old"
    shutil.copytree(tiny_run, old, ignore=shutil.ignore_patterns("checkpoints", "snapshots", "tb", "*.lock"))
    record = rundir.read_json(old / rundir.CONFIG)
    del record["config"]["ego_pool"]
    rundir.write_json(old / rundir.CONFIG, record)
    assert agents.load_policy(old).config.ego_pool == "anchors"
    proc = start_node("planner", {"run": str(old)})
    graph = Graph()
    try:
        probe = graph.add(Probe())
        wait_for(lambda: "/planner" in set(probe.get_fully_qualified_node_names()) or proc.poll() is not None,
                 60, "the planner")  # fmt: skip
        assert proc.poll() is None, proc.communicate()[0]
        client = AsyncParameterClient(probe, "/planner")
        assert client.wait_for_services(timeout_sec=20)
        got = client.get_parameters(["deploy.ego_pool"])
        wait_for(got.done, 20, "deploy.ego_pool")
        assert got.result().values[0].string_value == "anchors"
    finally:
        graph.close()
        rc, out = stop_node(proc)
    assert rc == 0, out
