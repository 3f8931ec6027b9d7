"""The topic table (`tdsg_ros.topics`): one row per topic, and every list derived from it agrees."""

from __future__ import annotations

import pytest

from tdsg_ros import topics as T


def test_table_rows_are_the_design_contract():
    names = [t.name for t in T.TABLE]
    assert len(names) == len(set(names))
    assert T.BY_NAME["/tdsg/observation"] is T.OBSERVATION
    # DESIGN §3: latched topics, and the volatile goal pose.
    latched = {t.name for t in T.TABLE if t.latched}
    assert {"/tdsg/episode", "/tdsg/goal", "/tdsg/markers", "/tdsg/episode_end"} <= latched
    assert not T.GOAL_POSE.latched and T.GOAL_POSE.reliability == "reliable"
    for t in T.TABLE:
        assert t.msgtype.count("/msg/") == 1 and t.comment, t
        assert t.depth >= 1
    labels = {t.label for t in T.TABLE if t.label}
    assert labels == {"observation", "goal", "subgoal", "command", "episode_end"}
    assert T.label_of("/tdsg/command") == "command"
    with pytest.raises(KeyError):
        T.label_of("/odom")


def test_names_are_relative_except_the_global_ones():
    assert T.OBSERVATION.node_name == "tdsg/observation"
    assert T.CLOCK.node_name == "/clock"
    assert T.OBSERVATION.resolve("/robot1") == "/robot1/tdsg/observation"
    assert T.CLOCK.resolve("/robot1") == "/clock"
    assert T.OBSERVATION.resolve("/") == "/tdsg/observation"
    assert T.reset_service() == "/sim_bridge/reset"
    assert T.reset_service("/robot1") == "/robot1/sim_bridge/reset"
    assert T.normalize_namespace("robot1/") == "/robot1"
    assert T.normalize_namespace("") == "/"
    with pytest.raises(ValueError, match="namespace '1robot'"):
        T.normalize_namespace("1robot")


def test_collect_and_record_columns():
    point = [t.name for t in T.collected(legged=False)]
    assert point == ["/clock", "/tdsg/observation", "/odom", "/goal_pose", "/tdsg/command", "/tdsg/episode"]
    assert "/joint_states" in [t.name for t in T.collected(legged=True)]
    recorded = {t.name for t in T.recorded_by_default()}
    assert {"/tdsg/subgoal", "/tdsg/command", "/tdsg/success", "/tdsg/goal"} <= recorded
    assert "/tdsg/markers" not in recorded and "/goal_pose" not in recorded


def test_bag_specs_and_qos_profiles_follow_the_table():
    from tdsg_ros.bag import messages as M

    for t in T.TABLE:
        assert M.TOPICS[t.name] == t.spec
    qos = pytest.importorskip("tdsg_ros.nodes.qos")
    for t in T.TABLE:
        msgtype, profile = qos.TOPICS[t.name]
        assert msgtype == t.msgtype and profile.depth == t.depth
        assert profile.durability.name.lower() == t.durability
        assert profile.reliability.name.lower() == t.reliability
    assert qos.MARKERS_SUBSCRIBER.depth >= 2 and qos.MARKERS.depth == 1
