"""Torso-frame actor inputs: the expert's features, blind to where the ant is and which way it faces."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from tdsg_learning.expert import features as expert_features
from tdsg_learning.nn import body_frame


def _random_ant(rng: np.random.Generator, n: int) -> np.ndarray:
    obs = rng.normal(size=(n, 29))
    obs[:, 3:7] /= np.linalg.norm(obs[:, 3:7], axis=1, keepdims=True)
    return obs


def _yaw(obs: np.ndarray, angle: float, shift: np.ndarray) -> np.ndarray:
    """The same ant turned by `angle` about the world z axis through the origin, then moved by shift."""
    c, s = math.cos(angle), math.sin(angle)
    out = obs.copy()
    out[:, :2] = obs[:, :2] @ np.array([[c, s], [-s, c]]) + shift
    qz = np.array([math.cos(angle / 2), 0.0, 0.0, math.sin(angle / 2)])
    w, x, y, z = obs[:, 3], obs[:, 4], obs[:, 5], obs[:, 6]
    a, _, _, d = qz
    out[:, 3:7] = np.stack([a * w - d * z, a * x - d * y, a * y + d * x, a * z + d * w], axis=1)
    out[:, 15:17] = obs[:, 15:17] @ np.array([[c, s], [-s, c]])
    return out


def test_state_features_equal_the_experts():
    obs = _random_ant(np.random.default_rng(0), 64)
    want = expert_features.features(obs, np.ones((64, 2)))[:, :26]
    got = body_frame.state_features(torch.as_tensor(obs, dtype=torch.float64)).numpy()
    np.testing.assert_allclose(got, want, atol=1e-5)


def test_inputs_do_not_change_when_the_scene_turns_and_moves():
    rng = np.random.default_rng(1)
    obs, goal = _random_ant(rng, 32), _random_ant(rng, 32)
    goal[:, :2] = obs[:, :2] + rng.uniform(-12, 12, size=(32, 2))
    f = body_frame.actor_input(torch.as_tensor(obs), torch.as_tensor(goal)).numpy()
    shift = np.array([3.0, -7.0])
    turned = [torch.as_tensor(_yaw(x, 1.1, shift)) for x in (obs, goal)]
    g = body_frame.actor_input(*turned)
    np.testing.assert_allclose(g.numpy(), f, atol=1e-6)
    np.testing.assert_allclose(np.linalg.norm(f[:, -3:-1], axis=1), 1.0, atol=1e-6)
    assert (f[:, -1] <= body_frame.GOAL_RANGE).all()


def test_upright_ant_facing_x_sees_a_goal_ahead_as_ahead():
    obs = np.zeros((1, 29))
    obs[0, 3] = 1.0  # identity orientation: facing +x
    goal = obs.copy()
    goal[0, :2] = [2.0, 0.0]
    f = body_frame.goal_features(torch.as_tensor(obs), torch.as_tensor(goal)).numpy()[0]
    np.testing.assert_allclose(f, [1.0, 0.0, 2.0], atol=1e-9)


def test_gcbc_with_ego_inputs_trains_and_refuses_other_bodies(tmp_path):
    from tdsg_fixtures import maze_dataset

    from tdsg_learning.agents import gcbc

    with pytest.raises(ValueError, match="exclude each other"):
        gcbc.config_for("tiny", "antmaze-medium", ego_inputs=True, obs_norm=True)
    cfg = gcbc.config_for("tiny", "pointmaze-umaze", ego_inputs=True)
    with pytest.raises(ValueError, match="ant's 29-dim observation, got 4"):
        gcbc.build_networks(cfg, 4, 2)
    data = maze_dataset("pointmaze-umaze", trajectories=2, steps=20)
    obs = np.concatenate([data.observations, np.zeros((40, 25), np.float32)], 1)
    obs[:, 3] = 1.0  # a fake 29-dim "ant" layout: enough to train and load the actor
    from tdsg_learning import agents
    from tdsg_learning.data.dataset import Dataset
    from tdsg_learning.training import trainer

    ds = Dataset(obs, np.zeros((40, 8), np.float32), data.terminals, {"env": "antmaze-medium"})
    cfg = gcbc.config_for("tiny", "antmaze-medium", ego_inputs=True, steps=5)
    opts = trainer.TrainOptions(progress=False, tensorboard=False)
    run = trainer.train(tmp_path / "r", gcbc, cfg, ds, "antmaze-medium", "tiny", options=opts)
    pol = agents.load_policy(run)
    x = body_frame.actor_input(torch.as_tensor(obs[:3]), torch.as_tensor(obs[5:8]))
    want = pol.actor.trunk(x).clamp(-1, 1)
    np.testing.assert_allclose(pol(obs[:3], obs[5:8]), want.detach().numpy(), atol=1e-5)


def test_tdsg_ego_subgoal_low_level_trains_and_deploys_on_anchor_states(tmp_path):
    from tdsg_fixtures import maze_dataset

    from tdsg_learning import agents
    from tdsg_learning.agents import tdsg
    from tdsg_learning.data.dataset import Dataset
    from tdsg_learning.training import trainer

    with pytest.raises(ValueError, match="needs raw observations"):
        tdsg.config_for("tiny", "antmaze-medium", low_inputs="ego_subgoal", obs_norm=True)
    data = maze_dataset("pointmaze-umaze", trajectories=3, steps=60)
    n = len(data.observations)
    obs = np.concatenate([data.observations, np.zeros((n, 25), np.float32)], 1)
    obs[:, 3] = 1.0  # the 29-dim ant layout, upright, with the point's xy and velocity
    ds = Dataset(obs, np.zeros((n, 8), np.float32), data.terminals, {"env": "antmaze-medium"})
    cfg = tdsg.config_for("tiny", "antmaze-medium", low_inputs="ego_subgoal", subgoal_distance=4.0,
                          subgoal_window=2.0, anchor_delta=2.0, psi_steps=5, vae_steps=5,
                          rl_steps=5)  # fmt: skip
    opts = trainer.TrainOptions(progress=False, tensorboard=False)
    run = trainer.train(tmp_path / "r", tdsg, cfg, ds, "antmaze-medium", "tiny", options=opts)
    pol = agents.load_policy(run, deploy={"ego_pool": "anchors"})
    assert pol.cond_dim == 29 and not pol.single_numpy
    w = pol.subgoal(obs[:4], obs[40:44])
    with torch.inference_mode():
        h_s, h_g = (pol.psi(torch.as_tensor(x)).numpy() for x in (obs[:4], obs[40:44]))
        x = body_frame.actor_input(torch.as_tensor(obs[:4]), torch.as_tensor(w))
        want = pol.low_actor.trunk(x).clamp(-1, 1).numpy()
    near = np.linalg.norm(h_g - h_s, axis=1) <= cfg.subgoal_distance
    anchors = pol.anchor_observations
    for i in range(4):  # each subgoal is the goal itself (within d) or one of the run's anchor states
        assert np.array_equal(w[i], obs[40 + i]) if near[i] else (anchors == w[i]).all(1).any()
    np.testing.assert_allclose(pol.act(obs[:4], w), want, atol=1e-5)
    assert pol(obs[0], obs[40]).shape == (8,)
    # diagnosis's low_level mode hands the low level a waypoint *state*, as the planner hands it an anchor
    from tdsg_learning.evaluation import diagnose

    np.testing.assert_array_equal(diagnose.subgoal_conditioner(pol)(obs[:4], obs[40:44]), obs[40:44])


def test_hiql_ego_low_level_targets_xy_offsets_and_acts_blind_to_heading(tmp_path):
    from tdsg_fixtures import maze_dataset

    from tdsg_learning import agents
    from tdsg_learning.agents import hiql
    from tdsg_learning.data.dataset import Dataset
    from tdsg_learning.evaluation import diagnose
    from tdsg_learning.training import trainer

    with pytest.raises(ValueError, match="exclude each other"):
        hiql.config_for("tiny", "antmaze-medium", ego_low_level=True, obs_norm=True)
    with pytest.raises(ValueError, match="ant's 29-dim observation, got 4"):
        hiql.build_networks(hiql.config_for("tiny", "pointmaze-umaze", ego_low_level=True), 4, 2)
    data = maze_dataset("pointmaze-umaze", trajectories=3, steps=40)
    n = len(data.observations)
    obs = np.concatenate([data.observations, np.zeros((n, 25), np.float32)], 1)
    obs[:, 3] = 1.0
    ds = Dataset(obs, np.zeros((n, 8), np.float32), data.terminals, {"env": "antmaze-medium"})
    cfg = hiql.config_for("tiny", "antmaze-medium", ego_low_level=True, steps=5)
    # The high level's regression target is the subgoal's world xy offset, not φ.
    nets = hiql.build_networks(cfg, 29, 8)
    s, t = torch.as_tensor(obs[:6]), torch.as_tensor(obs[10:16])
    b = {"s": s, "s_next": s, "a": torch.zeros(6, 8), "vg": t, "w": t, "hg": t, "ht": t}
    pre = hiql.no_grad_values(nets["value"], nets["value_target"], b, cfg)
    np.testing.assert_array_equal(pre["high_target"], t[:, :2] - s[:, :2])
    _, info = hiql.high_actor_loss(nets["value"], nets["high_actor"], b, cfg, pre)
    with torch.no_grad():
        mean = nets["high_actor"].trunk(torch.cat([s, t], -1))
    want = (mean - (t[:, :2] - s[:, :2])).square().mean()
    np.testing.assert_allclose(float(info["high_mse"]), float(want), rtol=1e-5)

    opts = trainer.TrainOptions(progress=False, tensorboard=False)
    run = trainer.train(tmp_path / "r", hiql, cfg, ds, "antmaze-medium", "tiny", options=opts)
    pol = agents.load_policy(run)
    assert pol.cond_dim == 2
    rng = np.random.default_rng(3)
    ant = _random_ant(rng, 5).astype(np.float32)
    offset = rng.uniform(-3, 3, size=(5, 2)).astype(np.float32)
    a = pol.act(ant, offset)
    c, sn = math.cos(0.7), math.sin(0.7)
    turned = _yaw(ant.astype(np.float64), 0.7, np.array([2.0, 1.0])).astype(np.float32)
    # the same body and the same subgoal, turned about z with the scene: the same torques
    turned_offset = offset @ np.array([[c, sn], [-sn, c]], np.float32)
    np.testing.assert_allclose(pol.act(turned, turned_offset), a, atol=1e-4)
    w = ant.copy()
    w[:, :2] += offset
    np.testing.assert_allclose(diagnose.subgoal_conditioner(pol)(ant, w), offset, atol=1e-6)
    assert pol.subgoal(ant, w).shape == (5, 2)


def test_tdsg_ego_pool_window_picks_bank_states_at_the_trained_distance(tmp_path):
    from tdsg_fixtures import maze_dataset

    from tdsg_learning import agents
    from tdsg_learning.agents import tdsg
    from tdsg_learning.data.dataset import Dataset
    from tdsg_learning.training import rundir, trainer

    with pytest.raises(ValueError, match="ego_pool must be one of"):
        tdsg.config_for("tiny", "antmaze-medium", low_inputs="ego_subgoal", ego_pool="near")
    data = maze_dataset("pointmaze-umaze", trajectories=4, steps=80)
    n = len(data.observations)
    obs = np.concatenate([data.observations, np.zeros((n, 25), np.float32)], 1)
    obs[:, 3] = 1.0
    ds = Dataset(obs, np.zeros((n, 8), np.float32), data.terminals, {"env": "antmaze-medium"})
    cfg = tdsg.config_for("tiny", "antmaze-medium", low_inputs="ego_subgoal", subgoal_distance=3.0,
                          subgoal_window=1.0, anchor_delta=2.0, subgoal_bank=100, psi_steps=20,
                          vae_steps=5, rl_steps=5)  # fmt: skip
    opts = trainer.TrainOptions(progress=False, tensorboard=False)
    run = trainer.train(tmp_path / "r", tdsg, cfg, ds, "antmaze-medium", "tiny", options=opts)
    bank = rundir.read_npz(run / tdsg.SUBGOAL_BANK, ("observations", "h"))
    assert bank["observations"].shape == (100, 29)
    assert agents.load_policy(run).config.ego_pool == "window"  # the default for new runs
    anchors_pol = agents.load_policy(run, deploy={"ego_pool": "anchors"})
    pol = agents.load_policy(run, deploy={"ego_pool": "window", "direct_goal": False})
    s, g = obs[::7][:24].copy(), obs[::-5][:24].copy()
    w = pol.subgoal(s, g)
    with torch.inference_mode():
        h_s = pol.psi(torch.as_tensor(s)).numpy()
        _, h_hat, _ = pol._subgoal_h(torch.as_tensor(s), torch.as_tensor(g))
    h_hat = h_hat.numpy()
    d_t = np.linalg.norm(h_s[:, None] - bank["h"][None], axis=-1)
    d_hat = np.linalg.norm(h_hat[:, None] - bank["h"][None], axis=-1)
    inside = (d_t > 2.0) & (d_t < 4.0)
    assert inside.any(1).sum() >= 4  # the check below is about picks inside the window, mostly
    for i in range(len(s)):  # the bank state nearest π^h's subgoal, among those 2 < d < 4 from s
        k = np.where(inside[i], d_hat[i], np.inf).argmin() if inside[i].any() else d_hat[i].argmin()
        np.testing.assert_array_equal(w[i], bank["observations"][k])
    assert not np.array_equal(w, anchors_pol.subgoal(s, g))  # not the anchor pool's answer
    (run / tdsg.SUBGOAL_BANK).unlink()  # a run from before banks: added afterwards, the same rows
    tdsg.add_subgoal_bank(run, obs)
    again = rundir.read_npz(run / tdsg.SUBGOAL_BANK, ("observations", "h"))
    np.testing.assert_array_equal(again["observations"], bank["observations"])
    np.testing.assert_allclose(again["h"], bank["h"], atol=1e-4)
    (run / tdsg.SUBGOAL_BANK).unlink()
    with pytest.raises(FileNotFoundError, match="subgoal_bank.npz: ego_pool='window' needs"):
        agents.load_policy(run, deploy={"ego_pool": "window"}).subgoal(s, g)
    record = rundir.read_json(run / rundir.CONFIG)  # a run recorded before ego_pool: the anchors
    del record["config"]["ego_pool"]
    rundir.write_json(run / rundir.CONFIG, record)
    np.testing.assert_array_equal(agents.load_policy(run).subgoal(s, g), anchors_pol.subgoal(s, g))


def test_the_ant_defaults_to_torso_frame_inputs_except_on_the_paper_preset():
    from tdsg_learning.agents import gcbc, hiql, tdsg

    for preset in ("cpu", "cpu-steps", "demo", "tiny"):
        t = tdsg.config_for(preset, "antmaze-large")
        assert (t.low_inputs, t.high_cap_at_goal, t.ego_pool) == ("ego_subgoal", True, "window")
        assert gcbc.config_for(preset, "antmaze-medium").ego_inputs
        assert tdsg.config_for(preset, "pointmaze-medium").low_inputs == "direction"
        assert not gcbc.config_for(preset, "pointmaze-medium").ego_inputs
    paper = tdsg.config_for("paper", "antmaze-large")
    assert (paper.low_inputs, paper.high_cap_at_goal) == ("direction", False)
    assert not gcbc.config_for("paper", "antmaze-large").ego_inputs
    # asking for normalised observations gives up the torso-frame default instead of failing
    assert tdsg.config_for("cpu", "antmaze-medium", obs_norm=True).low_inputs == "direction"
    assert not gcbc.config_for("cpu", "antmaze-medium", obs_norm=True).ego_inputs
    assert not hiql.config_for("cpu", "antmaze-medium").ego_low_level  # HIQL's is not measured yet
