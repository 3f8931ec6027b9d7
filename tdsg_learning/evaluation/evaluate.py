"""`tdsg eval`: evaluate a trained run on a maze (the env's 5-task suite or held-out random pairs).

Rollouts are in `rollouts`, statistics (95% Wilson score intervals, per task
and overall) in `stats`, videos and figures in `tdsg_learning.viz`.

Outputs, in the run directory unless told otherwise: `eval.json` (or
`eval-<tasks>.json` for the other task sets), one GIF per task under `videos/`
(beside it, on a camera env or when asked, a PNG strip of the sim camera's frames along the same
rollout and the goal's frame), and a figure in the style of the paper's Figure 4 (maze, dataset states,
anchors, one rollout with its subgoals) under `figures/`.
"""

from __future__ import annotations

import functools
import json
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np

from tdsg_learning.envs import tasks
from tdsg_learning.envs.registry import is_visual, label
from tdsg_learning.evaluation.recording import record_rollouts
from tdsg_learning.evaluation.rollouts import (
    DEFAULT_BATCH,
    EpisodeSpec,
    Policy,
    PolicyFactory,
    episode_specs,
    load_policy,
    run_parallel,
)
from tdsg_learning.evaluation.stats import summarize
from tdsg_learning.util import atomic
from tdsg_learning.viz.figure4 import figure4
from tdsg_learning.viz.media import Rollout, evenly, write_frame_strip, write_gif

CAMERA_STRIP_FRAMES = 6  # camera frames per strip on a camera env (the first and last state included)


def eval_filename(task_set: str, env_name: str | None = None) -> str:
    """`eval.json` for the suite (the run directory contract), `eval-<set>.json` for the others.

    With `env_name` (an env other than the run's own): `eval-<env label>[-<set>].json`, so an
    evaluation on another maze no longer overwrites the run's own eval.json."""
    stem = "eval" if env_name is None else f"eval-{label(env_name)}"
    return f"{stem}.json" if task_set == "suite" else f"{stem}-{task_set}.json"


def foreign_env(run_dir: Path, env_name: str) -> str | None:
    """`env_name` when it is not the env the run in `run_dir` was trained on, else None.

    None too for a directory without config.json (an oracle's output directory). The run's own
    map env counts as its own under any name (the original map file, the run's copy, another file
    of the same layout)."""
    from tdsg_learning.envs import map_runs, registry
    from tdsg_learning.training import rundir

    record_path = Path(run_dir) / rundir.CONFIG
    if not record_path.is_file():
        return None
    trained = str(rundir.read_json(record_path).get("env"))
    if env_name == trained:
        return None
    try:
        return None if registry.same_env(map_runs.env_for_run(run_dir, trained), env_name) else env_name
    except ValueError:  # the run's map copy does not load: the env evaluated is not its own
        return env_name


def dataset_xy(run_dir: Path) -> np.ndarray | None:
    """Body xy of the run's training dataset (the record's "dataset" path), or None when unavailable."""
    from tdsg_learning.training import rundir

    if not (run_dir / rundir.CONFIG).is_file():  # e.g. an --oracle evaluation: no run behind it
        return None
    path = rundir.dataset_path(run_dir)
    if path is None:
        return None
    from tdsg_learning.data import dataset

    return np.asarray(dataset.load(path).observations[:, :2], dtype=np.float64)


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
    min_bfs: int | None = None,
    deploy: dict[str, Any] | None = None,
    camera_frames: int | None = None,
) -> dict[str, Any]:
    """Evaluate the run in `run_dir` and write eval.json (+ videos and the Figure-4 plot).

    `policy_factory` (picklable, no arguments) replaces `policy.load(run_dir)`,
    e.g. for scripted reference policies. `out` overrides the JSON path. `deploy`: deployment
    settings over the run's config (`policy.load`'s); recorded in the report either way.
    `camera_frames`: frames per camera strip beside each GIF (None: CAMERA_STRIP_FRAMES on a camera
    env, none on a state env, where the sim camera renders them for the strip alone; 0: none).
    """
    strip = (CAMERA_STRIP_FRAMES if is_visual(env_name) else 0) if camera_frames is None else camera_frames
    if strip < 0:
        raise ValueError(f"camera_frames {camera_frames}: must be >= 0")
    run_dir = Path(run_dir)
    factory = policy_factory or functools.partial(load_policy, str(run_dir), "cpu", deploy)
    specs = episode_specs(env_name, task_set, episodes, seed, min_bfs)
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
        # The pairs' minimum BFS cell distance (random and far sets).
        "min_bfs": None if task_set == "suite" else (tasks.MIN_BFS[task_set] if min_bfs is None else min_bfs),
        "max_steps": int(max_steps) if max_steps is not None else None,
        "workers": workers,
        "deploy": dict(deploy or {}),
        "wall_s": round(wall, 2),
        **summary,
        "episodes_detail": [asdict(r) for r in results],
    }
    if render or figure:
        media = _media(factory(), run_dir, env_name, task_set, specs, render, figure, max_steps, strip)
        report.update(media)
    default = eval_filename(task_set, foreign_env(run_dir, env_name))  # per env for another maze
    out_path = Path(out) if out is not None else run_dir / default
    atomic.atomic_write_text(out_path, json.dumps(report, indent=1))
    report["path"] = str(out_path)
    return report


def _media(
    pol: Policy,
    run_dir: Path,
    env_name: str,
    task_set: str,
    specs: list[EpisodeSpec],
    render: bool,
    figure: bool,
    max_steps: int | None,
    strip: int = 0,
) -> dict[str, Any]:
    """One rollout per chosen task, re-run in this process: the GIFs (`videos`), with `strip` > 0 a
    strip of that many camera frames beside each (`camera_frames`: path, steps), and the Figure-4
    plot of the first (`figure`), for the report."""
    media: dict[str, Any] = {}
    tag = "" if task_set == "suite" else f"-{task_set}"
    name = label(env_name)  # a map env's full name is a path: not a file name
    first = {}
    for s in specs:
        first.setdefault(s.task_id, s)
    # Videos for every suite task; for random pairs only the first 5 (50 GIFs tell nothing more).
    chosen = list(first.values()) if task_set == "suite" else list(first.values())[:5]
    videos, strips, fig_rollout = {}, {}, None
    recorded = record_rollouts(
        pol, env_name, chosen, render=render, max_steps=max_steps, camera_frames=render and strip > 0
    )
    for s, ro in zip(chosen, recorded, strict=True):
        if render:
            vpath = run_dir / "videos" / f"{name}{tag}-task{s.task_id}.gif"
            write_gif(ro.frames, vpath)
            videos[str(s.task_id)] = str(vpath)
        if ro.camera:
            cpath = run_dir / "videos" / f"{name}{tag}-task{s.task_id}-camera.png"
            strips[str(s.task_id)] = _camera_strip(ro, cpath, strip)
        if fig_rollout is None:
            fig_rollout = (s, ro)
    media["videos"] = videos
    if strips:
        media["camera_frames"] = strips
    if figure and fig_rollout is not None:
        s, ro = fig_rollout
        fpath = run_dir / "figures" / f"{name}{tag}-figure4.png"
        anchors = getattr(pol, "anchor_observations", None)
        figure4(
            fpath,
            env_name,
            ro,
            dataset_xy(run_dir),
            None if anchors is None else np.asarray(anchors)[:, :2],
            title=f"{getattr(pol, 'method', '')} {name} task {s.task_id}: "
            f"{'success' if ro.success else 'failure'}",
        )
        media["figure"] = str(fpath)
    return media


def _camera_strip(ro: Rollout, path: Path, count: int) -> dict[str, Any]:
    """Write `count` of the rollout's camera frames (evenly spaced) and its goal frame as one PNG;
    returns its record for eval.json: the path and the step of each frame."""
    pick = evenly(len(ro.camera), count)
    write_frame_strip([ro.camera[k] for k in pick], path, goal=ro.camera_goal)
    return {"path": str(path), "steps": [int(ro.camera_steps[k]) for k in pick]}
