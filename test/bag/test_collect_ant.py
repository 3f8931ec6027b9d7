"""`tdsg collect` on the ant: BFS waypoints + the locomotion expert + torque noise, recorded as a bag."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from cli_harness import error_line, run_cli

from tdsg_learning.data import dataset as ds
from tdsg_learning.envs import registry
from tdsg_learning.expert import sac as S
from tdsg_learning.expert.arena import ArenaConfig
from tdsg_learning.expert.model import Expert
from tdsg_learning.expert.train import TrainConfig, train
from tdsg_ros.bag.collect import CollectConfig, collect
from tdsg_ros.bag.convert import convert

ENV = "antmaze-medium"


@pytest.fixture(scope="module")
def expert_dir(tmp_path_factory) -> Path:
    """A briefly trained expert: walking quality does not matter here, only the data path."""
    torch.set_num_threads(1)
    tc = TrainConfig(steps=150, start_steps=100, update_after=100, log_every=50, checkpoint_every=100,
                     seed=3, arena=ArenaConfig(episode_steps=150, direction_every=50))  # fmt: skip
    sac = S.SACConfig(hidden=(32, 32), batch_size=32, replay_capacity=300, fast=False)
    out = tmp_path_factory.mktemp("expert") / "ant"
    train(out, ENV, tc, sac, progress=False, tensorboard=False)
    return out


def test_ant_bag_round_trips_into_a_dataset(expert_dir: Path, tmp_path: Path) -> None:
    rows: list[tuple[int, np.ndarray, np.ndarray]] = []
    # noise=None: the default, the ant's torque noise.
    cfg = CollectConfig(env=ENV, kind="navigate", steps=300, episode_steps=150, seed=2, noise=None,
                        expert=str(expert_dir))  # fmt: skip
    res = collect(cfg, tmp_path / "bag", on_step=lambda e, o, a: rows.append((e, o.copy(), a.copy())))
    assert res.steps == 300 and res.trajectories == 2 + res.falls and not res.interrupted
    obs = np.array([o for _, o, _ in rows])
    act = np.array([a for _, _, a in rows])
    assert obs.shape == (300, 29) and act.shape == (300, 8)
    assert np.all(np.abs(act) <= 1.0)
    sidecar = json.loads((tmp_path / "bag" / "tdsg.json").read_text())
    col = sidecar["collector"]
    assert col["noise"] == 0.2  # the default: OGBench's 0.2 of its gear-30 torque range ...
    assert col["action_noise_std"] == pytest.approx(0.2 * 30 / 150)  # ... = 0.04 on the gear-150 Ant
    assert "OGBench" in col["noise_unit"]
    assert col["expert_weights_sha256"] == Expert(expert_dir).weights_sha256()
    assert col["falls"] == res.falls
    assert col["falls_per_1000_steps"] == pytest.approx(1000 * res.falls / 300, abs=1e-3)
    assert sidecar["expert"]["weights_sha256"] == Expert(expert_dir).weights_sha256()

    report = convert(tmp_path / "bag", tmp_path / "ant.npz")
    assert report.rows == 300 and report.trajectories == res.trajectories and not report.dropped
    counts = report.topic_counts
    assert counts["/joint_states"] == counts["/tdsg/observation"] == counts["/tdsg/command"] == 300
    d = ds.load(tmp_path / "ant.npz")
    np.testing.assert_array_equal(d.observations, obs.astype(np.float32))
    np.testing.assert_array_equal(d.actions, act.astype(np.float32))
    assert d.metadata["env"] == registry.canonical(ENV)
    assert d.metadata["collector"]["falls"] == res.falls  # the dataset records expert, noise, falls
    assert d.metadata["collector"]["action_noise_std"] == col["action_noise_std"]

    # The same collection without noise starts in the same state with the expert's clean torques;
    # the noisy one's first action differs from them by one N(0, 0.04²) draw per joint (before clipping).
    clean_rows: list[np.ndarray] = []
    quiet = CollectConfig(env=ENV, kind="navigate", steps=5, episode_steps=5, seed=2, noise=0.0,
                          expert=str(expert_dir))  # fmt: skip
    collect(quiet, tmp_path / "quiet", on_step=lambda e, o, a: clean_rows.append(np.r_[o, a]))
    np.testing.assert_array_equal(clean_rows[0][:29], obs[0])
    diff = act[0] - clean_rows[0][29:]
    assert 0 < np.abs(diff).max() < 5 * 0.04


def test_a_fall_ends_the_trajectory_and_its_steps_start_afresh(
    expert_dir: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from tdsg_learning.envs import make
    from tdsg_learning.expert.oracle import ExpertOracle

    # The rule itself, on the env's real observation: upright at reset, fallen on its back or lying
    # flat; a hop above the training arena's 1 m bound is not a fall (arena.maze_fall_rule).
    env = make(ENV)
    oracle = ExpertOracle(env, Expert(expert_dir))
    obs = env.reset(seed=0)
    assert not oracle.fallen(obs)
    on_back = obs.copy()
    on_back[3:7] = [0.0, 1.0, 0.0, 0.0]  # rolled 180 degrees about x, height unchanged
    assert oracle.fallen(on_back)
    hop, flat = obs.copy(), obs.copy()
    hop[2], flat[2] = 1.3, 0.1
    assert not oracle.fallen(hop) and oracle.fallen(flat)
    env.close()

    # Bookkeeping: the ant "falls" on every 40th step the collector takes (120, 160 in the second).
    calls = {"n": 0}

    def fall_every_40(self, obs):
        calls["n"] += 1
        return calls["n"] % 40 == 0

    monkeypatch.setattr(ExpertOracle, "fallen", fall_every_40)
    traj: list[int] = []
    cfg = CollectConfig(env=ENV, kind="navigate", steps=200, episode_steps=100, seed=2, noise=0.0,
                        expert=str(expert_dir))  # fmt: skip
    res = collect(cfg, tmp_path / "bag", on_step=lambda e, o, a: traj.append(e))
    lengths = np.bincount(traj).tolist()
    # 100 -> 40 + 60 -> 40 + 40 + 20; then 100 -> 20 + 80 -> 20 + 40 + 40 (the last 40 ends at step
    # 200 with no steps left, so it is not split).
    assert lengths == [40, 40, 20, 20, 40, 40] and res.steps == 200
    assert res.falls == 4 and res.trajectories == 6
    report = convert(tmp_path / "bag", tmp_path / "fall.npz")
    assert report.rows == 200 and report.trajectories == 6
    ends = np.flatnonzero(ds.load(tmp_path / "fall.npz").terminals)
    assert (np.diff([-1, *ends]).tolist()) == lengths


def test_ant_collection_errors_are_one_line(expert_dir: Path, tmp_path: Path) -> None:
    p = run_cli("collect", "--env", ENV, "--steps", "10", "--out", str(tmp_path / "a"))
    error_line(p, 2, r"antmaze-medium needs --expert DIR")
    p = run_cli("collect", "--env", ENV, "--steps", "10", "--expert", str(tmp_path / "nope"), "--out",
                str(tmp_path / "b"))  # fmt: skip
    error_line(p, 2, r"nope.*not an expert directory")
    p = run_cli("collect", "--env", "pointmaze-medium", "--steps", "10", "--expert", str(expert_dir),
                "--out", str(tmp_path / "c"))  # fmt: skip
    error_line(p, 2, r"--expert drives legged bodies; pointmaze-medium")
    p = run_cli("collect", "--env", ENV, "--steps", "10", "--expert", str(expert_dir), "--noise", "6",
                "--out", str(tmp_path / "d"))  # fmt: skip
    error_line(p, 2, r"--noise 6.*180 N·m exceeds this body's whole torque range \(gear 150\); at most 5")
    assert not any((tmp_path / x).exists() for x in "abcd")
