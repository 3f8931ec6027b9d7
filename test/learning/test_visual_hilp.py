"""HILP on camera frames (issue 32 item 4): φ and the skill networks read packed frames, the trained
skill actor reads an action only the frames show, the deployed policy reads the state and goal
frames (not the state vector), `tdsg eval` rolls it out on the visual env with the env's frames, and
HILP-Plan, whose planning states are vectors, refuses an encoder in one line."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from visual_fixtures import assert_eval_replays_by_hand, camera_dataset

from tdsg_learning import agents, envs
from tdsg_learning.agents import hilp
from tdsg_learning.data import dataset as ds
from tdsg_learning.training import trainer

REPO = Path(__file__).resolve().parents[2]
ENV = "visual-pointmaze-medium"
OPTS = trainer.TrainOptions(progress=False, tensorboard=False)


@pytest.fixture(scope="module")
def camera_data(tmp_path_factory) -> Path:
    return camera_dataset(tmp_path_factory.mktemp("visual_hilp"), seed=9, steps=300, episode_steps=150)


@pytest.fixture(scope="module")
def hilp_run(camera_data, tmp_path_factory) -> Path:
    torch.set_num_threads(1)
    cfg = hilp.config_for("tiny", ENV, encoder="small", encoder_dim=32, steps=30)
    out = tmp_path_factory.mktemp("runs") / "vhilp"
    return trainer.train(out, hilp, cfg, ds.load(camera_data), ENV, "tiny", options=OPTS)


def test_deployed_hilp_reads_the_state_and_goal_frames(hilp_run):
    pol = agents.load_policy(hilp_run)
    assert pol.image_shape == (64, 64, 3) and pol.cond_dim == pol.config.phi_dim
    env = envs.make(ENV, seed=0)
    obs = env.reset(start_cell=(1, 1), goal_cell=(6, 6), seed=0)
    goal, frame, goal_frame = env.goal_observation(), env.image(), env.goal_image()
    z = pol.subgoal(obs, goal, goal_image=goal_frame, image=frame)
    np.testing.assert_allclose(np.linalg.norm(z), 1.0, rtol=1e-5)
    other = frame[::-1].copy()
    assert not np.allclose(pol.subgoal(obs, goal, goal_image=other, image=frame), z)
    assert not np.allclose(pol.subgoal(obs, goal, goal_image=goal_frame, image=other), z)
    a = pol.act(obs, z, image=frame)
    assert not np.allclose(pol.act(obs, z, image=other), a)
    np.testing.assert_array_equal(pol(obs + 3.0, goal, image=frame, goal_image=goal_frame), a)
    env.close()


def test_eval_on_the_visual_env_replays_by_hand(hilp_run, tmp_path):
    assert_eval_replays_by_hand(hilp_run, 0, tmp_path)


def test_the_skill_actor_learns_an_action_only_the_frames_show(tmp_path, one_torch_thread):
    rng = np.random.default_rng(5)
    pos = rng.integers(0, 26, size=(512, 2))
    frames = np.zeros((512, 32, 32, 3), np.uint8)
    for k, (r, c) in enumerate(pos):
        frames[k, r : r + 6, c : c + 6] = 255
    actions = ((pos + 3) / 32 * 2 - 1).astype(np.float32)
    obs = rng.normal(size=(512, 4)).astype(np.float32)  # noise: the action is in the frames only
    term = np.zeros(512, np.float32)
    term[63::64] = 1
    data = ds.Dataset(obs, actions, term, {"observation_fields": ["x", "y", "vx", "vy"]}, frames)
    cfg = hilp.config_for(
        "tiny",
        ENV,
        encoder="small",
        encoder_dim=64,
        hidden=[64],
        steps=250,
        lr=1e-3,
        crop_pad=1,
        skill_temperature=0.0,
    )  # AWR with β = 0: behaviour cloning
    pol = agents.load_policy(trainer.train(tmp_path / "run", hilp, cfg, data, ENV, "tiny", options=OPTS))
    z = pol.subgoal(obs, obs, goal_image=frames[::-1].copy(), image=frames)
    mse = float(np.square(pol.act(obs, z, image=frames) - actions).mean())
    baseline = float(np.square(actions - actions.mean(0)).mean())
    assert mse < 0.3 * baseline, (mse, baseline)


def test_hilp_plan_refuses_an_encoder_in_one_line(camera_data, tmp_path):
    cmd = [sys.executable, "-P", "-m", "tdsg_ros.cli", "train", "--dataset", str(camera_data), "--env", ENV,
           "--method", "hilp_plan", "--preset", "tiny", "--out", str(tmp_path / "never"), "--no-progress",
           "--set", "encoder=small"]  # fmt: skip
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=120, cwd=REPO)
    assert res.returncode == 2 and "hilp_plan has no camera option" in res.stderr, res.stderr
    assert len(res.stderr.strip().splitlines()) == 1
