"""Velocity interface end to end: collect with /cmd_vel (Twist), convert /odom + /cmd_vel, train tiny,
close the loop through cmd_vel over DDS, step for step equal to the in-process rollout."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

pytestmark = pytest.mark.ros
REPO = Path(__file__).resolve().parents[2]
ENV = "pointmaze-medium"
MAX_STEPS = 100


def _reference(policy, spec, limit: int) -> tuple[np.ndarray, bool]:
    """What the graph computes: the policy's action is a desired velocity, the bridge's loop the force."""
    obs, _, ok = _reference_with_actions(policy, spec, limit)
    return obs, ok


def _reference_with_actions(policy, spec, limit: int) -> tuple[np.ndarray, np.ndarray, bool]:
    """`_reference` plus the commanded velocity of every observation (the final one's answer too)."""
    from tdsg_learning import envs
    from tdsg_learning.envs.velocity import VelocityLoop

    loop = VelocityLoop()
    env = envs.make(ENV)
    o = env.reset(start_cell=spec.start_cell, goal_cell=spec.goal_cell, seed=spec.seed)
    goal = env.goal_observation()
    obs, acts, ok = [o], [], False
    for _ in range(limit):
        v_des = policy.act(o, policy.subgoal(o, goal))
        acts.append(v_des)
        r = env.step(loop.action(o, np.asarray(v_des, dtype=np.float64)))
        o = r.obs
        obs.append(o)
        if r.success:
            ok = True
            break
    acts.append(policy.act(o, policy.subgoal(o, goal)))
    return np.array(obs), np.array(acts), ok


def test_twist_collect_convert_train_and_close_the_loop(tmp_path):
    import torch

    from tdsg_learning import agents
    from tdsg_learning.agents import tdsg
    from tdsg_learning.data.dataset import load, trajectory_bounds
    from tdsg_learning.envs.velocity import VelocityLoop
    from tdsg_learning.evaluation import evaluate as offline
    from tdsg_learning.training import trainer
    from tdsg_ros.bag.collect import CollectConfig, collect
    from tdsg_ros.bag.convert import convert
    from tdsg_ros.bag.fields import load_map
    from tdsg_ros.bag.read import resolve
    from tdsg_ros.system import bringup, ros_eval

    torch.set_num_threads(1)
    # 1. A velocity-commanded log: /odom + /cmd_vel (no /tdsg/command), like a wheeled base's bag.
    bag, seen = tmp_path / "bag", []
    collect(CollectConfig(env=ENV, steps=3000, episode_steps=300, seed=4, command="twist"), bag,
            on_step=lambda e, o, a: seen.append((o.copy(), a.copy())))  # fmt: skip
    topics = {t["topic_metadata"]["name"] for t in resolve(bag).metadata["topics_with_message_count"]}
    assert "/cmd_vel" in topics and "/tdsg/command" not in topics
    # 2. Converted with the /odom + /cmd_vel map: actions are the commanded velocities (±1 m/s).
    data_path = tmp_path / "twist.npz"
    report = convert(bag, data_path, topic_map=load_map(REPO / "config" / "bag_map_cmd_vel.yaml"))
    assert report.rows == 3000 and not report.dropped
    data = load(data_path)
    assert data.metadata["observation_fields"] == ["x", "y", "vx", "vy"]
    assert np.abs(data.actions).max() <= VelocityLoop().max_speed
    # The force the collector applied is the loop's law on the recorded velocity and observation.
    loop = VelocityLoop()
    for k in (0, 17, 1234):
        obs, force = seen[k]
        np.testing.assert_allclose(loop.action(obs, data.actions[k].astype(np.float64)), force, atol=1e-5)
        np.testing.assert_allclose(data.observations[k], obs.astype(np.float32), atol=1e-6)
    # 3. Train tiny on it.
    run = tmp_path / "run"
    cfg = tdsg.config_for("tiny", ENV, anchor_delta=3.0)
    options = trainer.TrainOptions(progress=False, tensorboard=False, log_every=50)
    trainer.train(run, tdsg, cfg, data, ENV, "tiny", options=options, dataset_path=str(data_path))
    assert bringup.command_interface_of(run) == "twist"
    # 4. Close the loop over DDS: the controller publishes Twist on cmd_vel, the bridge tracks it.
    out_bag = tmp_path / "loop-bag"
    summary = ros_eval.evaluate(ros_eval.RosEvalConfig(
        run=str(run), episodes=1, seed=2, max_steps=MAX_STEPS, record=str(out_bag),
        out=str(tmp_path / "eval-ros.json"), progress=False))  # fmt: skip
    assert summary["command_interface"] == "twist"
    recorded = {t["topic_metadata"]["name"]: t["message_count"]
                for t in resolve(out_bag).metadata["topics_with_message_count"]}  # fmt: skip
    assert recorded["/cmd_vel"] == summary["steps"] + len(summary["episodes"])  # + each final answer
    assert "/tdsg/command" not in recorded
    policy = agents.load_policy(run)
    specs = offline.episode_specs(ENV, "suite", 1, 2)
    refs = [_reference_with_actions(policy, s, MAX_STEPS) for s in specs]
    for e, (obs, _, ok) in zip(summary["episodes"], refs, strict=True):
        assert e["success"] == ok and e["steps"] == len(obs) - 1, (e, len(obs), ok)
    # The loop's own bag converts back with the same map, to exactly those trajectories.
    report = convert(out_bag, tmp_path / "loop.npz", topic_map=dict(_raw_map(), staleness=5.0, gap=10.0))
    ds = load(tmp_path / "loop.npz")
    starts, ends = trajectory_bounds(ds.terminals)
    assert report.trajectories == len(specs)
    for (s, e), (obs, acts, _) in zip(zip(starts, ends, strict=True), refs, strict=True):
        np.testing.assert_array_equal(ds.observations[s : e + 1], obs.astype(np.float32))
        # Each /odom row carries the command that answered it: the bag is in send order, and the
        # bridge sends /odom before the observation the controller answers.
        np.testing.assert_allclose(ds.actions[s : e + 1], acts.astype(np.float32), atol=1e-5)


def _raw_map() -> dict:
    import yaml

    return yaml.safe_load((REPO / "config" / "bag_map_cmd_vel.yaml").read_text())
