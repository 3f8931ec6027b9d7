"""Benchmark of the TD-aware subgoal table (Alg. 1, `sampling.TDSubgoalSampler`): time and memory.

The table is built once per training run, and again on every resume (the bench
resumes each TDSG job twice to take its snapshots), so both its time and the
memory it leaves behind matter on a 2-core, 24 GiB machine. Synthetic TD
states shaped like ψ's output on a 1M-step maze dataset: trajectories of a
persistent random walk, about one TD unit per step (`benchmarks/anchors.py`'s
generator), with the cpu preset's window (15 ± 5) and `subgoal_max_offset`
200.

Prints: build time per run, the pairs stored, the in-window fraction, and the
process's resident memory before, after and at its peak (VmHWM), so a heap
that grows with every build shows up.

    .venv/bin/python benchmarks/subgoals.py [--trajectories 5000] [--steps 201] [--builds 2] [--out FILE.json]
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from anchors import synthetic_td_states  # noqa: E402


def _status_mib(field: str) -> float:
    """VmRSS / VmHWM of this process in MiB (Linux /proc)."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1]) / 1024.0
    return float("nan")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--trajectories", type=int, default=5000, help="trajectories (5000: large-stitch)")
    p.add_argument("--steps", type=int, default=201, help="steps per trajectory (201)")
    p.add_argument("--dim", type=int, default=32, help="TD dimension (32)")
    p.add_argument("--d", type=float, default=15.0, help="window centre d (cpu preset: 15)")
    p.add_argument("--window", type=float, default=5.0, help="window half-width (5)")
    p.add_argument("--max-offset", type=int, default=200, help="subgoal_max_offset (200)")
    p.add_argument("--builds", type=int, default=2, help="tables built one after another, like resumes")
    p.add_argument("--threads", type=int, default=1, help="torch threads (1)")
    p.add_argument("--out", default=None, help="also write the figures as JSON here")
    args = p.parse_args(argv)

    import torch

    from tdsg_learning.data.sampling import GCDataset, TDSubgoalSampler

    torch.set_num_threads(args.threads)
    n = args.trajectories * args.steps
    h = torch.from_numpy(synthetic_td_states(args.trajectories, args.steps, args.dim).astype(np.float32))
    terminals = np.zeros(n, dtype=bool)
    terminals[args.steps - 1 :: args.steps] = True
    data = GCDataset(np.zeros((n, 4), np.float32), np.zeros((n, 2), np.float32), terminals, device="cpu")
    rss0 = _status_mib("VmRSS")
    builds = []
    for k in range(args.builds):
        t0 = time.perf_counter()
        sampler = TDSubgoalSampler(
            data, h, args.d - args.window, args.d + args.window, max_offset=args.max_offset
        )
        wall = time.perf_counter() - t0
        s = sampler.stats
        rss = _status_mib("VmRSS")
        builds.append({"build": k, "seconds": round(wall, 2), "pairs": s.pairs, "rss_mib": rss})
        print(
            f"build {k}: {wall:.2f} s, {s.pairs:,} pairs, {100 * s.states_with_candidate:.1f}% of states "
            f"with a candidate ({s.mean_candidates:.1f} each), RSS {builds[-1]['rss_mib']:.0f} MiB"
        )
        del sampler
        gc.collect()
    result = {
        "states": n,
        "offsets": args.max_offset,
        "threads": args.threads,
        "cpus": os.cpu_count(),
        "rss_before_mib": round(rss0, 1),
        "rss_peak_mib": round(_status_mib("VmHWM"), 1),
        "builds": builds,
    }
    print(
        f"{n:,} states x {args.max_offset} offsets on {args.threads} thread(s): "
        f"{min(b['seconds'] for b in builds):.2f} s per build; RSS {rss0:.0f} MiB before, "
        f"{builds[-1]['rss_mib']:.0f} after {args.builds} builds, peak {result['rss_peak_mib']:.0f}"
    )
    if args.out:
        Path(args.out).write_text(json.dumps(result, indent=1))
        print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
