"""Observation normalisation (`obs_norm`): statistics stored with the run, applied by the Policy."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from tdsg_fixtures import maze_dataset

from tdsg_learning import agents
from tdsg_learning.data.normalization import STD_FLOOR, ObsStats
from tdsg_learning.training import trainer


@pytest.fixture(scope="module")
def data():
    return maze_dataset("pointmaze-umaze", trajectories=6, steps=120, seed=3)


def test_stats_match_numpy_and_round_trip(data):
    obs = np.asarray(data.observations, dtype=np.float64)
    st = ObsStats.fit(obs)
    np.testing.assert_allclose(st.mean, obs.mean(0), rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(st.std, np.maximum(obs.std(0), STD_FLOOR), rtol=1e-6)
    x = obs[:5].astype(np.float32)
    np.testing.assert_allclose(st.denormalize(st.normalize(x)), x, atol=1e-5)
    z = st.normalize(obs.astype(np.float32))
    np.testing.assert_allclose(z.mean(0), 0.0, atol=1e-4)
    back = ObsStats.from_json(json.loads(json.dumps(st.to_json())), obs.shape[1], "x")
    np.testing.assert_array_equal(back.mean, st.mean)


@pytest.mark.parametrize(
    "raw, msg",
    [
        ({"mean": [0.0] * 4}, "'mean' and 'std'"),
        ({"mean": [0.0] * 3, "std": [1.0] * 4}, "obs_stats.mean"),
        ({"mean": [0.0] * 4, "std": [1.0, 1.0, 0.0, 1.0]}, "> 0"),
        ({"mean": [0.0] * 4, "std": [1.0, float("nan"), 1.0, 1.0]}, "obs_stats.std"),
    ],
)
def test_bad_stats_name_the_field(raw, msg):
    with pytest.raises(ValueError, match=msg):
        ObsStats.from_json(raw, 4, "runs/x/config.json")


def test_gcbc_run_with_obs_norm_feeds_normalised_inputs(tmp_path, data):
    from tdsg_learning.agents import gcbc

    cfg = gcbc.config_for("tiny", "pointmaze-umaze", obs_norm=True, steps=30)
    opts = trainer.TrainOptions(progress=False, tensorboard=False, log_every=10)
    run = trainer.train(tmp_path / "run", gcbc, cfg, data, "pointmaze-umaze", "tiny", options=opts)
    record = json.loads((run / "config.json").read_text())
    st = ObsStats.from_json(record["obs_stats"], record["obs_dim"], "config.json")
    np.testing.assert_allclose(st.mean, np.asarray(data.observations).mean(0), rtol=1e-5, atol=1e-5)

    pol = agents.load_policy(run)
    obs = np.asarray(data.observations[:7], dtype=np.float32)
    goal = np.asarray(data.observations[50:57], dtype=np.float32)
    # The reference: the actor's network on inputs normalised by hand.
    with torch.inference_mode():
        x = torch.as_tensor(np.concatenate([st.normalize(obs), st.normalize(goal)], -1))
        want = pol.actor.trunk(x).clamp(-1, 1).numpy()
    np.testing.assert_allclose(pol(obs, goal), want, atol=1e-5)
    np.testing.assert_allclose(pol(obs[0], goal[0]), want[0], atol=1e-5)  # the single-observation path
    raw = agents.load_policy(run)
    raw.obs_stats = None  # the same weights fed raw observations answer differently
    assert not np.allclose(raw(obs, goal), want, atol=1e-3)


def test_obs_norm_without_stats_is_refused(tmp_path, data):
    from tdsg_learning.agents import gcbc

    cfg = gcbc.config_for("tiny", "pointmaze-umaze", obs_norm=True, steps=5)
    opts = trainer.TrainOptions(progress=False, tensorboard=False)
    run = trainer.train(tmp_path / "run", gcbc, cfg, data, "pointmaze-umaze", "tiny", options=opts)
    path = run / "config.json"
    record = json.loads(path.read_text())
    del record["obs_stats"]
    path.write_text(json.dumps(record))
    with pytest.raises(ValueError, match="config.json.*no 'obs_stats'"):
        agents.load_policy(run)
