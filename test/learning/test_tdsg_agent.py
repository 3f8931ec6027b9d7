"""TDSG agent: presets vs Table 5, stages and ablation switches, anchor substitution, learning on mazes."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from tdsg_fixtures import maze_dataset

from tdsg_learning.agents import tdsg
from tdsg_learning.data.sampling import GCDataset

torch.set_num_threads(1)
ENV = "pointmaze-umaze"


@pytest.fixture(scope="module")
def small():
    return maze_dataset(ENV, trajectories=8, steps=150, seed=3)


def test_paper_preset_is_table_5():
    c = tdsg.config_for("paper", "antmaze-large")
    assert c.hidden == (512, 512, 512) and c.batch_size == 1024 and c.lr == 3e-4
    assert (c.psi_steps, c.vae_steps, c.rl_steps) == (200_000, 200_000, 500_000)
    assert c.target_tau == 0.005 and c.psi_dim == 32 and c.z_dim == 10
    assert (c.vae_beta, c.vae_kappa) == (0.1, 0.8)
    assert (c.psi_expectile, c.high_expectile, c.low_expectile, c.high_beta, c.low_beta) == (
        0.9,
        0.7,
        0.9,
        5,
        10,
    )
    assert (c.psi_p_trajectory, c.psi_p_random) == (0.625, 0.375)
    assert (c.high_p_current, c.high_p_trajectory, c.high_p_random) == (0.2, 0.5, 0.3)
    k = tdsg.config_for("paper", "kitchen-mixed")
    assert k.psi_expectile == 0.95 and k.subgoal_distance == 40
    with pytest.raises(ValueError, match="unknown TDSG config field"):
        tdsg.config_for("tiny", ENV, no_such_field=1)
    with pytest.raises(ValueError, match="direction"):
        tdsg.config_for("tiny", ENV, direction="sideways")
    with pytest.raises(ValueError, match="preset"):
        tdsg.config_for("huge", ENV)


def _run_stages(cfg, data_obj, rl_steps=3):
    torch.manual_seed(0)
    data = GCDataset(data_obj.observations, data_obj.actions, data_obj.terminals, seed=0)
    nets = tdsg.build_networks(cfg, data.obs_dim, data.act_dim)
    stages = tdsg.stages(cfg, data, nets)
    infos = {}
    for s in stages:
        if s.steps == 0:
            infos[s.name] = s.run()
        else:
            for _ in range(rl_steps):
                infos[s.name] = {k: float(v) for k, v in s.update(s.sample()).items()}
    return data, nets, stages, infos


@pytest.mark.parametrize(
    "overrides",
    [
        {},
        {"td_aware_sampling": False},
        {"use_anchors": False},
        {"use_subgoal_vae": False},
        {"td_aware_sampling": False, "use_anchors": False, "use_subgoal_vae": False},
        {"direction": "dataset"},
        {"direction": "uniform"},
        {"direction_sample": False, "subgoal_offsets": (5, 10, 15)},
        {
            "psi_expectile_sign": "target_advantage",
            "high_expectile_sign": "target_advantage",
            "high_value_ensemble": 2,
        },
        {"anchor_method": "kmeans1x"},
    ],
)
def test_every_switch_trains(small, overrides):
    cfg = tdsg.config_for(
        "tiny", ENV, subgoal_distance=4.0, subgoal_window=2.0, anchor_delta=2.0, **overrides
    )
    data, nets, stages, infos = _run_stages(cfg, small)
    names = [s.name for s in stages]
    want = (
        ["psi", "precompute_h", "subgoals"]
        + (["vae"] if cfg.use_subgoal_vae else [])
        + ["anchors", "policies"]
    )
    assert names == want
    assert ("vae" in nets) == cfg.use_subgoal_vae
    assert nets["high_actor"].out_dim == (cfg.z_dim if cfg.use_subgoal_vae else cfg.psi_dim)
    for name in ("psi", "policies"):
        assert all(np.isfinite(v) for v in infos[name].values()), (name, infos[name])
    if not cfg.td_aware_sampling:
        assert infos["subgoals"]["mode"].startswith("fixed-step")
        assert infos["policies"]["subgoal_in_window"] == 1.0
    if not cfg.use_anchors:
        assert infos["anchors"]["mode"].startswith("all states")
    else:
        assert infos["anchors"]["count"] >= 1


def test_rl_batch_substitutes_the_nearest_anchor(small):
    cfg = tdsg.config_for("tiny", ENV, subgoal_distance=4.0, subgoal_window=2.0, anchor_delta=1.5)
    data, nets, stages, infos = _run_stages(cfg, small, rl_steps=1)
    assert infos["anchors"]["count"] > 3
    policies = stages[-1]
    b = policies.sample()
    import tdsg_learning.anchors as anchors_mod

    res = anchors_mod.select(data.h.numpy(), cfg.anchor_delta)
    anchor_h = data.h[torch.as_tensor(res.indices)].numpy()
    for hs, ha in zip(b["h_sub"].numpy(), b["h_sub_a"].numpy(), strict=True):
        d = np.linalg.norm(anchor_h - hs, axis=1)
        assert np.allclose(ha, anchor_h[np.argmin(d)])  # brute-force nearest anchor


def test_nearest_rows_brute_force():
    rng = np.random.default_rng(0)
    p, c = rng.normal(size=(300, 5)), rng.normal(size=(17, 5))
    got = tdsg.nearest_rows(torch.tensor(p), torch.tensor(c), chunk=64).numpy()
    want = np.argmin(((p[:, None] - c[None]) ** 2).sum(-1), axis=1)
    assert np.array_equal(got, want)


def test_losses_decrease_on_real_maze_data(small):
    cfg = tdsg.config_for(
        "tiny", ENV, hidden=(64, 64), subgoal_distance=4.0, subgoal_window=2.0, anchor_delta=2.0
    )
    torch.manual_seed(0)
    data = GCDataset(small.observations, small.actions, small.terminals, seed=0)
    nets = tdsg.build_networks(cfg, data.obs_dim, data.act_dim)
    stages = {s.name: s for s in tdsg.stages(cfg, data, nets)}
    psi = stages["psi"]
    first = np.mean([float(psi.update(psi.sample())["loss"]) for _ in range(20)])
    for _ in range(300):
        psi.update(psi.sample())
    last = np.mean([float(psi.update(psi.sample())["loss"]) for _ in range(20)])
    assert last < first
    stages["precompute_h"].run()
    stages["subgoals"].run()
    vae = stages["vae"]
    first = np.mean([float(vae.update(vae.sample())["recon"]) for _ in range(20)])
    for _ in range(300):
        vae.update(vae.sample())
    last = np.mean([float(vae.update(vae.sample())["recon"]) for _ in range(20)])
    assert last < 0.5 * first
    stages["anchors"].run()
    pol = stages["policies"]
    first = np.mean([float(pol.update(pol.sample())["low_actor_mse"]) for _ in range(20)])
    for _ in range(300):
        pol.update(pol.sample())
    last = np.mean([float(pol.update(pol.sample())["low_actor_mse"]) for _ in range(20)])
    assert last < first
