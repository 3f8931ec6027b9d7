"""The policy API on a trained tiny TDSG run: shapes, batch = singles, no pickle, anchors, errors."""

from __future__ import annotations

import json
import pickle

import numpy as np
import pytest
import torch
from tdsg_fixtures import maze_dataset

from tdsg_learning import agents, envs
from tdsg_learning.agents import tdsg
from tdsg_learning.training import trainer

torch.set_num_threads(1)
ENV = "pointmaze-umaze"


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    data = maze_dataset(ENV, trajectories=8, steps=150, seed=2)
    cfg = tdsg.config_for("tiny", ENV, anchor_delta=3.0)
    out = tmp_path_factory.mktemp("runs") / "tiny"
    trainer.train(
        out,
        tdsg,
        cfg,
        data,
        ENV,
        "tiny",
        options=trainer.TrainOptions(progress=False, tensorboard=False, log_every=50),
    )
    return out, data


def test_load_without_pickle(run, monkeypatch):
    out, _ = run

    def refuse(*a, **k):
        raise AssertionError("policy loading must not unpickle")

    monkeypatch.setattr(pickle, "load", refuse)
    monkeypatch.setattr(pickle, "loads", refuse)
    monkeypatch.setattr(torch, "load", refuse)
    p = agents.load_policy(out)
    assert p.method == "tdsg" and p.env_name == ENV
    assert (p.obs_dim, p.act_dim, p.cond_dim) == (4, 2, 32)
    assert p.observation_fields == ["x", "y", "vx", "vy"]
    assert p.anchor_observations is not None and p.anchor_observations.shape[1] == 4


def test_single_and_batch_agree(run):
    out, data = run
    p = agents.load_policy(out)
    obs, goal = data.observations[:16], data.observations[-16:]
    cond = p.subgoal(obs, goal)
    assert cond.shape == (16, 32) and cond.dtype == np.float32
    assert np.allclose(np.linalg.norm(cond, axis=1), 1.0, atol=1e-5)  # unit direction in TD space
    act = p.act(obs, cond)
    assert act.shape == (16, 2) and np.all(np.abs(act) <= 1.0)
    for i in (0, 7, 15):
        c1 = p.subgoal(obs[i], goal[i])
        assert c1.shape == (32,)
        assert np.allclose(c1, cond[i], atol=1e-5)
        assert np.allclose(p.act(obs[i], c1), act[i], atol=1e-5)
        assert np.allclose(p(obs[i].astype(np.float64), goal[i]), act[i], atol=1e-5)
    assert np.allclose(p(obs, goal), act, atol=1e-5)
    # One goal for a whole batch broadcasts.
    assert np.allclose(p.subgoal(obs, goal[0]), p.subgoal(obs, np.repeat(goal[:1], 16, 0)), atol=1e-6)


def test_subgoal_observation_is_an_anchor(run):
    out, data = run
    p = agents.load_policy(out)
    s = p.subgoal_observation(data.observations[:5], data.observations[-5:])
    assert s.shape == (5, 4)
    for row in s:
        assert np.any(np.all(np.isclose(p.anchor_observations, row), axis=1))
    assert p.subgoal_observation(data.observations[0], data.observations[-1]).shape == (4,)


def test_shape_and_run_errors(run, tmp_path):
    out, data = run
    p = agents.load_policy(out)
    with pytest.raises(ValueError, match=r"obs: expected shape \[4\]"):
        p.subgoal(np.zeros(3), np.zeros(4))
    with pytest.raises(ValueError, match=r"cond: expected shape \[32\]"):
        p.act(np.zeros(4), np.zeros(4))
    with pytest.raises(ValueError, match="does not match"):
        p.subgoal(np.zeros((3, 4)), np.zeros((2, 4)))
    with pytest.raises(FileNotFoundError, match="config.json"):
        agents.load_policy(tmp_path)
    (tmp_path / "config.json").write_text('{"method": "nope"}')
    with pytest.raises(ValueError, match="unknown method 'nope'"):
        agents.load_policy(tmp_path)


def test_drives_the_real_env_in_a_batch(run):
    out, _ = run
    p = agents.load_policy(out)
    pool = [envs.make(ENV) for _ in range(3)]
    obs = np.stack([e.reset(start_cell=(1, 1), goal_cell=(3, 1), seed=k) for k, e in enumerate(pool)])
    goals = np.stack([e.goal_observation() for e in pool])
    start = obs.copy()
    for _ in range(30):
        acts = p(obs, goals)
        assert acts.shape == (3, 2) and np.all(np.isfinite(acts))
        obs = np.stack([e.step(a.astype(np.float64)).obs for e, a in zip(pool, acts, strict=True)])
    assert np.all(np.linalg.norm(obs[:, :2] - start[:, :2], axis=1) > 1e-3)  # the actions move the point
    for e in pool:
        e.close()


def test_repeated_input_reuses_the_forward_pass_and_new_input_does_not(run):
    """The planner's marker asks for subgoal_observation() twice on one input: one forward pass."""
    out, data = run
    p, fresh = agents.load_policy(out), agents.load_policy(out)
    calls = []
    original = p.psi.forward
    p.psi.forward = lambda x: calls.append(1) or original(x)
    o, g = data.observations[3], data.observations[-1]
    point = p.subgoal_observation(o, g)
    assert np.array_equal(p.subgoal_observation(o, g), point) and len(calls) == 1
    assert np.array_equal(point, fresh.subgoal_observation(o, g))
    # A new observation (or goal) is computed, never served from the previous call.
    o2 = data.observations[40]
    assert np.array_equal(p.subgoal_observation(o2, g), fresh.subgoal_observation(o2, g)) and len(calls) == 2
    g2 = data.observations[-60]
    assert np.array_equal(p.subgoal_observation(o2, g2), fresh.subgoal_observation(o2, g2))
    assert len(calls) == 3


def test_single_observations_take_the_numpy_path_and_match_torch(run):
    """One observation per call (the nodes) runs in numpy, not torch; it equals the batched torch answer."""
    out, data = run
    p = agents.load_policy(out)
    assert p.single_numpy
    calls = []
    for net in (p.psi, p.high_actor.trunk, p.low_actor.trunk):
        original = net.forward
        net.forward = lambda x, original=original: calls.append(1) or original(x)
    obs, goals = data.observations[:6], data.observations[[-1, -1, -90, -90, -1, -1]]
    singles = [p.subgoal(o, g) for o, g in zip(obs, goals, strict=True)]
    acts = [p.act(o, c) for o, c in zip(obs, singles, strict=True)]
    assert calls == []  # no torch forward for single observations
    batch = p.subgoal(obs, goals)  # torch
    np.testing.assert_allclose(np.stack(singles), batch, atol=1e-5)
    np.testing.assert_allclose(np.stack(acts), p.act(obs, batch), atol=1e-5)
    # The goal cache follows the goal: alternating goals give each goal's own answer.
    fresh = agents.load_policy(out)
    for k in (0, 2, 4):
        np.testing.assert_array_equal(singles[k], fresh.subgoal(obs[k], goals[k]))
    assert singles[0].dtype == np.float32 and acts[0].dtype == np.float32


def test_direct_goal_heads_for_goals_within_d_and_keeps_far_ones(run):
    """direct_goal: a goal within d (subgoal_distance) in ψ is the subgoal itself; a farther one
    keeps the high level's subgoal, which is also every answer with direct_goal=false. Both paths,
    against ψ computed here."""
    out, data = run
    obs, goals = data.observations[:40], data.observations[::-1][:40].copy()
    goals[:10] = obs[:10] + 0.2  # some goals next to their start
    plain = agents.load_policy(out, deploy={"direct_goal": False})
    assert not plain.config.direct_goal
    with torch.no_grad():
        h_t = plain.psi(torch.as_tensor(obs)).numpy()
        h_g = plain.psi(torch.as_tensor(goals)).numpy()
    dist = np.linalg.norm(h_g - h_t, axis=1)
    d = float(np.sort(dist)[19:21].mean())  # halfway between two pairs: no pair on the edge
    near = dist <= d
    assert 0 < near.sum() < len(near)
    toward_goal = (h_g - h_t) / np.linalg.norm(h_g - h_t, axis=1, keepdims=True)
    high_level = plain.subgoal(obs, goals)
    assert not np.allclose(high_level[near], toward_goal[near], atol=1e-2)  # the rule changes something
    for batched in (True, False):
        p = agents.load_policy(out)
        assert p.config.direct_goal  # the default
        p.config.subgoal_distance = d
        if batched:
            cond = p.subgoal(obs, goals)
        else:
            cond = np.stack([p.subgoal(o, g) for o, g in zip(obs, goals, strict=True)])
        np.testing.assert_allclose(cond[near], toward_goal[near], atol=1e-4)
        np.testing.assert_allclose(cond[~near], high_level[~near], atol=1e-5)


def test_deploy_overrides_only_deployment_fields(run):
    out, _ = run
    with pytest.raises(
        ValueError, match=r"--set lr: not a deployment setting of tdsg \(those: direct_goal\b.*\)"
    ):
        agents.load_policy(out, deploy={"lr": 1e-3})
    with pytest.raises(ValueError, match="direct_goal"):
        agents.load_policy(out, deploy={"direct_goal": "often"})


def test_evaluate_records_and_applies_deploy(run, tmp_path):
    """evaluate(deploy=...) loads the policy with it (same episodes as that policy's own factory)
    and writes it into the report."""
    import functools

    from tdsg_learning.evaluation import evaluate, rollouts

    out, _ = run
    kw = {"episodes": 1, "workers": 1, "render": False, "figure": False, "show_progress": False}
    off = {"direct_goal": False}
    rep = evaluate.evaluate(out, ENV, out=tmp_path / "a.json", deploy=off, **kw)
    factory = functools.partial(rollouts.load_policy, str(out), "cpu", off)
    same = evaluate.evaluate(out, ENV, out=tmp_path / "b.json", policy_factory=factory, **kw)
    assert json.loads((tmp_path / "a.json").read_text())["deploy"] == off
    assert [e["steps"] for e in rep["episodes_detail"]] == [e["steps"] for e in same["episodes_detail"]]
    assert evaluate.evaluate(out, ENV, out=tmp_path / "c.json", **kw)["deploy"] == {}
