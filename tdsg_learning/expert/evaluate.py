"""How good an expert is: speed toward commanded directions, and one-cell waypoint success in a maze.

- Speed (open arena, the training world): episodes of `speed_steps` steps with a new random
  direction every 100 steps, deterministic actions. `speed_along` = mean of v·d (m/s, v the
  torso's xy velocity, d the unit command); `alignment` = Σ v·d / Σ |v|: the fraction of the
  distance walked that went the commanded way (1 = straight along it); `fall_rate` = falls per
  episode (an episode ends on a fall).
- Waypoints (the maze env, e.g. antmaze-medium, walls and all): a random free cell with a free
  neighbour, reset there (gymnasium-robotics adds ±0.25 cell of position noise), then the
  direction to the neighbour's centre from the torso, recomputed every step; success when the
  torso comes within `radius_cells` × cell size of that centre within `waypoint_steps` steps.
  This is the step the BFS waypoint oracle repeats to cross a maze.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np

from tdsg_learning.evaluation.stats import wilson_interval
from tdsg_learning.expert.arena import AntArena, ArenaConfig
from tdsg_learning.expert.model import Expert
from tdsg_learning.util.atomic import write_json

EVAL = "eval.json"


def speed(expert: Expert, episodes: int, steps: int = 500, seed: int = 0) -> dict[str, Any]:
    arena = AntArena(ArenaConfig(episode_steps=steps))
    rng = np.random.default_rng([seed, 11])
    along = total = 0.0
    n = falls = 0
    for _ in range(episodes):
        obs = arena.reset(rng)
        while True:
            if arena.due_new_direction():
                arena.new_direction(rng)
            d = arena.direction
            xy0 = obs[:2].copy()
            obs, _, fell, done = arena.step(expert.act(obs, d))
            v = (obs[:2] - xy0) / arena.dt
            along += float(v @ d)
            total += float(np.linalg.norm(v))
            n += 1
            if fell or done:
                falls += int(fell)
                break
    return {
        "episodes": episodes,
        "steps": n,
        "speed_along": along / max(n, 1),
        "speed": total / max(n, 1),
        "alignment": along / total if total > 0 else 0.0,
        "fall_rate": falls / max(episodes, 1),
    }


def waypoints(
    expert: Expert,
    env_name: str,
    episodes: int,
    max_steps: int = 200,
    radius_cells: float = 0.5,
    seed: int = 0,
) -> dict[str, Any]:
    from tdsg_learning import envs

    env = envs.make(env_name)
    rng = np.random.default_rng([seed, 12])
    maze = env.maze
    starts = [c for c in maze.free_cells() if maze.neighbours(c)]
    radius = radius_cells * maze.scale
    successes, steps_to = 0, []
    for k in range(episodes):
        cell = starts[int(rng.integers(len(starts)))]
        nbrs = maze.neighbours(cell)
        target_cell = nbrs[int(rng.integers(len(nbrs)))]
        target = np.array(maze.cell_to_xy(*target_cell))
        obs = env.reset(start_cell=cell, goal_cell=target_cell, seed=seed * 100003 + k)
        for t in range(1, max_steps + 1):
            obs = env.step(expert.act_toward(obs, target)).obs
            if np.linalg.norm(obs[:2] - target) <= radius:
                successes += 1
                steps_to.append(t)
                break
    env.close()
    lo, hi = wilson_interval(successes, episodes)
    return {
        "episodes": episodes,
        "success": successes / max(episodes, 1),
        "ci95": [lo, hi],
        "mean_steps": float(np.mean(steps_to)) if steps_to else None,  # of the successes
        "max_steps": max_steps,
        "radius_m": radius,
    }


def evaluate(
    expert: Expert | str | Path,
    env_name: str,
    episodes: int = 50,
    speed_episodes: int | None = None,
    seed: int = 0,
    out: str | Path | None = None,
) -> dict[str, Any]:
    """Both measurements; writes the report to `out` (default: EXPERT/eval.json) and returns it."""
    expert = expert if isinstance(expert, Expert) else Expert(expert)
    expert.check_body(env_name)
    t0 = time.perf_counter()
    report = {
        "expert": str(expert.path),
        "env": env_name,
        "seed": seed,
        "speed": speed(expert, speed_episodes or max(1, episodes // 5), seed=seed),
        "waypoints": waypoints(expert, env_name, episodes, seed=seed),
    }
    report["seconds"] = round(time.perf_counter() - t0, 2)
    write_json(Path(out) if out else expert.path / EVAL, report)
    return report
