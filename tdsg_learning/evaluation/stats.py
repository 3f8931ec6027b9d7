"""Success statistics of an evaluation: Wilson 95% intervals, per-task and overall rates."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from tdsg_learning.evaluation.rollouts import EpisodeResult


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
        "falls": int(sum(r.fell for r in results)),  # legged bodies: episodes in which the body fell
        "per_task": per_task,
    }
