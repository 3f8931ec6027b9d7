"""Maze geometry against gymnasium-robotics' own conversions and an independent all-pairs reference."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from tdsg_learning.envs import maze as mz
from tdsg_learning.envs import tasks


def _all_pairs(geom: mz.MazeGeometry) -> dict:
    """Floyd-Warshall over free cells: independent of the BFS under test."""
    cells = geom.free_cells()
    idx = {c: i for i, c in enumerate(cells)}
    n = len(cells)
    d = np.full((n, n), np.inf)
    np.fill_diagonal(d, 0)
    for c in cells:
        for dr, dc in ((1, 0), (-1, 0), (0, 1), (0, -1)):
            nb = (c[0] + dr, c[1] + dc)
            if nb in idx:
                d[idx[c], idx[nb]] = 1
    for k in range(n):
        d = np.minimum(d, d[:, [k]] + d[[k], :])
    return {(a, b): d[idx[a], idx[b]] for a in cells for b in cells}


@pytest.mark.parametrize("name,scale", [("umaze", 1.0), ("medium", 1.0), ("large", 4.0), ("giant", 1.0)])
def test_cell_xy_round_trip_matches_gymnasium_robotics(name: str, scale: float) -> None:
    from gymnasium_robotics.envs.maze.maze_v4 import Maze

    geom = mz.geometry(name, scale=scale)
    ref = Maze(mz.MAPS[name], scale, 0.5)
    rng = np.random.default_rng(0)
    for r, c in itertools.product(range(geom.rows), range(geom.cols)):
        xy = geom.cell_to_xy(r, c)
        np.testing.assert_allclose(xy, ref.cell_rowcol_to_xy(np.array([r, c])), atol=1e-12)
        assert geom.xy_to_cell(*xy) == (r, c)
        # Any point strictly inside the cell maps back to it.
        off = rng.uniform(-0.49, 0.49, size=2) * scale
        assert geom.xy_to_cell(xy[0] + off[0], xy[1] + off[1]) == (r, c)
        assert tuple(ref.cell_xy_to_rowcol(np.array(xy) + off)) == (r, c)


def test_free_cells_and_known_layouts() -> None:
    medium = mz.geometry("medium")
    assert len(medium.free_cells()) == 26
    assert (1, 1) in medium.free_cells() and (1, 3) not in medium.free_cells()
    giant = mz.geometry("giant")
    assert (giant.rows, giant.cols) == (12, 16)
    assert sum(v == 0 for row in mz.GIANT for v in row) == len(giant.free_cells())
    # Medium/large are gymnasium-robotics' own layouts cell for cell.
    from gymnasium_robotics.envs.maze import maps

    assert mz.MEDIUM == maps.MEDIUM_MAZE and mz.LARGE == maps.LARGE_MAZE and mz.UMAZE == maps.U_MAZE


@pytest.mark.parametrize("name", ["medium", "large", "giant"])
def test_bfs_matches_all_pairs_reference(name: str) -> None:
    geom = mz.geometry(name)
    ref = _all_pairs(geom)
    for goal in geom.free_cells():
        dist = geom.bfs_distances(goal)
        for start in geom.free_cells():
            assert dist[start] == ref[(start, goal)]
        assert (dist[~geom.free_mask] == -1).all()


def test_shortest_path_is_valid_and_shortest() -> None:
    geom = mz.geometry("large")
    ref = _all_pairs(geom)
    for t in tasks.suite("pointmaze-large"):
        path = geom.shortest_path(t.start_cell, t.goal_cell)
        assert path[0] == t.start_cell and path[-1] == t.goal_cell
        assert len(path) - 1 == ref[(t.start_cell, t.goal_cell)]
        for a, b in zip(path, path[1:], strict=False):
            assert abs(a[0] - b[0]) + abs(a[1] - b[1]) == 1 and geom.is_free(b)


def test_bad_cells_are_rejected_with_the_cell_named() -> None:
    geom = mz.geometry("medium")
    with pytest.raises(ValueError, match=r"\(0, 0\)"):
        geom.bfs_distances((0, 0))
    with pytest.raises(ValueError, match="start cell"):
        geom.shortest_path((1, 3), (1, 1))
    with pytest.raises(ValueError, match="unknown maze"):
        mz.geometry("huge")


def test_task_suites() -> None:
    for env_name in ("pointmaze-medium", "pointmaze-large", "pointmaze-giant", "antmaze-large"):
        suite = tasks.suite(env_name)
        geom = mz.geometry(env_name.split("-")[1])
        assert [t.task_id for t in suite] == [1, 2, 3, 4, 5]
        for t in suite:
            assert geom.is_free(t.start_cell) and geom.is_free(t.goal_cell)
    assert tasks.suite("pointmaze-medium")[0] == tasks.Task(1, (1, 1), (6, 6))
    assert tasks.max_steps("pointmaze-giant") == 2000 and tasks.max_steps("pointmaze-large") == 1000
    pairs = tasks.random_pairs("pointmaze-medium", n=40, seed=3, min_bfs=6)
    assert pairs == tasks.random_pairs("pointmaze-medium", n=40, seed=3, min_bfs=6)
    geom = mz.geometry("medium")
    assert all(geom.bfs_distances(p.goal_cell)[p.start_cell] >= 6 for p in pairs)
    assert len({(p.start_cell, p.goal_cell) for p in pairs}) > 10


def test_nearest_free_cell_by_brute_force() -> None:
    m = mz.geometry("medium")
    rng = np.random.default_rng(0)
    goal = m.free_cells()[0]
    dist = m.bfs_distances(goal)
    for xy in rng.uniform(-4.0, 4.0, size=(50, 2)):
        ref = min(m.free_cells(), key=lambda c: float(np.sum((np.array(m.cell_to_xy(*c)) - xy) ** 2)))
        assert m.nearest_free_cell(xy) == ref
        assert m.nearest_free_cell(xy, dist) == ref  # medium is connected: every free cell counts
    # Only cells with a known distance are candidates.
    blocked = dist.copy()
    blocked[goal] = -1
    assert m.nearest_free_cell(np.array(m.cell_to_xy(*goal)), blocked) != goal
