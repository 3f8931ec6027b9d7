"""Anchor states (Alg. 2) against a straightforward sequential implementation, and the k-means comparison."""

from __future__ import annotations

import time

import numpy as np
import pytest
import torch
from tdsg_fixtures import sequential_alg2

from tdsg_learning import anchors
from tdsg_learning.anchors.kmeans import kmeans


def _random_case(seed: int) -> tuple[np.ndarray, float]:
    """Random states: varied size, dimension, scale, offset, duplicates or lattice ties; δ from pairs."""
    rng = np.random.default_rng(seed)
    n = int(rng.integers(30, 2500))
    dim = int(rng.choice([1, 2, 3, 8, 32]))
    kind = seed % 4
    if kind == 0:  # plain Gaussian, random scale
        h = rng.normal(size=(n, dim)) * float(rng.choice([0.01, 1.0, 100.0]))
    elif kind == 1:  # many exact duplicates, far from the origin (large float32 rounding in the GEMM filter)
        base = rng.normal(size=(max(n // 5, 1), dim)) + float(rng.choice([0.0, 1e3, -5e4]))
        h = base[rng.integers(0, base.shape[0], size=n)]
    elif kind == 2:  # small-integer lattice: exact ties of distances and distances exactly equal to δ
        h = rng.integers(-3, 4, size=(n, dim)).astype(np.float64)
    else:  # trajectories: smooth random walks, as TD states of a dataset are
        h = np.cumsum(rng.normal(size=(n, dim)) * 0.3, axis=0)
    h = h.astype(np.float32)
    sample = h[: min(n, 200)].astype(np.float64)
    pair = np.linalg.norm(sample[:, None] - sample[None], axis=-1)
    pair = pair[pair > 0]
    if kind == 2:
        delta = float(rng.choice([1.0, np.sqrt(2.0), 2.0, 3.0]))  # exact lattice distances
    else:
        delta = float(np.quantile(pair, rng.uniform(0.03, 0.6))) if pair.size else 1.0
    return h, delta


@pytest.mark.parametrize("seed", range(16))
def test_select_equals_sequential_reference(seed: int) -> None:
    h, delta = _random_case(seed)
    ref_greedy, ref_assign, ref_final = sequential_alg2(h, delta)
    for block_size in (1, 5, 128, 1024):
        got = anchors.select(h, delta, block_size=block_size)
        np.testing.assert_array_equal(got.greedy_indices, ref_greedy, err_msg=f"greedy, block {block_size}")
        np.testing.assert_array_equal(got.assignment, ref_assign, err_msg=f"assignment, block {block_size}")
        np.testing.assert_array_equal(got.indices, ref_final, err_msg=f"refined, block {block_size}")


def test_float64_input_equals_reference() -> None:
    rng = np.random.default_rng(7)
    h = np.cumsum(rng.normal(size=(1500, 6)), axis=0) + 1e4  # float64, far from the origin
    ref = sequential_alg2(h, 3.0)
    got = anchors.select(h, 3.0)
    for a, b in zip((got.greedy_indices, got.assignment, got.indices), ref, strict=True):
        np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("seed", range(6))
def test_greedy_delta_coverage_invariant(seed: int) -> None:
    h, delta = _random_case(100 + seed)
    got = anchors.select(h, delta)
    H = h.astype(np.float64)
    g = got.greedy_indices
    assert g[0] == 0 and np.all(np.diff(g) > 0), "greedy anchors are created in dataset order"
    # Every state lies within δ of the greedy anchor of its cluster.
    to_own = np.linalg.norm(H - H[g][got.assignment], axis=1)
    assert to_own.max() <= delta
    # Greedy anchors are pairwise more than δ apart.
    pair = np.linalg.norm(H[g][:, None] - H[g][None], axis=-1)
    np.fill_diagonal(pair, np.inf)
    assert pair.min() > delta
    # Each refined anchor is a member of its own cluster; clusters are 0..K-1, all non-empty.
    assert np.array_equal(got.assignment[got.indices], np.arange(got.count))
    assert np.bincount(got.assignment).min() >= 1
    assert got.max_member_distance_initial <= delta
    assert got.max_member_distance == pytest.approx(
        np.linalg.norm(H - H[got.indices][got.assignment], axis=1).max()
    )


def test_threshold_is_inclusive_and_exact_far_from_origin() -> None:
    # A float32 matrix-product distance is off by far more than one float64 ulp at this magnitude.
    h = np.array([[3.0e4, -2.0e4, 1.0e4], [3.0e4 + 0.75, -2.0e4 - 0.5, 1.0e4 + 0.125]], np.float32)
    d = float(np.linalg.norm(h[1].astype(np.float64) - h[0].astype(np.float64)))
    at = anchors.select(h, d)
    assert at.greedy_indices.tolist() == [0] and at.assignment.tolist() == [0, 0]
    below = anchors.select(h, float(np.nextafter(d, 0.0)))
    assert below.greedy_indices.tolist() == [0, 1] and below.assignment.tolist() == [0, 1]


def test_ties_and_join_time_by_hand() -> None:
    # State 2 is 1.0 from both anchors: it joins the earliest one.
    got = anchors.select(np.array([[0.0, 0.0], [2.0, 0.0], [1.0, 0.0]], np.float32), 1.5)
    assert got.greedy_indices.tolist() == [0, 1] and got.assignment.tolist() == [0, 1, 0]
    # State 1 joins anchor 0 (1.4 away) although the anchor created after it (state 2) is nearer (1.1).
    got = anchors.select(np.array([[0.0], [1.4], [2.5]], np.float32), 1.5)
    assert got.greedy_indices.tolist() == [0, 2] and got.assignment.tolist() == [0, 0, 1]


def test_refinement_weights_states_near_the_centre_by_hand() -> None:
    # Two mirrored clusters, so h_center = 0. Cluster {10, 11, 12, 13, 19}: weights 1/h, μ = 5/Σ(1/h) ≈ 12.38,
    # so the anchor is 12 (index 2); weighting by distance instead (the authors' code) or no weights gives 13.
    values = [10.0, 11.0, 12.0, 13.0, 19.0, -10.0, -11.0, -12.0, -13.0, -19.0]
    got = anchors.select(np.array(values, np.float32)[:, None], 9.5)
    assert got.greedy_indices.tolist() == [0, 5]
    assert got.indices.tolist() == [2, 7]


def test_member_at_the_centre_is_chosen() -> None:
    # The mean is exactly (0, 0); state 3 sits there and has infinite weight: it is its cluster's anchor.
    h = np.array([[0.5, 0.0], [1.5, 0.0], [1.0, 0.0], [0.0, 0.0], [-1.0, 0.0], [-2.0, 0.0]], np.float32)
    got = anchors.select(h, 1.2)
    ref = sequential_alg2(h, 1.2)
    assert got.assignment[3] == got.assignment[0]
    assert got.indices[got.assignment[3]] == 3
    for a, b in zip((got.greedy_indices, got.assignment, got.indices), ref, strict=True):
        np.testing.assert_array_equal(a, b)


def test_summary_report() -> None:
    h = np.cumsum(np.random.default_rng(3).normal(size=(4000, 4)), axis=0).astype(np.float32)
    got = anchors.select(h, 5.0)
    s = got.summary()
    assert s["count"] == got.count == got.indices.shape[0]
    assert s["fraction"] == pytest.approx(got.count / 4000)
    assert s["n_states"] == 4000 and s["delta"] == 5.0
    assert 0 < s["mean_member_distance"] <= s["max_member_distance"] <= 2 * 5.0
    assert s["cluster_size_min"] >= 1 and s["cluster_size_max"] <= 4000


def test_bad_input_is_rejected_with_a_clear_error() -> None:
    with pytest.raises(ValueError, match="shape"):
        anchors.select(np.zeros(5, np.float32), 1.0)
    with pytest.raises(ValueError, match="non-finite.*state 2"):
        anchors.select(np.array([[0.0], [1.0], [np.nan]], np.float32), 1.0)
    with pytest.raises(ValueError, match="delta"):
        anchors.select(np.zeros((3, 2), np.float32), 0.0)
    with pytest.raises(ValueError, match="anchor_method"):
        anchors.build(np.zeros((3, 2), np.float32), anchors.AnchorConfig(anchor_method="vqvae"))


def test_save_load_round_trip(tmp_path) -> None:
    h = np.cumsum(np.random.default_rng(4).normal(size=(800, 3)), axis=0).astype(np.float32)
    got = anchors.select(h, 4.0)
    path = tmp_path / "run" / "anchors.npz"
    anchors.save(path, got, anchor_h=h[got.indices])
    assert sorted(p.name for p in path.parent.iterdir()) == ["anchors.npz"]  # no temp file left behind
    back, extra = anchors.load(path)
    np.testing.assert_array_equal(back.indices, got.indices)
    np.testing.assert_array_equal(back.assignment, got.assignment)
    np.testing.assert_array_equal(back.greedy_indices, got.greedy_indices)
    np.testing.assert_array_equal(extra["anchor_h"], h[got.indices])
    assert back.summary() == got.summary()
    np.savez(tmp_path / "other.npz", x=np.zeros(2))
    with pytest.raises(ValueError, match="other.npz.*not an anchors file"):
        anchors.load(tmp_path / "other.npz")


def test_nearest_matches_brute_force() -> None:
    gen = torch.Generator().manual_seed(0)
    anchor_h = torch.randn(300, 32, generator=gen) * 5
    query = torch.randn(1000, 32, generator=gen) * 5
    expected = torch.cdist(query.double(), anchor_h.double()).argmin(-1)
    assert torch.equal(anchors.nearest(query, anchor_h), expected)


def _blobs(k: int, per: int, dim: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    centres = rng.normal(size=(k, dim)) * 50
    labels = np.repeat(np.arange(k), per)
    rng.shuffle(labels)
    return (centres[labels] + rng.normal(size=(labels.size, dim))).astype(np.float32), labels


@pytest.mark.parametrize("init", ["kmeans++", "random"])
def test_kmeans_recovers_separated_blobs(init: str) -> None:
    h, labels = _blobs(8, 150, 5, seed=1)
    got = kmeans(h, 8, seed=0, iters=50, init=init)
    assert got.method == "kmeans" and got.count == 8
    # With k-means++ every blob gets its own centroid; then clusters are the blobs exactly.
    if init == "kmeans++":
        pairs = set(zip(got.assignment.tolist(), labels.tolist(), strict=True))
        assert len(pairs) == 8
    # Lloyd fixed point: every state's nearest cluster mean is its own cluster's.
    means = np.stack([h[got.assignment == j].astype(np.float64).mean(0) for j in range(got.count)])
    nearest_mean = np.linalg.norm(h[:, None].astype(np.float64) - means[None], axis=-1).argmin(1)
    np.testing.assert_array_equal(nearest_mean, got.assignment)
    # Each anchor is the member of its cluster nearest the cluster mean (= the final centroid).
    for j, idx in enumerate(got.indices):
        members = np.flatnonzero(got.assignment == j)
        assert idx == members[np.linalg.norm(h[members] - means[j], axis=1).argmin()]


def test_kmeans_seeded_and_subsampled_fit() -> None:
    h = np.cumsum(np.random.default_rng(2).normal(size=(6000, 4)), axis=0).astype(np.float32)
    a = kmeans(h, 40, seed=3, iters=5, fit_size=2000)
    b = kmeans(h, 40, seed=3, iters=5, fit_size=2000)
    c = kmeans(h, 40, seed=4, iters=5, fit_size=2000)
    np.testing.assert_array_equal(a.indices, b.indices)
    np.testing.assert_array_equal(a.assignment, b.assignment)
    assert not np.array_equal(a.greedy_indices, c.greedy_indices)
    assert a.assignment.shape == (6000,) and a.extra["fit_size"] == 2000
    assert np.array_equal(a.assignment[a.indices], np.arange(a.count))
    with pytest.raises(ValueError, match="k must be"):
        kmeans(h, 0)


def test_build_switches_methods_with_the_tdsg_count() -> None:
    h = np.cumsum(np.random.default_rng(5).normal(size=(3000, 4)), axis=0).astype(np.float32)
    tdsg = anchors.build(h, anchors.AnchorConfig(anchor_method="tdsg", delta=6.0))
    k1 = anchors.build(h, anchors.AnchorConfig(anchor_method="kmeans1x", delta=6.0, kmeans_iters=5))
    k2 = anchors.build(h, anchors.AnchorConfig(anchor_method="kmeans2x", delta=6.0, kmeans_iters=5))
    assert tdsg.method == "tdsg" and k1.method == k2.method == "kmeans"
    assert k1.count == tdsg.count and k2.count == 2 * tdsg.count
    assert k1.extra["tdsg_count"] == tdsg.count
    # A tiny dataset where 2× the TDSG count exceeds the number of states: capped at N.
    tiny = np.arange(12, dtype=np.float32)[:, None] * 10.0
    capped = anchors.build(tiny, anchors.AnchorConfig(anchor_method="kmeans2x", delta=1.0))
    assert capped.count == 12 and capped.extra["requested"] == 24
    assert sorted(capped.indices.tolist()) == list(range(12))


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_kmeans_on_cuda_recovers_blobs() -> None:
    h, labels = _blobs(8, 150, 5, seed=1)
    got = kmeans(h, 8, seed=0, iters=50, device="cuda")
    assert len(set(zip(got.assignment.tolist(), labels.tolist(), strict=True))) == 8
    assert np.array_equal(got.assignment[got.indices], np.arange(8))


@pytest.mark.slow
def test_one_million_states_within_budget() -> None:
    """The issue's target: 1M × 32 trajectory-like states, ~1-2k anchors, ≤ 15 s on 2 cores (load matters)."""
    rng = np.random.default_rng(0)
    steps = rng.normal(size=(1000, 1000, 2))
    walk = (rng.uniform(0, 600, size=(1000, 1, 2)) + np.cumsum(steps, axis=1)).reshape(-1, 2)
    embed = np.linalg.qr(rng.normal(size=(32, 2)))[0]
    h = (walk @ embed.T + 0.1 * rng.normal(size=(walk.shape[0], 32))).astype(np.float32)
    t0 = time.perf_counter()
    got = anchors.select(h, 20.0)
    elapsed = time.perf_counter() - t0
    assert 500 <= got.count <= 5000, got.count
    assert elapsed <= 15.0, f"{elapsed:.1f} s"
