"""Anchor states by Alg. 2 (paper §4.3): the greedy δ pass and the distance-weighted refinement.

`select(h, delta)` runs Alg. 2 on the TD states h = ψ(s) of the whole dataset:
a greedy δ-threshold pass in dataset order followed by the distance-weighted
refinement. `build(h, AnchorConfig(...))` picks between that and k-means with
1× / 2× as many centroids (`anchor_method: "tdsg" | "kmeans1x" | "kmeans2x"`).

How the paper's text is read where it leaves details open
----------------------------------------------------------
Greedy pass (Alg. 2, first loop; §4.3 steps 1-3):
- State 0 creates anchor 0 (cluster 0). Each later state i, in dataset order,
  is compared with every anchor created so far. Anchors are the greedy anchors
  a_k = h of the state that created cluster k (never the refined ones).
- k = the nearest anchor; on an exact tie the earliest-created anchor wins
  (argmin's first index).
- If ‖h_i − a_k‖ > δ, h_i creates a new anchor and cluster (strict ">", as in
  "if d_k > δ"); a state at exactly δ joins. Otherwise h_i joins cluster k: the
  pseudocode's "A_k ← A_k ∪ {h_i}" sits before "end if" but the text says it is
  the else branch ("If the distance is within the threshold δ, h_i is assigned
  to the cluster of the nearest anchor state").
- A state joins the nearest anchor *existing when it is visited*; an anchor
  created later may lie closer to it. That is what the sequential algorithm
  does, and it is kept. Consequences, both checked in the tests: every state is
  within δ of the anchor of its cluster (so within δ of some greedy anchor), and
  greedy anchors are pairwise more than δ apart.
Refinement (Alg. 2, second loop):
- h_center = mean of all states; W_i = 1 / ‖h_i − h_center‖;
  μ_j = Σ_{i∈A_j} W_i h_i / Σ_{i∈A_j} W_i. The pseudocode's denominator
  "Σ (h_i)" is a typo for Σ W(h_i): the text calls μ_j a weighted mean.
- A member exactly at the centre has infinite weight; the weighted mean then
  tends to that member, so μ_j = h_center and that member (the first of its
  duplicates) is the final anchor of its cluster.
- Final anchor j = the member of A_j nearest μ_j; ties → lowest dataset index.
  Output order = cluster order = creation order of the greedy anchors.
Arithmetic (what "identical to the sequential algorithm" means bit for bit):
- Every decision uses float64 Euclidean distances of the input values,
  `np.linalg.norm(x - y, axis=-1)` on float64 rows. h_center is
  `np.mean(h, axis=0, dtype=np.float64)`; the sums of μ_j accumulate in
  dataset order (np.bincount adds its inputs in index order).

How it is fast (1M × 32 states with ~1.5k anchors in a few seconds on 2 cores)
------------------------------------------------------------------------------
The greedy pass is sequential in principle, but only states that create an
anchor need sequential treatment. States are processed in blocks of
consecutive indices (consecutive states of a trajectory are close):
1. Prune: only anchors within r + δ of the block's centroid (r = block radius)
   can lie within δ of a block member (triangle inequality).
2. Filter: squared distances from the block to those anchors in float32 with
   one matrix product, ‖x‖² + ‖a‖² − 2x·a, on coordinates centred at the block
   centroid (small magnitudes, small rounding). A rigorous rounding bound `err`
   on |float32 value − exact value| (inputs rounded to float32, length-32 dot
   products, the two additions; taken 3× larger than the derivation) gives, per
   state, a candidate set (value ≤ row minimum + 2·err) that surely contains
   the exact nearest anchor, and tells states surely within δ of an anchor
   from states surely farther than δ from all of them.
   - If every state of the block is surely covered (most blocks), no anchor
     can be created in it: each state takes its nearest candidate, and exact
     float64 distances are computed only for states with several candidates.
   - Otherwise the exact distance to each candidate pair is computed (a state
     surely farther than δ from all anchors needs none) and step 3 runs.
3. Sequential part: walk the block in order; the first state whose exact
   nearest existing anchor is farther than δ creates a new anchor, whose exact
   distance to every later state of the block replaces those states' best
   where strictly smaller (later anchors lose ties). Repeat from the next state
   that is still uncovered. The Python loop runs once per new anchor, not once
   per state.
The block products are tiny, so BLAS runs single-threaded here (threadpoolctl):
threads cost more than they give and spin on a loaded machine. Shuffled data
(no locality, pruning useless) stays exact and costs ~3× more.
The refinement is vectorised with np.add.at / np.bincount (no per-cluster loop).
"""

from __future__ import annotations

import time

import numpy as np
from threadpoolctl import threadpool_limits

from tdsg_learning.anchors.common import (
    AnchorSet,
    finish,
    first_argmin_per_cluster,
    member_distances,
    row_norm,
    validate_h,
)

# Unit roundoff of float32: the rounding bound of the float32 filter is a multiple of it.
_U32 = float(np.finfo(np.float32).eps) / 2.0


# 3× the derived coefficient (≈ 37 u for 32-dim inputs, see _err_bound): room for BLAS blocking/FMA variants.
_ERR_COEF = 128.0


# Relative slack on δ² comparisons for the float64 rounding of the exact distances themselves.
_REL64 = 1e-9


def _err_bound(s: float) -> float:
    """Bound on |float32 ‖x‖²+‖a‖²−2x·a − exact ‖x−a‖²| for centred inputs with ‖x_c‖ + ‖a_c‖ ≤ s.

    Rounding the centred inputs to float32 moves ‖x − a‖ by ≤ u·s, i.e. ‖x − a‖²
    by ≤ 3u·s²; the length-n float32 dot products err by ≤ γ_n·‖x‖‖a‖ (norms
    alike) and the two additions by ≤ 2u·s², together ≈ (n + 5)·u·s² with
    n = 32. _ERR_COEF = 128 covers that with a 3× margin.
    """
    return _ERR_COEF * _U32 * s * s


def greedy_pass(h: np.ndarray, delta: float, block_size: int = 128) -> tuple[np.ndarray, np.ndarray]:
    """First loop of Alg. 2, exactly: (greedy anchor indices in creation order, cluster of every state)."""
    h = validate_h(h, delta)
    if block_size < 1:
        raise ValueError(f"anchors: block_size must be ≥ 1, got {block_size}")
    # The block products are small: BLAS threads cost more than they give (and spin on a loaded machine).
    with threadpool_limits(limits=1, user_api="blas"):
        return _greedy_blocks(h, float(delta), block_size)


def _exact_nearest(
    xb: np.ndarray, anchors64: np.ndarray, rows: np.ndarray, cols: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Each row's exact nearest anchor among candidate (row, anchor) pairs sorted by row; ties: lowest index.

    Returns (rows, their exact distance, their anchor), one entry per distinct row.
    """
    d = row_norm(xb[rows] - anchors64[cols])
    if rows.size > 1 and not (rows[1:] != rows[:-1]).all():
        order = np.lexsort((cols, d, rows))
        rows_o = rows[order]
        first = np.ones(order.size, bool)
        first[1:] = rows_o[1:] != rows_o[:-1]
        pick = order[first]
        return rows[pick], d[pick], cols[pick]
    return rows, d, cols


class _Anchors:
    """The greedy anchors so far: float64 values and squared norms (arrays grown by doubling) and their
    dataset indices."""

    def __init__(self, dim: int) -> None:
        self.values = np.empty((1024, dim), np.float64)
        self.sq = np.empty(1024, np.float64)  # squared norms, for the pruning test
        self.indices: list[int] = []

    def add(self, x: np.ndarray, index: int) -> int:
        """Append state `x` (dataset index `index`) as an anchor; returns its anchor number."""
        k = len(self.indices)
        if k == self.values.shape[0]:
            self.values = np.concatenate([self.values, np.empty_like(self.values)])
            self.sq = np.concatenate([self.sq, np.empty_like(self.sq)])
        self.values[k] = x
        self.sq[k] = x @ x
        self.indices.append(index)
        return k


def _greedy_blocks(h: np.ndarray, delta: float, block_size: int) -> tuple[np.ndarray, np.ndarray]:
    """greedy_pass in blocks: each block's states meet the earlier anchors in one product, and only a
    block with a state that may be > δ from all of them walks its rows in order."""
    n_total, dim = h.shape
    anchors = _Anchors(dim)
    assignment = np.empty(n_total, np.int64)
    for b0 in range(0, n_total, block_size):
        xb = h[b0 : b0 + block_size].astype(np.float64)
        best, arg, need_sequential = _against_anchors(xb, anchors, delta)
        if need_sequential:
            _new_anchors(xb, b0, best, arg, anchors, delta)
        assignment[b0 : b0 + xb.shape[0]] = arg
    return np.asarray(anchors.indices, np.int64), assignment


def _against_anchors(xb: np.ndarray, anchors: _Anchors, delta: float) -> tuple[np.ndarray, np.ndarray, bool]:
    """A block's states against the anchors made before it: (exact distance to the nearest anchor, or
    any value > δ when that is all we know; that anchor, -1 if none; whether any state may become an
    anchor, so the block needs the sequential pass)."""
    n = xb.shape[0]
    delta2 = delta * delta
    best = np.full(n, np.inf)
    arg = np.full(n, -1, np.int64)
    n_anchors = len(anchors.indices)
    if not n_anchors:
        return best, arg, True
    anchors64, anchors_sq = anchors.values, anchors.sq
    centre = xb.mean(axis=0)
    xc = xb - centre
    xn = row_norm(xc)
    radius = float(xn.max())
    # Prune: ‖a − c‖ > r + δ ⇒ a is > δ from every member. Squared distance by expansion in float64
    # (its rounding, ~1e-16 of ‖a‖² + ‖c‖², is covered by the relative slack).
    c_sq = float(centre @ centre)
    ac_sq = anchors_sq[:n_anchors] + c_sq - 2.0 * (anchors64[:n_anchors] @ centre)
    reach = radius + delta
    slack = 1e-9 * (float(anchors_sq[:n_anchors].max()) + c_sq) + 1e-12 * reach * reach
    cand = np.flatnonzero(ac_sq <= reach * reach + slack)
    if not cand.size:
        return best, arg, True
    ac = anchors64[cand] - centre
    xt = xc.astype(np.float32)
    at = ac.astype(np.float32)
    sq = (np.einsum("ij,ij->i", xt, xt)[:, None] + np.einsum("ij,ij->i", at, at)[None, :]) - 2.0 * (xt @ at.T)
    err = _err_bound((radius + float(row_norm(ac).max())) * (1.0 + 1e-6))
    row_min = sq.min(axis=1)
    in_set = sq <= (row_min + 2.0 * err)[:, None]  # surely holds each row's exact nearest anchor
    surely_covered = row_min + err < delta2 * (1.0 - _REL64)
    if surely_covered.all():
        # No state of the block can create an anchor: only the nearest anchor matters, and it
        # needs exact distances only where several candidates are close.
        arg = cand[sq.argmin(axis=1)]
        multi = np.flatnonzero(in_set.sum(axis=1) > 1)
        if multi.size:
            pr, pc = np.nonzero(in_set[multi])
            r_, _, a_ = _exact_nearest(xb, anchors64, multi[pr], cand[pc])
            arg[r_] = a_
        return best, arg, False
    # Rows surely farther than δ from every anchor keep best = +inf; the rest get exact ones.
    maybe = np.flatnonzero((row_min - err) <= delta2 * (1.0 + _REL64))
    if maybe.size:
        pr, pc = np.nonzero(in_set[maybe])
        r_, d_, a_ = _exact_nearest(xb, anchors64, maybe[pr], cand[pc])
        best[r_] = d_
        arg[r_] = a_
    return best, arg, bool((best > delta).any())


def _new_anchors(
    xb: np.ndarray, b0: int, best: np.ndarray, arg: np.ndarray, anchors: _Anchors, delta: float
) -> None:
    """The sequential pass over a block (first row b0): each state still > δ from every anchor becomes
    one, in order, and the later states' best/arg take it in where it is nearer (one iteration per
    anchor created)."""
    n = xb.shape[0]
    p = 0
    while p < n:
        over = np.flatnonzero(best[p:] > delta)
        if over.size == 0:
            break
        q = p + int(over[0])
        k = anchors.add(xb[q], b0 + q)
        arg[q] = k
        best[q] = 0.0
        if q + 1 < n:
            dn = row_norm(xb[q + 1 :] - xb[q])
            tail_best = best[q + 1 :]
            closer = dn < tail_best
            tail_best[closer] = dn[closer]
            arg[q + 1 :][closer] = k
        p = q + 1


def refine(h: np.ndarray, assignment: np.ndarray, n_clusters: int, chunk: int = 16384) -> np.ndarray:
    """Second loop of Alg. 2: per cluster, the member nearest the 1/‖h − h_center‖-weighted mean."""
    n_total, dim = h.shape
    center = np.mean(h, axis=0, dtype=np.float64)
    (dist_c,) = member_distances(h, np.zeros(n_total, np.int64), center[None, :], chunk=chunk)
    at_center = dist_c == 0.0
    with np.errstate(divide="ignore"):
        weight = 1.0 / dist_c  # +inf exactly at the centre; those clusters are handled below
    weight[at_center] = 0.0
    wsum = np.bincount(assignment, weights=weight, minlength=n_clusters)  # adds in index order too
    mu = np.zeros((n_clusters, dim), np.float64)
    for c0 in range(0, n_total, chunk):
        sl = slice(c0, c0 + chunk)
        # ufunc.at adds element by element in index order, chunks in order: the same float64 sums as a
        # loop over each cluster's members (float32 × float64 promotes exactly: W_i · h_i in float64).
        np.add.at(mu, assignment[sl], weight[sl, None] * h[sl])
    with np.errstate(invalid="ignore", divide="ignore"):
        mu /= wsum[:, None]
    # Infinite weight at the centre: the weighted mean is the centre itself.
    mu[np.unique(assignment[at_center])] = center
    (dist_mu,) = member_distances(h, assignment, mu, chunk=chunk)
    return first_argmin_per_cluster(dist_mu, assignment, n_clusters)


def select(h: np.ndarray, delta: float, block_size: int = 128) -> AnchorSet:
    """Alg. 2 (greedy δ pass in dataset order + distance-weighted refinement) on TD states h [N, dim]."""
    t0 = time.perf_counter()
    h = validate_h(h, delta)
    greedy, assignment = greedy_pass(h, delta, block_size)
    indices = refine(h, assignment, greedy.shape[0])
    seconds = time.perf_counter() - t0
    return finish("tdsg", h, indices, assignment, greedy, float(delta), seconds, {})
