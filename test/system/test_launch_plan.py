"""launch/tdsg.launch.py's decisions (`tdsg_ros.system.launch_plan`): every argument checked before any
node starts, the same parameters and defaults as `tdsg ros up`, the env/map refused against the run,
frames from the namespace. `launch`/`launch_ros` have no wheels here, so what is tested is what the
launch file hands to launch_ros's `Node`: the processes and their parameter dicts, given to real nodes."""

from __future__ import annotations

import ast
import time
from pathlib import Path

import pytest
from ros_harness import REPO, Graph, train_tiny_run

from tdsg_ros.system import bringup, launch_plan, preflight
from tdsg_ros.system.launch_plan import LaunchArgumentError, plan

OFFICE = REPO / "config" / "maps" / "office.yaml"


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory) -> Path:
    return train_tiny_run(tmp_path_factory.mktemp("runs") / "tiny")


@pytest.mark.parametrize(
    ("argument", "value", "message"),
    [
        ("compose", "maybe", r"'compose' = 'maybe': expected true or false"),
        ("mode", "fast", r"'mode' = 'fast': expected one of lockstep, realtime"),
        ("command_interface", "joy", r"'command_interface' = 'joy'"),
        ("task", "7", r"'task' = '7': expected an integer 0..5"),
        ("seed", "-1", r"'seed' = '-1'"),
        ("max_steps", "many", r"'max_steps' = 'many'"),
        ("namespace", "9robot", r"'namespace'.*must start with a letter"),
        ("env", "pointmaze-foo", r"unknown environment 'pointmaze-foo'"),
        ("map", str(OFFICE), r"trained on.*not the maze of pointmaze@.*office.yaml"),
        ("managed", "maybe", r"'managed' = 'maybe': expected true or false"),
        ("deploy", "direct_goal", r"'deploy' = 'direct_goal': expected KEY=VALUE"),
        ("deploy", "nope=1", r"'deploy': --set nope: not a deployment setting of tdsg"),
        ("deploy", "direct_goal=3", r"'deploy': --set: config field 'direct_goal' = 3"),
    ],
)
def test_a_bad_argument_is_refused_naming_it(tiny_run, argument, value, message):
    with pytest.raises(LaunchArgumentError, match=message):
        plan({"run": str(tiny_run), argument: value})


def test_run_and_record_are_checked(tiny_run, tmp_path):
    with pytest.raises(LaunchArgumentError, match=r"'run' is required"):
        plan({})
    with pytest.raises(LaunchArgumentError, match=r"nowhere/config.json not found"):
        plan({"run": str(tmp_path / "nowhere")})
    with pytest.raises(LaunchArgumentError, match=r"'record' = .*exists"):
        plan({"run": str(tiny_run), "record": str(tiny_run)})
    with pytest.raises(LaunchArgumentError, match=r"unknown launch argument\(s\) \['robot'\]"):
        plan({"run": str(tiny_run), "robot": "1"})


def test_defaults_are_tdsg_ros_ups(tiny_run):
    """`ros2 launch ... run:=RUN` and `tdsg ros up --run RUN` start nodes with the same parameters."""
    from tdsg_ros.cli import build_parser

    up = build_parser().parse_args(["ros", "up", "--run", str(tiny_run)])
    cfg = bringup.BringupConfig.for_run(run=up.run, env=preflight.resolve_env(up.run, up.env), mode=up.mode,
                                seed=up.seed, task_id=up.task, compose=not up.separate)  # fmt: skip
    p = plan({"run": str(tiny_run)})
    assert p.params == bringup.node_params(cfg)
    assert p.params["sim_bridge"]["mode"] == "lockstep" and p.params["sim_bridge"]["task_id"] == 1
    assert p.params["planner"]["env"] == "pointmaze-medium"  # the planner checks the run against it
    assert [(q.executable, q.name) for q in p.processes()] == [("sim_bridge", "sim_bridge"), ("agent", None)]


def test_layouts_and_recorder(tiny_run, tmp_path):
    bag = tmp_path / "bag"
    p = plan({"run": str(tiny_run), "compose": "False", "record": str(bag), "namespace": "/robot1/"})
    assert p.namespace == "/robot1" and not p.compose
    assert [q.executable for q in p.processes()] == ["recorder", "sim_bridge", "planner", "controller"]
    recorder = p.processes()[0].parameters
    assert recorder["output"] == str(bag) and not bag.exists()  # created by the node, not the plan
    agent = plan({"run": str(tiny_run), "compose": "1"}).processes()[-1].parameters
    assert {"run", "env", "sync", "command_interface"} <= agent.keys()  # both nodes' keys in one dict


def test_frame_prefix_is_left_to_the_nodes_unless_given(tiny_run):
    ns = plan({"run": str(tiny_run), "namespace": "robot1"})
    assert all("frame_prefix" not in q.parameters for q in ns.processes())
    given = plan({"run": str(tiny_run), "namespace": "robot1", "frame_prefix": "r1/"})
    assert [q.parameters.get("frame_prefix") for q in given.processes()] == ["r1/", "r1/"]


def test_real_nodes_accept_the_parameters_and_take_the_namespace_frames(tiny_run):
    """The dicts launch_ros would pass, given to the real nodes under the namespace launch_ros sets."""
    from rclpy.parameter import Parameter

    from tdsg_ros.nodes.agent import Controller, Planner
    from tdsg_ros.nodes.sim_bridge import SimBridge

    p = plan({"run": str(tiny_run), "namespace": "robot1"})
    bridge_params, agent_params = (q.parameters for q in p.processes())
    # launch_ros hands the agent's one dict to both its nodes; each takes the keys it declares.
    bridge_over = [Parameter(k, value=v) for k, v in bridge_params.items()]
    agent_over = [Parameter(k, value=v) for k, v in agent_params.items()]
    graph = Graph()
    try:
        bridge = graph.add(SimBridge(namespace=p.namespace, parameter_overrides=bridge_over))
        planner = graph.add(Planner(namespace=p.namespace, parameter_overrides=agent_over))
        controller = graph.add(Controller(policy=planner.policy, namespace=p.namespace,
                                          parameter_overrides=agent_over))  # fmt: skip
        assert bridge.frames.odom == "robot1/odom" and planner.frame_id == "robot1/map"
        assert bridge.mode == "lockstep" and controller.get_parameter("sync").value is True
        assert planner.get_parameter("env").value == "pointmaze-medium"
    finally:
        graph.close()


def test_managed_and_deploy_reach_the_lifecycle_nodes(tiny_run):
    """`managed:=true deploy:=direct_goal=false`: the managed_agent process, whose lifecycle planner,
    given the dict launch_ros would pass, configures with the run's policy under that setting."""
    from rclpy.parameter import Parameter

    from tdsg_ros.nodes.managed_agent import ManagedController, ManagedPlanner

    with pytest.raises(LaunchArgumentError, match=r"managed:=true and compose:=false exclude"):
        plan({"run": str(tiny_run), "managed": "true", "compose": "false"})
    p = plan({"run": str(tiny_run), "managed": "true", "deploy": "direct_goal=false"})
    started = [(q.executable, q.name) for q in p.processes()]
    assert started == [("sim_bridge", "sim_bridge"), ("managed_agent", None)]
    params = p.processes()[-1].parameters
    assert params["deploy.direct_goal"] is False
    over = [Parameter(k, value=v) for k, v in params.items()]
    graph = Graph()
    try:
        nodes = [graph.add(ManagedPlanner(parameter_overrides=over)),
                 graph.add(ManagedController(parameter_overrides=over))]  # fmt: skip
        assert all(getattr(n, "policy", None) is None for n in nodes)  # unconfigured: nothing loaded
        for n in nodes:
            n.trigger_configure()
            assert n.policy.config.direct_goal is False
    finally:
        graph.close()


def test_the_launch_file_declares_every_argument_and_starts_nodes_only_from_the_plan():
    """The launch file cannot be run here; its source must route every node through the plan."""
    source = (REPO / "launch" / "tdsg.launch.py").read_text()
    tree = ast.parse(source)
    nodes = [c for c in ast.walk(tree) if isinstance(c, ast.Call) and getattr(c.func, "id", "") == "Node"]
    assert len(nodes) == 1 and "plan.processes()" in source and "launch_plan.ARGUMENTS" in source
    keywords = {kw.arg for kw in nodes[0].keywords}
    assert keywords >= {"executable", "name", "namespace", "parameters", "on_exit"}
    assert [a.name for a in launch_plan.ARGUMENTS][0] == "run"


@pytest.mark.parametrize("case", ["no-weights", "record-exists", "other-body"])
def test_launch_and_ros_up_refuse_before_any_node_starts(tiny_run, tmp_path, case):
    """What a node would refuse seconds after the others started is refused up front, by both."""
    import shutil

    from cli_harness import error_line, run_cli

    run, record, env = tiny_run, "", ""
    if case == "other-body":  # a point-mass run on the ant's maze: the planner's field check, up front
        env = "antmaze-medium"
        pattern = r"trained on observation fields \['x', 'y', 'vx', 'vy'\], but env 'antmaze-medium' observes"
    elif case == "no-weights":
        run = shutil.copytree(tiny_run, tmp_path / "run")
        (run / "weights.safetensors").unlink()
        pattern = r"run/weights.safetensors: no weights"
    else:
        record = str(tiny_run)  # any existing path
        pattern = r"record.*exists"
    with pytest.raises(LaunchArgumentError, match=pattern):
        plan({"run": str(run), "record": record, "env": env})
    argv = ["ros", "up", "--run", str(run)] + (["--record", record] if record else [])
    argv += ["--env", env] if env else []
    t0 = time.monotonic()
    error_line(run_cli(*argv, timeout=120), 2, r"^tdsg ros up: error: .*" + pattern)
    assert time.monotonic() - t0 < 60  # no node started: the CLI's own start-up only
