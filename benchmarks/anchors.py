"""Benchmark of anchor selection (Alg. 2): the fast exact implementation vs the sequential loop.

Synthetic TD states shaped like a real ψ output: 1000 trajectories × 1000 steps
of a persistent random walk (about one TD unit per step, like ψ's
‖ψ(s) − ψ(g)‖ ≈ steps) in a 2-D "maze" box, embedded in 32 dimensions by a
fixed random linear map plus smooth sinusoidal bends and small noise, so the
states lie near a curved 2-D sheet as TD embeddings of mazes do. δ is chosen so
that ~1-2k anchors result.

Prints: selection time for all states (and the anchor count, fraction, max
member-to-anchor distance), the sequential reference's time on a random subset
in dataset order as a per-state cost, the extrapolated reference time for all
states and the speed ratio; checks that both give identical output on the
subset. `--kmeans` also times k-means with 1× and 2× the anchor count.

    .venv/bin/python benchmarks/anchors.py [--n 1000000] [--threads 2] [--kmeans] [--out FILE.json]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np


def synthetic_td_states(n_traj: int, steps: int, dim: int, seed: int = 0, box: float = 600.0) -> np.ndarray:
    """Persistent random walks in a box, embedded as a curved 2-D sheet in `dim` dimensions."""
    rng = np.random.default_rng(seed)
    pos = rng.uniform(0, box, size=(n_traj, 2))
    heading = rng.uniform(0, 2 * np.pi, size=n_traj)
    out = np.empty((n_traj, steps, 2), np.float64)
    for t in range(steps):
        heading += rng.normal(0.0, 0.15, size=n_traj)
        step = np.stack([np.cos(heading), np.sin(heading)], axis=1) * rng.uniform(0.6, 1.4, size=(n_traj, 1))
        pos = pos + step
        # Reflect at the walls (and turn around) so trajectories stay inside the box.
        low, high = pos < 0, pos > box
        pos = np.where(low, -pos, np.where(high, 2 * box - pos, pos))
        heading = np.where(low[:, 0] | high[:, 0], np.pi - heading, heading)
        heading = np.where(low[:, 1] | high[:, 1], -heading, heading)
        out[:, t] = pos
    p = out.reshape(-1, 2)
    lin, _ = np.linalg.qr(rng.normal(size=(dim, 2)))
    h = p @ lin.T
    freq = rng.normal(0.0, 2 * np.pi / 400.0, size=(6, 2))
    phase = rng.uniform(0, 2 * np.pi, size=6)
    bend_dirs = rng.normal(size=(6, dim)) / np.sqrt(dim)
    h += 40.0 * np.sin(p @ freq.T + phase) @ bend_dirs
    h += rng.normal(0.0, 0.1, size=h.shape)
    return h.astype(np.float32)


def main() -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--n", type=int, default=1_000_000, help="number of states (multiple of --steps)")
    parser.add_argument("--steps", type=int, default=1000, help="steps per synthetic trajectory")
    parser.add_argument("--dim", type=int, default=32, help="TD representation dimension")
    parser.add_argument("--delta", type=float, default=20.0, help="δ threshold (20 gives ~1.4k anchors here)")
    parser.add_argument("--ref-n", type=int, default=20_000, help="subset size for the sequential reference")
    parser.add_argument("--threads", type=int, default=2, help="BLAS/torch threads")
    parser.add_argument("--block-size", type=int, default=128, help="block size of the fast greedy pass")
    parser.add_argument(
        "--kmeans", action="store_true", help="also time k-means with 1x and 2x the anchor count"
    )
    parser.add_argument("--kmeans-iters", type=int, default=10, help="Lloyd iterations for --kmeans")
    parser.add_argument("--out", type=Path, default=None, help="also write the figures as JSON here")
    args = parser.parse_args()

    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ[var] = str(args.threads)
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "test"))
    import torch
    from tdsg_fixtures import sequential_alg2

    from tdsg_learning import anchors

    torch.set_num_threads(args.threads)
    figures: dict = {"threads": args.threads, "load_before": os.getloadavg()}

    h = synthetic_td_states(args.n // args.steps, args.steps, args.dim)
    print(f"synthetic TD states: {h.shape[0]} x {h.shape[1]} float32, delta = {args.delta}")

    t0 = time.perf_counter()
    result = anchors.select(h, args.delta, block_size=args.block_size)
    fast_s = time.perf_counter() - t0
    s = result.summary()
    print(
        f"fast Alg. 2 on {h.shape[0]} states: {fast_s:.2f} s  ->  {s['count']} anchors "
        f"({100 * s['fraction']:.3f}% of the dataset), max member-to-anchor distance "
        f"{s['max_member_distance']:.2f} (greedy anchors: {s['max_member_distance_initial']:.2f} <= delta)"
    )
    t0 = time.perf_counter()
    anchors.greedy_pass(h, args.delta, block_size=args.block_size)
    greedy_s = time.perf_counter() - t0
    print(f"  of which the greedy pass alone (timed again): {greedy_s:.2f} s; refinement + report: the rest")
    figures.update(
        {
            "n": int(h.shape[0]),
            "delta": args.delta,
            "fast_seconds": fast_s,
            "greedy_seconds": greedy_s,
            "summary": s,
        }
    )

    rng = np.random.default_rng(1)
    subset = np.sort(rng.choice(h.shape[0], size=min(args.ref_n, h.shape[0]), replace=False))
    hs = h[subset]
    t0 = time.perf_counter()
    ref = sequential_alg2(hs, args.delta)
    ref_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    fast_sub = anchors.select(hs, args.delta, block_size=args.block_size)
    fast_sub_s = time.perf_counter() - t0
    same = (
        np.array_equal(ref[0], fast_sub.greedy_indices)
        and np.array_equal(ref[1], fast_sub.assignment)
        and np.array_equal(ref[2], fast_sub.indices)
    )
    per_state = ref_s / hs.shape[0]
    print(
        f"sequential reference on a random {hs.shape[0]}-state subset ({ref[0].shape[0]} anchors): "
        f"{ref_s:.2f} s "
        f"= {1e6 * per_state:.1f} us/state; fast on the same subset {fast_sub_s:.3f} s "
        f"(x{ref_s / fast_sub_s:.0f}); identical output: {same}"
    )
    print(
        f"extrapolated reference for {h.shape[0]} states: >= {per_state * h.shape[0]:.0f} s "
        f"(its per-state cost grows with the anchor count) -> speed ratio >= "
        f"x{per_state * h.shape[0] / fast_s:.0f}"
    )
    figures.update(
        {
            "ref_n": int(hs.shape[0]),
            "ref_seconds": ref_s,
            "ref_us_per_state": 1e6 * per_state,
            "fast_subset_seconds": fast_sub_s,
            "identical": bool(same),
            "speed_ratio_full": per_state * h.shape[0] / fast_s,
        }
    )

    if args.kmeans:
        from tdsg_learning.anchors.kmeans import kmeans

        for mult in (1, 2):
            t0 = time.perf_counter()
            km = kmeans(h, mult * result.count, seed=0, iters=args.kmeans_iters)
            km_s = time.perf_counter() - t0
            ks = km.summary()
            print(
                f"k-means {mult}x ({mult * result.count} centroids, {ks['iterations']} iterations): "
                f"{km_s:.1f} s, "
                f"max member-to-anchor distance {ks['max_member_distance']:.2f}"
            )
            figures[f"kmeans{mult}x_seconds"] = km_s
            figures[f"kmeans{mult}x_summary"] = ks
    figures["load_after"] = os.getloadavg()
    print(f"machine load (1/5/15 min) before {figures['load_before']}, after {figures['load_after']}")
    if args.out is not None:
        tmp = args.out.with_suffix(args.out.suffix + ".tmp")
        tmp.write_text(json.dumps(figures, indent=2))
        tmp.replace(args.out)
        print(f"figures written to {args.out}")
    return 0 if same else 1


if __name__ == "__main__":
    sys.exit(main())
