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
- Suite (the issue's acceptance figure): the maze's evaluation tasks (`envs.tasks.suite`, 1000
  steps, success = the env's own <= 0.45 m), the expert driven by BFS waypoints: the centre of
  the neighbouring cell one step closer to the goal cell, the goal itself once in its cell (the
  point oracle's waypoint rule, `envs.oracle`), noise-free.
- Falls (what `tdsg collect` cuts trajectories at): the collector's driving, `oracle.ExpertOracle`
  with its torque noise, a new random goal cell on each success, 1001-step episodes, for
  `fall_steps` steps. A fall is the collector's (`arena.maze_fall_rule`), counted by the rule that
  fired (torso below `healthy_z_min`: `low`, rolled past horizontal: `roll`); the episode then goes
  on for up to 100 steps, and `recovered` counts the falls after which the ant stood upright again
  (up axis z > 0.5) and stayed so for 20 steps. A new episode follows every fall. `hops`: the times
  the torso rose above the training arena's `healthy_z_max` (1 m; a fall in the arena, not in
  the maze), and `hops_then_fell`: those followed by a fall within 100 steps.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np

from tdsg_learning.expert.arena import AntArena, ArenaConfig
from tdsg_learning.expert.model import Expert
from tdsg_learning.expert.oracle import DEFAULT_NOISE, ExpertOracle, bfs_waypoint
from tdsg_learning.util.atomic import write_json
from tdsg_learning.util.intervals import wilson_interval

EVAL = "eval.json"


def speed(expert: Expert, episodes: int, steps: int = 500, seed: int = 0) -> dict[str, Any]:
    # A fixed protocol, whatever the training arena's defaults: a new direction every 100 steps.
    arena = AntArena(ArenaConfig(episode_steps=steps, direction_every=100, direction_every_min=None))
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


def suite(expert: Expert, env_name: str, episodes_per_task: int, seed: int = 0) -> dict[str, Any]:
    from tdsg_learning import envs
    from tdsg_learning.envs import tasks

    env = envs.make(env_name)
    limit = tasks.max_steps(env_name)
    per_task: dict[str, float] = {}
    steps_to: list[int] = []
    for task in tasks.suite(env_name):
        wins = 0
        for k in range(episodes_per_task):
            obs = env.reset(start_cell=task.start_cell, goal_cell=task.goal_cell, seed=seed * 100003 + k)
            goal = env.goal_xy
            for t in range(1, limit + 1):
                step = env.step(expert.act_toward(obs, bfs_waypoint(env.maze, obs[:2], goal)))
                obs = step.obs
                if step.success:
                    wins += 1
                    steps_to.append(t)
                    break
        per_task[str(task.task_id)] = wins / episodes_per_task
    env.close()
    n, won = episodes_per_task * len(per_task), len(steps_to)
    lo, hi = wilson_interval(won, n)
    return {
        "episodes": n,
        "success": won / max(n, 1),
        "ci95": [lo, hi],
        "per_task": per_task,
        "mean_steps": float(np.mean(steps_to)) if steps_to else None,
        "max_steps": limit,
    }


FALL_KINDS = ("low", "roll")


def fall_kind(obs: np.ndarray, rule: ArenaConfig) -> str:
    """Which of the fall rules a fallen state breaks (the height rule first, as is_healthy reads it)."""
    return "low" if float(obs[2]) < rule.healthy_z_min else "roll"


def falls(expert: Expert, env_name: str, steps: int, noise: float, seed: int = 0) -> dict[str, Any]:
    from tdsg_learning import envs
    from tdsg_learning.expert.arena import maze_fall_rule, up_z

    env = envs.make(env_name)
    oracle = ExpertOracle(env, expert, noise=noise, rng=np.random.default_rng([seed, 13]))
    rng, cells, rule = np.random.default_rng([seed, 14]), env.maze.free_cells(), maze_fall_rule()
    hop_z = ArenaConfig().healthy_z_max
    count, recovered = dict.fromkeys(FALL_KINDS, 0), dict.fromkeys(FALL_KINDS, 0)
    hops: list[int] = []  # the step of each crossing of hop_z
    fell_at: list[int] = []

    def cell() -> tuple[int, int]:
        return cells[int(rng.integers(len(cells)))]

    def go(o: np.ndarray) -> np.ndarray:
        return env.step(oracle.action(o)).obs

    def upright(o: np.ndarray) -> bool:
        return not oracle.fallen(o) and up_z(o[3:7]) > 0.5

    done = 0
    while done < steps:
        obs = env.reset(start_cell=cell(), goal_cell=cell(), seed=int(rng.integers(1 << 31)))
        for _ in range(min(1001, steps - done)):
            high = obs[2] > hop_z
            step = env.step(oracle.action(obs))
            obs, done = step.obs, done + 1
            if obs[2] > hop_z and not high:
                hops.append(done)
            if step.success:
                env.set_goal_xy(np.array(env.maze.cell_to_xy(*cell())))
            if oracle.fallen(obs):
                kind = fall_kind(obs, rule)
                count[kind] += 1
                fell_at.append(done)
                for _ in range(100):
                    obs = go(obs)
                    if upright(obs):
                        stayed = True
                        for _ in range(20):
                            obs = go(obs)
                            stayed = stayed and upright(obs)
                        recovered[kind] += int(stayed)
                        break
                break
    env.close()
    total = sum(count.values())
    return {
        "steps": steps,
        "noise": noise,
        "falls": total,
        "falls_per_1000_steps": 1000.0 * total / max(steps, 1),
        "by_rule": count,
        "recovered": recovered,
        "hops": len(hops),
        "hops_then_fell": sum(any(0 <= f - h <= 100 for f in fell_at) for h in hops),
    }


def evaluate(
    expert: Expert | str | Path,
    env_name: str,
    episodes: int = 50,
    speed_episodes: int | None = None,
    suite_episodes: int = 2,
    seed: int = 0,
    out: str | Path | None = None,
    fall_steps: int = 0,
    noise: float | None = None,
) -> dict[str, Any]:
    """Speed, waypoints, (suite_episodes > 0) the suite and (fall_steps > 0) falls at collection
    noise `noise` (default the collector's), written to `out` (default EXPERT/eval.json)."""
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
    if suite_episodes > 0:
        report["suite"] = suite(expert, env_name, suite_episodes, seed=seed)
    if fall_steps > 0:
        report["falls"] = falls(expert, env_name, fall_steps, DEFAULT_NOISE if noise is None else noise, seed)
    report["seconds"] = round(time.perf_counter() - t0, 2)
    write_json(Path(out) if out else expert.path / EVAL, report)
    return report
