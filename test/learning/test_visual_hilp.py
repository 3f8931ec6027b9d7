"""HILP on camera frames (issue 32 item 4): φ and the skill networks read packed frames, the trained
skill actor reads an action only the frames show, the deployed policy reads the state and goal
frames (not the state vector), `tdsg eval` rolls it out on the visual env with the env's frames, and
HILP-Plan plans among waypoint candidates whose frames its run stores."""

from __future__ import annotations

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


def test_hilp_plan_on_frames_plans_among_its_stored_candidates(camera_data, tmp_path):
    """planning.npz holds the candidates' dataset frames; the loaded policy's φ of each candidate is
    φ of its packed frame, its subgoal is the hand-computed midpoint plan, and the subgoal state it
    shows is the candidate nearest that plan's waypoint. `tdsg eval` rolls it out."""
    from tdsg_learning.agents import hilp_plan
    from tdsg_learning.nn import cnn
    from tdsg_learning.nn.losses import unit

    torch.set_num_threads(1)
    cfg = hilp_plan.config_for("tiny", ENV, encoder="small", encoder_dim=32, steps=20,
                               planning_num_states=120, planning_num_knns=5)  # fmt: skip
    data = ds.load(camera_data)
    run = trainer.train(tmp_path / "vplan", hilp_plan, cfg, data, ENV, "tiny", options=OPTS)
    z = np.load(run / hilp_plan.PLANNING)
    idx = z["indices"]
    assert len(idx) == 120 and np.array_equal(z["frames"], data.images[idx])
    np.testing.assert_array_equal(z["observations"], data.observations[idx])
    pol = agents.load_policy(run)
    with torch.inference_mode():
        phi_c = pol.phi(cnn.pack(torch.from_numpy(z["frames"]), None))
        torch.testing.assert_close(pol._ex_phi, phi_c, rtol=1e-5, atol=1e-5)
    env = envs.make(ENV, seed=0)
    obs = env.reset(start_cell=(1, 1), goal_cell=(6, 6), seed=0)
    goal, frame, goal_frame = env.goal_observation(), env.image(), env.goal_image()
    assert pol.subgoal_observation(obs, goal) is None  # no plan yet: φ needs the frames
    cond = pol.subgoal(obs, goal, goal_image=goal_frame, image=frame)
    with torch.inference_mode():  # the plan by hand: 3 recursions over the 5 nearest midpoints
        p_s = pol.phi(cnn.pack(torch.from_numpy(frame[None]), None))
        p_g = pol.phi(cnn.pack(torch.from_numpy(goal_frame[None]), None))
        for _ in range(3):
            d = torch.maximum(torch.cdist(p_s, phi_c), torch.cdist(p_g, phi_c))
            p_g = phi_c[d.topk(5, largest=False).indices[0]].mean(0, keepdim=True)
        np.testing.assert_allclose(cond, unit(p_g - p_s)[0].numpy(), rtol=1e-4, atol=1e-5)
        nearest = int(torch.cdist(p_g, phi_c).argmin())
    np.testing.assert_array_equal(pol.subgoal_observation(obs, goal), z["observations"][nearest])
    env.close()
    assert_eval_replays_by_hand(run, 1, tmp_path)
