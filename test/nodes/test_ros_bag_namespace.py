"""`tdsg bag convert` on bags the recorder node wrote under a namespace, over real DDS.

A recorder process under `-r __ns:=/robot1` records /robot1/tdsg/...; the converter, given no
--map and no --namespace, must find that namespace (from metadata.yaml, and from the MCAP file
alone when a killed recorder left no metadata.yaml and no summary) and pair the loop's own
observations with its own commands. A bag holding two robots' loops is refused without
--namespace, and converts each robot's loop with it.
"""

from __future__ import annotations

import struct
import time
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("rclpy")

import rclpy.duration  # noqa: E402
from cli_harness import error_line, run_cli  # noqa: E402
from ros_harness import Graph, Probe, start_node, stop_node, wait_for  # noqa: E402
from std_msgs.msg import Float64MultiArray, UInt32  # noqa: E402

from tdsg_learning.data import dataset as ds  # noqa: E402
from tdsg_ros import topics as T  # noqa: E402
from tdsg_ros.nodes import qos  # noqa: E402

pytestmark = pytest.mark.ros

START_TIMEOUT = 60.0  # s: a fresh interpreter importing rclpy + rosbags on 2 loaded cores
STEPS = 40


@pytest.fixture
def graph():
    g = Graph()
    yield g
    g.close()


def _loop(robot: int, k: int) -> tuple[list[float], list[float]]:
    """Observation and command k of robot `robot`: distinct per robot, so a mix-up shows."""
    return [100.0 * robot + k, -0.5 * k, 0.25 * robot, 1e-3 * k], [robot + 0.01 * k, -robot - 0.02 * k]


def _publish_loops(graph: Graph, recorder, robots: dict[str, int], recorded: tuple[str, ...]) -> None:
    """Each namespace's loop: a latched episode, then STEPS (observation, command) pairs, once the
    recorder has subscribed to the topics of the `recorded` namespaces."""
    probe = graph.add(Probe("loop_source"))
    pubs = {}
    for ns in robots:
        pubs[ns] = (
            probe.create_publisher(UInt32, T.EPISODE.resolve(ns), qos.EPISODE),
            probe.create_publisher(Float64MultiArray, T.OBSERVATION.resolve(ns), qos.OBSERVATION),
            probe.create_publisher(Float64MultiArray, T.COMMAND.resolve(ns), qos.COMMAND),
        )

    def matched() -> bool:
        if recorder.poll() is not None:
            raise AssertionError(f"recorder exited early: {recorder.communicate()[0]}")
        return all(p.get_subscription_count() >= 1 for ns in recorded for p in pubs[ns])

    wait_for(matched, START_TIMEOUT, "the recorder to subscribe to every loop topic")
    time.sleep(0.3)
    for ns in robots:
        pubs[ns][0].publish(UInt32(data=1))
    for k in range(STEPS):
        for ns, robot in robots.items():
            obs, cmd = _loop(robot, k)
            pubs[ns][1].publish(Float64MultiArray(data=obs))
            pubs[ns][2].publish(Float64MultiArray(data=cmd))
        time.sleep(0.01)
    for ps in pubs.values():
        for p in ps:
            assert p.wait_for_all_acked(rclpy.duration.Duration(seconds=10))
    time.sleep(0.5)


def _expected(robot: int) -> tuple[np.ndarray, np.ndarray]:
    pairs = [_loop(robot, k) for k in range(STEPS)]
    return np.array([o for o, _ in pairs]), np.array([c for _, c in pairs])


def _convert_ok(bag: Path, out: Path, *extra: str) -> ds.Dataset:
    res = run_cli("bag", "convert", str(bag), "--out", str(out), "--no-progress", *extra)
    assert res.returncode == 0, res.stderr + res.stdout
    return ds.load(out)


def _cut_before_summary(mcap: Path) -> None:
    """The file as a SIGKILLed recorder leaves it: no summary, no footer, no data-end record."""
    raw = mcap.read_bytes()
    (summary_start,) = struct.unpack_from("<Q", raw, len(raw) - 8 - 29 + 9)  # the footer's first field
    assert 0 < summary_start < len(raw)
    mcap.write_bytes(raw[: summary_start - 13])  # 13: the data-end record (opcode, length, crc)


def test_namespaced_recorder_bag_converts_without_flags(graph, tmp_path):
    bag = tmp_path / "bag"
    recorder = start_node("recorder", {"output": str(bag)}, ["-r", "__ns:=/robot1"])
    try:
        # /robot2's loop is on the graph too: the /robot1 recorder must not take it, nor the converter.
        _publish_loops(graph, recorder, {"/robot1": 1, "/robot2": 2}, ("/robot1",))
    finally:
        rc, out = stop_node(recorder)
    assert rc == 0, out
    obs, act = _expected(1)
    data = _convert_ok(bag, tmp_path / "d.npz")
    np.testing.assert_array_equal(data.observations, obs.astype(data.observations.dtype))
    np.testing.assert_array_equal(data.actions, act.astype(data.actions.dtype))
    assert data.metadata["topic_map"]["action"]["topic"] == "/robot1/tdsg/command"

    # A killed recorder: no metadata.yaml, the MCAP cut before its summary. Same namespace, same rows.
    (bag / "metadata.yaml").unlink()
    (mcap,) = sorted(bag.glob("*.mcap"))
    _cut_before_summary(mcap)
    data = _convert_ok(bag, tmp_path / "killed.npz")
    np.testing.assert_array_equal(data.observations, obs.astype(data.observations.dtype))
    np.testing.assert_array_equal(data.actions, act.astype(data.actions.dtype))


def test_two_robots_in_one_bag_need_a_namespace(graph, tmp_path):
    bag = tmp_path / "bag"
    names = [t.resolve(ns) for ns in ("/robot1", "/robot2") for t in (T.EPISODE, T.OBSERVATION, T.COMMAND)]
    listed = "[" + ",".join(f"'{n}'" for n in names) + "]"
    recorder = start_node("recorder", {"output": str(bag), "topics": listed})
    try:
        _publish_loops(graph, recorder, {"/robot1": 1, "/robot2": 2}, ("/robot1", "/robot2"))
    finally:
        rc, out = stop_node(recorder)
    assert rc == 0, out
    res = run_cli("bag", "convert", str(bag), "--out", str(tmp_path / "x.npz"), "--no-progress")
    error_line(res, 2, r"namespaces /robot1, /robot2; pass --namespace")
    assert not (tmp_path / "x.npz").exists()
    for ns, robot in (("robot2", 2), ("/robot1/", 1)):  # either spelling of a namespace
        obs, act = _expected(robot)
        data = _convert_ok(bag, tmp_path / f"{robot}.npz", "--namespace", ns)
        np.testing.assert_array_equal(data.observations, obs.astype(data.observations.dtype))
        np.testing.assert_array_equal(data.actions, act.astype(data.actions.dtype))
    res = run_cli("bag", "convert", str(bag), "--out", str(tmp_path / "y.npz"), "--namespace", "1robot")
    error_line(res, 2, r"--namespace: namespace '1robot'")
    res = run_cli(
        "bag", "convert", str(bag), "--out", str(tmp_path / "y.npz"), "--namespace", "/robot1",
        "--map", "config/bag_map_cmd_vel.yaml",
    )  # fmt: skip
    error_line(res, 2, r"--namespace applies to the default topic map")
