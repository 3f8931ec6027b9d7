"""Rollouts of a policy on a maze: the episodes of a task set, run batched in worker processes.

Protocol (DESIGN §4): deterministic policy, the goal given as the env's goal
observation (a camera run, `Policy.image_shape` set: also the env's camera frame each step and
the goal frame rendered at the goal state, on a `visual-*` env), an episode ends at the env's own
success signal (gymnasium-robotics' distance ≤ 0.45) or at `tasks.max_steps(env)` steps.

Episodes are spread over worker processes. Inside a worker the episodes run
in lockstep on several env instances so the policy is called on a batch (one
network forward for all live episodes instead of one per episode), which is
what makes a 2000-step giant-maze evaluation affordable on CPU. Episode k of
an evaluation with seed s always gets reset seed `s * 100003 + k`, so results
do not depend on how many workers or how large a batch was used.
"""

from __future__ import annotations

import math
import multiprocessing as mp
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

# Episodes stepped together in one worker; bounded so env instances stay cheap.
DEFAULT_BATCH = 16


class Policy(Protocol):
    """The part of `tdsg_learning.agents.base.BasePolicy` the evaluator uses (docs/INTERFACES.md)."""

    method: str
    anchor_observations: np.ndarray | None
    image_shape: tuple[int, ...] | None  # a camera run's [H, W, C]; None: state vectors only

    def subgoal(
        self, obs: np.ndarray, goal: np.ndarray, goal_image: np.ndarray | None = None,
        image: np.ndarray | None = None,
    ) -> np.ndarray: ...

    def act(self, obs: np.ndarray, cond: np.ndarray, image: np.ndarray | None = None) -> np.ndarray: ...

    def __call__(
        self, obs: np.ndarray, goal: np.ndarray, image: np.ndarray | None = None,
        goal_image: np.ndarray | None = None,
    ) -> np.ndarray: ...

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
    fell: bool = False  # legged bodies: the body was fallen (rolled over or too low) at some step


def episode_specs(
    env_name: str, task_set: str, episodes: int, seed: int = 0, min_bfs: int | None = None
) -> list[EpisodeSpec]:
    """The episodes of an evaluation.

    `suite`: the env's 5 tasks, `episodes` episodes each. `random` / `far`:
    `episodes` held-out (start, goal) pairs at least `min_bfs` BFS cells apart
    (default `tasks.MIN_BFS`: 6 / 15; seeded by `seed`), one episode each.
    """
    from tdsg_learning.envs import tasks

    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    if task_set == "suite":
        task_list = tasks.suite(env_name)
        per_task = episodes
    elif task_set in tasks.MIN_BFS:
        limit = tasks.MIN_BFS[task_set] if min_bfs is None else min_bfs
        task_list = tasks.random_pairs(env_name, n=episodes, seed=seed, min_bfs=limit)
        per_task = 1
    else:
        raise ValueError(f"task set must be one of {', '.join(tasks.TASK_SETS)}, got {task_set!r}")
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


def fall_rule(env_name: str) -> Callable[[np.ndarray], bool] | None:
    """fallen(obs) for a legged body (the collector's rule, `expert.arena.maze_fall_rule`), or None
    for the point mass."""
    from tdsg_learning.envs.registry import parse_name

    if parse_name(env_name)[0] == "point":
        return None
    from tdsg_learning.expert.arena import is_healthy, maze_fall_rule

    rule = maze_fall_rule()
    return lambda obs: not is_healthy(np.asarray(obs[:15], dtype=np.float64), rule)


def reads_frames(policy: Policy, env_name: str) -> bool:
    """Does `policy` read camera frames? Then `env_name` must be a camera env with frames of its size
    (ValueError naming both otherwise)."""
    shape = getattr(policy, "image_shape", None)
    if shape is None:
        return False
    from tdsg_learning.envs import registry
    from tdsg_learning.envs.camera import CameraConfig

    if not registry.is_visual(env_name):
        names = ", ".join(registry.VISUAL_ENV_NAMES)
        raise ValueError(f"{env_name}: this {policy.method} run reads camera frames; evaluate it on a "
                         f"camera env ({names})")  # fmt: skip
    cam = CameraConfig()
    if tuple(shape) != (cam.height, cam.width, 3):
        raise ValueError(f"{env_name}: the camera gives {[cam.height, cam.width, 3]} frames, "
                         f"the run was trained on {list(shape)}")  # fmt: skip
    return True


def frame_inputs(envs_live: Sequence[Any], idx: np.ndarray, goal_frames: np.ndarray | None) -> dict[str, Any]:
    """The camera keywords of a policy call for live episodes idx: their frames and goal frames."""
    if goal_frames is None:
        return {}
    return {"image": np.stack([envs_live[j].image() for j in idx]), "goal_image": goal_frames[idx]}


def body_xy(env: Any) -> np.ndarray:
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
    camera = reads_frames(policy, env_name)
    pool = [envs.make(env_name) for _ in range(min(batch, len(specs)))]
    fallen = fall_rule(env_name)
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
        goal_frames = np.stack([e.goal_image() for e in live]) if camera else None
        done = np.zeros(len(chunk), dtype=bool)
        success = np.zeros(len(chunk), dtype=bool)
        steps = np.full(len(chunk), limit, dtype=np.int64)
        fell = np.zeros(len(chunk), dtype=bool)
        for t in range(limit):
            idx = np.flatnonzero(~done)
            if idx.size == 0:
                break
            frames = frame_inputs(live, idx, goal_frames)
            actions = np.asarray(policy(obs[idx], goals[idx], **frames), dtype=np.float64)
            actions = actions.reshape(idx.size, -1)
            for j, a in zip(idx, actions, strict=True):
                res = live[j].step(a)
                obs[j] = res.obs
                if res.success:
                    done[j], success[j], steps[j] = True, True, t + 1
                elif fallen is not None and not fell[j]:
                    fell[j] = fallen(res.obs)
        for j, s in enumerate(chunk):
            dist = float(np.linalg.norm(body_xy(live[j]) - np.asarray(live[j].goal_xy, dtype=np.float64)[:2]))
            results.append(
                EpisodeResult(
                    s.index, s.task_id, s.start_cell, s.goal_cell, bool(success[j]), int(steps[j]), dist,
                    bool(fell[j]),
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
    from tdsg_learning.envs.registry import label
    from tdsg_learning.util import progress

    workers = max(1, min(int(workers), len(specs)))
    bar = progress.bar(total=len(specs), desc=f"eval {label(env_name)}", unit="ep", enabled=show_progress)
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


def load_policy(run_dir: str, device: str = "cpu", deploy: dict[str, Any] | None = None) -> Policy:
    from tdsg_learning import agents

    return agents.load_policy(run_dir, device=device, deploy=deploy)
