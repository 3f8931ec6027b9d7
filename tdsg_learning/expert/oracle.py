"""The AntMaze data collector's controller: BFS waypoints driving the locomotion expert, plus noise.

The point mass's `envs.oracle.WaypointOracle` steers a PD law toward the next BFS cell; a legged
body cannot be steered that way, so here the expert walks toward that cell's centre (the goal
itself once in the goal cell, the same waypoint rule) and Gaussian noise is added to its torques,
as OGBench made its AntMaze datasets (noisy expert actions, std 0.2). Same interface as
WaypointOracle (`action`, `clean_action`, `rng`, `noise`), so `tdsg collect` drives either.
"""

from __future__ import annotations

import numpy as np

from tdsg_learning.expert.arena import ArenaConfig, is_healthy
from tdsg_learning.expert.evaluate import bfs_waypoint
from tdsg_learning.expert.model import Expert

DEFAULT_NOISE = 0.2  # std of the torque noise (OGBench's AntMaze datasets)

Cell = tuple[int, int]


class ExpertOracle:
    """Noisy expert torques toward the next BFS cell on the way to `env.goal_xy`."""

    def __init__(self, env, expert: Expert, noise: float = DEFAULT_NOISE,
                 rng: np.random.Generator | None = None) -> None:  # fmt: skip
        expert.check_body(env.name)
        if noise < 0 or not np.isfinite(noise):
            raise ValueError(f"noise must be a finite value >= 0, got {noise}")
        self.env = env
        self.expert = expert
        self.noise = float(noise)
        self.rng = rng if rng is not None else np.random.default_rng()
        self._tables: dict[Cell, dict[Cell, np.ndarray]] = {}  # goal cell -> cell -> waypoint
        self._fall_rule = ArenaConfig()  # today's rule, whatever the expert was trained with

    def waypoint(self, xy: np.ndarray) -> np.ndarray:
        """The point the expert walks toward from world position `xy` (cached per goal and cell)."""
        maze = self.env.maze
        goal_xy = self.env.goal_xy
        goal_cell = maze.xy_to_cell(goal_xy[0], goal_xy[1])
        cell = maze.xy_to_cell(xy[0], xy[1])
        if cell == goal_cell:
            return np.asarray(goal_xy, dtype=np.float64)
        table = self._tables.setdefault(goal_cell, {})
        w = table.get(cell)
        if w is None:
            w = bfs_waypoint(maze, np.asarray(xy, dtype=np.float64), goal_xy)
            if maze.is_free(cell):  # a wall cell's answer depends on where in it the torso is
                table[cell] = w
        return w

    def fallen(self, obs: np.ndarray) -> bool:
        """The ant has fallen by the training arena's rule (height out of range or rolled over)."""
        return not is_healthy(np.asarray(obs[:15], dtype=np.float64), self._fall_rule)

    def clean_action(self, obs: np.ndarray) -> np.ndarray:
        """The expert's torques toward the waypoint, without noise."""
        return self.expert.act_toward(obs, self.waypoint(obs[:2]))

    def action(self, obs: np.ndarray) -> np.ndarray:
        """Expert torques plus N(0, noise²) per joint, clipped to [-1, 1]."""
        a = self.clean_action(obs)
        if self.noise > 0:
            a = a + self.rng.normal(0.0, self.noise, size=a.shape)
        return np.clip(a, -1.0, 1.0)
