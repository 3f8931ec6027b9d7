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


def test_low_level_options_train_resume_exactly_and_deploy_the_averaged_actors(small, tmp_path):
    """Hindsight directions, advantage normalisation and EMA actors (issue 12): the EMA actors are
    what the Policy runs, and a run with every option on still resumes bit for bit."""
    from safetensors.torch import load_file

    from tdsg_learning import agents
    from tdsg_learning.training import rundir, trainer

    opts = {"low_hindsight": 0.5, "low_adv_norm": True, "actor_ema": 0.9, "direction_sample": False}
    cfg = tdsg.config_for("tiny", ENV, **opts)
    o = {"progress": False, "tensorboard": False, "log_every": 50, "checkpoint_every": 40}
    full = trainer.TrainOptions(**o)
    straight = trainer.train(tmp_path / "a", tdsg, cfg, small, ENV, "tiny", options=full)
    part = trainer.TrainOptions(**{**o, "stop_after": 350})  # inside the policies stage
    trainer.train(tmp_path / "b", tdsg, cfg, small, ENV, "tiny", options=part)
    resumed = trainer.train(tmp_path / "b", tdsg, cfg, small, ENV, "tiny", resume=True,
                            options=trainer.TrainOptions(**o))  # fmt: skip
    wa, wb = load_file(str(straight / rundir.WEIGHTS)), load_file(str(resumed / rundir.WEIGHTS))
    assert wa.keys() == wb.keys() and all(torch.equal(wa[k], wb[k]) for k in wa)
    ema = {k.removeprefix("low_actor_ema."): v for k, v in wa.items() if k.startswith("low_actor_ema.")}
    raw = {k.removeprefix("low_actor."): v for k, v in wa.items() if k.startswith("low_actor.")}
    assert ema.keys() == raw.keys() and any(not torch.equal(ema[k], raw[k]) for k in raw)
    pol = agents.load_policy(straight)
    for k, v in pol.low_actor.state_dict().items():  # the deployed low level is the average
        assert torch.equal(v, ema[k])
    obs = small.observations[:4]
    assert pol.act(obs, pol.subgoal(obs, obs[::-1])).shape == (4, small.actions.shape[1])
    with pytest.raises(ValueError, match="low_hindsight"):
        tdsg.config_for("tiny", ENV, low_hindsight=1.5)
    with pytest.raises(ValueError, match="actor_ema"):
        tdsg.config_for("tiny", ENV, actor_ema=1.0)


def test_hindsight_directions_point_at_the_samples_own_subgoal(small):
    """With low_hindsight=1 every actor direction is unit(h_sub − h_t), Eq. 17's 'dataset' direction:
    from the same seeds the first update sees the same batch, so both recipes give the same low-level
    actor loss and advantage to the bit, and the default policy directions give another."""
    hind = _run_stages(tdsg.config_for("tiny", ENV, low_hindsight=1.0), small, rl_steps=1)[3]["policies"]
    data = _run_stages(tdsg.config_for("tiny", ENV, direction="dataset"), small, rl_steps=1)[3]["policies"]
    pol = _run_stages(tdsg.config_for("tiny", ENV), small, rl_steps=1)[3]["policies"]
    assert hind["low_actor_loss"] == data["low_actor_loss"] and hind["low_adv"] == data["low_adv"]
    assert pol["low_actor_loss"] != hind["low_actor_loss"]


def test_cpu_recipe_is_the_measured_low_level_default():
    """docs/results/low-level-ablation: π^h's mean and β_low 3 for the cpu preset; paper keeps Table 5."""
    cpu, paper, steps = (tdsg.config_for(p, ENV) for p in ("cpu", "paper", "cpu-steps"))
    assert (cpu.direction_sample, cpu.low_beta) == (False, 3.0)
    assert (paper.direction_sample, paper.low_beta) == (True, 10.0)
    assert (steps.direction_sample, steps.low_beta) == (True, 10.0)
    assert tdsg.config_for("cpu", ENV, low_beta=10.0).low_beta == 10.0  # overrides still win


@pytest.mark.parametrize("psi_tau", [None, 0.5])
def test_psi_target_tau_moves_only_psis_target(small, psi_tau):
    """After one ψ step, ψ's target is the Polyak mix at psi_target_tau (default: target_tau)."""
    cfg = tdsg.config_for("tiny", ENV, target_tau=0.1, psi_target_tau=psi_tau)
    data = GCDataset(small.observations, small.actions, small.terminals, seed=0)
    nets = tdsg.build_networks(cfg, data.obs_dim, data.act_dim)
    psi_stage = tdsg.stages(cfg, data, nets)[0]
    before = [p.detach().clone() for p in nets["psi_target"].parameters()]
    psi_stage.update(psi_stage.sample())
    tau = 0.1 if psi_tau is None else psi_tau
    pairs = zip(nets["psi_target"].parameters(), nets["psi"].parameters(), strict=True)
    for old, (new, online) in zip(before, pairs, strict=True):
        torch.testing.assert_close(new, old + tau * (online.detach() - old), rtol=1e-5, atol=1e-6)
    with pytest.raises(ValueError, match="psi_target_tau"):
        from tdsg_learning.training import config_check

        config_check.check_config(tdsg.config_for("tiny", ENV, psi_target_tau=0.0), "tdsg config")


def test_cap_at_goal_brute_force():
    """Only a goal of the state's own trajectory that precedes the subgoal replaces it (and its anchor)."""
    from tdsg_learning.data.sampling import GCDataset

    term = np.zeros(40)
    term[[9, 24, 39]] = 1  # trajectories 0-9, 10-24, 25-39
    data = GCDataset(np.zeros((40, 2)), np.zeros((40, 1)), term)
    rng = np.random.default_rng(1)
    idx = torch.as_tensor(rng.integers(0, 39, 500))
    goal = torch.as_tensor(rng.integers(0, 40, 500))
    sub = torch.minimum(idx + torch.as_tensor(rng.integers(1, 12, 500)), data.ends[idx])
    sub_a = torch.as_tensor(rng.integers(100, 200, 500))
    got_sub, got_a = tdsg.cap_at_goal(data, idx, goal, sub, sub_a)
    ends = {i: next(e for e in (9, 24, 39) if e >= i) for i in range(40)}
    for i, g, s, a, gs, ga in zip(idx.tolist(), goal.tolist(), sub.tolist(), sub_a.tolist(),
                                  got_sub.tolist(), got_a.tolist(), strict=True):  # fmt: skip
        capped = i <= g <= ends[i] and g < s
        assert (gs, ga) == ((g, g) if capped else (s, a))
    assert 0 < int((got_sub != sub).sum()) < 500


def test_cap_at_goal_trains(small):
    cfg = tdsg.config_for("tiny", ENV, subgoal_distance=4.0, subgoal_window=2.0, anchor_delta=2.0,
                          high_cap_at_goal=True)  # fmt: skip
    _, _, _, infos = _run_stages(cfg, small)
    assert all(np.isfinite(v) for v in infos["policies"].values())
