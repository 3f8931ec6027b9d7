"""`tdsg bench CONFIG`: train and evaluate datasets × methods × seeds, resumably, and write the tables."""

from __future__ import annotations

import argparse


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "bench",
        help="run a benchmark config (datasets × methods × seeds) and write results/<name>/table.md",
        description=(
            "Collect missing datasets, train every (dataset, method, seed) job with snapshots, evaluate "
            "the last snapshots on the suite and on random pairs, and write results/<name>/table.md, "
            "table.csv, runs.csv, table.png and learning curves. Every finished step is kept, so running "
            "the same command again resumes where it stopped. Configs: configs/bench/*.yaml."
        ),
    )
    p.add_argument("config", help="bench YAML, e.g. configs/bench/table1-quick.yaml")
    p.add_argument("--only", default=None, help="run only jobs whose id (dataset/label/seedN) contains this")
    p.add_argument("--parallel", default=None, help="jobs side by side (overrides the config; 'auto' or N)")
    p.add_argument("--preset", default=None, help="override the config's preset (paper, cpu, tiny)")
    p.add_argument("--dry-run", action="store_true", help="print what would run, run nothing")
    p.add_argument("--tables-only", action="store_true", help="rewrite the tables from finished jobs only")
    p.add_argument("--results", default=None, help="results root (default: the config's, 'results')")
    p.set_defaults(func=_main)


def _main(args: argparse.Namespace) -> int:
    import dataclasses
    import shlex
    import sys

    from tdsg_learning.experiments import runner as experiments

    try:
        cfg = experiments.load_config(args.config)
    except (FileNotFoundError, ValueError) as e:
        print(f"tdsg bench: {e}", file=sys.stderr)
        return 2
    if args.parallel is not None:
        par = args.parallel if args.parallel == "auto" else int(args.parallel)
        cfg = dataclasses.replace(cfg, parallel=par)
    if args.preset is not None:
        cfg = dataclasses.replace(cfg, preset=args.preset)
    if args.results is not None:
        cfg = dataclasses.replace(cfg, results_root=args.results)
    command = "tdsg bench " + " ".join(shlex.quote(a) for a in sys.argv[2:]) if len(sys.argv) > 2 else ""
    command = command or f"tdsg bench {args.config}"
    if args.dry_run:
        for line in experiments.plan(cfg):
            print(line)
        return 0
    paths = experiments.paths_of(cfg)
    if args.tables_only:
        out = experiments.write_tables(cfg, paths, command)
        print(f"wrote {', '.join(str(p) for p in out.values())}")
        return 0
    summary = experiments.run(cfg, command=command, only=args.only)
    for k, e in summary["errors"].items():
        print(f"FAILED {k}: {e.splitlines()[0]}", file=sys.stderr)
    print(f"results in {summary['root']}: {', '.join(summary['tables'].values())}")
    return 1 if summary["errors"] else 0
