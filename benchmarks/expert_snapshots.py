"""The table of a set of expert evaluations (`tdsg expert eval --fall-steps ...` JSON files).

    .venv/bin/python benchmarks/expert_snapshots.py docs/results/antmaze-expert/robust/*/eval.json \
        --out docs/results/antmaze-expert/robust/table.md

One row per file, in the order given: the expert directory it evaluated, the env, its training steps
(status.json beside the evaluated weights, when there), the arena's torque noise and healthy reward
and SAC's actor learning rate (its config.json), the suite with BFS waypoints, and the falls of
collection driving (per 1000 steps, the hops above 1 m and those followed by a fall). Prints the
table and writes it to --out when given.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def _read(path: Path) -> dict | None:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def row(eval_json: Path) -> str:
    rep = json.loads(eval_json.read_text())
    here = eval_json.parent
    config = _read(here / "config.json") or _read(Path(rep["expert"]) / "config.json") or {}
    status = _read(here / "status.json") or _read(Path(rep["expert"]) / "status.json") or {}
    arena = config.get("train", {}).get("arena", {})
    lr = config.get("sac", {}).get("actor_lr")
    suite, falls = rep.get("suite"), rep.get("falls")
    cells = [
        f"`{rep['expert']}`",
        rep.get("env", "?"),
        str(status.get("steps_done", "?")),
        f"{arena.get('torque_noise', 0.0):g}",
        f"{arena.get('healthy_reward', 1.0):g}",
        "?" if lr is None else f"{lr:g}",
        "-" if suite is None else f"{100 * suite['success']:.0f}% of {suite['episodes']}",
    ]
    if falls is None:
        cells += ["-", "-", "-"]
    else:
        cells += [
            f"{falls['falls_per_1000_steps']:.2f} ({falls['falls']} in {falls['steps']}, "
            f"noise {falls['noise']:g})",
            str(falls["hops"]),
            str(falls["hops_then_fell"]),
        ]
    return "| " + " | ".join(cells) + " |"


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("evals", nargs="+", type=Path, help="eval JSON files of `tdsg expert eval`")
    p.add_argument("--out", type=Path, default=None, help="markdown file to write the table to")
    args = p.parse_args()
    head = (
        "| expert | env | steps | arena torque noise | healthy reward | actor lr | suite (BFS waypoints) "
        "| falls / 1000 steps | hops > 1 m | hops then a fall |\n"
        "|---|---|---|---|---|---|---|---|---|---|"
    )
    table = "\n".join([head, *(row(f) for f in args.evals)]) + "\n"
    print(table, end="")
    if args.out is not None:
        args.out.write_text(table)
        print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
