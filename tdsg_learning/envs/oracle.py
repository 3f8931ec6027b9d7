"""The BFS + PD waypoint oracle that generates the maze datasets (DESIGN §4).

Each step: BFS (over free cells, from the goal cell) picks the neighbouring
cell one step closer to the goal; its centre is the waypoint w (the goal
itself once in the goal cell). PD: a = 10·(w − xy) − 1·v, plus Gaussian noise
of standard deviation `noise`, clipped to [-1, 1].

The PD law drives a point mass; a legged body would need a learned walking
controller, so the oracle refuses AntMaze envs rather than produce garbage.
"""

from __future__ import annotations

import numpy as np

from tdsg_learning.envs import MazeEnv
from tdsg_learning.envs.maze import Cell

KP = 10.0  # position gain of the PD law
KD = 1.0  # velocity gain of the PD law


class WaypointOracle:
    """Noisy PD controller toward the next BFS cell on the way to `env.goal_xy`."""

    def __init__(self, env: MazeEnv, noise: float = 0.5, rng: np.random.Generator | None = None) -> None:
        if env.body != "point":
            raise ValueError(
                f"WaypointOracle drives the point mass only; {env.name} has a legged body "
                "(collect AntMaze data with a walking controller instead)"
            )
        if noise < 0 or not np.isfinite(noise):
            raise ValueError(f"noise must be a finite value >= 0, got {noise}")
        self.env = env
        self.noise = float(noise)
        self.rng = rng if rng is not None else np.random.default_rng()
        self._tables: dict[Cell, dict[Cell, tuple[float, float]]] = {}  # goal cell -> cell -> waypoint

    def waypoint(self, xy: np.ndarray) -> np.ndarray:
        """The point the PD law steers toward from world position `xy`."""
        maze = self.env.maze
        goal_xy = self.env.goal_xy
        goal_cell = maze.xy_to_cell(goal_xy[0], goal_xy[1])
        cell = maze.xy_to_cell(xy[0], xy[1])
        dist = maze.bfs_distances(goal_cell)
        if cell == goal_cell:
            return goal_xy
        if not maze.is_free(cell) or dist[cell] < 0:
            # Only reachable by numerical overshoot into a wall cell: head back to the nearest
            # free cell with a known distance.
            cell = maze.nearest_free_cell(xy, dist)
            if cell == goal_cell:
                return goal_xy
        best: Cell = min(
            (n for n in maze.neighbours(cell) if dist[n] >= 0), key=lambda n: dist[n], default=cell
        )
        return np.array(maze.cell_to_xy(*best))

    def _fast_waypoint(self, x: float, y: float) -> tuple[float, float]:
        """`waypoint` from a per-goal lookup table of next-cell centres (the collector's hot path)."""
        maze = self.env.maze
        gx, gy = self.env.goal_xy.tolist()
        goal_cell = maze.xy_to_cell(gx, gy)
        cell = maze.xy_to_cell(x, y)
        if cell == goal_cell:
            return gx, gy
        table = self._tables.get(goal_cell)
        if table is None:
            table = self._tables[goal_cell] = {}
        w = table.get(cell)
        if w is None:
            w = table[cell] = tuple(self.waypoint(np.array([x, y])).tolist())
        return w

    def clean_action(self, obs: np.ndarray) -> np.ndarray:
        """The PD action without noise, clipped to [-1, 1]."""
        return self._pd(obs, 0.0, 0.0)

    def _pd(self, obs: np.ndarray, n0: float, n1: float) -> np.ndarray:
        # Scalar float64 arithmetic: the same IEEE operations as the vector form, ~10x less overhead.
        x, y, vx, vy = obs[:4].tolist()
        wx, wy = self._fast_waypoint(x, y)
        a0 = KP * (wx - x) - KD * vx + n0
        a1 = KP * (wy - y) - KD * vy + n1
        return np.array([min(max(a0, -1.0), 1.0), min(max(a1, -1.0), 1.0)])

    def action(self, obs: np.ndarray) -> np.ndarray:
        """PD action plus N(0, noise²) per dimension, clipped to [-1, 1]."""
        if self.noise > 0:
            n0, n1 = self.rng.normal(0.0, self.noise, size=2).tolist()
            return self._pd(obs, n0, n1)
        return self._pd(obs, 0.0, 0.0)
