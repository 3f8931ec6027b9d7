"""K-means on TD states, the comparison method of §6.4 / Figure 6 (k-means with 1× and 2× centroids).

Lloyd's algorithm in torch (float32 matrix products, chunked), seeded:
- Lloyd's iterations use a random subsample of `fit_size` states (default
  200k; all states when fewer), then every state is assigned to its nearest
  final centroid: an iteration costs N·k·dim multiply-adds (~100 GFLOP for
  1M × 1.5k × 32; 1× with 10 iterations took ~50 s on 2 loaded cores).
- init "kmeans++": k-means++ (D²) seeding on a random subsample of
  max(16·k, 4096) fitting states (seeding is k sequential passes);
  "random": k distinct random fitting states.
- each iteration assigns every state to its nearest centroid and moves each
  centroid to the mean of its members; a centroid left without members is
  moved to the state currently farthest from its own centroid (the usual
  repair), so all k clusters stay in use. Stops early when no state changes.
- the result is an `AnchorSet` like Alg. 2's: `assignment` from the final
  centroids, `indices[j]` = the member of cluster j nearest centroid j (ties:
  lowest index), so anchors are dataset states as the high level needs.
  `greedy_indices` holds the seed states. A cluster that ends empty after the
  final assignment (possible only in degenerate data, e.g. many duplicates) is
  dropped, so `count` can be below k (`extra["requested"]` keeps k).
"""

from __future__ import annotations

import time

import numpy as np
import torch
from threadpoolctl import threadpool_limits

from tdsg_learning.anchors.common import (
    AnchorSet,
    finish,
    first_argmin_per_cluster,
    member_distances,
    validate_h,
)


def _assign(
    x: torch.Tensor, x_sq: torch.Tensor, c: torch.Tensor, chunk: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """Nearest centroid of every row and its squared distance (float32, clamped at 0)."""
    c_sq = (c * c).sum(-1)
    labels = torch.empty(x.shape[0], dtype=torch.long, device=x.device)
    dist = torch.empty(x.shape[0], dtype=x.dtype, device=x.device)
    for c0 in range(0, x.shape[0], chunk):
        xs = x[c0 : c0 + chunk]
        d = torch.addmm(c_sq[None, :], xs, c.T, alpha=-2.0)
        m, j = d.min(dim=1)
        labels[c0 : c0 + chunk] = j
        dist[c0 : c0 + chunk] = (m + x_sq[c0 : c0 + chunk]).clamp_min(0.0)
    return labels, dist


def _kmeanspp(x: np.ndarray, k: int, rng: np.random.Generator) -> np.ndarray:
    """k-means++ seeding (D² sampling) on the rows of x [m, dim]; returns k distinct row indices."""
    m = x.shape[0]
    x_sq = np.einsum("ij,ij->i", x, x).astype(np.float64)
    chosen = np.empty(k, np.int64)
    chosen[0] = int(rng.integers(m))
    d2 = np.maximum(x_sq - 2.0 * (x @ x[chosen[0]]) + x_sq[chosen[0]], 0.0)
    d2[chosen[0]] = 0.0
    for t in range(1, k):
        cum = np.cumsum(d2)
        total = float(cum[-1])
        if total <= 0.0:
            # Fewer distinct points than k: the rest are arbitrary states not chosen yet.
            rest = np.setdiff1d(np.arange(m), chosen[:t])
            chosen[t:] = rng.choice(rest, size=k - t, replace=False)
            break
        pick = min(int(np.searchsorted(cum, rng.random() * total, side="right")), m - 1)
        chosen[t] = pick
        d2 = np.minimum(d2, np.maximum(x_sq - 2.0 * (x @ x[pick]) + x_sq[pick], 0.0))
        d2[pick] = 0.0
    return chosen


def kmeans(
    h: np.ndarray,
    k: int,
    seed: int = 0,
    iters: int = 20,
    init: str = "kmeans++",
    fit_size: int = 200_000,
    device: str = "cpu",
    chunk: int = 16384,
) -> AnchorSet:
    """K-means with k centroids on TD states h [N, dim]; anchors = the member nearest each centroid.

    Lloyd iterations run on a random subsample of `fit_size` states (all of
    them when N ≤ fit_size; k-means on 1M states costs N·k·dim per iteration),
    then every state is assigned to its nearest final centroid.
    """
    t0 = time.perf_counter()
    h = validate_h(h, None)
    n = h.shape[0]
    if not 1 <= k <= min(n, fit_size):
        raise ValueError(f"kmeans: k must be in 1..{min(n, fit_size)} (states, fit_size), got {k}")
    if iters < 0:
        raise ValueError(f"kmeans: iters must be ≥ 0, got {iters}")
    rng = np.random.default_rng(seed)
    h32 = np.ascontiguousarray(h, dtype=np.float32)
    fit_idx = np.sort(rng.choice(n, size=fit_size, replace=False)) if fit_size < n else np.arange(n)
    if init == "kmeans++":
        # Seeding is k sequential passes: run it on a subsample of the fitting set.
        m = min(fit_idx.size, max(16 * k, 4096))
        pool = np.sort(rng.choice(fit_idx, size=m, replace=False)) if m < fit_idx.size else fit_idx
        with threadpool_limits(limits=1, user_api="blas"):
            seeds = pool[_kmeanspp(h32[pool], k, rng)]
    elif init == "random":
        seeds = np.sort(rng.choice(fit_idx, size=k, replace=False))
    else:
        raise ValueError(f"kmeans: init must be 'kmeans++' or 'random', got {init!r}")
    x = torch.as_tensor(h32[fit_idx], device=device)
    x_sq = (x * x).sum(-1)
    centroids = torch.as_tensor(h32[seeds], device=device).clone()
    labels, dist = _assign(x, x_sq, centroids, chunk)
    done = 0
    for _ in range(iters):
        sums = torch.zeros_like(centroids).index_add_(0, labels, x)
        counts = torch.bincount(labels, minlength=k).to(x.dtype)
        empty = torch.nonzero(counts == 0).flatten()
        centroids = sums / counts.clamp_min(1.0)[:, None]
        if empty.numel():
            # Repair: an empty cluster restarts at the state farthest from its current centroid.
            centroids[empty] = x[torch.topk(dist, int(empty.numel())).indices]
        new_labels, dist = _assign(x, x_sq, centroids, chunk)
        done += 1
        changed = int((new_labels != labels).sum())
        labels = new_labels
        if changed == 0 and empty.numel() == 0:
            break
    if fit_idx.size < n:
        x_all = torch.as_tensor(h32, device=device)
        labels, _ = _assign(x_all, (x_all * x_all).sum(-1), centroids, chunk)
    used, assignment = np.unique(labels.cpu().numpy().astype(np.int64), return_inverse=True)
    cent = centroids.double().cpu().numpy()[used]
    (d_cent,) = member_distances(h, assignment, cent)
    indices = first_argmin_per_cluster(d_cent, assignment, used.shape[0])
    extra = {
        "requested": int(k),
        "iterations": done,
        "init": init,
        "seed": int(seed),
        "fit_size": int(fit_idx.size),
    }
    return finish("kmeans", h, indices, assignment, seeds, None, time.perf_counter() - t0, extra)
