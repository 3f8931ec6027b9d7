"""Baselines: each trains on a tiny real maze dataset with the shared trainer; loads by agents.load_policy."""

from __future__ import annotations

import csv
import importlib

import numpy as np
import pytest
import torch
from tdsg_fixtures import maze_dataset

from tdsg_learning import agents
from tdsg_learning.data.sampling import GCDataset
from tdsg_learning.training import rundir, trainer

ENV = "pointmaze-umaze"
BASELINES = ("gcbc", "gcivl", "gciql", "hiql", "hilp", "hilp_plan")
# A loss (or fit) per method that must fall over 200 tiny steps: the networks do learn from the data.
FALLING = {
    "gcbc": ("mse",),
    "gcivl": ("value_loss", "mse"),
    "gciql": ("q_loss", "v_loss"),
    "hiql": ("value_loss", "mse"),
    "hilp": ("skill_q_loss", "mse"),
    "hilp_plan": ("skill_q_loss", "mse"),
}
OPTS = dict(log_every=50, checkpoint_every=100, progress=False, tensorboard=False)


pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def data():
    return maze_dataset(ENV, trajectories=20, steps=200, seed=0)


@pytest.fixture(scope="module")
def trained(data, tmp_path_factory):
    root = tmp_path_factory.mktemp("baselines")
    runs = {}
    for m in BASELINES:
        agent = importlib.import_module(f"tdsg_learning.agents.{m}")
        cfg = agent.config_for("tiny", ENV)
        runs[m] = trainer.train(root / m, agent, cfg, data, ENV, "tiny", options=trainer.TrainOptions(**OPTS))
    return runs


def _metric(run_dir, name):
    with open(run_dir / rundir.METRICS, newline="") as f:
        return [float(r["value"]) for r in csv.DictReader(f) if r["name"] == name]


@pytest.mark.parametrize("method", BASELINES)
def test_baseline_trains_and_loads_through_policy_api(method, trained, data):
    run = trained[method]
    pol = agents.load_policy(run)
    assert pol.method == method and pol.env_name == ENV and (pol.obs_dim, pol.act_dim) == (4, 2)
    obs, goal = data.observations[:7], data.observations[100:107]
    cond = pol.subgoal(obs, goal)
    assert cond.shape == (7, pol.cond_dim)
    act = pol.act(obs, cond)
    assert act.shape == (7, 2) and np.all(np.abs(act) <= 1.0) and np.isfinite(act).all()
    # Single inputs give the batch rows; calls are deterministic; __call__ = act ∘ subgoal.
    np.testing.assert_allclose(pol(obs[3], goal[3]), act[3], atol=1e-5)
    np.testing.assert_array_equal(pol(obs, goal), pol(obs, goal))
    np.testing.assert_allclose(pol(obs, goal), act, atol=1e-6)
    if method in ("gcbc", "gcivl", "gciql"):
        np.testing.assert_allclose(cond, goal, atol=1e-6)  # flat methods condition on the goal itself
    if method in ("hilp", "hilp_plan"):
        np.testing.assert_allclose(np.linalg.norm(cond, axis=-1), 1.0, atol=1e-4)  # unit latent directions
    if method == "hiql":
        np.testing.assert_allclose(np.linalg.norm(cond, axis=-1), np.sqrt(10), atol=1e-4)  # length √rep_dim
    with pytest.raises(ValueError, match="obs"):
        pol.act(np.zeros((2, 3)), cond[:2])
    for name in FALLING[method]:
        values = _metric(run, name)
        assert len(values) == 4 and np.isfinite(values).all()
        assert values[-1] < values[0], f"{method}: {name} did not fall: {values}"


def test_config_for_applies_ogbench_env_settings_and_rejects_unknown_fields():
    from tdsg_learning.agents import gciql, hiql

    assert hiql.config_for("cpu", "pointmaze-giant").discount == 0.995
    assert hiql.config_for("cpu", "pointmaze-large").discount == 0.99
    cfg = hiql.config_for("cpu", "pointmaze-large", actor_p_trajectory=0.5, actor_p_random=0.5)
    assert (cfg.subgoal_steps, cfg.rep_dim, cfg.high_alpha, cfg.low_alpha, cfg.expectile) == (
        25,
        10,
        3.0,
        3.0,
        0.7,
    )
    assert cfg.actor_p_random == 0.5
    assert gciql.config_for("cpu", "pointmaze-large", discount=0.9).discount == 0.9
    with pytest.raises(ValueError, match="bogus"):
        hiql.config_for("cpu", "pointmaze-large", bogus=1)
    with pytest.raises(ValueError, match="actor_loss"):
        gciql.config_for("cpu", "pointmaze-large", actor_loss="sac")


def _index_dataset(lengths: list[int]) -> GCDataset:
    """Observations that carry their own dataset index in column 0, so batches reveal the sampled indices."""
    n = sum(lengths)
    obs = np.zeros((n, 4), dtype=np.float32)
    obs[:, 0] = np.arange(n)
    term = np.zeros(n, dtype=np.float32)
    term[np.cumsum(lengths) - 1] = 1
    return GCDataset(obs, np.zeros((n, 2), dtype=np.float32), term, seed=0)


def test_hiql_samples_waypoints_and_high_targets_as_ogbench():
    from tdsg_learning.agents import hiql

    data = _index_dataset([60, 90, 40, 110])
    ends = data.ends.numpy()
    cfg = hiql.config_for("tiny", ENV, batch_size=512, actor_p_trajectory=0.5, actor_p_random=0.5)
    stage = hiql.stages(cfg, data, hiql.build_networks(cfg, 4, 2))[0]
    b = {k: v[:, 0].long().numpy() if v.dim() == 2 else v.numpy() for k, v in stage.sample().items()}
    s, w, hg, ht, vg = b["s"], b["w"], b["hg"], b["ht"], b["vg"]
    np.testing.assert_array_equal(w, np.minimum(s + 25, ends[s]))
    traj = (hg >= s) & (hg <= ends[s])
    # Trajectory goals: target min(s + k, goal); random goals: min(s + k, trajectory end).
    ok = (traj & (ht == np.minimum(s + 25, hg))) | (ht == np.minimum(s + 25, ends[s]))
    assert ok.all()
    assert 0.3 < (~traj).mean() < 0.6  # about half the high-level goals are random (some land in-trajectory)
    np.testing.assert_array_equal(b["reward"], np.where(vg == s, 0.0, -1.0))
    np.testing.assert_array_equal(b["mask"], np.where(vg == s, 0.0, 1.0))


def test_flat_actor_goals_follow_the_goal_mix():
    from tdsg_learning.agents import gcivl

    data = _index_dataset([60, 90, 40, 110])
    ends = data.ends.numpy()
    for p_random, lo, hi in ((0.0, 1.0, 1.0), (0.5, 0.45, 0.8)):
        cfg = gcivl.config_for(
            "tiny", ENV, batch_size=1024, actor_p_trajectory=1 - p_random, actor_p_random=p_random
        )
        stage = gcivl.stages(cfg, data, gcivl.build_networks(cfg, 4, 2))[0]
        b = stage.sample()
        s, ag = b["s"][:, 0].long().numpy(), b["ag"][:, 0].long().numpy()
        in_traj = ((ag > s) & (ag <= ends[s])).mean()
        assert lo <= in_traj <= hi


def test_hilp_plan_waypoint_is_the_recursive_midpoint(trained):
    pol = agents.load_policy(trained["hilp_plan"])
    # Identity φ over candidates on a line: each recursion averages the 50 candidates nearest the midpoint.
    pol.phi = torch.nn.Identity()
    xs = torch.linspace(0.0, 100.0, 1001)
    pol._ex_phi = torch.stack([xs, torch.zeros_like(xs), torch.zeros_like(xs), torch.zeros_like(xs)], 1)
    pol._ex_obs = pol._ex_phi.clone()
    obs, goal = np.zeros(4, np.float32), np.array([100.0, 0, 0, 0], np.float32)
    for recursions, expected in ((1, 50.0), (2, 25.0), (3, 12.5)):
        pol.plan_config.planning_num_recursions = recursions
        _, p_w = pol._plan(torch.as_tensor(obs)[None], torch.as_tensor(goal)[None])
        assert p_w[0, 0].item() == pytest.approx(expected, abs=0.06)
        np.testing.assert_allclose(pol.subgoal(obs, goal), [1, 0, 0, 0], atol=1e-6)
        # The candidate nearest p_w: within half the 0.1 spacing of p_w, so within 0.06 + 0.05 of the
        # midpoint (the bare 0.1 failed on an AMD CPU, where p_w came out 0.05 below 25 and the
        # float32 candidate 24.9 is 24.8999996).
        assert pol.subgoal_observation(obs, goal)[0] == pytest.approx(expected, abs=0.06 + 0.05 + 1e-4)


@pytest.mark.parametrize("method", ["hiql", "hilp_plan"])
def test_resumed_training_equals_a_straight_run(method, data, tmp_path):
    agent = importlib.import_module(f"tdsg_learning.agents.{method}")
    cfg = agent.config_for("tiny", ENV, steps=120)
    straight = trainer.train(
        tmp_path / "a", agent, cfg, data, ENV, "tiny", options=trainer.TrainOptions(**OPTS)
    )
    part = trainer.TrainOptions(**{**OPTS, "stop_after": 70})
    trainer.train(tmp_path / "b", agent, cfg, data, ENV, "tiny", options=part)
    resumed = trainer.train(tmp_path / "b", agent, cfg, data, ENV, "tiny", resume=True,
                            options=trainer.TrainOptions(**OPTS))  # fmt: skip
    from safetensors.torch import load_file

    a, b = load_file(str(straight / rundir.WEIGHTS)), load_file(str(resumed / rundir.WEIGHTS))
    assert a.keys() == b.keys()
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=0, atol=0)


@pytest.mark.slow
@pytest.mark.parametrize("method", ["gcbc", "hiql"])
def test_baseline_learns_to_solve_umaze(method, tmp_path):
    """Real learning: trained on oracle data the policy solves the umaze suite; untrained it does not."""
    from tdsg_learning.evaluation import rollouts

    ds = maze_dataset(ENV, trajectories=40, steps=400, seed=0)
    agent = importlib.import_module(f"tdsg_learning.agents.{method}")
    specs = rollouts.episode_specs(ENV, "suite", 4)
    rates = {}
    for steps in (1, 3000):
        cfg = agent.config_for("tiny", ENV, hidden=(128, 128), batch_size=256, steps=steps)
        run = trainer.train(tmp_path / f"s{steps}", agent, cfg, ds, ENV, "tiny",
                            options=trainer.TrainOptions(**{**OPTS, "log_every": 500}))  # fmt: skip
        res = rollouts.run_episodes(agents.load_policy(run), ENV, specs)
        rates[steps] = np.mean([r.success for r in res])
    assert rates[3000] >= 0.85 and rates[3000] - rates[1] >= 0.4, rates
