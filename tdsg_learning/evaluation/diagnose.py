"""Where a trained goal-reaching policy fails: long-range guidance or short-range control.

A hierarchical policy can miss a far goal because its high level points the
wrong way (its distance estimate is poor at long range) or because its low
level cannot follow even a good subgoal. This module separates the two with
the maze's exact geometry (BFS over free cells) as the reference:

- `own`: the run's policy toward the real goal (what `tdsg eval` measures).
- `waypoint`: the same policy, high and low level, but each step the goal it
  is given is the BFS waypoint `k` cells ahead on a shortest path to the real
  goal (the real goal once it is that close). Success here and failure under
  `own` means the far-goal guidance is what breaks.
- `low_level`: the high level is bypassed: the low level gets the
  conditioning vector its training built for an explicit subgoal state, for
  the waypoint (TDSG: unit(ψ(w) − ψ(s)), Eq. 12/17; HIQL: φ(s, w)). Flat
  methods have no separate low level (their `waypoint` is this).
- `distance`: Spearman rank correlation between the run's learned distance
  (TDSG ‖ψ(s) − ψ(g)‖; HIQL −V(s, g)) and the BFS cell distance, over random
  free-cell pairs (cell centres, zero velocity), overall and split at the
  median BFS distance, so poor long-range ordering shows up as a lower
  "far" figure.

Every figure comes from rollouts in the real env (the evaluator's batched
runner) or from the run's own networks; nothing is estimated.
"""

from __future__ import annotations

import contextlib
import functools
import json
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from tdsg_learning.util import atomic

MODES: tuple[str, ...] = ("own", "waypoint", "low_level")
TRAIN_STEP_FIELDS = ("psi_steps", "vae_steps", "rl_steps", "steps")  # config fields shown in the table
DEFAULT_K = 2  # cells ahead: ~25 env steps of the point mass, HIQL's subgoal_steps
Conditioner = Callable[[np.ndarray, np.ndarray], np.ndarray]


# --------------------------------------------------------------------------- BFS waypoints


class Waypoints:
    """The goal observation moved to the cell `k` BFS steps ahead of the body, toward the real goal."""

    def __init__(self, maze: Any, k: int) -> None:
        if k < 1:
            raise ValueError(f"waypoint distance k must be >= 1 cell, got {k}")
        self.maze = maze
        self.k = int(k)
        self._ahead: dict[tuple[tuple[int, int], tuple[int, int]], tuple[int, int]] = {}

    def _cell(self, xy: np.ndarray) -> tuple[int, int]:
        cell = self.maze.xy_to_cell(float(xy[0]), float(xy[1]))
        if self.maze.is_free(cell):
            return cell
        return self.maze.nearest_free_cell(xy)  # numerical overshoot into a wall cell

    def cell_ahead(self, cell: tuple[int, int], goal_cell: tuple[int, int]) -> tuple[int, int]:
        key = (cell, goal_cell)
        hit = self._ahead.get(key)
        if hit is None:
            path = self.maze.shortest_path(cell, goal_cell)
            hit = self._ahead[key] = path[min(self.k, len(path) - 1)]
        return hit

    def __call__(self, obs: np.ndarray, goal: np.ndarray) -> np.ndarray:
        """[B, obs_dim] waypoint goals for [B, obs_dim] observations and goals."""
        obs, goal = np.atleast_2d(obs), np.atleast_2d(goal)
        out = np.array(goal, dtype=np.float64, copy=True)
        for i in range(obs.shape[0]):
            goal_cell = self._cell(goal[i, :2])
            ahead = self.cell_ahead(self._cell(obs[i, :2]), goal_cell)
            if ahead != goal_cell:  # the real goal (exact xy) once it is k cells away or less
                out[i, :2] = self.maze.cell_to_xy(*ahead)
        return out


# --------------------------------------------------------------------------- per-method hooks


def _torch_fn(fn: Callable[..., Any]) -> Callable[..., np.ndarray]:
    import torch

    def wrapped(*arrays: np.ndarray) -> np.ndarray:
        with torch.inference_mode():
            ts = [torch.as_tensor(np.atleast_2d(a), dtype=torch.float32) for a in arrays]
            return fn(*ts).numpy()

    return wrapped


def subgoal_conditioner(policy: Any) -> Conditioner | None:
    """cond(obs, subgoal_obs): the low level's conditioning for an explicit subgoal state, or None."""
    fn = policy.subgoal_conditioner()
    return None if fn is None else _torch_fn(fn)


def learned_distance(policy: Any) -> Callable[[np.ndarray, np.ndarray], np.ndarray] | None:
    """d(obs, goal) >= 0 that should grow with the steps between them, or None for this method."""
    fn = policy.learned_distance()
    return None if fn is None else _torch_fn(fn)


# --------------------------------------------------------------------------- policies for the runner


class GuidedPolicy:
    """A run's policy steered by BFS waypoints instead of the far goal (the Policy protocol)."""

    def __init__(self, inner: Any, env_name: str, k: int, mode: str) -> None:
        from tdsg_learning import envs

        if mode not in ("waypoint", "low_level"):
            raise ValueError(f"mode must be 'waypoint' or 'low_level', got {mode!r}")
        self.inner = inner
        self.method = f"{inner.method}[{mode}]"
        self.anchor_observations = None
        self.waypoints = Waypoints(envs.make(env_name).maze, k)
        self.condition: Conditioner | None = None
        if mode == "low_level":
            self.condition = subgoal_conditioner(inner)
            if self.condition is None:
                raise ValueError(f"{inner.method}: no separate low level to condition on a subgoal")

    def subgoal(self, obs: np.ndarray, goal: np.ndarray) -> np.ndarray:
        w = self.waypoints(obs, goal)
        if self.condition is not None:
            return self.condition(np.atleast_2d(obs), w)
        return self.inner.subgoal(np.atleast_2d(obs), w)

    def act(self, obs: np.ndarray, cond: np.ndarray) -> np.ndarray:
        return self.inner.act(np.atleast_2d(obs), cond)

    def __call__(self, obs: np.ndarray, goal: np.ndarray) -> np.ndarray:
        return self.act(obs, self.subgoal(obs, goal))

    def subgoal_observation(self, obs: np.ndarray, goal: np.ndarray) -> np.ndarray:
        return self.waypoints(obs, goal)


def _load(run_dir: str, env_name: str, k: int, mode: str) -> Any:
    from tdsg_learning import agents

    inner = agents.load_policy(run_dir)
    return inner if mode == "own" else GuidedPolicy(inner, env_name, k, mode)


# --------------------------------------------------------------------------- distance quality


def spearman(x: np.ndarray, y: np.ndarray) -> float:
    """Spearman rank correlation (average ranks for ties); NaN when either side is constant."""

    def ranks(v: np.ndarray) -> np.ndarray:
        order = np.argsort(v, kind="stable")
        r = np.empty(len(v), dtype=np.float64)
        r[order] = np.arange(len(v), dtype=np.float64)
        _, inv, counts = np.unique(v, return_inverse=True, return_counts=True)
        sums = np.bincount(inv, weights=r)
        return sums[inv] / counts[inv]

    rx, ry = ranks(np.asarray(x, np.float64)), ranks(np.asarray(y, np.float64))
    if rx.std() == 0 or ry.std() == 0:
        return float("nan")
    return float(np.corrcoef(rx, ry)[0, 1])


def distance_quality(policy: Any, env_name: str, pairs: int = 2000, seed: int = 0) -> dict[str, Any] | None:
    """Spearman(learned distance, BFS cell distance) over random free-cell pairs; None if no distance."""
    dist_fn = learned_distance(policy)
    if dist_fn is None:
        return None
    return ranking_quality(dist_fn, env_name, pairs, seed)


def ranking_quality(
    dist_fn: Callable[[np.ndarray, np.ndarray], np.ndarray], env_name: str, pairs: int = 2000, seed: int = 0
) -> dict[str, Any]:
    """Spearman(dist_fn(s, g), BFS cell distance) over random free-cell pairs: all, near, far."""
    from tdsg_learning import envs

    env = envs.make(env_name)
    env.reset(seed=seed)
    maze = env.maze
    cells = maze.free_cells()
    rng = np.random.default_rng(seed)
    picks = rng.integers(0, len(cells), size=(pairs, 2))
    picks = picks[picks[:, 0] != picks[:, 1]]

    def observation(cell: tuple[int, int]) -> np.ndarray:
        env.set_goal_xy(np.array(maze.cell_to_xy(*cell)))
        return env.goal_observation()

    obs = {c: observation(c) for c in {cells[i] for i in picks.ravel()}}
    s = np.stack([obs[cells[i]] for i in picks[:, 0]])
    g = np.stack([obs[cells[j]] for j in picks[:, 1]])
    bfs = np.array([maze.bfs_distances(cells[j])[cells[i]] for i, j in picks], dtype=np.float64)
    learned = np.asarray(dist_fn(s, g), dtype=np.float64)
    env.close()
    median = float(np.median(bfs))
    near, far = bfs <= median, bfs > median
    return {
        "pairs": int(len(bfs)),
        "spearman": spearman(learned, bfs),
        "median_bfs_cells": median,
        "spearman_near": spearman(learned[near], bfs[near]),
        "spearman_far": spearman(learned[far], bfs[far]),
        "max_bfs_cells": float(bfs.max()),
    }


def steps_trained(run_dir: str | Path) -> dict[str, int]:
    """The gradient steps each stage of a run (or of one of its snapshots) really got.

    A time budget makes a stage's configured steps a cap, so the figures come from the run's
    `stages.json`. A snapshot `RUN/snapshots/step_N` was taken N global steps in, during the
    last gradient stage (stage order: `metrics.csv`), which then had N minus the earlier stages'
    steps. Empty when the run has no stages.json (an older run: the caller falls back to caps).
    """
    run_dir = Path(run_dir)
    snapshot = run_dir.parent.name == "snapshots" and run_dir.name.startswith("step_")
    root = run_dir.parent.parent if snapshot else run_dir
    try:
        record = json.loads((root / "stages.json").read_text())
    except (OSError, ValueError):
        return {}
    gradient = {
        k: int(v["steps"]) for k, v in record.items() if isinstance(v, dict) and v.get("kind") == "gradient"
    }
    order: list[str] = []
    with contextlib.suppress(OSError):
        for line in (root / "metrics.csv").read_text().splitlines()[1:]:
            name = line.split(",", 1)[0]
            if name in gradient and name not in order:
                order.append(name)
    order += [k for k in gradient if k not in order]
    if snapshot and order:
        earlier = sum(gradient[k] for k in order[:-1])
        gradient[order[-1]] = max(int(run_dir.name.removeprefix("step_")) - earlier, 0)
    return {k: gradient[k] for k in order}


# --------------------------------------------------------------------------- the whole diagnosis


def diagnose(
    run_dir: str | Path,
    env_name: str,
    task_set: str = "random",
    episodes: int = 50,
    k: int = DEFAULT_K,
    modes: tuple[str, ...] = MODES,
    workers: int = 1,
    seed: int = 0,
    pairs: int = 2000,
    out: str | Path | None = None,
    show_progress: bool = True,
) -> dict[str, Any]:
    """Success under each mode on the same episodes, plus the distance quality; writes diagnose.json."""
    from tdsg_learning import agents
    from tdsg_learning.evaluation import rollouts, stats
    from tdsg_learning.training import rundir

    run_dir = Path(run_dir)
    unknown = [m for m in modes if m not in MODES]
    if unknown:
        raise ValueError(f"unknown mode(s) {unknown}; expected some of {list(MODES)}")
    probe = agents.load_policy(run_dir)
    if getattr(probe, "image_shape", None) is not None:  # its waypoints would need rendered frames
        raise ValueError(f"{run_dir}: a camera run ({probe.method} on frames): diagnosis reads state "
                         "vectors only (evaluate it with tdsg eval)")  # fmt: skip
    if "low_level" in modes and subgoal_conditioner(probe) is None:
        modes = tuple(m for m in modes if m != "low_level")  # flat methods: `waypoint` is the same thing
    specs = rollouts.episode_specs(env_name, task_set, episodes, seed)
    trained = rundir.read_record(run_dir).get("config", {})
    report: dict[str, Any] = {
        "run": str(run_dir),
        "method": probe.method,
        # Gradient steps per stage, to read the distance figures against the training budget.
        "train_steps": steps_trained(run_dir)
        or {k: trained[k] for k in TRAIN_STEP_FIELDS if isinstance(trained.get(k), int)},
        "env": env_name,
        "tasks": task_set,
        "episodes": len(specs),
        "seed": seed,
        "waypoint_cells_ahead": k,
        "modes": {},
    }
    for mode in modes:
        t0 = time.monotonic()
        factory = functools.partial(_load, str(run_dir), env_name, k, mode)
        results = rollouts.run_parallel(factory, env_name, specs, workers, show_progress=show_progress)
        summary = stats.summarize(results)
        report["modes"][mode] = {
            "success": summary["success"],
            "ci95": summary["ci95"],
            "successes": summary["successes"],
            "mean_final_distance": float(np.mean([r.final_distance for r in results])),
            "falls": summary["falls"],
            "wall_s": round(time.monotonic() - t0, 1),
        }
    report["distance"] = distance_quality(probe, env_name, pairs=pairs, seed=seed)
    out_path = Path(out) if out is not None else run_dir / f"diagnose-{task_set}.json"
    atomic.atomic_write_text(out_path, json.dumps(report, indent=1))
    report["path"] = str(out_path)
    return report


def summary_lines(report: dict[str, Any]) -> list[str]:
    """Human-readable lines of a diagnose report."""
    from tdsg_learning.envs.registry import label

    lines = [
        f"{report['method']} on {label(report['env'])} ({report['tasks']}, {report['episodes']} episodes, "
        f"waypoints {report['waypoint_cells_ahead']} cells ahead)"
    ]
    for mode, r in report["modes"].items():
        lo, hi = r["ci95"]
        lines.append(
            f"  {mode:<10} success {100 * r['success']:5.1f}%  [{100 * lo:.0f}, {100 * hi:.0f}]  "
            f"mean final distance {r['mean_final_distance']:.2f} m  falls {r.get('falls', 0)}  "
            f"({r['wall_s']:.0f} s)"
        )
    d = report.get("distance")
    if d:
        lines.append(
            f"  distance   Spearman vs BFS {d['spearman']:.3f} over {d['pairs']} pairs; near (<= "
            f"{d['median_bfs_cells']:.0f} cells) {d['spearman_near']:.3f}, far {d['spearman_far']:.3f}"
        )
    return lines


def table_markdown(reports: list[dict[str, Any]], command: str) -> str:
    """One markdown table over several diagnose reports, with the command and the machine."""
    from tdsg_learning.envs.registry import label
    from tdsg_learning.util.hardware import hardware

    hw = hardware()
    first = reports[0]
    lines = [
        "# Failure diagnosis: far-goal guidance vs low-level control",
        "",
        f"- command: `{command}`",
        f"- protocol: {first['tasks']} set, {first['episodes']} episodes per run (seed {first['seed']}); "
        f"waypoints {first['waypoint_cells_ahead']} BFS cells ahead; Spearman over random free-cell "
        "pairs at rest, split at the median BFS distance",
        f"- hardware: {hw.get('cpu', '')}, {hw.get('cores')} cores, torch {hw.get('torch', '?')}; "
        f"load average {hw.get('load_avg')}",
        "- own: the run toward the real goal; waypoint: the run given the BFS waypoint as its goal; "
        "low_level: the low level conditioned on the waypoint directly (high level bypassed)",
        "",
        "| run | method | gradient steps | env | own (%) | waypoint (%) | low_level (%) "
        "| Spearman all | near | far |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]

    def pct(r: dict[str, Any], mode: str) -> str:
        m = r["modes"].get(mode)
        if m is None:
            return "—"
        fell = f" ({m['falls']} fell)" if m.get("falls") else ""  # legged bodies
        return f"{100 * m['success']:.0f}{fell}"

    for r in reports:
        d = r.get("distance") or {}
        fig = [f"{d[k]:.2f}" if k in d else "—" for k in ("spearman", "spearman_near", "spearman_far")]
        budget = r.get("train_steps", {}).items()
        steps = ", ".join(f"{k.removesuffix('_steps').replace('psi', 'ψ')} {v}" for k, v in budget)
        lines.append(
            f"| `{r['run']}` | {r['method']} | {steps} | {label(r['env'])} | {pct(r, 'own')} | "
            f"{pct(r, 'waypoint')} | {pct(r, 'low_level')} | {' | '.join(fig)} |"
        )
    return "\n".join(lines) + "\n"
