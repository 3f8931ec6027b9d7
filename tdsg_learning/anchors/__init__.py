"""Anchor states: Alg. 2 (`greedy.select`) or k-means with 1× / 2× as many centroids (§6.4).

`build(h, AnchorConfig(...))` picks the method (`anchor_method: "tdsg" | "kmeans1x" | "kmeans2x"`);
`common` holds the `AnchorSet` result and its `.npz` I/O.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from tdsg_learning.anchors.common import METHODS, AnchorSet, load, nearest, save, validate_h
from tdsg_learning.anchors.greedy import greedy_pass, refine, select
from tdsg_learning.anchors.kmeans import kmeans

__all__ = [
    "METHODS",
    "AnchorConfig",
    "AnchorSet",
    "build",
    "greedy_pass",
    "kmeans",
    "load",
    "nearest",
    "refine",
    "save",
    "select",
]


@dataclass
class AnchorConfig:
    """How the high level's subgoal candidates are chosen (Table 3 / §6.4 switches)."""

    anchor_method: str = "tdsg"  # "tdsg" = Alg. 2; "kmeans1x" / "kmeans2x" = k-means, 1× / 2× its count
    delta: float = 20.0  # δ of Alg. 2 in TD units (paper/code: 20 antmaze & kitchen, 4 fetch)
    block_size: int = 128  # states per block of the fast greedy pass (speed only; same result for any)
    kmeans_iters: int = 20  # Lloyd iterations of k-means (stops early when no state changes cluster)
    kmeans_init: str = "kmeans++"  # "kmeans++" (on a subsample) or "random" (distinct random states)
    kmeans_fit_size: int = 200_000  # states the Lloyd iterations run on (a random subsample; all if fewer)
    seed: int = 0  # seed of k-means initialisation


def build(h: np.ndarray, cfg: AnchorConfig, device: str = "cpu") -> AnchorSet:
    """Anchors by `cfg.anchor_method`; k-means uses 1× / 2× the TDSG anchor count for `cfg.delta` (§6.4)."""
    if cfg.anchor_method not in METHODS:
        raise ValueError(f"anchor_method must be one of {METHODS}, got {cfg.anchor_method!r}")
    if cfg.anchor_method == "tdsg":
        return select(h, cfg.delta, cfg.block_size)
    h = validate_h(h, cfg.delta)
    greedy, _ = greedy_pass(h, cfg.delta, cfg.block_size)
    multiple = 1 if cfg.anchor_method == "kmeans1x" else 2
    # 2× the TDSG count can exceed the number of states on tiny datasets: cap it (extra["requested"] says so).
    k = min(multiple * greedy.shape[0], h.shape[0], cfg.kmeans_fit_size)
    result = kmeans(
        h,
        k,
        seed=cfg.seed,
        iters=cfg.kmeans_iters,
        init=cfg.kmeans_init,
        fit_size=cfg.kmeans_fit_size,
        device=device,
    )
    result.delta = float(cfg.delta)
    result.extra["tdsg_count"] = int(greedy.shape[0])
    result.extra["multiple"] = multiple
    result.extra["requested"] = int(multiple * greedy.shape[0])
    return result
