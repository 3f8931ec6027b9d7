"""What every anchor method shares: the `AnchorSet` result, input checks, member distances, file I/O.

Alg. 2 (`greedy`) and k-means (`kmeans`) both build an `AnchorSet` through `finish`.
"""

from __future__ import annotations

import json
import os
import zipfile
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from tdsg_learning.util import atomic
from tdsg_learning.util.atomic import tmp_beside

if TYPE_CHECKING:
    import torch

METHODS = ("tdsg", "kmeans1x", "kmeans2x")


@dataclass
class AnchorSet:
    """The result of an anchor selection: which dataset states are anchors, and who belongs to whom."""

    method: str  # "tdsg" (Alg. 2) or "kmeans"
    indices: np.ndarray  # [K] int64: dataset index of the final anchor of each cluster, in cluster order
    assignment: np.ndarray  # [N] int64: cluster of every dataset state (0..K-1)
    greedy_indices: np.ndarray  # tdsg: greedy-pass anchors in creation order; kmeans: k-means++/random seeds
    delta: float | None  # the δ threshold (tdsg); None for k-means
    n_states: int  # N, the number of dataset states
    max_member_distance: float  # max over states of ‖h_i − h_anchor(cluster(i))‖ (final anchors)
    mean_member_distance: float  # mean of the same distance
    max_member_distance_initial: float | None  # the same to the greedy anchors (≤ δ); None for k-means
    seconds: float  # wall time of the selection
    extra: dict = field(default_factory=dict)  # method facts (k-means iterations, requested count, ...)

    @property
    def count(self) -> int:
        return int(self.indices.shape[0])

    def summary(self) -> dict:
        """Plain-JSON report: anchor count, fraction of the dataset, member-to-anchor distances, timing."""
        sizes = np.bincount(self.assignment, minlength=self.count)
        return {
            "method": self.method,
            "count": self.count,
            "fraction": self.count / max(self.n_states, 1),
            "n_states": self.n_states,
            "delta": self.delta,
            "max_member_distance": self.max_member_distance,
            "mean_member_distance": self.mean_member_distance,
            "max_member_distance_initial": self.max_member_distance_initial,
            "cluster_size_min": int(sizes.min()) if sizes.size else 0,
            "cluster_size_median": float(np.median(sizes)) if sizes.size else 0.0,
            "cluster_size_max": int(sizes.max()) if sizes.size else 0,
            "seconds": self.seconds,
            **self.extra,
        }


def validate_h(h: np.ndarray, delta: float | None) -> np.ndarray:
    h = np.asarray(h)
    if h.ndim != 2 or h.shape[0] == 0 or h.shape[1] == 0:
        raise ValueError(f"anchors: h must be a non-empty [N, dim] array, got shape {h.shape}")
    if h.dtype not in (np.float32, np.float64):
        h = h.astype(np.float64)
    if not np.isfinite(h).all():
        bad = int(np.flatnonzero(~np.isfinite(h).all(axis=1))[0])
        raise ValueError(f"anchors: h has non-finite values (first at state {bad})")
    if delta is not None and not (np.isfinite(delta) and delta > 0):
        raise ValueError(f"anchors: delta must be a finite number > 0, got {delta!r}")
    return h


def row_norm(x: np.ndarray) -> np.ndarray:
    """Euclidean norm of each float64 row, the one distance formula every decision uses."""
    return np.linalg.norm(x, axis=-1)


def member_distances(
    h: np.ndarray, assignment: np.ndarray, *points: np.ndarray, chunk: int = 16384
) -> list[np.ndarray]:
    """For each points array P: ‖h_i − P[assignment_i]‖ in float64, in one chunked pass over h."""
    outs = [np.empty(h.shape[0], np.float64) for _ in points]
    for c0 in range(0, h.shape[0], chunk):
        sl = slice(c0, c0 + chunk)
        x = h[sl].astype(np.float64)
        a = assignment[sl]
        for out, p in zip(outs, points, strict=True):
            out[sl] = row_norm(x - p[a])
    return outs


def first_argmin_per_cluster(values: np.ndarray, assignment: np.ndarray, n_clusters: int) -> np.ndarray:
    """For every cluster, the lowest dataset index among its members with the smallest value."""
    best = np.full(n_clusters, np.inf)
    np.minimum.at(best, assignment, values)
    hit = np.flatnonzero(values == best[assignment])
    first = np.full(n_clusters, values.shape[0], np.int64)
    np.minimum.at(first, assignment[hit], hit)
    if (first == values.shape[0]).any():
        raise ValueError("anchors: a cluster has no members")
    return first


def finish(
    method: str,
    h: np.ndarray,
    indices: np.ndarray,
    assignment: np.ndarray,
    initial: np.ndarray,
    delta: float | None,
    seconds: float,
    extra: dict,
) -> AnchorSet:
    """Attach the report (member-to-anchor distances) to a selection."""
    if method == "tdsg":
        d_final, d_init = member_distances(
            h, assignment, h[indices].astype(np.float64), h[initial].astype(np.float64)
        )
        max_init = float(d_init.max())
    else:
        (d_final,) = member_distances(h, assignment, h[indices].astype(np.float64))
        max_init = None  # k-means seeds do not define the final clusters
    return AnchorSet(
        method=method,
        indices=indices.astype(np.int64),
        assignment=assignment.astype(np.int64),
        greedy_indices=initial.astype(np.int64),
        delta=delta,
        n_states=int(h.shape[0]),
        max_member_distance=float(d_final.max()),
        mean_member_distance=float(d_final.mean()),
        max_member_distance_initial=max_init,
        seconds=seconds,
        extra=extra,
    )


def nearest(
    query: torch.Tensor, anchor_h: torch.Tensor, anchor_sqnorm: torch.Tensor | None = None
) -> torch.Tensor:
    """Nearest anchor of each query row (torch tensors, any device): the h_sub → h^a_sub swap of §4.4.1.

    Uses ‖a‖² − 2q·a (the ‖q‖² term does not change the argmin); pass the
    precomputed `anchor_sqnorm` [K] to skip recomputing it every batch.
    """
    if anchor_sqnorm is None:
        anchor_sqnorm = (anchor_h * anchor_h).sum(-1)
    return (anchor_sqnorm - 2.0 * query @ anchor_h.T).argmin(-1)


def save(path: str | os.PathLike, anchors: AnchorSet, **arrays: np.ndarray) -> None:
    """Write an AnchorSet (plus extra arrays, e.g. anchor_h, anchor_observations) to .npz atomically."""
    path = Path(path)
    meta = {k: v for k, v in asdict(anchors).items() if not isinstance(v, np.ndarray)}
    payload = {
        "indices": anchors.indices,
        "assignment": anchors.assignment,
        "greedy_indices": anchors.greedy_indices,
        "meta_json": np.array(json.dumps(meta)),
        **arrays,
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = tmp_beside(path)
    try:
        with open(tmp, "wb") as f:  # a file object: np.savez would append ".npz" to a name
            np.savez(f, **payload)
        os.chmod(tmp, 0o644)
        atomic.replace(tmp, path)  # fsynced before the rename
    finally:
        tmp.unlink(missing_ok=True)


def load(path: str | os.PathLike) -> tuple[AnchorSet, dict[str, np.ndarray]]:
    """Read what `save` wrote: the AnchorSet and a dict of the extra arrays (errors name the file)."""
    try:
        with np.load(path, allow_pickle=False) as z:
            missing = {"indices", "assignment", "greedy_indices", "meta_json"} - set(z.files)
            if missing:
                raise ValueError(f"{path}: not an anchors file, missing {sorted(missing)}")
            meta = json.loads(str(z["meta_json"]))
            anchors = AnchorSet(
                indices=z["indices"], assignment=z["assignment"], greedy_indices=z["greedy_indices"], **meta
            )
            extra = {
                k: z[k] for k in z.files if k not in {"indices", "assignment", "greedy_indices", "meta_json"}
            }
    except (OSError, EOFError, ValueError, TypeError, zipfile.BadZipFile) as exc:
        if str(path) in str(exc):
            raise
        raise ValueError(f"{path}: not a readable anchors file ({type(exc).__name__}: {exc})") from None
    return anchors, extra
