"""The recorder node over real DDS: what is published is what the bag holds, read back two ways.

The recorder runs as its own process (`python -m tdsg_ros.nodes.recorder --ros-args ...`); a test
node publishes known sequences. The bag is read back with tdsg_ros.bag.read (+ the rosbags
Jazzy typestore) and independently with mcap_ros2's decoder, and compared with what was sent.
"""

from __future__ import annotations

import signal
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

pytest.importorskip("rclpy")

import rclpy.duration  # noqa: E402
import rclpy.time  # noqa: E402
from nav_msgs.msg import Odometry  # noqa: E402
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy  # noqa: E402
from ros_harness import Graph, Probe, start_node, stop_node, wait_for  # noqa: E402
from rosgraph_msgs.msg import Clock  # noqa: E402
from std_msgs.msg import Float64MultiArray, String, UInt32  # noqa: E402

from tdsg_ros.bag.read import McapScanner, resolve  # noqa: E402
from tdsg_ros.bag.write import jazzy_typestore  # noqa: E402
from tdsg_ros.nodes import qos  # noqa: E402

pytestmark = pytest.mark.ros

START_TIMEOUT = 40.0  # s: a fresh interpreter importing rclpy + rosbags on 2 loaded cores
BEST_EFFORT = QoSProfile(depth=10, reliability=ReliabilityPolicy.BEST_EFFORT,
                         durability=DurabilityPolicy.VOLATILE)


@pytest.fixture
def graph():
    g = Graph()
    yield g
    g.close()


def _array(values) -> Float64MultiArray:
    return Float64MultiArray(data=[float(v) for v in values])


def _obs(i: int) -> list[float]:
    return [float(i), 0.5 * i, -1.25 * i, 1e-3 * i + 0.1]


def _cmd(i: int) -> list[float]:
    return [np.sin(i), np.cos(i)]


def _recorder(bag: Path, topics: list[str], **params) -> subprocess.Popen:
    listed = "[" + ",".join(f"'{t}'" for t in topics) + "]"
    return start_node("recorder", {"output": str(bag), "topics": listed, **params})


def _wait_matched(proc: subprocess.Popen, pubs) -> None:
    def ready() -> bool:
        if proc.poll() is not None:
            raise AssertionError(f"recorder exited early: {proc.communicate()[0]}")
        return all(p.get_subscription_count() >= 1 for p in pubs)

    wait_for(ready, START_TIMEOUT, "the recorder to subscribe to every published topic")


def _settle(pubs) -> None:
    """Wait until every reliable message is acknowledged, then give the recorder time to write it."""
    for p in pubs:
        assert p.wait_for_all_acked(rclpy.duration.Duration(seconds=10))
    time.sleep(0.5)


def _read_tdsg(bag: Path) -> dict[str, list[tuple[int, object]]]:
    """topic -> [(log time, rosbags message)] via tdsg_ros.bag.read, in log-time order."""
    source = resolve(bag)
    scanner = McapScanner(source.files)
    ts = jazzy_typestore()
    out: dict[str, list[tuple[int, object]]] = {}
    for batch in scanner.batches():
        for t, cid, data in batch:
            ch = scanner.channels[cid]
            out.setdefault(ch.topic, []).append((t, ts.deserialize_cdr(bytes(data), ch.msgtype)))
    return out


def _read_mcap_ros2(bag: Path) -> dict[str, list[tuple[int, object]]]:
    """The same through mcap_ros2's own decoder (schemas from the file, not our typestore)."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    out: dict[str, list[tuple[int, object]]] = {}
    for path in sorted(bag.glob("*.mcap")):
        with path.open("rb") as f:
            reader = make_reader(f, decoder_factories=[DecoderFactory()])
            for _, channel, message, decoded in reader.iter_decoded_messages(log_time_order=True):
                out.setdefault(channel.topic, []).append((message.log_time, decoded))
    return out


def test_sigint_records_sequence_latched_and_qos(graph, tmp_path):
    probe = graph.add(Probe("recorder_source"))
    episode = probe.create_publisher(UInt32, "/tdsg/episode", qos.EPISODE)
    obs = probe.create_publisher(Float64MultiArray, "/tdsg/observation", qos.OBSERVATION)
    cmd = probe.create_publisher(Float64MultiArray, "/tdsg/command", qos.COMMAND)
    odom = probe.create_publisher(Odometry, "/odom", qos.ODOM)
    chatter = probe.create_publisher(String, "/test/best_effort", BEST_EFFORT)
    # Latched, published before the recorder exists: must still be recorded.
    episode.publish(UInt32(data=7))

    bag = tmp_path / "bag"
    topics = ["/tdsg/episode", "/tdsg/observation", "/tdsg/command", "/odom", "/test/best_effort",
              "/never/published"]
    proc = _recorder(bag, topics)
    try:
        _wait_matched(proc, [episode, obs, cmd, odom, chatter])
        time.sleep(0.3)  # let the latched sample arrive before the live ones
        t0 = time.time_ns()
        n = 40
        for i in range(n):
            obs.publish(_array(_obs(i)))
            time.sleep(0.001)  # the command answers the observation: strictly later, as in a loop
            cmd.publish(_array(_cmd(i)))
            m = Odometry()
            m.header.frame_id = "odom"
            m.child_frame_id = "base_link"
            m.pose.pose.position.x = float(i)
            m.pose.pose.orientation.w = 1.0
            m.twist.twist.linear.y = -0.5 * i
            odom.publish(m)
            chatter.publish(String(data=f"msg {i}"))
            time.sleep(0.002)
        episode.publish(UInt32(data=8))
        _settle([episode, obs, cmd, odom])
        t1 = time.time_ns()
    finally:
        rc, out = stop_node(proc)
    assert rc == 0, out
    assert f"to {bag}" in out

    # metadata.yaml: written on SIGINT, counts and the offered QoS of each publisher.
    info = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert info["version"] == 9 and info["storage_identifier"] == "mcap"
    meta = {e["topic_metadata"]["name"]: e for e in info["topics_with_message_count"]}
    assert set(meta) == {"/tdsg/episode", "/tdsg/observation", "/tdsg/command", "/odom", "/test/best_effort"}
    assert meta["/tdsg/observation"]["message_count"] == n
    assert meta["/tdsg/episode"]["message_count"] == 2
    assert meta["/odom"]["topic_metadata"]["type"] == "nav_msgs/msg/Odometry"

    def offered(topic: str) -> dict:
        (profile,) = meta[topic]["topic_metadata"]["offered_qos_profiles"]
        return profile

    assert offered("/tdsg/episode")["durability"] in ("transient_local", 1)
    assert offered("/tdsg/episode")["reliability"] in ("reliable", 1)
    assert offered("/tdsg/observation")["durability"] in ("volatile", 2)
    assert offered("/test/best_effort")["reliability"] in ("best_effort", 2)

    for read in (_read_tdsg, _read_mcap_ros2):
        got = read(bag)
        assert [m.data for _, m in got["/tdsg/episode"]] == [7, 8], read.__name__
        obs_got = [list(m.data) for _, m in got["/tdsg/observation"]]
        assert obs_got == [_obs(i) for i in range(n)], read.__name__
        cmd_got = [list(m.data) for _, m in got["/tdsg/command"]]
        assert cmd_got == [_cmd(i) for i in range(n)], read.__name__
        od = got["/odom"]
        assert [m.pose.pose.position.x for _, m in od] == [float(i) for i in range(n)]
        assert [m.twist.twist.linear.y for _, m in od] == [-0.5 * i for i in range(n)]
        assert {m.header.frame_id for _, m in od} == {"odom"}
        assert {m.child_frame_id for _, m in od} == {"base_link"}
        # Best effort may drop on a loaded machine, but what arrived is in order and intact.
        texts = [m.data for _, m in got["/test/best_effort"]]
        assert texts and texts == sorted(texts, key=lambda s: int(s.split()[1]))
        assert set(texts) <= {f"msg {i}" for i in range(n)}
        # Stamps: receive time on the system clock, inside the publishing window.
        stamps = [t for t, _ in got["/tdsg/observation"]]
        assert stamps == sorted(stamps) and t0 <= stamps[0] and stamps[-1] <= t1
        # Stamps are DDS reception times: each command arrives after the observation sent 1 ms
        # before it, whichever order the executor took them in.
        cmd_stamps = [t for t, _ in got["/tdsg/command"]]
        assert all(c >= o for o, c in zip(stamps, cmd_stamps, strict=True))


def test_sigterm_finalises_all_topics(graph, tmp_path):
    probe = graph.add(Probe("recorder_source"))
    obs = probe.create_publisher(Float64MultiArray, "/tdsg/observation", qos.OBSERVATION)
    extra = probe.create_publisher(String, "/test/extra", qos.SUCCESS)
    bag = tmp_path / "bag"
    proc = start_node("recorder", {"output": str(bag), "all_topics": True})
    try:
        _wait_matched(proc, [obs, extra])
        for i in range(10):
            obs.publish(_array(_obs(i)))
            extra.publish(String(data=f"extra {i}"))
        _settle([obs, extra])
        proc.send_signal(signal.SIGTERM)
        out, _ = proc.communicate(timeout=20)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 0, out
    info = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert info["message_count"] == 20
    got = _read_tdsg(bag)
    # all_topics: everything published, but never the log stream or parameter events.
    assert set(got) == {"/tdsg/observation", "/test/extra"}
    assert [list(m.data) for _, m in got["/tdsg/observation"]] == [_obs(i) for i in range(10)]
    assert [m.data for _, m in got["/test/extra"]] == [f"extra {i}" for i in range(10)]


def test_sigkill_leaves_convertible_bag(graph, tmp_path):
    from tdsg_learning.data import dataset
    from tdsg_ros.bag import convert as bag_convert
    from tdsg_ros.bag import info as bag_info

    probe = graph.add(Probe("recorder_source"))
    episode = probe.create_publisher(UInt32, "/tdsg/episode", qos.EPISODE)
    obs = probe.create_publisher(Float64MultiArray, "/tdsg/observation", qos.OBSERVATION)
    cmd = probe.create_publisher(Float64MultiArray, "/tdsg/command", qos.COMMAND)
    episode.publish(UInt32(data=0))
    bag = tmp_path / "bag"
    proc = _recorder(bag, ["/tdsg/episode", "/tdsg/observation", "/tdsg/command"], flush_period=0.2)
    n_a, n_b = 30, 20
    try:
        _wait_matched(proc, [episode, obs, cmd])
        time.sleep(0.3)
        for i in range(n_a + n_b):
            obs.publish(_array(_obs(i)))
            time.sleep(0.001)
            cmd.publish(_array(_cmd(i)))
            time.sleep(0.003)
            if i == n_a - 1:
                _settle([obs, cmd])  # batch A received ...
                time.sleep(0.5)  # ... and flushed (flush_period 0.2 s)
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.communicate(timeout=20)
    assert proc.returncode == -signal.SIGKILL
    assert not (bag / "metadata.yaml").exists()

    summary = bag_info.info(bag)
    assert not summary.complete and summary.chunks >= 1
    counts = {t.name: t.count for t in summary.topics}
    k = counts["/tdsg/observation"]
    assert n_a <= k <= n_a + n_b
    got = _read_tdsg(bag)
    # Everything up to the last flushed chunk, in order: a prefix of what was sent.
    assert [list(m.data) for _, m in got["/tdsg/observation"]] == [_obs(i) for i in range(k)]
    assert [m.data for _, m in got["/tdsg/episode"]] == [0]

    report = bag_convert.convert(bag, tmp_path / "data.npz")
    data = dataset.load(tmp_path / "data.npz")
    k_cmd = len(got["/tdsg/command"])
    rows = min(k, k_cmd)
    assert report.rows == rows
    np.testing.assert_array_equal(data.observations, np.array([_obs(i) for i in range(rows)], np.float32))
    np.testing.assert_array_equal(data.actions, np.array([_cmd(i) for i in range(rows)], np.float32))


def test_defaults_and_qos_matching():
    from tdsg_ros import topics as T
    from tdsg_ros.nodes.recorder import DEFAULT_TOPICS, matches, subscription_qos

    # The default list is the table's `record` column: the sim bridge's topics plus the loop's,
    # relative (so a namespaced recorder records its namespace) except the global /clock.
    assert {T.resolve(t) for t in DEFAULT_TOPICS} <= set(qos.TOPICS)
    wanted = {T.OBSERVATION, T.COMMAND, T.EPISODE, T.SUBGOAL, T.GOAL, T.SUCCESS, T.CLOCK, T.ODOM}
    assert {t.node_name for t in wanted} <= set(DEFAULT_TOPICS)
    assert "/clock" in DEFAULT_TOPICS and "tdsg/observation" in DEFAULT_TOPICS
    latched = subscription_qos([qos.EPISODE], depth=100)
    assert latched.durability == DurabilityPolicy.TRANSIENT_LOCAL
    assert latched.reliability == ReliabilityPolicy.RELIABLE
    mixed = subscription_qos([qos.EPISODE, BEST_EFFORT], depth=100)
    assert mixed.reliability == ReliabilityPolicy.BEST_EFFORT
    assert mixed.durability == DurabilityPolicy.VOLATILE
    assert matches(mixed, qos.EPISODE) and matches(mixed, BEST_EFFORT)
    assert not matches(latched, BEST_EFFORT) and not matches(latched, qos.OBSERVATION)


def test_existing_output_is_refused(tmp_path):
    bag = tmp_path / "bag"
    bag.mkdir()
    proc = _recorder(bag, ["/tdsg/observation"])
    out, _ = proc.communicate(timeout=START_TIMEOUT)
    assert proc.returncode != 0
    assert "parameter 'output'" in out and "exists" in out
    assert list(bag.iterdir()) == []


def test_in_process_rotate_sim_time_and_bad_message(graph, tmp_path):
    from rclpy.parameter import Parameter

    from tdsg_ros.nodes.common import StartupError
    from tdsg_ros.nodes.recorder import Recorder

    with pytest.raises(StartupError, match="parameter 'output'"):
        Recorder(topics=["/tdsg/observation"])
    with pytest.raises(StartupError, match="parameter 'stamp_source'"):
        Recorder(output=str(tmp_path / "x"), parameter_overrides=[Parameter("stamp_source", value="wall")])
    assert not (tmp_path / "x").exists()

    probe = graph.add(Probe("recorder_source"))
    clock = probe.create_publisher(Clock, "/clock", qos.CLOCK)
    obs = probe.create_publisher(Float64MultiArray, "/tdsg/observation", qos.OBSERVATION)
    first, second = tmp_path / "ep0", tmp_path / "ep1"
    rec = graph.add(Recorder(output=str(first), topics=["/tdsg/observation"],
                             parameter_overrides=[Parameter("use_sim_time", value=True)]))
    wait_for(lambda: obs.get_subscription_count() >= 1 and clock.get_subscription_count() >= 1, 20,
             "the recorder's subscriptions")

    def send(i: int, t_ns: int) -> None:
        clock.publish(Clock(clock=rclpy.time.Time(nanoseconds=t_ns).to_msg()))
        wait_for(lambda: rec.get_clock().now().nanoseconds == t_ns, 10, "the recorder's sim clock")
        obs.publish(_array(_obs(i)))

    for i in range(3):
        send(i, 1_000_000_000 + i * 10_000_000)
    wait_for(lambda: rec.counts.get("/tdsg/observation") == 3, 10, "3 messages in the first bag")
    assert rec.rotate(second) == first
    for i in range(3, 5):
        send(i, 1_000_000_000 + i * 10_000_000)
    wait_for(lambda: rec.counts.get("/tdsg/observation") == 2, 10, "2 messages in the second bag")

    rec._on_message("/tdsg/observation", b"\x00")  # not CDR: counted, logged, not fatal
    assert rec.dropped == 1
    rec.close()
    rec.close()  # idempotent

    for bag, idx in ((first, range(3)), (second, range(3, 5))):
        assert (bag / "metadata.yaml").exists()
        got = _read_tdsg(bag)["/tdsg/observation"]
        assert [list(m.data) for _, m in got] == [_obs(i) for i in idx]
        # use_sim_time: stamps are the /clock time sent last before the message was.
        assert [t for t, _ in got] == [1_000_000_000 + i * 10_000_000 for i in idx]


@pytest.mark.parametrize("source", ["source", "reception"])
def test_messages_are_written_in_stamp_order_whatever_order_they_arrive_in(graph, tmp_path, source):
    """A lockstep loop's samples reach the recorder out of send order (the answer before the
    question, ~4% of pairs on the 2-core VM). The recorder stamps with the chosen DDS time and
    writes through its reorder buffer, so the bag's file order is stamp order."""
    from rclpy.parameter import Parameter
    from rclpy.serialization import serialize_message

    from tdsg_ros.nodes.recorder import Recorder

    probe = graph.add(Probe("recorder_source"))
    obs = probe.create_publisher(Float64MultiArray, "/tdsg/observation", qos.OBSERVATION)
    cmd = probe.create_publisher(Float64MultiArray, "/tdsg/command", qos.COMMAND)
    bag = tmp_path / "bag"
    rec = graph.add(Recorder(output=str(bag), topics=["/tdsg/observation", "/tdsg/command"],
                             parameter_overrides=[Parameter("stamp_source", value=source),
                                                  Parameter("reorder_window", value=30.0)]))
    wait_for(lambda: obs.get_subscription_count() >= 1 and cmd.get_subscription_count() >= 1, 20,
             "the recorder's subscriptions")
    t0 = time.time_ns()
    topics = ("/tdsg/observation", "/tdsg/command")
    sent = [(t0 + k * 1_000_000, topics[k % 2], k) for k in range(40)]
    arrival = sent.copy()
    for k in range(0, 40, 4):  # every other pair arrives swapped: the command before its observation
        arrival[k], arrival[k + 1] = arrival[k + 1], arrival[k]
    for i, (t, topic, k) in enumerate(arrival):
        # The other field is what the other stamp source would read: arrival order, 0.1 ms apart.
        other = t0 + i * 100_000
        info = {"source_timestamp": t, "received_timestamp": other} if source == "source" else \
            {"source_timestamp": other, "received_timestamp": t}
        rec._on_message(topic, serialize_message(_array([k])), info)
    assert sum(rec.counts.values()) == 0  # all within the (30 s) window: held until close()
    rec.close()
    got = _read_tdsg(bag)
    merged = sorted((t, int(m.data[0])) for topic in got for t, m in got[topic])
    assert merged == [(t, k) for t, _, k in sent]
    # The file itself is in stamp order (the converter reads it as it comes).
    scanner = McapScanner(sorted(bag.glob("*.mcap")))
    stamps = [t for batch in scanner.batches() for t, _, _ in batch]
    assert stamps == sorted(stamps) and len(stamps) == 40
