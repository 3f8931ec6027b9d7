"""Time budgets (`tdsg train --minutes`): each stage stops on its share of the clock; resumes use the rest."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from tdsg_fixtures import maze_dataset

from tdsg_learning.agents import gcbc, tdsg
from tdsg_learning.agents.base import Stage
from tdsg_learning.data import dataset as dataset_lib
from tdsg_learning.training import presets, rundir, time_budget, trainer
from tdsg_ros.cli import main as cli_main

ENV = "pointmaze-umaze"
pytestmark = pytest.mark.usefixtures("one_torch_thread")
OPTS = {"progress": False, "tensorboard": False, "log_every": 20, "checkpoint_every": 40}


@pytest.fixture(scope="module")
def data():
    return maze_dataset(ENV, trajectories=8, steps=150, seed=1)


def _stages(run: Path) -> dict:
    return json.loads((run / rundir.STAGES).read_text())


def test_shares_split_the_budget_and_the_run_ends_on_time(data, tmp_path):
    budget = trainer.TimeBudget(minutes=0.1, clock="cpu")  # 6 CPU-seconds in all
    cfg = tdsg.config_for("tiny", ENV)
    run = trainer.train(tmp_path / "r", tdsg, cfg, data, ENV, "tiny", options=trainer.TrainOptions(**OPTS),
                        budget=budget)  # fmt: skip
    st = _stages(run)
    total = budget.minutes * 60
    assert st["budget"]["minutes"] == 0.1 and st["budget"]["clock"] == "cpu"
    # Within one step (toy steps are milliseconds) of the budget, not a step-count's worth of time.
    assert total <= st["budget"]["used_s"] < total + 0.5
    used = 0.0
    for name in ("psi", "vae", "policies"):
        s = st[name]
        # Each stage ran for its allotment (one step over at most, plus the checkpoint written as it
        # ends: 0.34 s of CPU for the policies' at load ~4 in one CI run) and its steps were recorded.
        assert s["allot_s"] <= s["clock_s"] < s["allot_s"] + 0.5, name
        assert s["steps"] > 0
    # ψ's allotment is its share of the whole budget (nothing ran before it).
    assert st["psi"]["allot_s"] == pytest.approx(total * tdsg.TIME_SHARES["psi"], rel=1e-6)
    # The policies get what remains after the one-shot stages: their share, renormalised.
    used = st["psi"]["clock_s"] + st["vae"]["clock_s"]
    assert st["policies"]["allot_s"] <= total - used + 1e-6
    record = json.loads((run / rundir.CONFIG).read_text())
    assert record["budget"] == {"minutes": 0.1, "clock": "cpu"}


def test_a_killed_budget_run_resumes_with_the_time_left(data, tmp_path):
    budget = trainer.TimeBudget(minutes=0.05, clock="cpu")
    cfg = gcbc.config_for("tiny", ENV)
    part = trainer.TrainOptions(**{**OPTS, "stop_after": 120})
    run = trainer.train(tmp_path / "r", gcbc, cfg, data, ENV, "tiny", options=part, budget=budget)
    assert not (run / rundir.WEIGHTS).exists()
    trainer.train(run, gcbc, cfg, data, ENV, "tiny", resume=True, options=trainer.TrainOptions(**OPTS),
                  budget=budget)  # fmt: skip
    st = _stages(run)
    # The checkpoint carried the time used: the two calls together spend the budget once.
    assert 3.0 <= st["budget"]["used_s"] < 3.5
    assert st["actor"]["steps"] > 120
    with pytest.raises(ValueError, match="budget"):
        trainer.train(run, gcbc, cfg, data, ENV, "tiny", resume=True, options=trainer.TrainOptions(**OPTS),
                      budget=trainer.TimeBudget(minutes=0.2))  # fmt: skip


def test_step_budget_runs_are_unchanged_by_the_budget_machinery(data, tmp_path):
    cfg = gcbc.config_for("tiny", ENV)
    run = trainer.train(tmp_path / "r", gcbc, cfg, data, ENV, "tiny", options=trainer.TrainOptions(**OPTS))
    st = _stages(run)
    assert st["actor"]["steps"] == cfg.steps and "budget" not in st
    assert json.loads((run / rundir.CONFIG).read_text())["budget"] is None


def test_bad_budgets_and_shares_are_refused():
    with pytest.raises(ValueError, match="minutes"):
        trainer.TimeBudget(minutes=0)
    with pytest.raises(ValueError, match="clock"):
        trainer.TimeBudget(minutes=1, clock="gpu")

    class Agent:
        __name__ = "two_stage"
        TIME_SHARES = {"a": 1.0}

    stages = [Stage(n, 5, lambda: {}, lambda b: {}) for n in ("a", "b")]
    with pytest.raises(ValueError, match="TIME_SHARES"):
        time_budget.time_shares(Agent, stages)


def test_cpu_preset_is_one_budget_for_every_method():
    assert presets.scale("cpu").minutes == 30.0
    assert presets.scale("cpu-steps").minutes is None
    for step_preset in ("paper", "demo", "tiny"):
        assert presets.scale(step_preset).minutes is None


def test_cli_minutes_flag(data, tmp_path):
    path = tmp_path / "d.npz"
    dataset_lib.save(data, path)
    out = tmp_path / "run"
    rc = cli_main(["train", "--dataset", str(path), "--env", ENV, "--preset", "tiny", "--method", "gcbc",
                   "--out", str(out), "--minutes", "0.03", "--no-progress", "--threads", "1"])  # fmt: skip
    assert rc == 0
    st = _stages(out)
    assert 1.8 <= st["budget"]["used_s"] < 2.3 and st["actor"]["steps"] > 0


def test_time_budget_splits_tdsg_as_its_shares_say():
    """The split both budgets use (time_budget.stage_shares; experiments.rates.budget_steps too):
    TDSG without its VAE stage shares ψ 0.35 : policies 0.55, one-shot stages get none; a single
    gradient stage gets everything."""
    stages = [Stage("psi", 5, lambda: {}, lambda b: {}), Stage("anchors", run=lambda: {}),
              Stage("policies", 5, lambda: {}, lambda b: {})]  # fmt: skip
    got = time_budget.time_shares(tdsg, stages)
    assert got == pytest.approx({"psi": 0.35 / 0.90, "policies": 0.55 / 0.90}, abs=1e-12)
    assert time_budget.stage_shares(gcbc, ["actor"]) == {"actor": 1.0}
