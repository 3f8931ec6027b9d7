"""HIQL on camera frames (issue 32 item 4): camera batches gather every state's frame from the memory map
with one crop per sample, the trained low actor reads an action only the frames show, the deployed
policy reads the state and goal frames (not the state vector), `tdsg eval` rolls it out on the visual
env with the env's frames, and bad settings are one line."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from visual_fixtures import assert_eval_replays_by_hand, camera_dataset, squares

from tdsg_learning import agents, envs
from tdsg_learning.agents import _baseline as bl
from tdsg_learning.agents import hiql
from tdsg_learning.data import dataset as ds
from tdsg_learning.data.sampling import GCDataset
from tdsg_learning.training import trainer

REPO = Path(__file__).resolve().parents[2]
ENV = "visual-pointmaze-medium"
OPTS = trainer.TrainOptions(progress=False, tensorboard=False)


@pytest.fixture(scope="module")
def camera_data(tmp_path_factory) -> Path:
    return camera_dataset(tmp_path_factory.mktemp("visual_hiql"), seed=6)


@pytest.fixture(scope="module")
def hiql_run(camera_data, tmp_path_factory) -> Path:
    torch.set_num_threads(1)
    cfg = hiql.config_for("tiny", ENV, encoder="small", encoder_dim=32, steps=40)
    out = tmp_path_factory.mktemp("runs") / "vhiql"
    return trainer.train(out, hiql, cfg, ds.load(camera_data), ENV, "tiny", options=OPTS)


def test_camera_batches_hold_each_states_frame_with_one_crop(camera_data):
    data = ds.load(camera_data)
    gc = GCDataset(data.observations, data.actions, data.terminals, seed=1, images=data.images)
    cfg = hiql.config_for("tiny", ENV, encoder="small", image_shape=[64, 64, 3], proprio=True)
    idx = gc.sample_indices(8)
    rows = {"s": idx, "w": torch.minimum(idx + 25, gc.ends[idx])}
    b = bl.image_batch(cfg, gc, rows, {"a": gc.actions[idx]})
    for key, r in rows.items():
        np.testing.assert_array_equal(b[f"{key}_f"].numpy(), data.images[r.numpy()])
        np.testing.assert_array_equal(b[f"{key}_p"].numpy(), data.observations[r.numpy(), 2:])
    v = bl.views(b, list(rows))
    assert set(v) == {"a", "s", "w"} and v["s"].crop is v["w"].crop and v["s"].crop.shape == (8, 2)


def test_deployed_hiql_reads_the_state_and_goal_frames(hiql_run):
    pol = agents.load_policy(hiql_run)
    assert pol.image_shape == (64, 64, 3) and pol.cond_dim == pol.config.rep_dim
    env = envs.make(ENV, seed=0)
    obs = env.reset(start_cell=(1, 1), goal_cell=(6, 6), seed=0)
    goal, frame, goal_frame = env.goal_observation(), env.image(), env.goal_image()
    z = pol.subgoal(obs, goal, goal_image=goal_frame, image=frame)
    assert z.shape == (pol.config.rep_dim,)
    np.testing.assert_allclose(np.linalg.norm(z), np.sqrt(pol.config.rep_dim), rtol=1e-5)
    other = frame[::-1].copy()
    assert not np.allclose(pol.subgoal(obs, goal, goal_image=other, image=frame), z)  # the goal frame
    assert not np.allclose(pol.subgoal(obs, goal, goal_image=goal_frame, image=other), z)  # the state's
    a = pol.act(obs, z, image=frame)
    assert not np.allclose(pol.act(obs, z, image=other), a)
    np.testing.assert_array_equal(pol(obs + 3.0, goal, image=frame, goal_image=goal_frame), a)  # no xy read
    with pytest.raises(ValueError, match="reads the state's camera frame"):
        pol.subgoal(obs, goal, goal_image=goal_frame)
    env.close()


def test_eval_on_the_visual_env_replays_by_hand(hiql_run, tmp_path):
    assert_eval_replays_by_hand(hiql_run, 2, tmp_path)


def test_the_low_actor_learns_an_action_only_the_frames_show(tmp_path, one_torch_thread):
    rng = np.random.default_rng(1)
    frames, actions = squares(rng, 512)
    obs = rng.normal(size=(512, 4)).astype(np.float32)  # noise: the action is in the frames only
    term = np.zeros(512, np.float32)
    term[63::64] = 1
    data = ds.Dataset(obs, actions, term, {"observation_fields": ["x", "y", "vx", "vy"]}, frames)
    cfg = hiql.config_for("tiny", ENV, encoder="small", encoder_dim=64, hidden=[64], steps=250, lr=1e-3,
                          crop_pad=1, low_alpha=0.0)  # fmt: skip
    pol = agents.load_policy(trainer.train(tmp_path / "run", hiql, cfg, data, ENV, "tiny", options=OPTS))
    z = pol.subgoal(obs, obs, goal_image=frames, image=frames)
    mse = float(np.square(pol.act(obs, z, image=frames) - actions).mean())
    baseline = float(np.square(actions - actions.mean(0)).mean())
    assert mse < 0.3 * baseline, (mse, baseline)


def test_bad_hiql_camera_settings_are_one_line(camera_data, tmp_path):
    cmd = [sys.executable, "-P", "-m", "tdsg_ros.cli", "train", "--dataset", str(camera_data), "--env", ENV,
           "--method", "hiql", "--preset", "tiny", "--out", str(tmp_path / "never"), "--no-progress",
           "--set", "encoder=small", "--set", "ego_low_level=true"]  # fmt: skip
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=120, cwd=REPO)
    assert res.returncode == 2 and "ego_low_level: not with an image encoder" in res.stderr, res.stderr
    assert len(res.stderr.strip().splitlines()) == 1
