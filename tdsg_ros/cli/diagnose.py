"""`tdsg diagnose RUN`: does a run fail at long-range guidance or at short-range control?"""

from __future__ import annotations

import argparse

from tdsg_learning.envs.registry import MAP_HELP


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "diagnose",
        help="split a run's failures into far-goal guidance vs low-level control (BFS waypoints)",
        description=(
            "Run the same episodes three ways: the run's policy toward the real goal (own); the same "
            "policy given the BFS waypoint K cells ahead as its goal (waypoint); and the low level "
            "conditioned directly on that waypoint, bypassing the high level (low_level; TDSG and "
            "HIQL). Also ranks the run's learned distance against BFS cell distance (Spearman). "
            "Writes RUN/diagnose-<tasks>.json."
        ),
    )
    p.add_argument("runs", nargs="+", metavar="RUN", help="run directories (`tdsg train` or bench snapshots)")
    p.add_argument("--env", default=None, help="env name (default: the run's env)")
    p.add_argument("--map", default=None, help=MAP_HELP)
    p.add_argument("--tasks", choices=("suite", "random"), default="random", help="task set (random)")
    p.add_argument("--episodes", type=int, default=50, help="suite: episodes per task; random: pairs (50)")
    p.add_argument("--k", type=int, default=2, help="waypoint distance in BFS cells ahead (2)")
    p.add_argument(
        "--modes", default="own,waypoint,low_level", help="comma-separated subset of own,waypoint,low_level"
    )
    p.add_argument("--workers", type=int, default=1, help="worker processes for the episodes (1)")
    p.add_argument("--pairs", type=int, default=2000, help="random cell pairs for the distance ranking")
    p.add_argument("--seed", type=int, default=0, help="seed of pairs and reset noise (0)")
    p.add_argument("--out", default=None, help="JSON path, one RUN only (default: RUN/diagnose-<tasks>.json)")
    p.add_argument("--table", default=None, help="also write one markdown table over all RUNs here")
    p.set_defaults(func=_main)


def _main(args: argparse.Namespace) -> int:
    import os
    import shlex
    import sys
    from pathlib import Path

    from tdsg_ros.cli import errors

    try:
        errors.check_min(("--episodes", args.episodes, 1), ("--k", args.k, 1), ("--workers", args.workers, 1),
                         ("--pairs", args.pairs, 1), ("--seed", args.seed, 0))  # fmt: skip
    except ValueError as exc:
        return errors.fail("tdsg diagnose", exc)
    if args.out and len(args.runs) > 1:
        print("tdsg diagnose: --out takes one RUN; use --table for several", file=sys.stderr)
        return 2
    import torch

    from tdsg_learning.evaluation import diagnose
    from tdsg_learning.training import env_check, rundir
    from tdsg_learning.util import atomic

    torch.set_num_threads(int(os.environ.get("TDSG_NUM_THREADS", "1")))
    reports = []
    for name in args.runs:
        run = Path(name)
        from tdsg_learning.envs import map_runs, registry

        try:
            trained = rundir.read_record(run)["env"]
            given = args.env or args.map
            env_name = registry.with_map(args.env or trained, args.map) if given else trained
            env_name = map_runs.env_for_run(run, env_name) if env_name == trained else env_name
            map_runs.check_run_env(run, trained, env_name)
            env_check.check_env(env_name)
            report = diagnose.diagnose(
                run,
                env_name,
                task_set=args.tasks,
                episodes=args.episodes,
                k=args.k,
                modes=tuple(m.strip() for m in args.modes.split(",") if m.strip()),
                workers=args.workers,
                seed=args.seed,
                pairs=args.pairs,
                out=args.out,
            )
        except (ValueError, KeyError, OSError) as e:
            return errors.fail("tdsg diagnose", e)
        for line in diagnose.summary_lines(report):
            print(line)
        print(f"wrote {report['path']}")
        reports.append(report)
    if args.table:
        command = "tdsg diagnose " + " ".join(shlex.quote(a) for a in sys.argv[2:])
        atomic.atomic_write_text(Path(args.table), diagnose.table_markdown(reports, command))
        print(f"wrote {args.table}")
    return 0
