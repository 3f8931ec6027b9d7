"""The sim bridge's velocity interface over DDS: /cmd_vel (Twist) steps the point via the velocity loop."""

from __future__ import annotations

import time

import numpy as np
import pytest
from ros_harness import Graph, Probe, start_node, stop_node, wait_for

from tdsg_ros import topics as T
from tdsg_ros.nodes import qos

pytestmark = pytest.mark.ros
ENV = "pointmaze-medium"


@pytest.fixture
def graph():
    g = Graph()
    yield g
    g.close()


def test_cmd_vel_steps_through_the_velocity_loop_and_survives_nan(graph):
    from geometry_msgs.msg import Twist
    from std_msgs.msg import Float64MultiArray
    from std_srvs.srv import Trigger

    from tdsg_learning import envs
    from tdsg_learning.envs import tasks
    from tdsg_learning.envs.velocity import VelocityLoop

    proc = start_node("sim_bridge", {"env": ENV, "seed": 5, "task_id": 4, "max_steps": 50})
    try:
        probe = graph.add(Probe())
        obs = probe.listen(T.OBSERVATION.name, Float64MultiArray, qos.OBSERVATION)
        pub = probe.create_publisher(Twist, T.CMD_VEL.name, qos.CMD_VEL)
        client = probe.create_client(Trigger, T.reset_service())
        assert client.wait_for_service(timeout_sec=30)
        wait_for(lambda: pub.get_subscription_count() >= 1, 20, "the bridge's cmd_vel subscription")
        time.sleep(0.3)
        future = client.call_async(Trigger.Request())
        wait_for(future.done, 20, "the reset")
        commands = [(0.8, -0.3)] * 20 + [(float("nan"), 0.0)] + [(-2.5, 0.4)] * 10  # -2.5: over max_speed
        for k, (vx, vy) in enumerate(commands):
            wait_for(lambda k=k: len(obs) >= k + 1, 10, f"observation {k}")
            msg = Twist()
            msg.linear.x, msg.linear.y = vx, vy
            pub.publish(msg)
        wait_for(lambda: len(obs) >= len(commands) + 1, 10, "the last observation")
        time.sleep(0.2)
        assert len(obs) == len(commands) + 1

        task = {t.task_id: t for t in tasks.suite(ENV)}[4]
        env, loop = envs.make(ENV), VelocityLoop()
        o = env.reset(start_cell=task.start_cell, goal_cell=task.goal_cell, seed=5)
        ref = [o]
        for vx, vy in commands:
            v = np.array([vx, vy]) if np.isfinite(vx) else np.zeros(2)  # NaN -> zero velocity
            o = env.step(loop.action(o, v)).obs
            ref.append(o)
        np.testing.assert_array_equal(np.array([m.data for m in obs]), np.array(ref))
        assert np.asarray(obs[20].data)[2] > 0.5  # it tracked +0.8 m/s in x
    finally:
        rc, out = stop_node(proc)
    assert rc == 0, out
    assert "/cmd_vel is not finite" in out
