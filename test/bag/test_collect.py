"""The collector: round trip bag -> dataset against the rollout, determinism, stitch goals, killed runs."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from tdsg_learning.data import dataset as ds
from tdsg_learning.envs.maze import geometry
from tdsg_ros.bag.collect import CollectConfig, collect
from tdsg_ros.bag.convert import convert


def _collect_with_record(cfg: CollectConfig, out: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    obs, act, traj = [], [], []

    def on_step(e: int, o: np.ndarray, a: np.ndarray) -> None:
        obs.append(o.copy())
        act.append(a.copy())
        traj.append(e)

    collect(cfg, out, on_step=on_step)
    return np.array(obs), np.array(act), np.array(traj)


def test_round_trip_bag_to_dataset_equals_rollout(tmp_path: Path) -> None:
    cfg = CollectConfig(env="pointmaze-medium", kind="navigate", steps=520, episode_steps=200, seed=7)
    obs, act, traj = _collect_with_record(cfg, tmp_path / "bag")
    assert obs.dtype == np.float64 and obs.shape == (520, 4)
    report = convert(tmp_path / "bag", tmp_path / "d.npz")
    assert report.rows == 520 and report.trajectories == 3 and not report.dropped
    d = ds.load(tmp_path / "d.npz")
    # Bit-exact against the float64 rollout cast to float32.
    np.testing.assert_array_equal(d.observations, obs.astype(np.float32))
    np.testing.assert_array_equal(d.actions, act.astype(np.float32))
    assert np.flatnonzero(d.terminals).tolist() == [199, 399, 519]
    assert d.metadata["env"] == "pointmaze-medium"
    assert d.metadata["observation_fields"] == ["x", "y", "vx", "vy"]
    assert d.metadata["collector"]["seed"] == 7 and d.metadata["collector"]["noise"] == 0.5
    assert d.metadata["source"] == str(tmp_path / "bag")
    # Each trajectory's observations are consecutive env steps (no row lost or duplicated):
    # position advances by the velocity of the next observation times dt (Euler integration).
    start = 0
    for end in (199, 399, 519):
        seg = obs[start : end + 1]
        np.testing.assert_allclose(seg[1:, :2] - seg[:-1, :2], 0.01 * seg[1:, 2:], atol=1e-9)
        start = end + 1

    # The same rollout rebuilt from /odom (pose + twist) with the shipped example map.
    from tdsg_ros.bag.convert import load_map

    odom_map = load_map(Path(__file__).resolve().parents[2] / "config" / "bag_map_odom.yaml")
    convert(tmp_path / "bag", tmp_path / "odom.npz", odom_map)
    d2 = ds.load(tmp_path / "odom.npz")
    np.testing.assert_array_equal(d2.observations, d.observations)
    np.testing.assert_array_equal(d2.terminals, d.terminals)


def test_same_seed_same_bag_bytes(tmp_path: Path) -> None:
    cfg = CollectConfig(env="pointmaze-large", steps=300, episode_steps=101, seed=3)
    # Same bag name in different folders: the name is part of the embedded metadata.
    collect(cfg, tmp_path / "a" / "bag")
    collect(cfg, tmp_path / "b" / "bag")
    collect(
        CollectConfig(env="pointmaze-large", steps=300, episode_steps=101, seed=4), tmp_path / "c" / "bag"
    )
    a, b, c = ((tmp_path / n / "bag" / "bag.mcap").read_bytes() for n in "abc")
    assert a == b and a != c
    assert (tmp_path / "a/bag/metadata.yaml").read_text() == (tmp_path / "b/bag/metadata.yaml").read_text()


def test_stitch_goals_are_four_cells_away(tmp_path: Path) -> None:
    from rosbags.highlevel import AnyReader

    cfg = CollectConfig(env="pointmaze-large", kind="stitch", steps=2010, seed=1)
    assert cfg.resolved().episode_steps == 201
    obs, _, traj = _collect_with_record(cfg, tmp_path / "bag")
    maze = geometry("large")
    first_goal = {}
    with AnyReader([tmp_path / "bag"]) as reader:
        conns = [c for c in reader.connections if c.topic in ("/goal_pose", "/tdsg/episode")]
        episode = -1
        for conn, _t, raw in reader.messages(connections=conns):
            msg = reader.deserialize(raw, conn.msgtype)
            if conn.topic == "/tdsg/episode":
                episode = msg.data
            elif episode not in first_goal:
                first_goal[episode] = maze.xy_to_cell(msg.pose.position.x, msg.pose.position.y)
    assert sorted(first_goal) == list(range(10))
    for e, goal in first_goal.items():
        start = maze.xy_to_cell(*obs[traj == e][0][:2])
        assert maze.bfs_distances(goal)[start] == 4


def test_defaults_follow_ogbench_shapes() -> None:
    nav = CollectConfig(kind="navigate").resolved()
    assert (nav.steps, nav.episode_steps, nav.noise) == (1000 * 1001, 1001, 0.5)
    st = CollectConfig(kind="stitch").resolved()
    assert (st.steps, st.episode_steps) == (5000 * 201, 201)
    with pytest.raises(ValueError, match="--kind"):
        CollectConfig(kind="explore").resolved()
    with pytest.raises(ValueError, match="--noise"):
        CollectConfig(noise=float("nan")).resolved()


def _start_collector(out: Path, steps: int) -> subprocess.Popen:
    cmd = [
        sys.executable,
        "-m",
        "tdsg_ros.cli",
        "collect",
        "--env",
        "pointmaze-medium",
        "--steps",
        str(steps),
        "--episode-steps",
        "500",
        "--seed",
        "11",
        "--out",
        str(out),
        "--no-progress",
    ]
    return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=dict(os.environ))


def _wait_for_bytes(proc: subprocess.Popen, path: Path, size: int, timeout: float = 60.0) -> None:
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        if path.exists() and path.stat().st_size > size:
            return
        if proc.poll() is not None:
            raise AssertionError(f"collector exited early: {proc.stderr.read().decode()[-2000:]}")
        time.sleep(0.02)
    raise AssertionError("collector wrote too little in time")


def test_killed_collector_leaves_a_bag_readable_to_the_last_chunk(tmp_path: Path) -> None:
    bag = tmp_path / "killed"
    proc = _start_collector(bag, 200_000)
    try:
        _wait_for_bytes(proc, bag / "killed.mcap", 250_000)  # a few zstd chunks are on disk
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    assert not (bag / "metadata.yaml").exists()  # never finalized
    from tdsg_ros.bag.info import info

    summary = info(bag)
    assert not summary.complete and not summary.has_metadata and summary.chunks >= 2
    assert "TRUNCATED" in "\n".join(summary.lines())
    report = convert(bag, tmp_path / "k.npz")
    assert report.truncated and report.rows > 1000
    counts = {t.name: t.count for t in summary.topics}
    # Every step whose command reached a complete chunk (a 1-step tail trajectory is dropped).
    assert report.rows + report.dropped.get("in trajectories shorter than 2", 0) == counts["/tdsg/command"]
    part = ds.load(tmp_path / "k.npz")
    # The same seed run to completion: the killed bag's rows are exactly its prefix.
    full_steps = report.rows + 600
    collect(
        CollectConfig(env="pointmaze-medium", steps=full_steps, episode_steps=500, seed=11), tmp_path / "full"
    )
    convert(tmp_path / "full", tmp_path / "f.npz")
    full = ds.load(tmp_path / "f.npz")
    n = part.observations.shape[0]
    np.testing.assert_array_equal(part.observations, full.observations[:n])
    np.testing.assert_array_equal(part.actions, full.actions[:n])
    np.testing.assert_array_equal(part.terminals[:-1], full.terminals[: n - 1])
    # A bag without metadata.yaml or footer is refused in strict mode, with the byte offset.
    from tdsg_ros.bag.convert import ConvertError

    with pytest.raises(ConvertError, match=r"truncated at byte \d+"):
        convert(bag, tmp_path / "strict.npz", strict=True)
    assert not (tmp_path / "strict.npz").exists()


def test_sigterm_finalizes_the_bag(tmp_path: Path) -> None:
    bag = tmp_path / "term"
    proc = _start_collector(bag, 200_000)
    _wait_for_bytes(proc, bag / "term.mcap", 100_000)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err.decode()[-2000:]
    assert (bag / "metadata.yaml").exists()
    report = convert(bag, tmp_path / "t.npz")
    assert not report.truncated and report.rows > 0


def test_antmaze_needs_an_expert(tmp_path: Path) -> None:
    """The PD oracle drives only the point mass: the ant needs a walking expert (test_collect_ant.py)."""
    with pytest.raises(ValueError, match="needs --expert"):
        collect(CollectConfig(env="antmaze-medium", steps=10), tmp_path / "ant")
    assert not (tmp_path / "ant").exists()
