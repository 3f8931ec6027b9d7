"""Evaluate a trained run on a maze: the env's 5-task suite or held-out random start/goal pairs.

Protocol (DESIGN §4): deterministic policy, the goal given as the env's goal
observation, an episode ends at the env's own success signal
(gymnasium-robotics' distance ≤ 0.45) or at `tasks.max_steps(env)` steps.
Per-task and overall success rates come with a 95% Wilson score interval
(binomial, per episode).

Episodes are spread over worker processes. Inside a worker the episodes run
in lockstep on several env instances so the policy is called on a batch (one
network forward for all live episodes instead of one per episode), which is
what makes a 2000-step giant-maze evaluation affordable on CPU. Episode k
always gets reset seed `seed + k`, so results do not depend on how many
workers or how large a batch was used.

Outputs, in the run directory unless told otherwise: `eval.json` (or
`eval-<tasks>.json` for the random set), one GIF per task under `videos/`,
and a figure in the style of the paper's Figure 4 (maze, dataset states,
anchors, one rollout with its subgoals) under `figures/`.
"""

from __future__ import annotations

import functools
import json
import math
import multiprocessing as mp
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from tdsg_learning.util import atomic

# Episodes stepped together in one worker; bounded so env instances stay cheap.
DEFAULT_BATCH = 16


class Policy(Protocol):
    """The part of `tdsg_learning.training.policy.Policy` the evaluator uses (docs/INTERFACES.md)."""

    method: str
    anchor_observations: np.ndarray | None

    def subgoal(self, obs: np.ndarray, goal: np.ndarray) -> np.ndarray: ...

    def act(self, obs: np.ndarray, cond: np.ndarray) -> np.ndarray: ...

    def subgoal_observation(self, obs: np.ndarray, goal: np.ndarray) -> np.ndarray | None: ...


PolicyFactory = Callable[[], Policy]


@dataclass(frozen=True)
class EpisodeSpec:
    """One episode to run: which task, and the seed for the env's reset noise."""

    index: int  # global episode index; also the order of results
    task_id: int  # 1..5 for the suite, 1..N for random pairs
    start_cell: tuple[int, int]  # (row, col)
    goal_cell: tuple[int, int]  # (row, col)
    seed: int  # reset seed: start/goal position noise of the env


@dataclass
class EpisodeResult:
    """Outcome of one episode, as recorded from the env."""

    index: int  # global episode index
    task_id: int  # task it belongs to
    start_cell: tuple[int, int]  # (row, col)
    goal_cell: tuple[int, int]  # (row, col)
    success: bool  # the env's own success signal fired before the step limit
    steps: int  # steps taken (first success step, or the limit)
    final_distance: float  # body xy to goal xy at the end, metres


def wilson_interval(successes: int, n: int, z: float = 1.959964) -> tuple[float, float]:
    """95% Wilson score interval for a binomial proportion (well behaved at 0% and 100%)."""
    if n <= 0:
        return (0.0, 1.0)
    p = successes / n
    denom = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    # At 0% / 100% the bound is exactly 0 / 1; pin it against rounding.
    lo = 0.0 if successes == 0 else max(0.0, centre - half)
    hi = 1.0 if successes == n else min(1.0, centre + half)
    return (lo, hi)


def episode_specs(env_name: str, task_set: str, episodes: int, seed: int = 0) -> list[EpisodeSpec]:
    """The episodes of an evaluation.

    `suite`: the env's 5 tasks, `episodes` episodes each. `random`: `episodes`
    held-out (start, goal) pairs at least 6 BFS cells apart (seeded by `seed`),
    one episode each.
    """
    from tdsg_learning.envs import tasks

    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    if task_set == "suite":
        task_list = tasks.suite(env_name)
        per_task = episodes
    elif task_set == "random":
        task_list = tasks.random_pairs(env_name, n=episodes, seed=seed)
        per_task = 1
    else:
        raise ValueError(f"task set must be 'suite' or 'random', got {task_set!r}")
    specs = []
    for task in task_list:
        for _ in range(per_task):
            k = len(specs)
            specs.append(
                EpisodeSpec(
                    index=k,
                    task_id=int(task.task_id),
                    start_cell=tuple(int(c) for c in task.start_cell),
                    goal_cell=tuple(int(c) for c in task.goal_cell),
                    seed=seed * 100_003 + k,
                )
            )
    return specs


def _body_xy(env: Any) -> np.ndarray:
    return np.asarray(env.body_pose()[0][:2], dtype=np.float64)


def run_episodes(
    policy: Policy,
    env_name: str,
    specs: Sequence[EpisodeSpec],
    batch: int = DEFAULT_BATCH,
    max_steps: int | None = None,
    progress: Callable[[int], None] | None = None,
) -> list[EpisodeResult]:
    """Run episodes in lockstep batches of `batch` envs with one batched policy call per step."""
    from tdsg_learning import envs
    from tdsg_learning.envs import tasks

    limit = int(max_steps if max_steps is not None else tasks.max_steps(env_name))
    results: list[EpisodeResult] = []
    pool = [envs.make(env_name) for _ in range(min(batch, len(specs)))]
    for lo in range(0, len(specs), len(pool)):
        chunk = list(specs[lo : lo + len(pool)])
        live = pool[: len(chunk)]
        obs = np.stack(
            [
                e.reset(start_cell=s.start_cell, goal_cell=s.goal_cell, seed=s.seed)
                for e, s in zip(live, chunk, strict=True)
            ]
        )
        goals = np.stack([e.goal_observation() for e in live])
        done = np.zeros(len(chunk), dtype=bool)
        success = np.zeros(len(chunk), dtype=bool)
        steps = np.full(len(chunk), limit, dtype=np.int64)
        for t in range(limit):
            idx = np.flatnonzero(~done)
            if idx.size == 0:
                break
            actions = np.asarray(policy(obs[idx], goals[idx]), dtype=np.float64).reshape(idx.size, -1)
            for j, a in zip(idx, actions, strict=True):
                res = live[j].step(a)
                obs[j] = res.obs
                if res.success:
                    done[j], success[j], steps[j] = True, True, t + 1
        for j, s in enumerate(chunk):
            dist = float(
                np.linalg.norm(_body_xy(live[j]) - np.asarray(live[j].goal_xy, dtype=np.float64)[:2])
            )
            results.append(
                EpisodeResult(
                    s.index, s.task_id, s.start_cell, s.goal_cell, bool(success[j]), int(steps[j]), dist
                )
            )
        if progress is not None:
            progress(len(chunk))
    for e in pool:
        close = getattr(e, "close", None)
        if close is not None:
            close()
    return results


def _worker(args: tuple[PolicyFactory, str, list[EpisodeSpec], int, int | None]) -> list[EpisodeResult]:
    factory, env_name, specs, batch, max_steps = args
    import torch

    # Workers share the machine: one thread each (the parent chose how many workers).
    torch.set_num_threads(1)
    return run_episodes(factory(), env_name, specs, batch=batch, max_steps=max_steps)


def run_parallel(
    factory: PolicyFactory,
    env_name: str,
    specs: Sequence[EpisodeSpec],
    workers: int = 2,
    batch: int = DEFAULT_BATCH,
    max_steps: int | None = None,
    show_progress: bool = True,
) -> list[EpisodeResult]:
    """Run `specs` on `workers` processes (spawned: MuJoCo/EGL and torch do not survive fork well)."""
    from tqdm import tqdm

    workers = max(1, min(int(workers), len(specs)))
    bar = tqdm(total=len(specs), desc=f"eval {env_name}", unit="ep", disable=not show_progress)
    results: list[EpisodeResult] = []
    if workers == 1:
        results = run_episodes(
            factory(), env_name, specs, batch=batch, max_steps=max_steps, progress=bar.update
        )
    else:
        # Small chunks so the bar moves and a slow chunk does not hold back the others.
        chunk = max(1, min(batch, math.ceil(len(specs) / workers)))
        parts = [list(specs[i : i + chunk]) for i in range(0, len(specs), chunk)]
        ctx = mp.get_context("spawn")
        with ctx.Pool(workers) as pool:
            for part in pool.imap_unordered(
                _worker, [(factory, env_name, p, batch, max_steps) for p in parts]
            ):
                results.extend(part)
                bar.update(len(part))
    bar.close()
    return sorted(results, key=lambda r: r.index)


def summarize(results: Sequence[EpisodeResult]) -> dict[str, Any]:
    """Per-task and overall success with 95% Wilson intervals."""
    per_task: dict[str, Any] = {}
    for tid in sorted({r.task_id for r in results}):
        rs = [r for r in results if r.task_id == tid]
        k = sum(r.success for r in rs)
        lo, hi = wilson_interval(k, len(rs))
        per_task[str(tid)] = {
            "start_cell": list(rs[0].start_cell),
            "goal_cell": list(rs[0].goal_cell),
            "episodes": len(rs),
            "successes": int(k),
            "success": k / len(rs),
            "ci95": [lo, hi],
            "mean_steps_success": float(np.mean([r.steps for r in rs if r.success])) if k else None,
        }
    k = sum(r.success for r in results)
    lo, hi = wilson_interval(k, len(results))
    return {
        "episodes": len(results),
        "successes": int(k),
        "success": k / len(results) if results else 0.0,
        "ci95": [lo, hi],
        # Mean over tasks (OGBench's headline number); equals `success` when tasks have equal episodes.
        "task_mean_success": float(np.mean([t["success"] for t in per_task.values()])) if per_task else 0.0,
        "per_task": per_task,
    }


def eval_filename(task_set: str) -> str:
    """`eval.json` for the suite (the run directory contract), `eval-random.json` for random pairs."""
    return "eval.json" if task_set == "suite" else f"eval-{task_set}.json"


class OraclePolicy:
    """The noise-free BFS + PD waypoint controller behind the Policy API: a reference upper bound.

    It sees the goal only through the goal observation, like a learned
    policy (its conditioning vector is the goal itself), so it runs through
    the same evaluator code path. Point mazes only.
    """

    method = "oracle"
    anchor_observations = None

    def __init__(self, env_name: str) -> None:
        from types import SimpleNamespace

        from tdsg_learning import envs
        from tdsg_learning.envs.oracle import WaypointOracle

        env = envs.make(env_name)
        if env.body != "point":
            raise ValueError(f"OraclePolicy drives the point mass only, not {env_name}")
        self.env_name = env_name
        self.obs_dim = env.obs_dim
        self.act_dim = env.act_dim
        self.cond_dim = env.obs_dim
        # The oracle reads the goal from an env-like view; act() points it at each row's goal.
        self._view = SimpleNamespace(body="point", name=env_name, maze=env.maze, goal_xy=np.zeros(2))
        self._oracle = WaypointOracle(self._view, noise=0.0)
        env.close()

    def subgoal(self, obs: np.ndarray, goal: np.ndarray) -> np.ndarray:
        return np.asarray(goal, dtype=np.float64).copy()

    def act(self, obs: np.ndarray, cond: np.ndarray) -> np.ndarray:
        obs, cond = np.asarray(obs, dtype=np.float64), np.asarray(cond, dtype=np.float64)
        if obs.ndim == 1:
            return self.act(obs[None], cond[None])[0]
        out = np.empty((obs.shape[0], self.act_dim))
        for i in range(obs.shape[0]):
            self._view.goal_xy = cond[i, :2]
            out[i] = self._oracle.clean_action(obs[i])
        return out

    def __call__(self, obs: np.ndarray, goal: np.ndarray) -> np.ndarray:
        return self.act(obs, self.subgoal(obs, goal))

    def subgoal_observation(self, obs: np.ndarray, goal: np.ndarray) -> np.ndarray:
        """The waypoint (next cell centre) the controller steers to, as an observation [x, y, 0, 0]."""
        obs, goal = np.asarray(obs, dtype=np.float64), np.asarray(goal, dtype=np.float64)
        if obs.ndim == 2:
            return np.stack([self.subgoal_observation(o, g) for o, g in zip(obs, goal, strict=True)])
        self._view.goal_xy = goal[:2]
        out = np.zeros(self.obs_dim)
        out[:2] = self._oracle.waypoint(obs[:2])
        return out


# --------------------------------------------------------------------------- rollouts, videos, figures


@dataclass
class Rollout:
    """One recorded episode: body positions, the policy's subgoal points, frames if rendered."""

    xy: np.ndarray  # [T+1, 2] body positions
    subgoal_xy: np.ndarray  # [T, 2] subgoal observation xy per step (NaN where the method has none)
    goal_xy: np.ndarray  # [2]
    success: bool  # env success signal fired
    frames: list[np.ndarray]  # RGB frames (at most MAX_FRAMES, evenly spaced), empty unless rendered


# Rendered frame size: MuJoCo's offscreen readback is ~60 ms per 480² frame on these CPUs, 4x less at 240².
FRAME_SIZE = 240
# Frames per GIF at most; the frame interval grows with the step limit.
MAX_FRAMES = 100


def _shrink_renderer(env: Any, size: int) -> None:
    """Render at size × size: set gymnasium's MujocoRenderer size before its first frame (no viewer yet)."""
    inner = getattr(env, "_mj", None)
    renderer = getattr(inner, "mujoco_renderer", None)
    if renderer is not None and not getattr(renderer, "_viewers", {}):
        renderer.width, renderer.height = size, size


def record_rollouts(
    policy: Policy,
    env_name: str,
    specs: Sequence[EpisodeSpec],
    render: bool = False,
    max_steps: int | None = None,
) -> list[Rollout]:
    """Run episodes in lockstep (batched policy calls), recording positions, subgoals and frames."""
    from tdsg_learning import envs
    from tdsg_learning.envs import tasks

    limit = int(max_steps if max_steps is not None else tasks.max_steps(env_name))
    every = max(1, math.ceil(limit / MAX_FRAMES))
    pool = [envs.make(env_name, render_mode="rgb_array" if render else None) for _ in specs]
    if render:
        for e in pool:
            _shrink_renderer(e, FRAME_SIZE)
    obs = np.stack(
        [
            e.reset(start_cell=s.start_cell, goal_cell=s.goal_cell, seed=s.seed)
            for e, s in zip(pool, specs, strict=True)
        ]
    )
    goals = np.stack([e.goal_observation() for e in pool])
    xy = [[_body_xy(e)] for e in pool]
    sub: list[list[np.ndarray]] = [[] for _ in pool]
    frames: list[list[np.ndarray]] = [[] for _ in pool]
    done = np.zeros(len(pool), dtype=bool)
    success = np.zeros(len(pool), dtype=bool)
    for t in range(limit):
        idx = np.flatnonzero(~done)
        if idx.size == 0:
            break
        cond = policy.subgoal(obs[idx], goals[idx])
        actions = np.asarray(policy.act(obs[idx], cond), dtype=np.float64).reshape(idx.size, -1)
        s_obs = policy.subgoal_observation(obs[idx], goals[idx])
        for n, j in enumerate(idx):
            if render and t % every == 0:
                frames[j].append(np.asarray(pool[j].render()))
            sub[j].append(
                np.asarray(s_obs[n], dtype=np.float64)[:2] if s_obs is not None else np.full(2, np.nan)
            )
            res = pool[j].step(actions[n])
            obs[j] = res.obs
            xy[j].append(_body_xy(pool[j]))
            if res.success:
                done[j], success[j] = True, True
    out = []
    for j, e in enumerate(pool):
        if render:
            frames[j].append(np.asarray(e.render()))
        goal_xy = np.asarray(e.goal_xy, dtype=np.float64)[:2]
        out.append(
            Rollout(
                np.asarray(xy[j]), np.asarray(sub[j]).reshape(-1, 2), goal_xy, bool(success[j]), frames[j]
            )
        )
        close = getattr(e, "close", None)
        if close is not None:
            close()
    return out


def record_rollout(
    policy: Policy, env_name: str, spec: EpisodeSpec, render: bool = False, max_steps: int | None = None
) -> Rollout:
    """One recorded episode (see `record_rollouts`)."""
    return record_rollouts(policy, env_name, [spec], render=render, max_steps=max_steps)[0]


def write_gif(frames: Sequence[np.ndarray], path: Path, fps: int = 20, max_side: int = 240) -> None:
    """Write frames as a looping GIF, downscaled (nearest) so a 2000-step rollout stays a few MB."""
    import imageio.v2 as imageio

    if not frames:
        raise ValueError(f"no frames to write to {path}")
    h, w = frames[0].shape[:2]
    stride = max(1, math.ceil(max(h, w) / max_side))
    small = [np.ascontiguousarray(f[::stride, ::stride, :3]).astype(np.uint8) for f in frames]
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.tmp{os.getpid()}{path.suffix}")
    imageio.mimsave(tmp, small, format="GIF", duration=1.0 / fps, loop=0)
    os.replace(tmp, path)


def draw_maze(ax: Any, maze: Any) -> None:
    """Wall cells as grey squares in world coordinates, using the maze's own cell→xy mapping."""
    from matplotlib.patches import Rectangle

    size = float(maze.scale)
    grid = np.asarray(maze.maze_map)
    for r in range(grid.shape[0]):
        for c in range(grid.shape[1]):
            if grid[r, c] == 1:
                x, y = maze.cell_to_xy(r, c)
                ax.add_patch(Rectangle((x - size / 2, y - size / 2), size, size, color="0.35", lw=0))
    xs = [maze.cell_to_xy(0, 0)[0], maze.cell_to_xy(0, grid.shape[1] - 1)[0]]
    ys = [maze.cell_to_xy(0, 0)[1], maze.cell_to_xy(grid.shape[0] - 1, 0)[1]]
    ax.set_xlim(min(xs) - size / 2, max(xs) + size / 2)
    ax.set_ylim(min(ys) - size / 2, max(ys) + size / 2)
    ax.set_aspect("equal")
    ax.set_xticks([])
    ax.set_yticks([])


def figure4(
    path: Path,
    env_name: str,
    rollout: Rollout,
    dataset_xy: np.ndarray | None,
    anchor_xy: np.ndarray | None,
    title: str = "",
    max_points: int = 20_000,
) -> None:
    """The paper's Figure 4 style: maze, dataset states, anchors, one rollout and its subgoals."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from tdsg_learning import envs

    maze = envs.make(env_name).maze
    fig, ax = plt.subplots(figsize=(7, 7))
    draw_maze(ax, maze)
    if dataset_xy is not None and len(dataset_xy):
        pick = np.random.default_rng(0).choice(
            len(dataset_xy), min(max_points, len(dataset_xy)), replace=False
        )
        ax.scatter(*dataset_xy[pick].T, s=0.5, c="tab:blue", alpha=0.15, lw=0, label="dataset states")
    if anchor_xy is not None and len(anchor_xy):
        ax.scatter(
            *anchor_xy.T, s=14, c="tab:orange", edgecolors="k", lw=0.3, label=f"anchors ({len(anchor_xy)})"
        )
    ax.plot(*rollout.xy.T, c="tab:red", lw=1.5, label="rollout")
    ok = ~np.isnan(rollout.subgoal_xy[:, 0])
    if ok.any():
        # Subgoals every few steps: they change slowly and a dot per step hides the path.
        every = max(1, int(ok.sum()) // 40)
        sg = rollout.subgoal_xy[ok][::every]
        ax.scatter(*sg.T, marker="x", s=22, c="tab:purple", lw=1.0, label="subgoals")
    ax.scatter(*rollout.xy[0], marker="o", s=60, c="lime", edgecolors="k", zorder=5, label="start")
    ax.scatter(*rollout.goal_xy, marker="*", s=160, c="gold", edgecolors="k", zorder=5, label="goal")
    ax.set_title(title or f"{env_name}: {'success' if rollout.success else 'failure'}")
    leg = ax.legend(loc="upper right", fontsize=7, framealpha=0.8)
    for h in leg.legend_handles:
        # Dataset dots are tiny and faint on purpose; their legend entry should not be.
        if hasattr(h, "set_sizes"):
            h.set_alpha(1.0)
            h.set_sizes([20.0])
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.tmp{os.getpid()}{path.suffix}")
    fig.savefig(tmp, dpi=120, bbox_inches="tight", format=path.suffix.lstrip("."))
    plt.close(fig)
    os.replace(tmp, path)


def dataset_xy_from_config(run_dir: Path) -> np.ndarray | None:
    """Body xy of the run's training dataset (config.json "dataset" path), or None when unavailable."""
    cfg_path = run_dir / "config.json"
    if not cfg_path.exists():
        return None
    cfg = json.loads(cfg_path.read_text())
    path = cfg.get("dataset") or cfg.get("dataset_path")
    if isinstance(path, dict):
        path = path.get("path")
    if not path or not Path(path).exists():
        return None
    from tdsg_learning.data import dataset

    data = dataset.load(path)
    return np.asarray(data.observations[:, :2], dtype=np.float64)


# --------------------------------------------------------------------------- the whole evaluation


def load_policy(run_dir: str, device: str = "cpu") -> Policy:
    from tdsg_learning.training import policy

    return policy.load(run_dir, device=device)


def evaluate(
    run_dir: str | Path,
    env_name: str,
    task_set: str = "suite",
    episodes: int = 50,
    workers: int = 2,
    seed: int = 0,
    render: bool = True,
    figure: bool = True,
    policy_factory: PolicyFactory | None = None,
    out: str | Path | None = None,
    batch: int = DEFAULT_BATCH,
    max_steps: int | None = None,
    show_progress: bool = True,
) -> dict[str, Any]:
    """Evaluate the run in `run_dir` and write eval.json (+ videos and the Figure-4 plot).

    `policy_factory` (picklable, no arguments) replaces `policy.load(run_dir)`,
    e.g. for scripted reference policies. `out` overrides the JSON path.
    """
    run_dir = Path(run_dir)
    factory = policy_factory or functools.partial(load_policy, str(run_dir))
    specs = episode_specs(env_name, task_set, episodes, seed)
    t0 = time.monotonic()
    results = run_parallel(factory, env_name, specs, workers, batch, max_steps, show_progress)
    wall = time.monotonic() - t0
    summary = summarize(results)
    report: dict[str, Any] = {
        "run": str(run_dir),
        "env": env_name,
        "tasks": task_set,
        "seed": seed,
        "episodes_per_task": episodes if task_set == "suite" else 1,
        "max_steps": int(max_steps) if max_steps is not None else None,
        "workers": workers,
        "wall_s": round(wall, 2),
        **summary,
        "episodes_detail": [asdict(r) for r in results],
    }
    pol = None
    if render or figure:
        pol = factory()
        tag = "" if task_set == "suite" else f"-{task_set}"
        first = {}
        for s in specs:
            first.setdefault(s.task_id, s)
        # Videos for every suite task; for random pairs only the first 5 (50 GIFs tell nothing more).
        chosen = list(first.values()) if task_set == "suite" else list(first.values())[:5]
        videos, fig_rollout = {}, None
        for s, ro in zip(
            chosen, record_rollouts(pol, env_name, chosen, render=render, max_steps=max_steps), strict=True
        ):
            if render:
                vpath = run_dir / "videos" / f"{env_name}{tag}-task{s.task_id}.gif"
                write_gif(ro.frames, vpath)
                videos[str(s.task_id)] = str(vpath)
            if fig_rollout is None:
                fig_rollout = (s, ro)
        report["videos"] = videos
        if figure and fig_rollout is not None:
            s, ro = fig_rollout
            fpath = run_dir / "figures" / f"{env_name}{tag}-figure4.png"
            anchors = getattr(pol, "anchor_observations", None)
            figure4(
                fpath,
                env_name,
                ro,
                dataset_xy_from_config(run_dir),
                None if anchors is None else np.asarray(anchors)[:, :2],
                title=f"{getattr(pol, 'method', '')} {env_name} task {s.task_id}: "
                f"{'success' if ro.success else 'failure'}",
            )
            report["figure"] = str(fpath)
    out_path = Path(out) if out is not None else run_dir / eval_filename(task_set)
    atomic.atomic_write_text(out_path, json.dumps(report, indent=1))
    report["path"] = str(out_path)
    return report
