"""TDSG on camera frames (issue 32 item 4): ψ and the low level read packed frames through their own
encoders, h = ψ(frame) is computed in chunks from the memory map, the trained low actor reads an action
only the frames show, the deployed policy reads the state and goal frames (not the state vector),
`tdsg eval` rolls it out on the visual env with the env's frames, and bad settings are one line."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from visual_fixtures import assert_eval_replays_by_hand, camera_dataset, squares

from tdsg_learning import agents, envs
from tdsg_learning.agents import tdsg
from tdsg_learning.agents.tdsg import _precompute_frames
from tdsg_learning.data import dataset as ds
from tdsg_learning.data.sampling import GCDataset
from tdsg_learning.nn import cnn
from tdsg_learning.training import trainer

REPO = Path(__file__).resolve().parents[2]
ENV = "visual-pointmaze-medium"
OPTS = trainer.TrainOptions(progress=False, tensorboard=False)
TINY = {"encoder": "small", "encoder_dim": 32, "psi_steps": 30, "vae_steps": 20, "rl_steps": 30,
        "anchor_delta": 3.0}


@pytest.fixture(scope="module")
def camera_data(tmp_path_factory) -> Path:
    return camera_dataset(tmp_path_factory.mktemp("visual_tdsg"), seed=7)


@pytest.fixture(scope="module")
def tdsg_run(camera_data, tmp_path_factory) -> Path:
    torch.set_num_threads(1)
    cfg = tdsg.config_for("tiny", ENV, **TINY)
    out = tmp_path_factory.mktemp("runs") / "vtdsg"
    return trainer.train(out, tdsg, cfg, ds.load(camera_data), ENV, "tiny", options=OPTS)


def test_h_is_psi_of_every_frame_in_chunks(camera_data):
    data = ds.load(camera_data)
    gc = GCDataset(data.observations, data.actions, data.terminals, images=data.images)
    cfg = tdsg.config_for("tiny", ENV, **TINY, image_shape=[64, 64, 3], proprio=True)
    torch.manual_seed(0)
    psi = tdsg.build_networks(cfg, 4, 2)["psi"]
    h = _precompute_frames(cfg, gc, psi, chunk=64)  # 400 rows: 7 chunks, the last one short
    frames = torch.from_numpy(np.array(data.images))
    with torch.no_grad():
        ref = psi.member(0)(cnn.pack(frames, torch.from_numpy(data.observations[:, 2:])))
    assert h.shape == (400, cfg.psi_dim)
    torch.testing.assert_close(h, ref, rtol=1e-5, atol=1e-5)
    with torch.no_grad():  # member 0 is the ensemble's first member
        first = psi(cnn.pack(frames[:5], torch.from_numpy(data.observations[:5, 2:])))[0]
    torch.testing.assert_close(first, ref[:5])


def test_deployed_tdsg_reads_the_state_and_goal_frames(tdsg_run):
    pol = agents.load_policy(tdsg_run)
    assert pol.image_shape == (64, 64, 3) and pol.cond_dim == pol.config.psi_dim and not pol.single_numpy
    env = envs.make(ENV, seed=0)
    obs = env.reset(start_cell=(1, 1), goal_cell=(6, 6), seed=0)
    goal, frame, goal_frame = env.goal_observation(), env.image(), env.goal_image()
    d = pol.subgoal(obs, goal, goal_image=goal_frame, image=frame)
    np.testing.assert_allclose(np.linalg.norm(d), 1.0, rtol=1e-5)  # a unit TD direction
    other = frame[::-1].copy()
    assert not np.allclose(pol.subgoal(obs, goal, goal_image=other, image=frame), d)
    assert not np.allclose(pol.subgoal(obs, goal, goal_image=goal_frame, image=other), d)
    a = pol.act(obs, d, image=frame)
    assert not np.allclose(pol.act(obs, d, image=other), a)
    np.testing.assert_array_equal(pol(obs + 3.0, goal, image=frame, goal_image=goal_frame), a)  # no xy read
    with pytest.raises(ValueError, match="reads the state's camera frame"):
        pol.subgoal(obs, goal, goal_image=goal_frame)
    env.close()


def test_eval_on_the_visual_env_replays_by_hand(tdsg_run, tmp_path):
    assert_eval_replays_by_hand(tdsg_run, 3, tmp_path)


def test_the_low_actor_learns_an_action_only_the_frames_show(tmp_path, one_torch_thread):
    rng = np.random.default_rng(2)
    frames, actions = squares(rng, 512)
    obs = rng.normal(size=(512, 4)).astype(np.float32)  # noise: the action is in the frames only
    term = np.zeros(512, np.float32)
    term[63::64] = 1
    data = ds.Dataset(obs, actions, term, {"observation_fields": ["x", "y", "vx", "vy"]}, frames)
    cfg = tdsg.config_for("tiny", ENV, **{**TINY, "encoder_dim": 64, "rl_steps": 250}, hidden=[64], lr=1e-3,
                          crop_pad=1, low_beta=0.0)  # fmt: skip
    pol = agents.load_policy(trainer.train(tmp_path / "run", tdsg, cfg, data, ENV, "tiny", options=OPTS))
    d = pol.subgoal(obs, obs, goal_image=frames[::-1].copy(), image=frames)
    mse = float(np.square(pol.act(obs, d, image=frames) - actions).mean())
    baseline = float(np.square(actions - actions.mean(0)).mean())
    assert mse < 0.3 * baseline, (mse, baseline)


def test_bad_tdsg_camera_settings_are_one_line(camera_data, tmp_path):
    cmd = [sys.executable, "-P", "-m", "tdsg_ros.cli", "train", "--dataset", str(camera_data), "--env", ENV,
           "--method", "tdsg", "--preset", "tiny", "--out", str(tmp_path / "never"), "--no-progress",
           "--set", "encoder=small", "--set", "low_inputs=ego_subgoal"]  # fmt: skip
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=120, cwd=REPO)
    assert res.returncode == 2, res.stderr
    assert "low_inputs: only 'direction' with an image encoder" in res.stderr
    assert len(res.stderr.strip().splitlines()) == 1


def test_pack_crops_uint8_frames_as_the_float_crop_does():
    frames = torch.randint(0, 256, (6, 9, 7, 3), dtype=torch.uint8)
    offsets, proprio = torch.randint(0, 7, (6, 2)), torch.randn(6, 2)
    packed = cnn.pack(frames, proprio, 3, offsets)
    ref = cnn.crop(cnn.to_float(frames), 3, offsets).permute(0, 2, 3, 1).reshape(6, -1)  # HWC order
    torch.testing.assert_close(packed, torch.cat([ref, proprio], -1), rtol=0, atol=0)
    assert torch.equal(cnn.pack(frames, None), cnn.to_float(frames).permute(0, 2, 3, 1).reshape(6, -1))
    assert not torch.equal(packed[:, :-2], cnn.pack(frames, None))  # some sample moved
