"""The AntMaze data collector's controller: BFS waypoints driving the locomotion expert, plus noise.

The point mass's `envs.oracle.WaypointOracle` steers a PD law toward the next BFS cell; a legged
body cannot be steered that way, so here the expert walks toward that cell's centre (the goal
itself once in the goal cell, the same waypoint rule) and Gaussian noise is added to its torques,
as OGBench made its AntMaze datasets (noisy expert actions, std 0.2 on its gear-30 motors; the
noise here is stated in those units, see REFERENCE_GEAR). Same interface as
WaypointOracle (`action`, `clean_action`, `rng`, `noise`), so `tdsg collect` drives either.
"""

from __future__ import annotations

import numpy as np

from tdsg_learning.expert.arena import is_healthy, maze_fall_rule
from tdsg_learning.expert.model import Expert

# Collection noise is stated relative to the actuators of OGBench's ant (ogbench/locomaze/assets/ant.xml,
# motor gear 30, ctrl range ±1): `noise` = std of the torque noise as a fraction of that ant's torque
# range, so noise 0.2 is OGBench's N(0, 0.2²) on its actions, i.e. σ = 6 N·m. Gymnasium's Ant has gear
# 150: the same 6 N·m is σ = 0.04 on its actions. Taking OGBench's 0.2 literally on gear 150 (what
# datasets before this change did, σ = 30 N·m) is 5× OGBench's torque noise: ~1.9 falls per 1000 steps.
REFERENCE_GEAR = 30.0
DEFAULT_NOISE = 0.2  # OGBench's AntMaze datasets
NOISE_UNIT = "fraction of OGBench's ant torque range (gear 30)"  # recorded with every dataset


def action_noise_std(noise: float, gear: float) -> float:
    """The std in action units of torque noise `noise` (REFERENCE_GEAR units) on motors with `gear`.

    ValueError unless 0 <= noise and the std stays within the action range (≤ 1)."""
    if not (np.isfinite(noise) and noise >= 0):
        raise ValueError(f"--noise must be a finite value >= 0, got {noise}")
    std = noise * REFERENCE_GEAR / gear
    if std > 1.0:
        raise ValueError(
            f"--noise {noise}: σ = {noise * REFERENCE_GEAR:g} N·m exceeds this body's whole torque range "
            f"(gear {gear:g}); at most {gear / REFERENCE_GEAR:g}"
        )
    return std

Cell = tuple[int, int]


def bfs_waypoint(maze, xy: np.ndarray, goal_xy: np.ndarray) -> np.ndarray:
    """The next BFS cell's centre on the way to `goal_xy` (the goal itself in the goal cell)."""
    goal_cell = maze.xy_to_cell(goal_xy[0], goal_xy[1])
    dist = maze.bfs_distances(goal_cell)
    cell = maze.xy_to_cell(xy[0], xy[1])
    if not maze.is_free(cell) or dist[cell] < 0:
        cell = maze.nearest_free_cell(xy, dist)  # pushed into a wall cell's square: back out
    if cell == goal_cell:
        return np.asarray(goal_xy, dtype=np.float64)
    nxt = min((n for n in maze.neighbours(cell) if dist[n] >= 0), key=lambda n: dist[n], default=cell)
    return np.array(maze.cell_to_xy(*nxt))


class ExpertOracle:
    """Noisy expert torques toward the next BFS cell on the way to `env.goal_xy`."""

    def __init__(self, env, expert: Expert, noise: float = DEFAULT_NOISE,
                 rng: np.random.Generator | None = None) -> None:  # fmt: skip
        expert.check_body(env.name)
        self.env = env
        self.expert = expert
        self.noise = float(noise)  # in REFERENCE_GEAR units (module comment)
        self.action_std = action_noise_std(self.noise, env.actuator_gear)
        self.rng = rng if rng is not None else np.random.default_rng()
        self._tables: dict[Cell, dict[Cell, np.ndarray]] = {}  # goal cell -> cell -> waypoint
        self._fall_rule = maze_fall_rule()  # today's rule, whatever the expert was trained with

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
        """The ant has fallen (`arena.maze_fall_rule`: torso too low or rolled past horizontal)."""
        return not is_healthy(np.asarray(obs[:15], dtype=np.float64), self._fall_rule)

    def clean_action(self, obs: np.ndarray) -> np.ndarray:
        """The expert's torques toward the waypoint, without noise."""
        return self.expert.act_toward(obs, self.waypoint(obs[:2]))

    def action(self, obs: np.ndarray) -> np.ndarray:
        """Expert torques plus N(0, action_std²) per joint, clipped to [-1, 1]."""
        a = self.clean_action(obs)
        if self.action_std > 0:
            a = a + self.rng.normal(0.0, self.action_std, size=a.shape)
        return np.clip(a, -1.0, 1.0)
