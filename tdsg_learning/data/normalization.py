"""Observation normalisation from dataset statistics (an agent's `obs_norm` config field).

Networks see (s − mean) / std per observation dimension, goals alike (a goal is an observation).
The statistics are computed once from the training dataset, written into the run's config.json
(`obs_stats`) and applied by the Policy at its numpy boundary, so evaluation, diagnosis and the
ROS nodes feed the networks exactly what training fed them. Files (anchors, planning states) keep
raw observations: they are read by people and plots.

Why: the ant's observation mixes world xy (±12 m), a height near 0.5 and joint velocities of
±10 rad/s; unscaled, the first layer of every network spends its capacity on the wide ranges.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

# A dimension that hardly varies in the data (e.g. a constant z in a flat maze) keeps a unit-ish
# scale instead of blowing its noise up to unit variance.
STD_FLOOR = 1e-2


@dataclass(frozen=True)
class ObsStats:
    """Per-dimension mean and std of a dataset's observations."""

    mean: np.ndarray  # [obs_dim] float32
    std: np.ndarray  # [obs_dim] float32, ≥ STD_FLOOR

    @staticmethod
    def fit(observations: np.ndarray) -> ObsStats:
        obs = np.asarray(observations, dtype=np.float64)
        mean = obs.mean(axis=0)
        std = np.maximum(obs.std(axis=0), STD_FLOOR)
        return ObsStats(mean.astype(np.float32), std.astype(np.float32))

    def normalize(self, x: np.ndarray) -> np.ndarray:
        return ((np.asarray(x, dtype=np.float32) - self.mean) / self.std).astype(np.float32)

    def denormalize(self, x: np.ndarray) -> np.ndarray:
        return (np.asarray(x, dtype=np.float32) * self.std + self.mean).astype(np.float32)

    def normalize_tensor(self, x: torch.Tensor) -> torch.Tensor:
        mean = torch.as_tensor(self.mean, device=x.device, dtype=x.dtype)
        std = torch.as_tensor(self.std, device=x.device, dtype=x.dtype)
        return (x - mean) / std

    def to_json(self) -> dict[str, list[float]]:
        return {"mean": [float(v) for v in self.mean], "std": [float(v) for v in self.std]}

    @staticmethod
    def from_json(raw: Any, obs_dim: int, where: str) -> ObsStats:
        """Parse config.json's `obs_stats`; ValueError naming `where` unless it is well formed."""
        if not isinstance(raw, dict) or set(raw) != {"mean", "std"}:
            raise ValueError(f"{where}: 'obs_stats' must be an object with 'mean' and 'std' lists")
        out = []
        for key in ("mean", "std"):
            v = raw[key]
            ok = isinstance(v, list) and len(v) == obs_dim
            ok = ok and all(_finite_number(x) for x in v)
            if not ok:
                raise ValueError(f"{where}: 'obs_stats.{key}' must be {obs_dim} finite numbers")
            out.append(np.asarray(v, dtype=np.float32))
        if (out[1] <= 0).any():
            raise ValueError(f"{where}: 'obs_stats.std' must be > 0 in every dimension")
        return ObsStats(out[0], out[1])


def _finite_number(x: Any) -> bool:
    return isinstance(x, int | float) and not isinstance(x, bool) and math.isfinite(x)


def from_record(record: dict[str, Any], where: str = "config.json") -> ObsStats | None:
    """The run's statistics, or None for a run trained on raw observations (every older run)."""
    raw = record.get("obs_stats")
    if raw is None:
        if (record.get("config") or {}).get("obs_norm"):
            raise ValueError(f"{where}: config.obs_norm is true but the record has no 'obs_stats'")
        return None
    return ObsStats.from_json(raw, int(record["obs_dim"]), where)
