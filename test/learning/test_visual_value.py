"""GC-IVL and GC-IQL on camera frames (issue 32 item 4): packed [state, goal] rows through one encoder
with the two frames stacked (`nn.cnn.PackedMLP`), GC-IQL's Q reading the action between them, the
trained actor reading an action only the frames show, the deployed policy reading the state and goal
frames (not the state vector), and `tdsg eval` on the visual env with the env's frames."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from visual_fixtures import assert_eval_replays_by_hand, camera_dataset, squares

from tdsg_learning import agents, envs
from tdsg_learning.data import dataset as ds
from tdsg_learning.nn import cnn
from tdsg_learning.training import trainer

REPO = Path(__file__).resolve().parents[2]
ENV = "visual-pointmaze-medium"
OPTS = trainer.TrainOptions(progress=False, tensorboard=False)
METHODS = ["gcivl", "gciql"]


@pytest.fixture(scope="module")
def camera_data(tmp_path_factory) -> ds.Dataset:
    return ds.load(
        camera_dataset(tmp_path_factory.mktemp("visual_value"), seed=8, steps=300, episode_steps=150)
    )


@pytest.fixture(scope="module", params=METHODS)
def run(request, camera_data, tmp_path_factory) -> Path:
    torch.set_num_threads(1)
    agent = agents.agent_module(request.param)
    cfg = agent.config_for("tiny", ENV, encoder="small", encoder_dim=32, steps=30)
    out = tmp_path_factory.mktemp("runs") / request.param
    return trainer.train(out, agent, cfg, camera_data, ENV, "tiny", options=OPTS)


def test_gciql_q_reads_the_action_between_the_two_frames():
    from tdsg_learning.agents import gciql

    torch.manual_seed(0)
    cfg = gciql.config_for(
        "tiny", ENV, encoder="small", encoder_dim=16, image_shape=[16, 16, 3], proprio=True
    )
    q = gciql.build_networks(cfg, 6, 2)["q"]
    frames = torch.randint(0, 256, (4, 16, 16, 3), dtype=torch.uint8)
    s, g = cnn.pack(frames, torch.randn(4, 4)), cnn.pack(frames.flip(0), torch.randn(4, 4))
    a = torch.rand(4, 2)
    with torch.no_grad():
        base = q(torch.cat([s, a, g], -1))
        assert base.shape == (2, 4, 1)
        assert not torch.allclose(q(torch.cat([s, -a, g], -1)), base)  # the action
        assert not torch.allclose(q(torch.cat([s, a, s], -1)), base)  # the goal frame
        g2 = g.clone()
        g2[:, -4:] = 0.0  # the goal's proprio columns: not read (the state's are)
        torch.testing.assert_close(q(torch.cat([s, a, g2], -1)), base)


def test_deployed_policy_reads_the_state_and_goal_frames(run):
    pol = agents.load_policy(run)
    assert pol.image_shape == (64, 64, 3) and pol.cond_dim == 64 * 64 * 3
    env = envs.make(ENV, seed=0)
    obs = env.reset(start_cell=(1, 1), goal_cell=(6, 6), seed=0)
    goal, frame, goal_frame = env.goal_observation(), env.image(), env.goal_image()
    a = pol(obs, goal, image=frame, goal_image=goal_frame)
    other = frame[::-1].copy()
    assert not np.allclose(pol(obs, goal, image=frame, goal_image=other), a)
    assert not np.allclose(pol(obs, goal, image=other, goal_image=goal_frame), a)
    np.testing.assert_array_equal(pol(obs + 3.0, goal, image=frame, goal_image=goal_frame), a)
    env.close()


def test_eval_on_the_visual_env_replays_by_hand(run, tmp_path):
    assert_eval_replays_by_hand(run, 4, tmp_path)


@pytest.mark.parametrize("method", METHODS)
def test_the_actor_learns_an_action_only_the_frames_show(method, tmp_path, one_torch_thread):
    rng = np.random.default_rng(4)
    frames, actions = squares(rng, 512)
    obs = rng.normal(size=(512, 4)).astype(np.float32)  # noise: the action is in the frames only
    term = np.zeros(512, np.float32)
    term[63::64] = 1
    data = ds.Dataset(obs, actions, term, {"observation_fields": ["x", "y", "vx", "vy"]}, frames)
    agent = agents.agent_module(method)
    extra = {"actor_loss": "awr"} if method == "gciql" else {}  # AWR with α = 0: behaviour cloning
    cfg = agent.config_for("tiny", ENV, encoder="small", encoder_dim=64, hidden=[64], steps=250, lr=1e-3,
                           crop_pad=1, alpha=0.0, **extra)  # fmt: skip
    pol = agents.load_policy(trainer.train(tmp_path / "run", agent, cfg, data, ENV, "tiny", options=OPTS))
    pred = pol(obs, obs, image=frames, goal_image=frames[::-1].copy())
    mse = float(np.square(pred - actions).mean())
    baseline = float(np.square(actions - actions.mean(0)).mean())
    assert mse < 0.3 * baseline, (mse, baseline)
