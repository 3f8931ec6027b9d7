"""Evaluation task suites: OGBench's 5 (start cell -> goal cell) tasks per maze.

Cells are (row, col) map indices, identical in OGBench and gymnasium-robotics
(see `tdsg_learning.envs.maze`). AntMaze uses the tasks of the maze of the same
name. OGBench has no U maze; its 5 tasks here are this project's own choice.

A maze from a map file (`pointmaze@PATH`) gets 5 far-apart tasks derived from its layout
alone (`derived_suite`, deterministic), a step limit from its BFS diameter, and random pairs
at least min(6, diameter // 2) cells apart by default; a distance asked for (`--min-bfs N`, the far
set's 15) is kept, and a map without such a pair is refused rather than given nearer pairs.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from tdsg_learning.envs.maze import Cell, MazeGeometry
from tdsg_learning.envs.registry import is_map_env, maze_geometry, parse_name

SUCCESS_RADIUS = 0.45  # gymnasium-robotics' success distance (world units)
# Evaluation task sets: the fixed suite, random pairs, and far random pairs (DESIGN §4).
TASK_SETS: tuple[str, ...] = ("suite", "random", "far")


class DefaultMinBfs(int):
    """The random set's default distance, told apart from the same number asked for explicitly.

    On a map the default random set adapts to the map (min(6, diameter // 2)); a distance asked for
    (`--min-bfs N`, the far set's 15) is never lowered: a map that has no such pair is refused.
    Callers pass `MIN_BFS[set]` through unchanged, so the marker travels with the value."""


# Default BFS cell distance a random / far pair has at least.
MIN_BFS: dict[str, int] = {"random": DefaultMinBfs(6), "far": 15}

_SUITES: dict[str, list[tuple[Cell, Cell]]] = {
    "umaze": [((1, 1), (3, 1)), ((3, 1), (1, 1)), ((1, 3), (3, 1)), ((1, 1), (3, 3)), ((3, 2), (1, 2))],
    "medium": [((1, 1), (6, 6)), ((6, 1), (1, 6)), ((5, 3), (4, 2)), ((6, 5), (6, 1)), ((2, 6), (1, 1))],
    "large": [((1, 1), (7, 10)), ((5, 4), (7, 1)), ((7, 4), (1, 10)), ((3, 8), (5, 4)), ((1, 1), (5, 4))],
    "giant": [((1, 1), (10, 14)), ((1, 14), (10, 1)), ((8, 14), (1, 1)), ((8, 3), (5, 12)), ((5, 9), (3, 8))],
}


@dataclass(frozen=True)
class Task:
    """One evaluation task."""

    task_id: int  # 1..5 for the suite; 1..n for random pairs
    start_cell: Cell  # (row, col) the episode starts in
    goal_cell: Cell  # (row, col) whose centre is the goal


def _maze_of(env_name: str) -> str:
    return parse_name(env_name)[1]


def derived_suite(maze: MazeGeometry) -> list[Task]:
    """5 far-apart tasks of a layout, deterministically: landmarks by farthest-point sampling over BFS
    distance (from one end of the maze's diameter), each task from a landmark to the free cell
    farthest from it (ties: row-major order), no (start, goal) pair twice.

    At most 11 BFS runs (one per landmark) and array argmaxes: linear in the free cells per BFS.
    It used to build one BFS per free cell and rank with list.index (a 50x50 map took 40 s)."""
    cells = maze.free_cells()  # row-major, so an array argmax's first maximum is the row-major tie
    rows, cols = (np.array(v, dtype=np.int64) for v in zip(*cells, strict=True))
    dist: dict[Cell, np.ndarray] = {}

    def from_cell(c: Cell) -> np.ndarray:
        if c not in dist:
            dist[c] = maze.bfs_distances(c)[rows, cols]
        return dist[c]

    def farthest(ds: list[np.ndarray]) -> Cell:
        return cells[int(np.argmax(np.minimum.reduce(ds)))]

    landmarks = [farthest([from_cell(cells[0])])]  # one end of a diameter
    nearest = from_cell(landmarks[0]).copy()  # each cell's BFS distance to its nearest landmark
    while len(landmarks) < min(len(cells), 10):
        nxt = farthest([nearest])
        if nxt in landmarks:
            break
        landmarks.append(nxt)
        np.minimum(nearest, from_cell(nxt), out=nearest)
    out: list[Task] = []
    for start in landmarks:
        # Landmarks are distinct, so no (start, goal) repeats; the start itself is at distance 0.
        d = from_cell(start)
        if d.max() <= 0:
            continue
        out.append(Task(len(out) + 1, start, cells[int(np.argmax(d))]))
        if len(out) == 5:
            break
    return out


def diameter(maze: MazeGeometry) -> int:
    """The longest shortest path between two free cells, in cell steps."""
    cells = maze.free_cells()
    a = max(cells, key=lambda c: int(maze.bfs_distances(cells[0])[c]))
    return int(maze.bfs_distances(a).max())


def suite(env_name: str) -> list[Task]:
    """The 5 tasks for the maze of `env_name` (ids 1..5): OGBench's, or a map's `derived_suite`."""
    if is_map_env(env_name):
        return derived_suite(maze_geometry(env_name))
    return [Task(i + 1, s, g) for i, (s, g) in enumerate(_SUITES[_maze_of(env_name)])]


def max_steps(env_name: str) -> int:
    """Evaluation step limit: 2000 on giant, 1000 elsewhere; a map: 1000 per 30 cells of diameter."""
    if is_map_env(env_name):
        return 1000 * max(1, -(-diameter(maze_geometry(env_name)) // 30))
    return 2000 if _maze_of(env_name) == "giant" else 1000


def max_bfs(env_name: str) -> int:
    """The largest BFS cell distance between two free cells (no far set exists beyond it)."""
    maze = maze_geometry(env_name)
    cells = maze.free_cells()
    rows, cols = (np.array(v) for v in zip(*cells, strict=True))
    return int(max(maze.bfs_distances(g)[rows, cols].max() for g in cells))


def has_pair(env_name: str, min_bfs: int) -> bool:
    """Is some free-cell pair at least `min_bfs` cell steps apart? Two BFS runs when it is clear.

    The double sweep (`diameter`) is a real pair's distance and at least half the true diameter, so
    only a maze whose every path is short (a few hundred cells at most) needs the exact answer."""
    return diameter(maze_geometry(env_name)) >= min_bfs or max_bfs(env_name) >= min_bfs


def task_sets_of(env_name: str) -> list[str]:
    """The task sets the env has: the far set only where some pair is MIN_BFS["far"] cells apart."""
    far = has_pair(env_name, MIN_BFS["far"])
    return [ts for ts in TASK_SETS if ts != "far" or far]


def random_pairs(env_name: str, n: int = 50, seed: int = 0, min_bfs: int = MIN_BFS["random"]) -> list[Task]:
    """`n` random (start, goal) free-cell pairs at least `min_bfs` cell steps apart (ids 1..n).

    On a map the default random distance (`DefaultMinBfs`) becomes min(6, diameter // 2); any other
    distance is kept, and a maze without such a pair raises ValueError naming its longest path."""
    maze = maze_geometry(env_name)
    if is_map_env(env_name) and isinstance(min_bfs, DefaultMinBfs):
        min_bfs = max(1, min(int(min_bfs), diameter(maze) // 2))
    min_bfs = int(min_bfs)
    cells = maze.free_cells()
    rng = np.random.default_rng(seed)
    far = [(s, g) for g in cells for s in cells if maze.bfs_distances(g)[s] >= min_bfs]
    if not far:
        raise ValueError(f"{env_name}: no free-cell pair is {min_bfs} or more cell steps apart "
                         f"(its longest shortest path is {max_bfs(env_name)} cells)")  # fmt: skip
    picks = rng.integers(0, len(far), size=n)
    return [Task(i + 1, far[k][0], far[k][1]) for i, k in enumerate(picks)]
