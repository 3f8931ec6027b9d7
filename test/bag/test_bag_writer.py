"""BagWriter and the message builders: bytes, two independent readers, rosbag2 Jazzy metadata."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import yaml

from tdsg_ros.bag import messages as M
from tdsg_ros.bag.write import BagWriter, jazzy_typestore, qos_of


def _cases(rng: np.random.Generator) -> list[tuple[str, dict]]:
    return [
        ("rosgraph_msgs/msg/Clock", M.clock(int(rng.integers(0, 2**40)))),
        ("std_msgs/msg/Float64MultiArray", M.observation(rng.normal(size=4))),
        ("std_msgs/msg/Float64MultiArray", M.command(rng.normal(size=8))),
        ("std_msgs/msg/Float64MultiArray", M.multi_array(np.zeros(0), "empty")),
        ("std_msgs/msg/Float32MultiArray", M.multi_array(rng.normal(size=5), "subgoal", np.float32)),
        (
            "nav_msgs/msg/Odometry",
            M.odometry(123, rng.normal(size=3), rng.normal(size=4), rng.normal(size=3), rng.normal(size=3)),
        ),
        (
            "sensor_msgs/msg/JointState",
            M.joint_states(5, ["hip_1", "ankle_10"], rng.normal(size=2), rng.normal(size=2)),
        ),
        ("sensor_msgs/msg/JointState", M.joint_states(5, [], np.zeros(0), np.zeros(0))),
        ("geometry_msgs/msg/PoseStamped", M.goal_pose(9, rng.normal(size=2))),
        ("std_msgs/msg/UInt32", M.episode(int(rng.integers(0, 2**32)))),
        ("std_msgs/msg/Bool", M.success(True)),
        ("std_msgs/msg/Bool", M.success(False)),
    ]


def test_fast_encoder_matches_rosbags_serializer_byte_for_byte() -> None:
    ts = jazzy_typestore()
    rng = np.random.default_rng(0)
    for _ in range(5):
        for msgtype, content in _cases(rng):
            ref = bytes(ts.serialize_cdr(M.to_rosbags(ts, msgtype, content), msgtype))
            assert M.encode_cdr(msgtype, content) == ref, msgtype
            assert M.encode_cdr_generic(msgtype, content) == ref, msgtype
    # Frame names of every length mod 8 (the hot path caches alignment per frame pair and label).
    for n in range(9):
        odom = M.odometry(5, rng.normal(size=3), rng.normal(size=4), rng.normal(size=3), rng.normal(size=3))
        odom["header"]["frame_id"] = "f" * n
        odom["child_frame_id"] = "c" * (8 - n)
        arr = M.multi_array(rng.normal(size=n + 1), "l" * n)
        for msgtype, content in (("nav_msgs/msg/Odometry", odom), ("std_msgs/msg/Float64MultiArray", arr)):
            ref = bytes(ts.serialize_cdr(M.to_rosbags(ts, msgtype, content), msgtype))
            assert M.encode_cdr(msgtype, content) == ref, (msgtype, n)


def test_fast_encoder_matches_rmw_serialization() -> None:
    """rclpy's serializer is the rmw's own (Fast-CDR): what a live recorder would store."""
    serialization = pytest.importorskip("rclpy.serialization")
    rng = np.random.default_rng(1)
    for msgtype, content in _cases(rng):
        msg = M.to_rclpy(msgtype, content)
        rmw = serialization.serialize_message(msg)
        ours = M.encode_cdr(msgtype, content)
        # Fast-CDR leaves alignment padding uninitialised and aligns even empty float64 sequences,
        # so the bytes can differ in padding only: compare through the rmw's deserializer both ways.
        assert serialization.deserialize_message(ours, type(msg)) == msg, msgtype
        assert serialization.deserialize_message(rmw, type(msg)) == msg, msgtype


def _write_sample_bag(path: Path, fast: bool = True, steps: int = 300) -> dict[str, list]:
    """A bag with every default topic; returns what was written per topic as (t, content)."""
    rng = np.random.default_rng(2)
    written: dict[str, list] = {t: [] for t in M.TOPICS}
    with BagWriter(path, list(M.TOPICS), custom_data={"tdsg.test": "1"}, fast=fast) as bag:
        assert bag._fast == fast
        for k in range(steps):
            t = 1_000_000_000 + k * 10_000_000
            items = [
                ("/clock", M.clock(t)),
                ("/tdsg/observation", M.observation(rng.normal(size=4))),
                ("/odom", M.odometry(t, rng.normal(size=3), [0, 0, 0, 1.0], rng.normal(size=3), np.zeros(3))),
                ("/joint_states", M.joint_states(t, ["a", "b"], rng.normal(size=2), rng.normal(size=2))),
                ("/tdsg/subgoal", M.multi_array(rng.normal(size=3), "subgoal", np.float32)),
                ("/tdsg/command", M.command(rng.uniform(-1, 1, size=2))),
            ]
            if k % 100 == 0:
                items += [("/tdsg/episode", M.episode(k // 100)), ("/goal_pose", M.goal_pose(t, [1.0, -2.0]))]
            if k % 50 == 0:
                items.append(("/tdsg/success", M.success(k % 100 == 0)))
            for topic, content in items:
                bag.write(topic, content, t)
                written[topic].append((t, content))
            # The recorder path: already-serialized CDR.
            raw = M.encode_cdr("std_msgs/msg/Float64MultiArray", M.multi_array([k, 2.0 * k], "goal"))
            bag.write_raw("/tdsg/goal", raw, t)
            written["/tdsg/goal"].append((t, M.multi_array([k, 2.0 * k], "goal")))
    return written


def test_bag_decodes_with_rosbags_and_mcap_ros2(tmp_path: Path) -> None:
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory
    from rosbags.highlevel import AnyReader

    bag = tmp_path / "bag"
    written = _write_sample_bag(bag)
    obs_ref = np.array([c["data"] for _, c in written["/tdsg/observation"]])
    cmd_ref = np.array([c["data"] for _, c in written["/tdsg/command"]])

    # Reader 1: rosbags on the bag directory.
    with AnyReader([bag]) as reader:
        counts = {c.topic: c.msgcount for c in reader.connections}
        assert counts == {t: len(v) for t, v in written.items()}
        obs, cmd, odom_x, joints = [], [], [], []
        for conn, t, raw in reader.messages():
            msg = reader.deserialize(raw, conn.msgtype)
            if conn.topic == "/tdsg/observation":
                assert msg.layout.dim[0].label == "observation"
                obs.append(msg.data)
            elif conn.topic == "/tdsg/command":
                cmd.append(msg.data)
            elif conn.topic == "/odom":
                assert (msg.header.frame_id, msg.child_frame_id) == ("odom", "base_link")
                assert msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec == t
                odom_x.append(msg.pose.pose.position.x)
            elif conn.topic == "/joint_states":
                joints.append(list(msg.name))
            elif conn.topic == "/tdsg/goal":
                assert msg.layout.dim[0].label == "goal"
    np.testing.assert_array_equal(np.array(obs), obs_ref)
    np.testing.assert_array_equal(np.array(cmd), cmd_ref)
    np.testing.assert_array_equal(odom_x, [c["pose"]["pose"]["position"]["x"] for _, c in written["/odom"]])
    assert joints[0] == ["a", "b"]

    # Reader 2: mcap + mcap_ros2's own CDR decoder on the bare .mcap file.
    obs2, cmd2, episodes, goal_data, success = [], [], [], [], []
    with open(next(bag.glob("*.mcap")), "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for _schema, channel, _message, decoded in reader.iter_decoded_messages():
            if channel.topic == "/tdsg/observation":
                obs2.append(list(decoded.data))
            elif channel.topic == "/tdsg/command":
                cmd2.append(list(decoded.data))
            elif channel.topic == "/tdsg/episode":
                episodes.append(decoded.data)
            elif channel.topic == "/tdsg/goal":
                goal_data.append(list(decoded.data))
            elif channel.topic == "/tdsg/success":
                success.append(decoded.data)
            elif channel.topic == "/goal_pose":
                assert decoded.header.frame_id == "map" and decoded.pose.orientation.w == 1.0
        summary = reader.get_summary()
        assert summary is not None and summary.statistics.message_count == sum(map(len, written.values()))
    np.testing.assert_array_equal(np.array(obs2), obs_ref)
    np.testing.assert_array_equal(np.array(cmd2), cmd_ref)
    assert episodes == [0, 1, 2]
    assert goal_data[7] == [7.0, 14.0]
    assert success == [True, False, True, False, True, False]


def test_fast_write_path_writes_the_same_bytes_as_rosbags(tmp_path: Path) -> None:
    # 3000 steps: several 1 MiB chunks, so chunk closing and indexes are compared too.
    _write_sample_bag(tmp_path / "fast" / "bag", fast=True, steps=3000)
    _write_sample_bag(tmp_path / "ref" / "bag", fast=False, steps=3000)
    for name in ("bag.mcap", "metadata.yaml"):
        assert (tmp_path / "fast/bag" / name).read_bytes() == (tmp_path / "ref/bag" / name).read_bytes(), name
    assert (tmp_path / "fast/bag/bag.mcap").stat().st_size > 300_000


def test_metadata_matches_rosbag2_jazzy_format(tmp_path: Path) -> None:
    bag = tmp_path / "bag"
    written = _write_sample_bag(bag)
    info = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert info["version"] == 9
    assert info["storage_identifier"] == "mcap"
    assert info["relative_file_paths"] == [f"{bag.name}.mcap"]
    assert info["message_count"] == sum(map(len, written.values()))
    assert info["starting_time"]["nanoseconds_since_epoch"] == 1_000_000_000
    assert info["duration"]["nanoseconds"] == 299 * 10_000_000
    assert info["custom_data"] == {"tdsg.test": "1"}
    # MCAP chunk compression is storage-level: rosbag2 reports no bag-level compression.
    assert info["compression_mode"] == "" and info["compression_format"] == ""
    ts = jazzy_typestore()
    topics = {t["topic_metadata"]["name"]: t for t in info["topics_with_message_count"]}
    assert set(topics) == set(M.TOPICS)
    for name, entry in topics.items():
        meta = entry["topic_metadata"]
        spec = M.TOPICS[name]
        assert entry["message_count"] == len(written[name])
        assert meta["type"] == spec.msgtype and meta["serialization_format"] == "cdr"
        assert meta["type_description_hash"] == ts.hash_rihs01(spec.msgtype)
        digest = meta["type_description_hash"]
        assert digest.startswith("RIHS01_") and len(digest) == 71
        # Version 9 stores the offered profiles as a YAML list (version 8 stored a string).
        (qos,) = meta["offered_qos_profiles"]
        assert qos["reliability"] == spec.reliability and qos["durability"] == spec.durability
        assert qos["history"] == "keep_last" and qos["depth"] == spec.depth
        assert qos["deadline"] == {"sec": 9223372036, "nsec": 854775807}
        assert qos["liveliness"] == "automatic" and qos["avoid_ros_namespace_conventions"] is False
    durability = {n: e["topic_metadata"]["offered_qos_profiles"][0]["durability"] for n, e in topics.items()}
    assert durability["/tdsg/episode"] == "transient_local" and durability["/goal_pose"] == "volatile"


@pytest.mark.ros
def test_type_hashes_and_qos_match_the_live_ros_graph() -> None:
    """RIHS01 hashes as rclpy's Jazzy type support reports them; QoS as tdsg_ros.nodes.qos declares them."""
    rclpy = pytest.importorskip("rclpy")
    qos_mod = pytest.importorskip("tdsg_ros.nodes.qos")
    from rclpy.qos import DurabilityPolicy, ReliabilityPolicy

    ts = jazzy_typestore()
    rclpy.init()
    try:
        node = rclpy.create_node("tdsg_hash_check")
        for topic, spec in M.TOPICS.items():
            node.create_publisher(M.rclpy_class(spec.msgtype), topic, qos_mod.profile_for(topic))
        for topic, spec in M.TOPICS.items():
            (info,) = node.get_publishers_info_by_topic(topic)
            assert str(info.topic_type_hash) == ts.hash_rihs01(spec.msgtype), topic
            # What the recorder does with an offered profile it discovers: discovery carries no
            # history depth, so it is recorded as reported (as rosbag2 Jazzy does).
            found = M.TopicSpec.from_qos(topic, spec.msgtype, info.qos_profile)
            assert (found.reliability, found.durability) == (spec.reliability, spec.durability), topic
            assert found.depth == info.qos_profile.depth
            qos_of(found)  # every reported value maps onto a rosbags Qos
            profile = info.qos_profile
            assert profile.reliability == ReliabilityPolicy[spec.reliability.upper()], topic
            assert profile.durability == DurabilityPolicy[spec.durability.upper()], topic
            assert qos_mod.TOPICS[topic][0] == spec.msgtype
            assert qos_mod.TOPICS[topic][1].depth == spec.depth, topic
        node.destroy_node()
    finally:
        rclpy.shutdown()


def test_writer_errors_name_the_problem(tmp_path: Path) -> None:
    bag = tmp_path / "bag"
    bag.mkdir()
    with pytest.raises(FileExistsError, match=str(bag)):
        BagWriter(bag, ["/clock"])
    with pytest.raises(ValueError, match="/my_topic"):
        BagWriter(tmp_path / "b2", ["/my_topic"])
    with BagWriter(tmp_path / "b3", ["/clock"]) as w:
        with pytest.raises(KeyError, match="/odom"):
            w.write("/odom", M.clock(0), 0)
        with pytest.raises(ValueError, match="not_a/msg/Type"):
            w.add_topic(M.TopicSpec("/x", "not_a/msg/Type"))
        with pytest.raises(ValueError, match="already recorded"):
            w.add_topic(M.TopicSpec("/clock", "std_msgs/msg/Bool"))
        with pytest.raises(ValueError, match="QoS"):
            w.add_topic(M.TopicSpec("/y", "std_msgs/msg/Bool", reliability="sometimes"))
