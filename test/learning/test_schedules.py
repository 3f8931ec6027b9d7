"""Learner schedules (issue 27 item 3): cosine lr decay over a stage's last steps and actor averages
started part-way, for TDSG, HIQL and GCBC; checked against a hand-driven loop, on resume, on deployment."""

from __future__ import annotations

import importlib
import json
import math

import pytest
import torch
from safetensors.torch import load_file
from tdsg_fixtures import maze_dataset

from tdsg_learning import agents
from tdsg_learning.agents import gcbc, tdsg
from tdsg_learning.data.sampling import GCDataset
from tdsg_learning.training import config_check, rundir, schedules, trainer

ENV = "pointmaze-umaze"
OPTS = dict(log_every=10, checkpoint_every=15, progress=False, tensorboard=False)
ON = {"actor_ema": 0.8, "actor_ema_start": 0.5, "lr_decay_last": 0.25, "lr_min": 1e-5}

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def data():
    return maze_dataset(ENV, trajectories=6, steps=80, seed=1)


def _weights(run):
    return load_file(str(run / rundir.WEIGHTS))


def _net(w, name):
    return {k.removeprefix(f"{name}."): v for k, v in w.items() if k.startswith(f"{name}.")}


def test_cosine_window_by_hand():
    # 10 steps, last 30%: steps 7, 8, 9 decay; lr_min + (lr − lr_min)(1 + cos(πk/3))/2 for k = 0, 1, 2.
    got = [schedules.cosine_lr(t, 10, 1.0, 0.1, 0.3) for t in range(10)]
    assert got == pytest.approx([1.0] * 7 + [1.0, 0.775, 0.325], abs=1e-12)
    assert [schedules.cosine_lr(t, 10, 1.0, 0.1, 0.0) for t in range(10)] == [1.0] * 10
    assert schedules.ema_start_step(200, 0.5) == 100 and schedules.ema_start_step(200, 0.0) == 0


@pytest.mark.parametrize("fast", [False, True])
def test_gcbc_run_matches_a_hand_driven_loop(data, tmp_path, fast):
    """The trainer's run with both options equals a loop written here: the agent's plain update with
    the lr set from the closed-form cosine, and the average begun at step 20 and lerped after; on the
    eager and on the compiled fused-Adam path (which reads the group's lr at every step)."""
    steps, ema = 40, ON["actor_ema"]
    cfg = gcbc.config_for("tiny", ENV, steps=steps, fast=fast, **ON)
    run = trainer.train(tmp_path / "a", gcbc, cfg, data, ENV, "tiny", options=trainer.TrainOptions(**OPTS))
    w = _weights(run)

    # The reference: the same seeds as the trainer, a config without the options, lr and average by hand.
    torch.manual_seed(0)
    gd = GCDataset(data.observations, data.actions, data.terminals, seed=0)
    plain = gcbc.config_for("tiny", ENV, steps=steps, fast=fast)
    nets = gcbc.build_networks(plain, gd.obs_dim, gd.act_dim)
    (stage,) = gcbc.stages(plain, gd, nets)
    assert stage.schedule is None
    opt, actor = stage.optimizers["adam"], nets["actor"]
    avg = None
    for t in range(steps):
        k = t - 30  # the decay window is the last 10 steps
        lr = cfg.lr if k < 0 else 1e-5 + 0.5 * (cfg.lr - 1e-5) * (1 + math.cos(math.pi * k / 10))
        opt.param_groups[0]["lr"] = lr
        stage.update(stage.sample())
        if t + 1 == 20:  # actor_ema_start 0.5 of 40 steps: the average begins at the weights after step 20
            avg = {n: p.detach().double().clone() for n, p in actor.named_parameters()}
        elif avg is not None:
            for n, p in actor.named_parameters():
                avg[n] = ema * avg[n] + (1 - ema) * p.detach().double()
    for n, p in actor.named_parameters():
        assert torch.equal(w[f"actor.{n}"], p.detach()), n
        torch.testing.assert_close(w[f"actor_ema.{n}"].double(), avg[n], rtol=0, atol=1e-6)
    assert any(not torch.equal(w[f"actor_ema.{n}"], p.detach()) for n, p in actor.named_parameters())
    # The decay mattered: the same run at a constant lr ends elsewhere.
    const = trainer.train(tmp_path / "c", gcbc, gcbc.config_for("tiny", ENV, steps=steps, fast=fast),
                          data, ENV, "tiny", options=trainer.TrainOptions(**OPTS))  # fmt: skip
    wc = _weights(const)
    assert not all(torch.equal(v, wc[f"actor.{k}"]) for k, v in _net(w, "actor").items())
    # The deployed actor is the average.
    pol = agents.load_policy(run)
    for k, v in pol.actor.state_dict().items():
        assert torch.equal(v, w[f"actor_ema.{k}"])


def test_average_holds_the_initial_weights_until_it_starts(data, tmp_path):
    """Snapshots of every step: before step 20 the average is the untrained actor, at 20 it is the
    actor's weights then, and it lags the actor afterwards."""
    cfg = gcbc.config_for("tiny", ENV, steps=30, actor_ema=0.8, actor_ema_start=2 / 3)
    run = trainer.train(tmp_path / "a", gcbc, cfg, data, ENV, "tiny",
                        options=trainer.TrainOptions(**{**OPTS, "snapshot_every": 1}))  # fmt: skip
    snap = {s: load_file(str(trainer.snapshot_dir(run, s) / rundir.WEIGHTS)) for s in (1, 19, 20, 21)}
    torch.manual_seed(0)
    init = gcbc.build_networks(cfg, data.observations.shape[1], data.actions.shape[1])["actor"].state_dict()
    for s in (1, 19):
        assert all(torch.equal(v, init[k]) for k, v in _net(snap[s], "actor_ema").items())
    assert all(torch.equal(v, snap[20][f"actor.{k}"]) for k, v in _net(snap[20], "actor_ema").items())
    for k, v in _net(snap[21], "actor_ema").items():
        torch.testing.assert_close(v, 0.8 * snap[20][f"actor.{k}"] + 0.2 * snap[21][f"actor.{k}"])


@pytest.mark.parametrize("method", ["gcbc", "hiql", "tdsg"])
def test_resumed_run_equals_a_straight_run_with_both_options(method, data, tmp_path):
    """Stops before the average starts, inside it, and inside the decay window; bit-identical."""
    agent = importlib.import_module(f"tdsg_learning.agents.{method}")
    if method == "tdsg":  # ψ 40, VAE 20, policies 60: averages from global step 90, decay from 105
        cfg = tdsg.config_for("tiny", ENV, psi_steps=40, vae_steps=20, rl_steps=60, anchor_delta=3.0, **ON)
        stops = (35, 50, 17, 8)
    else:  # 60 steps: averages from 30, decay from 45
        cfg = agent.config_for("tiny", ENV, steps=60, **ON)
        stops = (20, 17, 10)
    full = trainer.TrainOptions(**OPTS)
    straight = trainer.train(tmp_path / "a", agent, cfg, data, ENV, "tiny", options=full)
    b = tmp_path / "b"
    for i, stop in enumerate(stops):
        trainer.train(b, agent, cfg, data, ENV, "tiny", resume=i > 0,
                      options=trainer.TrainOptions(**{**OPTS, "stop_after": stop}))  # fmt: skip
    trainer.train(b, agent, cfg, data, ENV, "tiny", resume=True, options=full)
    wa, wb = _weights(straight), _weights(b)
    assert wa.keys() == wb.keys() and all(torch.equal(wa[k], wb[k]) for k in wa)
    pol = agents.load_policy(straight)
    high, low = (pol.high, pol.low) if method == "hiql" else (None, None)
    if method == "tdsg":
        high, low = pol.high_actor, pol.low_actor
    if high is not None:  # the hierarchical methods deploy both averages
        for net, name in ((high, "high_actor_ema"), (low, "low_actor_ema")):
            assert all(torch.equal(v, wa[f"{name}.{k}"]) for k, v in net.state_dict().items())
            assert any(not torch.equal(wa[f"{name}.{k}"], wa[f"{name[:-4]}.{k}"]) for k in net.state_dict())


def test_bad_combinations_are_refused_naming_the_field(data, tmp_path):
    with pytest.raises(ValueError, match=r"lr_decay_last 0\.2: needs fixed step counts"):
        trainer.train(tmp_path / "t", gcbc, gcbc.config_for("tiny", ENV, lr_decay_last=0.2), data, ENV,
                      "tiny", budget=trainer.TimeBudget(1.0))  # fmt: skip
    assert not (tmp_path / "t").exists()
    with pytest.raises(ValueError, match=r"actor_ema_start 0\.5: needs actor_ema > 0"):
        schedules.check(gcbc.config_for("tiny", ENV, actor_ema_start=0.5), False)
    with pytest.raises(ValueError, match=r"lr_min 0\.1: must be <= lr"):
        schedules.check(gcbc.config_for("tiny", ENV, lr_min=0.1), False)
    # An average from step 0 needs no stage length: allowed under a time budget, as TDSG's always was.
    schedules.check(tdsg.config_for("tiny", ENV, actor_ema=0.9), True)
    for field, value in (("lr_decay_last", 1.5), ("actor_ema_start", 1.0), ("lr_min", -1.0)):
        with pytest.raises(config_check.ConfigError, match=field):
            config_check.check_config(gcbc.config_for("tiny", ENV, **{field: value}), "gcbc config")


def test_a_run_recorded_before_the_new_fields_resumes(data, tmp_path):
    """A config.json without the schedule fields (written before they existed) resumes when this
    call leaves them at their defaults, and is refused when it turns one on."""
    cfg = gcbc.config_for("tiny", ENV, steps=30)
    run = tmp_path / "old"
    full, part = trainer.TrainOptions(**OPTS), trainer.TrainOptions(**{**OPTS, "stop_after": 16})
    trainer.train(run, gcbc, cfg, data, ENV, "tiny", options=part)
    rec = json.loads((run / rundir.CONFIG).read_text())
    for f in schedules.FIELDS:
        del rec["config"][f]
    (run / rundir.CONFIG).write_text(json.dumps(rec))
    on = gcbc.config_for("tiny", ENV, steps=30, lr_decay_last=0.5)
    with pytest.raises(ValueError, match="different 'config'"):
        trainer.train(run, gcbc, on, data, ENV, "tiny", resume=True, options=full)
    trainer.train(run, gcbc, cfg, data, ENV, "tiny", resume=True, options=full)
    straight = trainer.train(tmp_path / "s", gcbc, cfg, data, ENV, "tiny", options=full)
    assert _weights(run).keys() == _weights(straight).keys()
    assert all(torch.equal(v, _weights(straight)[k]) for k, v in _weights(run).items())
