"""A camera run (GCBC with an image encoder) deployed over real DDS (issue 32 item 5): the sim bridge
with camera:=true in its own process, the planner rendering the goal frame and the controller pairing
each observation with its state's camera/image_raw frame, step for step the in-process rollout; frames
of another size or encoding, and no frames at all, give zero commands while the nodes keep running."""

from __future__ import annotations

import time

import numpy as np
import pytest
import yaml
from ros_harness import Graph, Probe, start_node, stop_node, wait_for

from tdsg_ros.nodes import qos

pytestmark = pytest.mark.ros
ENV = "visual-pointmaze-medium"


@pytest.fixture
def graph():
    g = Graph()
    yield g
    g.close()


@pytest.fixture(scope="module")
def camera_data(tmp_path_factory):
    """A converted `collect --camera` bag: 300 pointmaze-medium steps with their frames."""
    from pathlib import Path

    import torch

    from tdsg_learning.data import dataset as ds
    from tdsg_ros.bag.collect import CollectConfig, collect
    from tdsg_ros.bag.convert import convert

    torch.set_num_threads(1)
    root = tmp_path_factory.mktemp("visual")
    collect(CollectConfig(env="pointmaze-medium", steps=300, episode_steps=150, seed=4, camera=True),
            root / "bag")  # fmt: skip
    map_path = Path(__file__).resolve().parents[2] / "config" / "bag_map_camera.yaml"
    camera_map = yaml.safe_load(map_path.read_text())
    return ds.load(convert(root / "bag", root / "cam.npz", topic_map=camera_map).out)


# Tiny step counts per method (TDSG has a step count per stage).
STEPS = {"gcbc": {"steps": 30}, "hiql": {"steps": 30},
         "tdsg": {"psi_steps": 30, "vae_steps": 20, "rl_steps": 30, "anchor_delta": 3.0}}  # fmt: skip


@pytest.fixture(scope="module", params=list(STEPS))
def visual_policy(request, camera_data, tmp_path_factory):
    """A tiny camera run of GCBC (flat: the planner renders the goal frame), HIQL or TDSG (hierarchical:
    the planner reads the state's frames too), trained on the camera bag (~10 s), loaded."""
    from tdsg_learning import agents
    from tdsg_learning.training import trainer

    agent = agents.agent_module(request.param)
    cfg = agent.config_for("tiny", ENV, encoder="small", encoder_dim=32, **STEPS[request.param])
    run = trainer.train(tmp_path_factory.mktemp("runs") / request.param, agent, cfg, camera_data, ENV, "tiny",
                        options=trainer.TrainOptions(progress=False, tensorboard=False))  # fmt: skip
    return agents.load_policy(run)


def _nodes(graph: Graph, policy):
    from tdsg_ros.nodes.controller import Controller
    from tdsg_ros.nodes.planner import Planner

    return graph.add(Planner(policy=policy)), graph.add(Controller(policy=policy))


def _image(frame: np.ndarray, encoding: str = "rgb8"):
    from sensor_msgs.msg import Image

    h, w = frame.shape[:2]
    c = 1 if frame.ndim == 2 else frame.shape[2]
    return Image(height=h, width=w, encoding=encoding, is_bigendian=0, step=w * c, data=frame.tobytes())


def test_visual_closed_loop_over_dds_matches_the_in_process_rollout(graph, visual_policy):
    from std_msgs.msg import Bool, Float64MultiArray
    from std_srvs.srv import Trigger

    from tdsg_learning import envs
    from tdsg_learning.envs import tasks

    pol, steps = visual_policy, 40
    params = {"env": ENV, "seed": 11, "task_id": 3, "max_steps": steps, "camera": True}
    proc = start_node("sim_bridge", params)
    try:
        planner, controller = _nodes(graph, pol)
        probe = graph.add(Probe())
        obs_box = probe.listen("/tdsg/observation", Float64MultiArray, qos.OBSERVATION)
        cmd_box = probe.listen("/tdsg/command", Float64MultiArray, qos.COMMAND)
        success = probe.listen("/tdsg/success", Bool, qos.SUCCESS)
        client = probe.create_client(Trigger, "/sim_bridge/reset")
        assert client.wait_for_service(timeout_sec=30)
        wait_for(lambda: probe.count_subscribers("/tdsg/observation") >= 3, 20, "observation subscribers")
        wait_for(lambda: probe.count_subscribers("/camera/image_raw") >= 1, 20, "the controller's camera")
        wait_for(lambda: probe.count_subscribers("/tdsg/goal") >= 1, 20, "the planner's goal subscription")
        time.sleep(0.3)
        future = client.call_async(Trigger.Request())
        wait_for(future.done, 20, "the reset")
        wait_for(lambda: len(success) >= steps or (success and success[-1].data), 60, "the episode's end")
        time.sleep(0.2)
        dds, commands = np.array([m.data for m in obs_box]), np.array([m.data for m in cmd_box])

        task = {t.task_id: t for t in tasks.suite(ENV)}[3]
        env = envs.make(ENV)
        o = env.reset(start_cell=task.start_cell, goal_cell=task.goal_cell, seed=11)
        goal, goal_frame = env.goal_observation(), env.goal_image()
        ref, acts, stale, before = [o], [], [], env.image()
        for _ in range(steps):
            frame = env.image()
            cond = pol.subgoal(o, goal, goal_image=goal_frame, image=frame)
            a = pol.act(o, cond, image=frame)
            acts.append(a)
            stale.append(pol.act(o, cond, image=before))  # paired with the previous state's frame
            before = frame
            r = env.step(a)
            o = r.obs
            ref.append(o)
            if r.success:
                break
        env.close()
        assert controller.zero_commands == 0 and controller.camera.bad_frames == 0
        assert planner.empty_answers == 0
        assert (planner.camera is not None) == (pol.method != "gcbc")  # a hierarchical run's state frames
        n = len(acts)
        # Float noise between the two forwards is ~1e-6; a frame paired with the wrong state is ~1e-2 off.
        np.testing.assert_allclose(commands[:n], np.array(acts), atol=1e-5)
        assert np.abs(commands[:n] - np.array(stale)).max() > 1e-3
        np.testing.assert_allclose(dds, np.array(ref), atol=1e-4)
        assert np.abs(commands).max() > 1e-3  # real commands, not zeros
    finally:
        rc, out = stop_node(proc)
    assert rc == 0, out


def test_wrong_frames_and_no_frames_give_zero_commands(graph, visual_policy):
    from sensor_msgs.msg import Image
    from std_msgs.msg import Float64MultiArray

    from tdsg_learning import envs
    from tdsg_learning.envs.camera import Camera
    from tdsg_ros import topics as T
    from tdsg_ros.nodes.conversions import to_float64_array

    pol = visual_policy
    planner, controller = _nodes(graph, pol)
    probe = graph.add(Probe())
    commands = probe.listen("/tdsg/command", Float64MultiArray, qos.COMMAND)
    obs_pub = probe.create_publisher(Float64MultiArray, "/tdsg/observation", qos.OBSERVATION)
    goal_pub = probe.create_publisher(Float64MultiArray, "/tdsg/goal", qos.GOAL)
    img_pub = probe.create_publisher(Image, "/camera/image_raw", qos.profile(T.CAMERA_IMAGE))
    for pub, n in ((obs_pub, 2), (goal_pub, 1), (img_pub, 1)):
        wait_for(lambda pub=pub, n=n: pub.get_subscription_count() >= n, 20, pub.topic_name)
    wait_for(lambda: probe.count_publishers("/tdsg/command") >= 1, 20, "the command publisher")
    time.sleep(0.2)

    env = envs.make("pointmaze-medium")
    env.reset(seed=0)
    cam = Camera(env)
    goal = np.array([*env.maze.cell_to_xy(1, 6), 0.0, 0.0])
    goal_pub.publish(to_float64_array(goal, "goal"))
    wait_for(lambda: planner.goal is not None, 10, "the goal")
    env.set_goal_xy(goal[:2])
    goal_frame = cam.render_goal()
    obs = np.array([*env.maze.cell_to_xy(1, 1), 0.0, 0.0])
    frame = cam.render_qpos(obs[:2])

    def step(image) -> np.ndarray:
        n = len(commands)
        if image is not None:
            img_pub.publish(image)
        obs_pub.publish(to_float64_array(obs, "observation"))
        wait_for(lambda: len(commands) == n + 1, 10, "a command")
        return np.asarray(commands[-1].data)

    expected = pol(obs, goal, image=frame, goal_image=goal_frame)
    assert np.abs(expected).max() > 1e-3
    np.testing.assert_allclose(step(_image(frame)), expected, atol=1e-6)
    np.testing.assert_array_equal(step(_image(frame[:32, :32].copy())), [0.0, 0.0])  # another size
    np.testing.assert_array_equal(step(_image(frame[:, :, 0].copy(), "mono8")), [0.0, 0.0])  # encoding
    np.testing.assert_allclose(step(_image(frame[:, :, ::-1].copy(), "bgr8")), expected, atol=1e-6)
    assert controller.camera.bad_frames == 2
    # No frame at all (a bridge without camera:=true): the command waits subgoal_timeout, then zero.
    t0 = time.monotonic()
    np.testing.assert_array_equal(step(None), [0.0, 0.0])
    assert time.monotonic() - t0 >= controller.subgoal_timeout * 0.9
    assert controller.commands_sent == len(commands) == 5 and controller.zero_commands == 3


def test_tdsg_ros_eval_runs_a_camera_run_with_the_bridges_camera_on(visual_policy, tmp_path):
    """`tdsg ros eval` of a visual-* run: bringup turns the bridge's camera on, so the recorded commands
    are the policy's (without frames the controller sends only zeros)."""
    import json
    import subprocess
    import sys
    from pathlib import Path

    from tdsg_learning.data import dataset as ds
    from tdsg_ros.bag.convert import convert

    if visual_policy.method != "gcbc":
        pytest.skip("one method suffices for the CLI path")
    repo = Path(__file__).resolve().parents[2]
    out, bag = tmp_path / "eval-ros.json", tmp_path / "bag"
    cmd = [sys.executable, "-P", "-m", "tdsg_ros.cli", "ros", "eval", "--run", str(visual_policy.run_dir),
           "--episodes", "1", "--max-steps", "8", "--record", str(bag), "--out", str(out)]  # fmt: skip
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=240, cwd=repo)
    assert res.returncode == 0, res.stderr[-3000:]
    report = json.loads(out.read_text())
    assert report["env"] == ENV and report["steps"] == 5 * 8
    data = ds.load(convert(bag, tmp_path / "rec.npz").out)
    # Every step of the 5 episodes was commanded by the policy (an episode's last row may be paired
    # with the command after the reset).
    assert np.count_nonzero(np.abs(data.actions).max(1) > 0) >= 5 * 8, data.actions
