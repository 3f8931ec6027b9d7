"""`tdsg demo`: collect → bag info → convert → train → eval → closed loop over ROS 2 → report."""

from __future__ import annotations

import argparse

from tdsg_learning.envs.registry import MAP_HELP


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "demo",
        help="run the whole product end to end on pointmaze-medium and write a report",
        description=(
            "Records a navigate dataset as a rosbag2/MCAP bag, prints `bag info`, converts it to a "
            "dataset, trains TDSG, evaluates it in MuJoCo, drives one closed-loop episode per task "
            "through the ROS 2 nodes (recorded to MCAP) and writes OUT/report.md and OUT/report.html. "
            "Each stage is the `tdsg` command it prints; a re-run reuses every stage whose command and "
            "inputs are unchanged."
        ),
    )
    p.add_argument(
        "--fast",
        action="store_true",
        help="≤ 3-minute smoke variant: a small bag and the tiny preset (numbers are meaningless)",
    )
    p.add_argument("--out", default=None, help="output directory (default: runs/demo, or runs/demo-fast)")
    p.add_argument("--seed", type=int, default=0, help="seed of collection, training and evaluation (0)")
    p.add_argument("--env", default="pointmaze-medium",
                   help="maze env (default); with --map: the family; a camera env (visual-pointmaze-medium, "
                   "...) trains TDSG on the sim camera's frames (with --fast only)")  # fmt: skip
    p.add_argument("--map", default=None, help=MAP_HELP)
    p.add_argument("--expert", default=None,
                   help="antmaze: the locomotion expert that walks the ant while collecting "
                   "(tdsg expert train --env antmaze-medium --out experts/ant)")  # fmt: skip
    p.set_defaults(func=_main)


def _main(args: argparse.Namespace) -> int:
    import os
    import sys
    import time
    from pathlib import Path

    os.environ.setdefault("MUJOCO_GL", "egl")
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    from tdsg_ros.pipeline import demo, report

    size_name = "fast" if args.fast else "default"
    out = Path(args.out or ("runs/demo-fast" if args.fast else "runs/demo"))
    start = time.monotonic()
    from tdsg_learning.envs import registry

    try:
        env = registry.with_map(args.env, args.map)
        plan = demo.pipeline(out, demo.SIZES[size_name], args.seed, env, args.expert)
    except ValueError as exc:
        print(f"tdsg demo: error: {exc}", file=sys.stderr)
        return 2
    out.mkdir(parents=True, exist_ok=True)
    try:
        stages = demo.run_stages(plan, out)
    except demo.StageError as exc:
        print(f"tdsg demo: {exc}; finished stages are kept, a re-run resumes after them", file=sys.stderr)
        return 1
    path = report.build(out, stages, size_name, env)
    print(
        f"[demo] finished in {time.monotonic() - start:.1f} s; "
        f"report: {path} (and {path.with_suffix('.html')})"
    )
    return 0
