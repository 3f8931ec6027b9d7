"""How long a map env's evaluation tasks take to derive on a large map (issue 31 item 6).

`python benchmarks/map_suite.py [--size 64] [--repeats 3]` writes two SIZE x SIZE text grids (the
largest a map may be, maps.MAX_CELLS per side) into a temporary directory — an open hall with
pillars (many free cells, short paths) and a serpentine corridor (long paths) — and prints, per
map, the seconds of `tasks.suite` (map load + `derived_suite`) and of `tasks.max_steps` (the BFS
diameter), best of --repeats, each from a cold cache. Target: the suite of a 64x64 map in <= 1 s.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from collections.abc import Callable
from pathlib import Path


def hall(n: int) -> list[str]:
    """Walls around, a pillar every third cell: ~ 85% free."""
    return ["".join("#" if r in (0, n - 1) or c in (0, n - 1) or (r % 3 == 0 and c % 3 == 0) else "."
                    for c in range(n)) for r in range(n)]  # fmt: skip


def serpentine(n: int) -> list[str]:
    """One corridor winding row by row: the longest shortest paths a grid this size has."""
    grid = [["#"] * n for _ in range(n)]
    for r in range(1, n - 1, 2):
        for c in range(1, n - 1):
            grid[r][c] = "."
        if r + 1 < n - 1:
            grid[r + 1][n - 2 if (r // 2) % 2 == 0 else 1] = "."
    return ["".join(row) for row in grid]


def timed(fn: Callable[[], object], repeats: int) -> float:
    best = float("inf")
    for _ in range(repeats):
        from tdsg_learning.envs import maps

        maps._CACHE.clear()  # cold: load and derive from the file each time
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--size", type=int, default=64)
    p.add_argument("--repeats", type=int, default=3)
    args = p.parse_args()
    from tdsg_learning.envs import tasks

    with tempfile.TemporaryDirectory() as tmp:
        for name, layout in (("hall", hall(args.size)), ("serpentine", serpentine(args.size))):
            path = Path(tmp) / f"{name}.txt"
            path.write_text("\n".join(layout) + "\n")
            env = f"pointmaze@{path}"
            free = sum(row.count(".") for row in layout)
            suite_s = timed(lambda env=env: tasks.suite(env), args.repeats)
            steps_s = timed(lambda env=env: tasks.max_steps(env), args.repeats)
            print(f"{name:10s} {args.size}x{args.size} ({free} free cells): suite {suite_s:.3f} s, "
                  f"max_steps {steps_s:.3f} s")


if __name__ == "__main__":
    main()
