"""Success statistics of an evaluation: Wilson 95% intervals, per-task and overall rates."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from tdsg_learning.evaluation.rollouts import EpisodeResult
from tdsg_learning.util.intervals import wilson_interval  # noqa: F401 - stats.wilson_interval is the API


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
