"""Namespaced robots get disjoint TF frames without being told: `frame_prefix` comes from the namespace."""

from __future__ import annotations

import time

import pytest
from ros_harness import Graph, OraclePolicy, Probe, start_node, stop_node, wait_for

from tdsg_ros import topics as T
from tdsg_ros.nodes import qos
from tdsg_ros.nodes.common import frame_prefix

pytestmark = pytest.mark.ros
ENV = "pointmaze-medium"


@pytest.fixture
def graph():
    g = Graph()
    yield g
    g.close()


def test_frame_prefix_follows_the_namespace_unless_given():
    assert frame_prefix("", "/") == ""
    assert frame_prefix("", "/robot1") == "robot1/"
    assert frame_prefix("", "/fleet/robot1") == "fleet/robot1/"
    assert frame_prefix("r1/", "/robot1") == "r1/"  # given: kept
    assert frame_prefix("/", "/robot1") == ""  # '/': the plain names under a namespace


def _frames(box: list) -> set[tuple[str, str]]:
    return {(t.header.frame_id, t.child_frame_id) for msg in box for t in msg.transforms}


# Slow set: on an idle 2-core VM it failed 1 run in 10 (2026-12-22: no /tf from one of the two
# bridges within 40 s of resets, after discovery of its reset service); the cause is not found,
# and `make test` must not depend on it. `make test-all` runs it.
@pytest.mark.slow
def test_two_namespaced_bridges_publish_disjoint_tf_frames(graph):
    """Two sim bridges started with only `-r __ns:=/robotN` (as `ros2 run` users do): each one's
    map -> odom -> base_link carries its own prefix on the shared /tf and /tf_static."""
    from nav_msgs.msg import OccupancyGrid
    from std_srvs.srv import Trigger
    from tf2_msgs.msg import TFMessage

    robots = ("/robot1", "/robot2")
    params = {"env": ENV, "max_steps": 5}
    procs = {ns: start_node("sim_bridge", params, ["-r", f"__ns:={ns}"]) for ns in robots}
    try:
        probe = graph.add(Probe())
        tf = probe.listen(T.TF.name, TFMessage, qos.TF)
        static = probe.listen(T.TF_STATIC.name, TFMessage, qos.TF_STATIC)
        grids = {ns: probe.listen(T.MAP.resolve(ns), OccupancyGrid, qos.MAP) for ns in robots}
        clients = {ns: probe.create_client(Trigger, T.reset_service(ns)) for ns in robots}
        for ns, client in clients.items():
            assert client.wait_for_service(timeout_sec=30), f"{T.reset_service(ns)} never appeared"
        # A reset publishes the first state once (/tf odom -> base_link, volatile). A bridge that has
        # not matched the probe's /tf subscription yet (discovery) sends it to nobody: reset again
        # until both robots' frames arrived.
        deadline = time.monotonic() + 40
        while True:
            futures = [client.call_async(Trigger.Request()) for client in clients.values()]
            for future in futures:
                wait_for(future.done, 20, "a reset")
                assert future.result().success, future.result().message
            try:
                wait_for(lambda: len(_frames(tf)) >= 2 and len(_frames(static)) >= 2, 5, "both robots' /tf")
                break
            except AssertionError:
                if time.monotonic() > deadline:
                    raise
        wait_for(lambda: all(grids.values()), 20, "both latched maps")
        time.sleep(0.2)  # anything else either bridge would send
        assert _frames(tf) == {("robot1/odom", "robot1/base_link"), ("robot2/odom", "robot2/base_link")}
        assert _frames(static) == {("robot1/map", "robot1/odom"), ("robot2/map", "robot2/odom")}
        assert {ns: grids[ns][0].header.frame_id for ns in robots} == {"/robot1": "robot1/map",
                                                                        "/robot2": "robot2/map"}
    finally:
        outs = {ns: stop_node(p) for ns, p in procs.items()}
    for ns, (rc, out) in outs.items():
        assert rc == 0, f"{ns}: {out}"


def test_planner_markers_are_in_its_namespace_frame(graph):
    """The planner places markers in <namespace>/map, the frame its robot's bridge publishes."""
    from rclpy.parameter import Parameter

    from tdsg_ros.nodes.planner import Planner

    policy = OraclePolicy(ENV)
    derived = graph.add(Planner(policy=policy, namespace="/robot1"))
    plain = graph.add(Planner(policy=policy, namespace="/robot2",
                              parameter_overrides=[Parameter("frame_prefix", value="/")]))  # fmt: skip
    assert derived.frame_id == "robot1/map" and derived.frames.odom == "robot1/odom"
    assert plain.frame_id == "map"
