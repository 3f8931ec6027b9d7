"""Adding a method is one file plus one registry call: a toy agent (test/agent_fixtures/toy.py)
registered here trains through `tdsg train --method toy` and evaluates through `tdsg eval`."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest
from safetensors.numpy import load_file
from tdsg_fixtures import saved_maze_dataset

from tdsg_learning import agents
from tdsg_ros.cli import main as cli_main

ENV = "pointmaze-umaze"


@pytest.fixture
def toy(monkeypatch):
    monkeypatch.setattr(agents, "_REGISTERED", {})  # this test's registrations end with it
    agents.register("toy", "agent_fixtures.toy")  # the one registry call
    return agents.agent_module("toy")


def test_a_registered_toy_agent_trains_and_evaluates_through_the_cli(toy, tmp_path, one_torch_thread):
    data = saved_maze_dataset(tmp_path / "d.npz", ENV, trajectories=6, steps=100)
    run = tmp_path / "run"
    assert "toy" in agents.methods()
    args = ["train", "--dataset", str(data), "--env", ENV, "--preset", "tiny", "--out", str(run),
            "--method", "toy", "--no-progress", "--set", "steps=150"]  # fmt: skip
    assert cli_main(args) == 0
    record = json.loads((run / "config.json").read_text())
    assert record["method"] == "toy" and record["config"]["steps"] == 150
    stages = json.loads((run / "stages.json").read_text())
    assert stages["bc"]["steps"] == 150
    with open(run / "metrics.csv", newline="") as f:
        losses = [float(r["value"]) for r in csv.DictReader(f) if (r["stage"], r["name"]) == ("bc", "loss")]
    assert len(losses) >= 2 and losses[-1] < losses[0]  # it learned something from the actions

    # The loaded policy is the toy's linear actor, computed here from the weights file itself.
    w = load_file(str(run / "weights.safetensors"))
    pol = agents.load_policy(run)
    obs = np.load(data)["observations"][:8].astype(np.float32)
    goal = obs[::-1].copy()
    want = np.tanh(np.concatenate([obs, goal], 1) @ w["actor.weight"].T + w["actor.bias"])
    np.testing.assert_allclose(pol(obs, goal), want, rtol=1e-5, atol=1e-6)

    out = tmp_path / "eval.json"
    args = ["eval", str(run), "--episodes", "1", "--workers", "1", "--max-steps", "60", "--no-render",
            "--no-figure", "--out", str(out)]  # fmt: skip
    assert cli_main(args) == 0
    report = json.loads(out.read_text())
    assert report["episodes"] == 5 and 0.0 <= report["success"] <= 1.0
    assert sorted(e["task_id"] for e in report["episodes_detail"]) == [1, 2, 3, 4, 5]
    assert all(1 <= e["steps"] <= 60 for e in report["episodes_detail"])


def test_the_registry_refuses_what_it_cannot_serve(toy, tmp_path):
    with pytest.raises(ValueError, match="not a built-in one"):
        agents.register("tdsg", "agent_fixtures.toy")
    agents.register("other", "agent_fixtures.toy")  # its Policy.method says "toy"
    with pytest.raises(ValueError, match=r"Policy.method is 'toy', expected 'other'"):
        agents.agent_module("other")
    with pytest.raises(ValueError, match="unknown method 'nope'.*toy"):
        agents.agent_module("nope")
    # The toy's own config rule fails before training, naming the method.
    with pytest.raises(ValueError, match="toy config: batch_size must be <= 4096"):
        agents.resolve_config("toy", "tiny", ENV, {"batch_size": 5000})
