"""Bench episodes pooled over seeds and each run's last evaluations: the success and episode counts
behind table.md's Wilson intervals, and its breakdowns by the random pairs' BFS distance and by suite task.

Kept apart from tables.py, which lays the tables out, because these open every evaluation report of
every run.
"""

from __future__ import annotations

import json
from typing import Any

import numpy as np

from tdsg_learning.experiments.config import BenchConfig, DatasetSpec, Job
from tdsg_learning.experiments.state import Paths

# Bins of BFS cell distance for the random set's breakdown: [6, 10), [10, 15), [15, ∞). A stitch
# trajectory spans 4 cells, so the farther bins are the pairs that need trajectories joined.
DISTANCE_BINS: tuple[int, ...] = (6, 10, 15)


def _bin_label(i: int) -> str:
    lo = DISTANCE_BINS[i]
    return f"{lo}-{DISTANCE_BINS[i + 1] - 1}" if i + 1 < len(DISTANCE_BINS) else f"≥{lo}"


def _pooled_tasks(
    cfg: BenchConfig, paths: Paths, results: list[dict[str, Any]], task_set: str, bucket_of
) -> list[dict[str, Any]]:
    """Episodes and successes per bucket for each (dataset, method label), pooled over the seeds and
    the last `table_last` evaluations of `task_set`. `bucket_of(dataset, task_id, entry)` maps one task entry
    of an evaluation report to a bucket index, or None to leave it out."""
    rows = []
    for d in cfg.datasets:
        for m in cfg.methods:
            wins: dict[int, int] = {}
            counts: dict[int, int] = {}
            for r in (r for r in results if r["dataset"] == d.name and r["label"] == m.label):
                edir = paths.eval_dir(Job(d, m, r["seed"]))
                for e in r.get("evaluations", {}).get(task_set, [])[-cfg.eval.table_last :]:
                    rep = json.loads((edir / f"step{e['step']}-{task_set}.json").read_text())
                    for task_id, t in rep["per_task"].items():
                        b = bucket_of(d, task_id, t)
                        if b is not None:
                            wins[b] = wins.get(b, 0) + int(t["successes"])
                            counts[b] = counts.get(b, 0) + int(t["episodes"])
            if counts:
                rows.append({"dataset": d.name, "method": m.label, "wins": wins, "episodes": counts})
    return rows


def success_by_distance(
    cfg: BenchConfig, paths: Paths, results: list[dict[str, Any]]
) -> list[dict[str, Any]]:
    """Random-set success per BFS-distance bin (index into DISTANCE_BINS) for each (dataset, method)."""
    from tdsg_learning.envs import parse_name
    from tdsg_learning.envs.maze import geometry

    mazes = {d.env: geometry(parse_name(d.env)[1]) for d in cfg.datasets}
    dist_to: dict[tuple[str, tuple[int, int]], np.ndarray] = {}  # BFS distances per (env, goal cell)

    def bin_of(d: DatasetSpec, task_id: str, t: dict[str, Any]) -> int | None:
        key = (d.env, tuple(t["goal_cell"]))
        if key not in dist_to:
            dist_to[key] = mazes[d.env].bfs_distances(key[1])
        b = int(np.searchsorted(DISTANCE_BINS, dist_to[key][tuple(t["start_cell"])], side="right")) - 1
        return b if b >= 0 else None  # None: closer than the random set's 6-cell minimum

    return _pooled_tasks(cfg, paths, results, "random", bin_of)


def success_by_suite_task(
    cfg: BenchConfig, paths: Paths, results: list[dict[str, Any]]
) -> list[dict[str, Any]]:
    """Suite success per task id (1..5) for each (dataset, method)."""
    return _pooled_tasks(cfg, paths, results, "suite", lambda d, task_id, t: int(task_id))


def _pooled_table(rows: list[dict[str, Any]], buckets: list[int], headers: list[str]) -> list[str]:
    lines = ["| dataset | method | " + " | ".join(headers) + " |", "|---|---|" + "---|" * len(headers)]
    for r in rows:
        cells = []
        for b in buckets:
            n = r["episodes"].get(b, 0)
            cells.append(f"{100 * r['wins'].get(b, 0) / n:.0f} ({n})" if n else "—")
        lines.append(f"| {r['dataset']} | {r['method']} | " + " | ".join(cells) + " |")
    return lines


def pooled_success(
    cfg: BenchConfig, paths: Paths, results: list[dict[str, Any]], task_set: str
) -> dict[tuple[str, str], tuple[int, int]]:
    """(successes, episodes) per (dataset, method label), pooled over seeds and the last evaluations."""
    rows = _pooled_tasks(cfg, paths, results, task_set, lambda d, task_id, t: 0)
    return {(r["dataset"], r["method"]): (r["wins"].get(0, 0), r["episodes"].get(0, 0)) for r in rows}


def breakdown_lines(cfg: BenchConfig, paths: Paths, results: list[dict[str, Any]]) -> list[str]:
    """Random-set success by pair distance and suite success per task (each only when recorded)."""
    lines: list[str] = []
    last = cfg.eval.table_last
    by_dist = success_by_distance(cfg, paths, results)
    if by_dist:
        lines += [
            "",
            "Random-set success by BFS cell distance of the pair, pooled over seeds and the last "
            f"{last} evaluations: % (episodes)",
            "",
            *_pooled_table(
                by_dist,
                list(range(len(DISTANCE_BINS))),
                [f"{_bin_label(i)} cells" for i in range(len(DISTANCE_BINS))],
            ),
        ]
    by_task = success_by_suite_task(cfg, paths, results)
    if by_task:
        ids = sorted({b for r in by_task for b in r["episodes"]})
        lines += [
            "",
            f"Suite success per task, pooled over seeds and the last {last} evaluations: % (episodes)",
            "",
            *_pooled_table(by_task, ids, [f"task {i}" for i in ids]),
        ]
    return lines
