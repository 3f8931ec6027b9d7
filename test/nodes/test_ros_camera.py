"""The sim bridge's camera over real DDS: camera:=true publishes one rgb8 frame and its CameraInfo per
lockstep state, each equal to the in-process camera's frame of that state; off by default; bad
camera parameters stop the bridge with a line naming them."""

from __future__ import annotations

import time

import numpy as np
import pytest
from ros_harness import Graph, Probe, node_endpoints, start_node, stop_node, wait_for

from tdsg_ros import topics as T
from tdsg_ros.nodes import qos

pytestmark = pytest.mark.ros

ENV = "pointmaze-medium"


@pytest.fixture
def graph():
    g = Graph()
    yield g
    g.close()


def _reset(probe: Probe, client) -> None:
    from std_srvs.srv import Trigger

    assert client.wait_for_service(timeout_sec=30), "/sim_bridge/reset never appeared"
    future = client.call_async(Trigger.Request())
    wait_for(future.done, 30, "the reset response")
    assert future.result().success, future.result().message


def test_lockstep_frames_equal_the_in_process_camera(graph):
    from sensor_msgs.msg import CameraInfo, Image
    from std_msgs.msg import Float64MultiArray
    from std_srvs.srv import Trigger

    from tdsg_learning import envs
    from tdsg_learning.envs import tasks
    from tdsg_learning.envs.camera import Camera, CameraConfig
    from tdsg_ros.nodes.conversions import to_float64_array

    params = {"env": ENV, "seed": 5, "task_id": 1, "camera": True, "camera_width": 48, "camera_height": 40,
              "wait_for_subscribers": 1}  # fmt: skip
    proc = start_node("sim_bridge", params)
    try:
        probe = graph.add(Probe())
        obs = probe.listen("/tdsg/observation", Float64MultiArray, qos.OBSERVATION)
        images = probe.listen("/camera/image_raw", Image, qos.profile(T.CAMERA_IMAGE))
        infos = probe.listen("/camera/camera_info", CameraInfo, qos.profile(T.CAMERA_INFO))
        cmd = probe.create_publisher(Float64MultiArray, "/tdsg/command", qos.COMMAND)
        client = probe.create_client(Trigger, "/sim_bridge/reset")
        wait_for(lambda: cmd.get_subscription_count() >= 1, 30, "the bridge's command subscription")
        wait_for(lambda: probe.count_publishers("/camera/image_raw") > 0, 30, "the image publisher")
        pub = node_endpoints(probe.get_publishers_info_by_topic, "/camera/image_raw", "sim_bridge")[0]
        assert pub.topic_type == "sensor_msgs/msg/Image"
        time.sleep(0.3)
        _reset(probe, client)
        rng = np.random.default_rng(0)
        actions = rng.uniform(-1, 1, size=(6, 2))
        for k, a in enumerate(actions):
            wait_for(lambda k=k: len(obs) > k and len(images) > k, 10, f"state {k}")
            cmd.publish(to_float64_array(a, "command"))
        wait_for(lambda: len(obs) == len(images) == len(actions) + 1, 10, "the last state's frame")
        wait_for(lambda: len(infos) == len(images), 10, "one camera_info per frame")

        # The same states in process, and the camera's frames of them.
        env = envs.make(ENV)
        task = {t.task_id: t for t in tasks.suite(ENV)}[1]
        env.reset(start_cell=task.start_cell, goal_cell=task.goal_cell, seed=5)
        cam = Camera(env, CameraConfig(width=48, height=40))
        want = [cam.render()]
        for a in actions:
            env.step(a)
            want.append(cam.render())
        for k, (msg, ref) in enumerate(zip(images, want, strict=True)):
            assert (msg.height, msg.width, msg.encoding, msg.step) == (40, 48, "rgb8", 144), k
            got = np.frombuffer(bytes(msg.data), np.uint8).reshape(40, 48, 3)
            np.testing.assert_array_equal(got, ref, err_msg=f"frame {k}")
            assert msg.header.frame_id == "base_link"
            assert msg.header.stamp == infos[k].header.stamp
        assert not np.array_equal(want[0], want[-1])  # the body moved: frames that differ were compared
        fx, fy, cx, cy = cam.intrinsics()
        np.testing.assert_allclose(infos[0].k, [fx, 0, cx, 0, fy, cy, 0, 0, 1])
        assert (infos[0].width, infos[0].height) == (48, 40)
    finally:
        rc, out = stop_node(proc)
    assert rc == 0, out


def test_realtime_frames_at_camera_rate_hz(graph):
    """Realtime at 100 Hz (dt 10 ms) with camera_rate_hz 20: a frame every fifth state, 50 ms of sim
    time apart, while the observation goes out every step."""
    from sensor_msgs.msg import Image
    from std_msgs.msg import Float64MultiArray

    params = {"env": ENV, "mode": "realtime", "rate_hz": 100.0, "camera": True, "camera_rate_hz": 20.0,
              "camera_width": 16, "camera_height": 16}  # fmt: skip
    proc = start_node("sim_bridge", params)
    try:
        probe = graph.add(Probe())
        obs = probe.listen("/tdsg/observation", Float64MultiArray, qos.OBSERVATION)
        images = probe.listen("/camera/image_raw", Image, qos.profile(T.CAMERA_IMAGE))
        wait_for(lambda: len(images) >= 12, 60, "a dozen realtime frames")
        n_obs, frames = len(obs), list(images)
        stamps = np.array([m.header.stamp.sec * 10**9 + m.header.stamp.nanosec for m in frames])
        np.testing.assert_array_equal(np.diff(stamps), 50_000_000)
        assert 3.5 * len(frames) < n_obs + 10  # observations every step, frames every fifth
    finally:
        rc, out = stop_node(proc)
    assert rc == 0, out


def test_camera_is_off_by_default(graph):
    proc = start_node("sim_bridge", {"env": ENV})
    try:
        probe = graph.add(Probe())
        wait_for(lambda: probe.count_publishers("/tdsg/observation") > 0, 30, "the bridge")
        assert probe.count_publishers("/camera/image_raw") == 0
    finally:
        rc, out = stop_node(proc)
    assert rc == 0, out


@pytest.mark.parametrize(
    ("params", "needle"),
    [({"camera_view": "sideways"}, "camera view 'sideways'"), ({"camera_width": 2}, "camera width 2"),
     ({"camera_rate_hz": -1.0}, "camera_rate_hz")],
)  # fmt: skip
def test_bad_camera_parameters_stop_the_bridge_naming_them(params, needle):
    proc = start_node("sim_bridge", {"env": ENV, "camera": True, **params})
    out, _ = proc.communicate(timeout=60)
    assert proc.returncode == 2, out
    assert needle in out and "Traceback" not in out, out
