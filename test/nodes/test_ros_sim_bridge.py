"""The sim bridge as its own process over real DDS: contract, lockstep determinism, realtime watchdog,
bad input and startup errors."""

from __future__ import annotations

import time

import numpy as np
import pytest
from ros_harness import Graph, Probe, node_endpoints, start_node, stop_node, wait_for

from tdsg_ros import topics as T
from tdsg_ros.bag import messages
from tdsg_ros.nodes import qos

pytestmark = pytest.mark.ros

ENV = "pointmaze-medium"


def _reset(probe: Probe, client, timeout: float = 30.0):
    from std_srvs.srv import Trigger

    assert client.wait_for_service(timeout_sec=timeout), "/sim_bridge/reset never appeared"
    future = client.call_async(Trigger.Request())
    wait_for(future.done, timeout, "the reset response")
    response = future.result()
    assert response.success, response.message
    return response


@pytest.fixture
def graph():
    g = Graph()
    yield g
    g.close()


def _listen_all(probe: Probe) -> dict[str, list]:
    from nav_msgs.msg import Odometry
    from rosgraph_msgs.msg import Clock
    from std_msgs.msg import Bool, Float64MultiArray, UInt32, UInt32MultiArray

    return {
        "obs": probe.listen("/tdsg/observation", Float64MultiArray, qos.OBSERVATION),
        "goal": probe.listen("/tdsg/goal", Float64MultiArray, qos.GOAL),
        "odom": probe.listen("/odom", Odometry, qos.ODOM),
        "clock": probe.listen("/clock", Clock, qos.CLOCK),
        "episode": probe.listen("/tdsg/episode", UInt32, qos.EPISODE),
        "success": probe.listen("/tdsg/success", Bool, qos.SUCCESS),
        "episode_end": probe.listen("/tdsg/episode_end", UInt32MultiArray, qos.EPISODE_END),
    }


def _wait_matched(pub, subs: int = 1, timeout: float = 30.0) -> None:
    wait_for(lambda: pub.get_subscription_count() >= subs, timeout, f"a subscriber on {pub.topic_name}")


def test_lockstep_trajectory_over_dds_equals_in_process(graph):
    """Same seed and task -> bit-identical observations over DDS and in process (oracle-driven)."""
    from std_msgs.msg import Float64MultiArray
    from std_srvs.srv import Trigger

    from tdsg_learning import envs
    from tdsg_learning.envs import tasks
    from tdsg_learning.envs.oracle import WaypointOracle
    from tdsg_ros.nodes.conversions import to_float64_array

    steps = 120
    proc = start_node(
        "sim_bridge", {"env": ENV, "seed": 7, "task_id": 2, "max_steps": steps, "wait_for_subscribers": 1}
    )
    try:
        probe = graph.add(Probe())
        box = _listen_all(probe)
        cmd_pub = probe.create_publisher(Float64MultiArray, "/tdsg/command", qos.COMMAND)
        client = probe.create_client(Trigger, "/sim_bridge/reset")
        _wait_matched(cmd_pub)
        wait_for(lambda: probe.count_publishers("/tdsg/observation") > 0, 30, "the observation publisher")
        time.sleep(0.3)  # let every endpoint pair match before the first publication

        driver_env = envs.make(ENV)  # the probe's own oracle needs the goal the bridge publishes
        driver_env.reset(seed=0)
        oracle = WaypointOracle(driver_env, noise=0.0)
        _reset(probe, client)
        wait_for(lambda: len(box["obs"]) == 1 and len(box["goal"]) == 1, 10, "the first observation")
        driver_env.set_goal_xy(np.asarray(box["goal"][0].data)[:2])
        for k in range(steps):
            obs = np.asarray(box["obs"][k].data)
            cmd_pub.publish(to_float64_array(oracle.clean_action(obs), "command"))
            wait_for(lambda k=k: len(box["obs"]) >= k + 2, 10, f"observation {k + 1}")
            if box["success"][-1].data:
                break
        n = len(box["obs"])
        # The episode has ended, but its final observation is not answered yet: no episode_end.
        time.sleep(0.3)
        assert box["episode_end"] == []
        # One more command after the episode ended is not stepped (nothing new arrives); it is the
        # final answer, and only now does /tdsg/episode_end say [episode, steps, success].
        cmd_pub.publish(to_float64_array(np.zeros(2), "command"))
        wait_for(lambda: len(box["episode_end"]) == 1, 10, "/tdsg/episode_end")
        time.sleep(0.3)
        assert len(box["obs"]) == n
        assert list(box["episode_end"][0].data) == [0, n - 1, int(box["success"][-1].data)]
        assert box["episode_end"][0].layout.dim[0].label == "episode_end"
        cmd_pub.publish(to_float64_array(np.zeros(2), "command"))  # a second one says nothing more
        time.sleep(0.3)
        assert len(box["episode_end"]) == 1
        dds_obs = np.array([m.data for m in box["obs"]])
        dds_success = [m.data for m in box["success"]]

        # The same episode in process.
        task = {t.task_id: t for t in tasks.suite(ENV)}[2]
        ref_env = envs.make(ENV)
        ref = [ref_env.reset(start_cell=task.start_cell, goal_cell=task.goal_cell, seed=7)]
        ref_success = []
        ref_oracle = WaypointOracle(ref_env, noise=0.0)
        # The collector's /odom content (bag.messages.state_messages), stamped as each /clock.
        ref_odom = [messages.state_messages(ref_env, 0)]
        for _ in range(n - 1):
            r = ref_env.step(ref_oracle.clean_action(ref[-1]))
            ref.append(r.obs)
            ref_success.append(r.success)
            ref_odom.append(messages.state_messages(ref_env, 0))
        np.testing.assert_array_equal(dds_obs, np.array(ref))
        assert dds_success == ref_success
        assert box["episode"][-1].data == 0
        np.testing.assert_array_equal(np.asarray(box["goal"][0].data), ref_env.goal_observation())
        # /odom and /clock describe the same states.
        odom_xy = np.array([[m.pose.pose.position.x, m.pose.pose.position.y] for m in box["odom"]])
        np.testing.assert_array_equal(odom_xy, dds_obs[:, :2])
        assert box["odom"][0].header.frame_id == "odom" and box["odom"][0].child_frame_id == "base_link"
        clock_s = [m.clock.sec + m.clock.nanosec * 1e-9 for m in box["clock"]]
        np.testing.assert_allclose(np.diff(clock_s), ref_env.dt, atol=2e-9)
        # The bridge fills one reused Odometry in place (nodes/body_out.py): every message, every
        # field, equals the collector's freshly built one stamped with that step's /clock.
        assert len(box["odom"]) == len(box["clock"]) == n
        for k, (msg, contents) in enumerate(zip(box["odom"], ref_odom, strict=True)):
            want = messages.to_rclpy(T.ODOM.msgtype, dict(contents)[T.ODOM.name])
            want.header.stamp = box["clock"][k].clock
            assert msg == want, f"/odom {k}"

        # The next reset advances the seed (7 -> 8) and the episode index.
        _reset(probe, client)
        wait_for(lambda: len(box["obs"]) == n + 1, 10, "the second episode's first observation")
        first = ref_env.reset(start_cell=task.start_cell, goal_cell=task.goal_cell, seed=8)
        np.testing.assert_array_equal(np.asarray(box["obs"][n].data), first)
        wait_for(lambda: box["episode"][-1].data == 1, 5, "episode index 1")
    finally:
        rc, out = stop_node(proc)
    assert rc == 0, out


def test_contract_topics_types_qos_and_bad_input(graph):
    """Every endpoint of the bridge has the DESIGN §3 type and QoS; bad commands and goals are survived."""
    from geometry_msgs.msg import PoseStamped
    from rclpy.qos import DurabilityPolicy, ReliabilityPolicy
    from std_msgs.msg import Float64MultiArray
    from std_srvs.srv import Trigger

    from tdsg_learning import envs
    from tdsg_ros.nodes.conversions import to_float64_array

    proc = start_node("sim_bridge", {"env": ENV, "seed": 3, "task_id": 1})
    try:
        probe = graph.add(Probe())
        box = _listen_all(probe)
        cmd_pub = probe.create_publisher(Float64MultiArray, "/tdsg/command", qos.COMMAND)
        goal_pub = probe.create_publisher(PoseStamped, "/goal_pose", qos.GOAL_POSE)
        client = probe.create_client(Trigger, "/sim_bridge/reset")
        _wait_matched(cmd_pub)
        _wait_matched(goal_pub)
        wait_for(lambda: probe.count_publishers("/tdsg/success") > 0, 30, "the success publisher")

        published = {
            "/clock", "/tdsg/observation", "/odom", "/tdsg/episode", "/tdsg/goal", "/tdsg/success",
            "/tdsg/episode_end",
        }  # fmt: skip
        for topic in published:
            infos = node_endpoints(probe.get_publishers_info_by_topic, topic, "sim_bridge")
            msgtype, profile = qos.TOPICS[topic]
            assert infos[0].topic_type == msgtype, topic
            assert infos[0].qos_profile.reliability == ReliabilityPolicy.RELIABLE, topic
            assert infos[0].qos_profile.durability == profile.durability, topic
        latched = {t for t in published if qos.TOPICS[t][1].durability == DurabilityPolicy.TRANSIENT_LOCAL}
        assert latched == {"/tdsg/episode", "/tdsg/goal", "/tdsg/episode_end"}
        # The point has no joints: no /joint_states publisher.
        assert not [
            i for i in probe.get_publishers_info_by_topic("/joint_states") if i.node_name == "sim_bridge"
        ]
        for topic in ("/tdsg/command", "/goal_pose"):
            infos = node_endpoints(probe.get_subscriptions_info_by_topic, topic, "sim_bridge")
            assert infos[0].topic_type == qos.TOPICS[topic][0], topic
            assert infos[0].qos_profile.durability == DurabilityPolicy.VOLATILE, topic
        wait_for(
            lambda: "/sim_bridge/reset" in dict(probe.get_service_names_and_types_by_node("sim_bridge", "/")),
            10,
            "the reset service in the graph",
        )
        services = dict(probe.get_service_names_and_types_by_node("sim_bridge", "/"))
        assert services["/sim_bridge/reset"] == ["std_srvs/srv/Trigger"]
        time.sleep(0.3)

        _reset(probe, client)
        wait_for(lambda: len(box["obs"]) == 1, 10, "the first observation")
        ref_env = envs.make(ENV)
        from tdsg_learning.envs import tasks

        task = tasks.suite(ENV)[0]
        ref = ref_env.reset(start_cell=task.start_cell, goal_cell=task.goal_cell, seed=3)
        np.testing.assert_array_equal(np.asarray(box["obs"][0].data), ref)
        # Wrong length, then NaN: each is stepped as a zero command (the loop stays alive).
        bad = Float64MultiArray(data=[0.5, 0.5, 0.5])
        cmd_pub.publish(bad)
        wait_for(lambda: len(box["obs"]) == 2, 10, "the step after a wrong-length command")
        cmd_pub.publish(to_float64_array(np.array([np.nan, 1.0]), "command"))
        wait_for(lambda: len(box["obs"]) == 3, 10, "the step after a NaN command")
        for k in (1, 2):
            ref = ref_env.step(np.zeros(2)).obs
            np.testing.assert_array_equal(np.asarray(box["obs"][k].data), ref)
        # A good command still works afterwards.
        cmd_pub.publish(to_float64_array(np.array([1.0, -1.0]), "command"))
        wait_for(lambda: len(box["obs"]) == 4, 10, "the step after a good command")
        np.testing.assert_array_equal(np.asarray(box["obs"][3].data), ref_env.step(np.array([1.0, -1.0])).obs)

        # Goals: one inside a wall is ignored (no new /tdsg/goal), a free-cell goal is taken.
        def pose(x: float, y: float) -> PoseStamped:
            msg = PoseStamped()
            msg.header.frame_id = "map"
            msg.pose.position.x, msg.pose.position.y = x, y
            msg.pose.orientation.w = 1.0
            return msg

        n_goals = len(box["goal"])
        wall_xy = ref_env.maze.cell_to_xy(0, 0)
        goal_pub.publish(pose(*wall_xy))
        goal_pub.publish(pose(float("nan"), 0.0))
        free_xy = ref_env.maze.cell_to_xy(6, 6)
        goal_pub.publish(pose(*free_xy))
        wait_for(lambda: len(box["goal"]) == n_goals + 1, 10, "the new goal")
        time.sleep(0.2)
        assert len(box["goal"]) == n_goals + 1
        np.testing.assert_allclose(np.asarray(box["goal"][-1].data), [free_xy[0], free_xy[1], 0.0, 0.0])
        assert proc.poll() is None, "the bridge died on bad input"
    finally:
        rc, out = stop_node(proc)
    assert rc == 0, out
    # The NaN command's warning falls inside the same throttle window as the wrong-length one.
    assert "3 values, expected 2" in out and "outside the free cells" in out and "not finite" in out, out


def test_realtime_holds_command_then_zero_after_timeout(graph):
    """Realtime: sample-and-hold while commands come, zero command once they stop (watchdog)."""
    from std_msgs.msg import Float64MultiArray

    from tdsg_ros.nodes.conversions import to_float64_array

    proc = start_node(
        "sim_bridge",
        {"env": ENV, "mode": "realtime", "task_id": 1, "seed": 0, "rate_hz": 100.0, "command_timeout": 0.1},
    )
    try:
        probe = graph.add(Probe())
        box = _listen_all(probe)
        cmd_pub = probe.create_publisher(Float64MultiArray, "/tdsg/command", qos.COMMAND)
        _wait_matched(cmd_pub)
        wait_for(lambda: len(box["obs"]) > 5, 30, "realtime observations")
        start = len(box["obs"])
        t_end = time.monotonic() + 0.5
        while time.monotonic() < t_end:
            cmd_pub.publish(to_float64_array(np.array([0.05, 0.0]), "command"))
            time.sleep(0.02)
        during = len(box["obs"])
        time.sleep(0.3)  # past command_timeout: the bridge must now apply zero
        after = len(box["obs"])
        time.sleep(0.3)
        vx = np.array([m.data[2] for m in box["obs"]])
        dv_during = np.diff(vx[start + 10 : during])
        dv_after = np.diff(vx[after:])
        assert len(dv_during) > 10 and len(dv_after) > 10, (start, during, after, len(vx))
        # With 0.05 held the point accelerates every step; with zero it only decays (damping).
        assert np.all(dv_during > 0), dv_during
        assert np.all(dv_after <= 0), dv_after
    finally:
        rc, out = stop_node(proc)
    assert rc == 0, out
    assert "holding zero" in out


@pytest.mark.parametrize(
    "params, needle",
    [
        ({}, "parameter 'env' is required"),
        ({"env": "pointmaze-nowhere"}, "parameter 'env' = 'pointmaze-nowhere'"),
        ({"env": ENV, "mode": "sometimes"}, "parameter 'mode' = 'sometimes'"),
    ],
)
def test_startup_errors_exit_nonzero_naming_the_parameter(params, needle):
    proc = start_node("sim_bridge", params)
    out, _ = proc.communicate(timeout=60)
    assert proc.returncode != 0
    assert needle in out, out


def test_body_topics_reach_a_subscriber_that_joins_mid_episode(graph):
    """/odom and /tf are filled only while someone listens (nodes/body_out.py): a subscriber that
    joins after a few steps gets every later state, each equal to that step's observation."""
    from nav_msgs.msg import Odometry
    from std_msgs.msg import Bool, Float64MultiArray
    from std_srvs.srv import Trigger
    from tf2_msgs.msg import TFMessage

    from tdsg_ros.nodes.conversions import to_float64_array

    proc = start_node("sim_bridge", {"env": ENV, "seed": 3, "task_id": 1, "max_steps": 100})
    try:
        probe = graph.add(Probe())
        obs = probe.listen(T.OBSERVATION.name, Float64MultiArray, qos.OBSERVATION)
        success = probe.listen(T.SUCCESS.name, Bool, qos.SUCCESS)
        cmd = probe.create_publisher(Float64MultiArray, T.COMMAND.name, qos.COMMAND)
        client = probe.create_client(Trigger, T.reset_service())
        _wait_matched(cmd)
        time.sleep(0.3)
        _reset(probe, client)

        def step(k: int) -> None:
            cmd.publish(to_float64_array(np.array([0.5, -0.3]), "command"))
            wait_for(lambda: len(obs) >= k + 2 and len(success) >= k + 1, 10, f"state {k + 1}")

        for k in range(5):
            step(k)
        odom = probe.listen(T.ODOM.name, Odometry, qos.ODOM)
        tf = probe.listen(T.TF.name, TFMessage, qos.TF)
        wait_for(lambda: probe.count_publishers(T.TF.name) > 0, 10, "the /tf publisher")
        time.sleep(0.5)  # the bridge's side of the match
        assert odom == [] and tf == []
        for k in range(5, 10):
            step(k)
        wait_for(lambda: len(odom) == 5 and len(tf) == 5, 10, "odom and tf of the last 5 states")
        later = np.array([m.data for m in obs[6:11]])
        odom_xy = [[m.pose.pose.position.x, m.pose.pose.position.y] for m in odom]
        np.testing.assert_array_equal(odom_xy, later[:, :2])
        moved = [m.transforms[0].transform.translation for m in tf]
        np.testing.assert_array_equal([[t.x, t.y] for t in moved], later[:, :2])
        assert [m.header.stamp for m in odom] == [m.transforms[0].header.stamp for m in tf]
    finally:
        rc, out = stop_node(proc)
    assert rc == 0, out


def test_legged_body_publishes_joint_states(graph):
    """AntMaze: /joint_states carries the 8 leg joints, equal to the observation's joint fields."""
    from sensor_msgs.msg import JointState
    from std_srvs.srv import Trigger

    from tdsg_learning import envs

    proc = start_node("sim_bridge", {"env": "antmaze-medium", "task_id": 1, "seed": 5})
    try:
        probe = graph.add(Probe())
        box = _listen_all(probe)
        joints = probe.listen("/joint_states", JointState, qos.JOINT_STATES)
        client = probe.create_client(Trigger, "/sim_bridge/reset")
        wait_for(lambda: probe.count_publishers("/joint_states") > 0, 60, "the joint_states publisher")
        time.sleep(0.3)
        _reset(probe, client, timeout=60)
        wait_for(lambda: len(joints) == 1 and len(box["obs"]) == 1, 10, "the first joint state")
        env = envs.make("antmaze-medium")
        fields = env.observation_fields
        obs = np.asarray(box["obs"][0].data)
        msg = joints[0]
        assert list(msg.name) == [f.removesuffix(".pos") for f in fields if f.endswith(".pos")]
        pos_idx = [i for i, f in enumerate(fields) if f.endswith(".pos")]
        vel_idx = [i for i, f in enumerate(fields) if f.endswith(".vel")]
        np.testing.assert_array_equal(np.asarray(msg.position), obs[pos_idx])
        np.testing.assert_array_equal(np.asarray(msg.velocity), obs[vel_idx])
        assert msg.header.frame_id == "base_link"
        odom = box["odom"][0].pose.pose
        assert (odom.position.x, odom.position.y, odom.position.z) == tuple(obs[:3])
        assert (odom.orientation.w, odom.orientation.x, odom.orientation.y, odom.orientation.z) == tuple(
            obs[3:7]
        )
    finally:
        rc, out = stop_node(proc)
    assert rc == 0, out


def test_first_observation_waits_for_its_subscribers(graph):
    """`wait_for_subscribers`: a reset before the observation's reader has matched still delivers the
    episode's first state (without it, a reliable volatile message sent before the match is lost and a
    lockstep loop never starts; CI saw exactly that)."""
    from std_msgs.msg import Float64MultiArray
    from std_srvs.srv import Trigger

    proc = start_node("sim_bridge", {"env": ENV, "seed": 3, "task_id": 1, "wait_for_subscribers": 1})
    try:
        probe = graph.add(Probe())
        client = probe.create_client(Trigger, "/sim_bridge/reset")
        assert client.wait_for_service(timeout_sec=30), "/sim_bridge/reset never appeared"
        future = client.call_async(Trigger.Request())  # no observation reader exists yet
        time.sleep(1.0)
        assert not future.done(), "the reset answered before any subscriber matched its observation"
        obs = probe.listen("/tdsg/observation", Float64MultiArray, qos.OBSERVATION)
        wait_for(future.done, 30, "the reset response")
        assert future.result().success, future.result().message
        wait_for(lambda: len(obs) >= 1, 10, "the episode's first observation")
        assert len(obs) == 1 and len(obs[0].data) == 4
    finally:
        stop_node(proc)
