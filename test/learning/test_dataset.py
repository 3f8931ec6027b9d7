"""Dataset loaders: our .npz, OGBench .npz, D4RL .hdf5 and a Minari directory, each built here."""

from __future__ import annotations

import json
from pathlib import Path

import h5py
import numpy as np
import pytest

from tdsg_learning.data import dataset as ds


def _trajectories(rng: np.random.Generator, lengths: list[int], obs_dim: int = 4, act_dim: int = 2):
    obs = [rng.normal(size=(t, obs_dim)) for t in lengths]
    act = [rng.uniform(-1, 1, size=(t, act_dim)) for t in lengths]
    return obs, act


def _terminals(lengths: list[int]) -> np.ndarray:
    out = []
    for t in lengths:
        z = np.zeros(t, dtype=np.float32)
        z[-1] = 1
        out.append(z)
    return np.concatenate(out)


def test_trajectory_bounds() -> None:
    starts, ends = ds.trajectory_bounds(np.array([0, 0, 1, 0, 1, 0, 0], dtype=np.float32))
    assert starts.tolist() == [0, 3, 5] and ends.tolist() == [2, 4, 6]
    starts, ends = ds.trajectory_bounds(np.zeros(0))
    assert starts.size == 0 and ends.size == 0


def test_our_npz_round_trip_is_atomic(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    obs, act = _trajectories(rng, [5, 7])
    meta = {"env": "pointmaze-medium", "observation_fields": ["x", "y", "vx", "vy"], "source": "bag"}
    d = ds.Dataset(np.concatenate(obs), np.concatenate(act), _terminals([5, 7]), meta)
    out = ds.save(d, tmp_path / "sub" / "d.npz")
    assert sorted(p.name for p in out.parent.iterdir()) == ["d.npz"]  # no temp file left
    back = ds.load(out)
    np.testing.assert_array_equal(back.observations, np.concatenate(obs).astype(np.float32))
    np.testing.assert_array_equal(back.actions, np.concatenate(act).astype(np.float32))
    assert back.observations.dtype == np.float32 and back.terminals.dtype == np.float32
    assert back.metadata["env"] == "pointmaze-medium" and back.metadata["observation_fields"][0] == "x"
    with np.load(out) as z:
        assert set(z.files) == {"observations", "actions", "terminals", "metadata_json"}
        assert json.loads(str(z["metadata_json"]))["source"] == "bag"


def test_ogbench_npz(tmp_path: Path) -> None:
    rng = np.random.default_rng(1)
    obs, act = _trajectories(rng, [4, 4, 3])
    path = tmp_path / "pointmaze-large-navigate-v0.npz"
    np.savez(
        path,
        observations=np.concatenate(obs).astype(np.float32),
        actions=np.concatenate(act).astype(np.float32),
        terminals=_terminals([4, 4, 3]),
        qpos=np.zeros((11, 2), np.float32),
    )
    d = ds.load(path)
    assert d.metadata["format"] == "ogbench" and d.metadata["env"] == "pointmaze-large"
    assert ds.trajectory_bounds(d.terminals)[1].tolist() == [3, 7, 10]
    np.testing.assert_array_equal(d.observations, np.concatenate(obs).astype(np.float32))


def test_d4rl_hdf5_splits_on_timeouts_and_discontinuities(tmp_path: Path) -> None:
    rng = np.random.default_rng(2)
    obs = rng.normal(size=(10, 4))
    nxt = np.concatenate([obs[1:], rng.normal(size=(1, 4))])
    nxt[5] += 10.0  # row 5's successor is not row 6: a trajectory boundary D4RL did not flag
    timeouts = np.zeros(10, bool)
    timeouts[2] = True
    path = tmp_path / "maze2d-medium-v1.hdf5"
    with h5py.File(path, "w") as f:
        f["observations"] = obs
        f["actions"] = rng.uniform(-1, 1, size=(10, 2))
        f["terminals"] = np.zeros(10, bool)
        f["timeouts"] = timeouts
        f["next_observations"] = nxt
        f["rewards"] = np.zeros(10)
    d = ds.load(path)
    assert d.metadata["format"] == "d4rl"
    assert ds.trajectory_bounds(d.terminals)[1].tolist() == [2, 5, 9]
    np.testing.assert_array_equal(d.observations, obs.astype(np.float32))


def test_minari_directory_with_goal_dict_observations(tmp_path: Path) -> None:
    """AntMaze-style: `observation` lacks the xy that `achieved_goal` carries -> [xy, observation]."""
    rng = np.random.default_rng(3)
    root = tmp_path / "D4RL" / "antmaze" / "medium-play-v1"
    (root / "data").mkdir(parents=True)
    expect_obs, expect_act = [], []
    with h5py.File(root / "data" / "main_data.hdf5", "w") as f:
        f.attrs["dataset_id"] = "D4RL/antmaze/medium-play-v1"
        for e, t in enumerate([6, 3]):
            g = f.create_group(f"episode_{e}")
            ag = rng.normal(size=(t + 1, 2))
            ob = rng.normal(size=(t + 1, 27))
            g.create_group("observations")
            g["observations/observation"] = ob
            g["observations/achieved_goal"] = ag
            g["observations/desired_goal"] = rng.normal(size=(t + 1, 2))
            g["actions"] = rng.uniform(-1, 1, size=(t, 8))
            g["terminations"] = np.zeros(t, bool)
            g["truncations"] = np.zeros(t, bool)
            expect_obs.append(np.concatenate([ag, ob], axis=1)[:t])
            expect_act.append(np.asarray(g["actions"]))
    d = ds.load(root)
    assert d.metadata["format"] == "minari" and d.metadata["env"] == "antmaze-medium"
    assert d.obs_dim == 29 and d.act_dim == 8
    np.testing.assert_array_equal(d.observations, np.concatenate(expect_obs).astype(np.float32))
    np.testing.assert_array_equal(d.actions, np.concatenate(expect_act).astype(np.float32))
    assert ds.trajectory_bounds(d.terminals)[1].tolist() == [5, 8]


def test_bad_datasets_name_file_and_field(tmp_path: Path) -> None:
    bad = tmp_path / "nan.npz"
    obs = np.zeros((5, 4), np.float32)
    obs[3, 1] = np.nan
    np.savez(bad, observations=obs, actions=np.zeros((5, 2)), terminals=np.zeros(5))
    with pytest.raises(ValueError, match=r"nan\.npz: observations has NaN/Inf, first at row 3"):
        ds.load(bad)
    short = tmp_path / "short.npz"
    np.savez(short, observations=np.zeros((5, 4)), actions=np.zeros((4, 2)), terminals=np.zeros(5))
    with pytest.raises(ValueError, match=r"short\.npz: actions"):
        ds.load(short)
    nokeys = tmp_path / "other.npz"
    np.savez(nokeys, x=np.zeros(3))
    with pytest.raises(ValueError, match="missing keys"):
        ds.load(nokeys)
    garbage = tmp_path / "garbage.npz"
    garbage.write_bytes(b"not a zip file")
    with pytest.raises(ValueError, match="garbage.npz"):
        ds.load(garbage)
    with pytest.raises(FileNotFoundError):
        ds.load(tmp_path / "absent.npz")
    with pytest.raises(ValueError, match="not a Minari dataset"):
        ds.load(tmp_path)
