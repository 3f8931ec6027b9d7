"""Maze layouts and cell geometry for the gymnasium-robotics mazes.

A maze map is a list of rows, 1 = wall, 0 = free. Cell (row, col) indexes the
map; gymnasium-robotics puts row 0 at the top (largest y) and column 0 at the
left (smallest x), with the map centred on the origin. The same (row, col)
indices are used by OGBench's task lists, so tasks carry over unchanged (the
world is mirrored in y relative to OGBench's, which does not change the
connectivity or path lengths).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np

Cell = tuple[int, int]

# gymnasium-robotics' U_MAZE (OGBench has no U maze).
UMAZE = [
    [1, 1, 1, 1, 1],
    [1, 0, 0, 0, 1],
    [1, 1, 1, 0, 1],
    [1, 0, 0, 0, 1],
    [1, 1, 1, 1, 1],
]

# Cell-for-cell identical in gymnasium-robotics (MEDIUM_MAZE) and OGBench ("medium").
MEDIUM = [
    [1, 1, 1, 1, 1, 1, 1, 1],
    [1, 0, 0, 1, 1, 0, 0, 1],
    [1, 0, 0, 1, 0, 0, 0, 1],
    [1, 1, 0, 0, 0, 1, 1, 1],
    [1, 0, 0, 1, 0, 0, 0, 1],
    [1, 0, 1, 0, 0, 1, 0, 1],
    [1, 0, 0, 0, 1, 0, 0, 1],
    [1, 1, 1, 1, 1, 1, 1, 1],
]

# Cell-for-cell identical in gymnasium-robotics (LARGE_MAZE) and OGBench ("large").
LARGE = [
    [1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1],
    [1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 0, 1],
    [1, 0, 1, 1, 0, 1, 0, 1, 0, 1, 0, 1],
    [1, 0, 0, 0, 0, 0, 0, 1, 0, 0, 0, 1],
    [1, 0, 1, 1, 1, 1, 0, 1, 1, 1, 0, 1],
    [1, 0, 0, 1, 0, 1, 0, 0, 0, 0, 0, 1],
    [1, 1, 0, 1, 0, 1, 0, 1, 0, 1, 1, 1],
    [1, 0, 0, 1, 0, 0, 0, 1, 0, 0, 0, 1],
    [1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1],
]

# OGBench's "giant" layout (gymnasium-robotics has none); 12 rows x 16 columns.
GIANT = [
    [1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1],
    [1, 0, 1, 0, 0, 0, 0, 0, 0, 1, 1, 0, 0, 0, 0, 1],
    [1, 0, 1, 0, 1, 1, 0, 1, 0, 1, 0, 0, 1, 1, 0, 1],
    [1, 0, 0, 0, 1, 0, 0, 1, 0, 0, 0, 1, 0, 0, 0, 1],
    [1, 0, 1, 1, 1, 0, 1, 1, 1, 1, 1, 1, 0, 1, 0, 1],
    [1, 0, 0, 0, 1, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0, 1],
    [1, 1, 1, 0, 1, 0, 1, 0, 0, 1, 0, 1, 0, 1, 1, 1],
    [1, 0, 0, 0, 1, 0, 0, 1, 0, 0, 0, 1, 0, 0, 0, 1],
    [1, 0, 1, 0, 1, 0, 1, 1, 1, 1, 1, 1, 0, 1, 0, 1],
    [1, 0, 1, 1, 1, 0, 0, 0, 1, 0, 0, 0, 1, 1, 0, 1],
    [1, 0, 0, 0, 0, 0, 1, 0, 0, 0, 1, 0, 0, 0, 0, 1],
    [1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1],
]

MAPS: dict[str, list[list[int]]] = {"umaze": UMAZE, "medium": MEDIUM, "large": LARGE, "giant": GIANT}

# 4-neighbourhood: the point and the ant move between edge-adjacent cells only.
_STEPS: tuple[Cell, ...] = ((-1, 0), (1, 0), (0, -1), (0, 1))


@dataclass
class MazeGeometry:
    """Cell <-> world geometry and shortest paths of one maze, as gymnasium-robotics lays it out."""

    maze_map: list[list[int]]  # rows of 0 (free) / 1 (wall); anything other than 1 counts as free
    scale: float = 1.0  # world metres per cell: 1 for PointMaze, 4 for AntMaze
    # Map-frame (x, y) of the maze's lower-left corner, as a ROS map's `origin`; None: the maze is
    # centred on the map frame's origin like the sim world (map -> odom is then the identity).
    origin: tuple[float, float] | None = None
    _free: np.ndarray = field(init=False, repr=False)  # bool [rows, cols], True where free
    _bfs_cache: dict[Cell, np.ndarray] = field(init=False, repr=False, default_factory=dict)

    def __post_init__(self) -> None:
        rows = len(self.maze_map)
        if rows == 0 or any(len(r) != len(self.maze_map[0]) for r in self.maze_map):
            raise ValueError("maze_map must be a non-empty list of equal-length rows")
        self._free = np.array([[v != 1 for v in row] for row in self.maze_map], dtype=bool)

    @property
    def rows(self) -> int:
        return self._free.shape[0]

    @property
    def cols(self) -> int:
        return self._free.shape[1]

    @property
    def free_mask(self) -> np.ndarray:
        """bool [rows, cols], True on free cells (a copy)."""
        return self._free.copy()

    @property
    def odom_in_map(self) -> tuple[float, float]:
        """The map -> odom translation: where the sim world's origin (the maze centre) is in `map`."""
        if self.origin is None:
            return 0.0, 0.0
        return (
            float(self.origin[0] + self.cols * self.scale / 2),
            float(self.origin[1] + self.rows * self.scale / 2),
        )

    @property
    def map_origin(self) -> tuple[float, float]:
        """Map-frame (x, y) of the lower-left corner (what an OccupancyGrid's `info.origin` holds)."""
        ox, oy = self.odom_in_map
        return ox - self.cols * self.scale / 2, oy - self.rows * self.scale / 2

    def _x_centre(self) -> float:
        return self.cols / 2 * self.scale

    def _y_centre(self) -> float:
        return self.rows / 2 * self.scale

    def cell_to_xy(self, row: int, col: int) -> tuple[float, float]:
        """World (x, y) of the centre of cell (row, col)."""
        x = (col + 0.5) * self.scale - self._x_centre()
        y = self._y_centre() - (row + 0.5) * self.scale
        return float(x), float(y)

    def xy_to_cell(self, x: float, y: float) -> Cell:
        """The cell containing world point (x, y) (may be a wall or outside the map)."""
        row = math.floor((self._y_centre() - y) / self.scale)
        col = math.floor((x + self._x_centre()) / self.scale)
        return int(row), int(col)

    def in_bounds(self, cell: Cell) -> bool:
        return 0 <= cell[0] < self.rows and 0 <= cell[1] < self.cols

    def is_free(self, cell: Cell) -> bool:
        return self.in_bounds(cell) and bool(self._free[cell[0], cell[1]])

    def free_cells(self) -> list[Cell]:
        """All free cells in row-major order."""
        return [(int(r), int(c)) for r, c in zip(*np.nonzero(self._free), strict=True)]

    def neighbours(self, cell: Cell) -> list[Cell]:
        """Free cells edge-adjacent to `cell`."""
        out = []
        for dr, dc in _STEPS:
            nxt = (cell[0] + dr, cell[1] + dc)
            if self.is_free(nxt):
                out.append(nxt)
        return out

    def nearest_free_cell(self, xy: np.ndarray, dist: np.ndarray | None = None) -> Cell:
        """The free cell whose centre is nearest to `xy` (only cells with `dist >= 0` when given).

        For a body that numerical overshoot has put inside a wall cell.
        """
        cells = [c for c in self.free_cells() if dist is None or dist[c] >= 0]
        centres = np.array([self.cell_to_xy(*c) for c in cells])
        return cells[int(np.argmin(np.sum((centres - np.asarray(xy)[:2]) ** 2, axis=1)))]

    def _check_free(self, cell: Cell, what: str) -> Cell:
        cell = (int(cell[0]), int(cell[1]))
        if not self.is_free(cell):
            raise ValueError(f"{what} {cell} is not a free cell of this {self.rows}x{self.cols} maze")
        return cell

    def bfs_distances(self, goal_cell: Cell) -> np.ndarray:
        """int [rows, cols]: cell steps from every cell to `goal_cell`; -1 on walls and unreachable cells.

        Cached per goal: the oracle asks for the same goal thousands of times.
        """
        goal = self._check_free(goal_cell, "goal cell")
        cached = self._bfs_cache.get(goal)
        if cached is not None:
            return cached
        dist = np.full(self._free.shape, -1, dtype=np.int64)
        dist[goal] = 0
        queue = deque([goal])
        while queue:
            cur = queue.popleft()
            for nxt in self.neighbours(cur):
                if dist[nxt] < 0:
                    dist[nxt] = dist[cur] + 1
                    queue.append(nxt)
        dist.setflags(write=False)
        self._bfs_cache[goal] = dist
        return dist

    def shortest_path(self, start_cell: Cell, goal_cell: Cell) -> list[Cell]:
        """Cells from start to goal inclusive along a shortest 4-connected path.

        Ties are broken in the fixed order up, down, left, right, so the path is deterministic.
        """
        start = self._check_free(start_cell, "start cell")
        dist = self.bfs_distances(goal_cell)
        if dist[start] < 0:
            raise ValueError(f"goal cell {tuple(goal_cell)} is unreachable from start cell {start}")
        path = [start]
        cur = start
        while dist[cur] > 0:
            cur = next(n for n in self.neighbours(cur) if dist[n] == dist[cur] - 1)
            path.append(cur)
        return path

    def next_cell(self, cell: Cell, goal_cell: Cell) -> Cell:
        """The cell one step closer to `goal_cell` (the goal itself when already there)."""
        path = self.shortest_path(cell, goal_cell)
        return path[1] if len(path) > 1 else path[0]


def geometry(maze_name: str, scale: float = 1.0) -> MazeGeometry:
    """The geometry of one of `MAPS` ('umaze', 'medium', 'large', 'giant')."""
    if maze_name not in MAPS:
        raise ValueError(f"unknown maze {maze_name!r}; expected one of {sorted(MAPS)}")
    return MazeGeometry([list(r) for r in MAPS[maze_name]], scale=scale)
