"""`tdsg bench CONFIG`: train and evaluate datasets × methods × seeds, resumably, and write the tables."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import TYPE_CHECKING

from tdsg_learning.experiments.config import BACKENDS
from tdsg_ros.cli import errors
from tdsg_ros.cli.train import add_set_argument

if TYPE_CHECKING:
    from tdsg_learning.experiments.config import BenchConfig, DatasetSpec


def register(subparsers: argparse._SubParsersAction) -> None:
    from tdsg_learning.training.presets import PRESETS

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
    p.add_argument("config", nargs="?", help="bench YAML, e.g. configs/bench/table1-quick.yaml")
    c = p.add_argument_group(
        "calibration (tdsg bench --calibrate FILE ...): steps per CPU-second of each method and stage "
        "on one idle core, for a config's `compute: {minutes: M, rates: FILE}`"
    )
    c.add_argument("--calibrate", metavar="FILE", default=None, help="measure and write this rates file")
    c.add_argument("--methods", default="tdsg,hiql,gcbc", help="comma-separated methods to calibrate")
    c.add_argument("--dataset", default=None, help="dataset to measure on (its first --max-transitions)")
    c.add_argument("--env", default=None, help="the dataset's env (default: the dataset's metadata)")
    c.add_argument("--trials", type=int, default=3, help="timed rounds per stage; the rate is their median")
    c.add_argument("--steps", type=int, default=200, help="updates per timed round")
    c.add_argument("--max-transitions", type=int, default=200_000, help="transitions of the dataset used")
    add_set_argument(c, "a config field of every calibrated method (JSON value), e.g. actor_layer_norm=false")
    p.add_argument(
        "--only",
        default=None,
        help="run only jobs whose id (dataset/label/seedN) contains this; comma-separated: any of them, "
        "in that order",
    )
    p.add_argument(
        "--backend",
        default="local",
        choices=BACKENDS,
        help="local: subprocesses of this command; ray: each job a Ray task (pip install '.[cluster]')",
    )
    p.add_argument(
        "--address",
        default=None,
        help="--backend ray: the cluster to join ('auto' or HOST:PORT; default: start Ray on this machine)",
    )
    p.add_argument("--parallel", default=None, help="jobs side by side (overrides the config; 'auto' or N)")
    p.add_argument("--preset", default=None, choices=PRESETS, help="override the config's preset")
    p.add_argument("--dry-run", action="store_true", help="print what would run, run nothing")
    p.add_argument("--tables-only", action="store_true", help="rewrite the tables from finished jobs only")
    p.add_argument("--results", default=None, help="results root (default: the config's, 'results')")
    p.set_defaults(func=_main)


def bag_path(d: DatasetSpec) -> Path:
    """Where the dataset's bag is recorded before conversion: beside the .npz, `<name>.bag/`."""
    p = Path(d.path)
    return p.with_name(p.stem + ".bag")


def dataset_commands(d: DatasetSpec) -> list[list[str]]:
    """`tdsg collect` into a bag, then `tdsg bag convert` into the dataset file (the user's pipeline)."""
    if not d.collect:
        raise FileNotFoundError(
            f"dataset {d.name}: {d.path} does not exist and the config gives no 'collect' args"
        )
    from tdsg_learning.util.process import python_module

    tdsg = python_module("tdsg_ros.cli")  # this interpreter's CLI, console script or not
    bag = bag_path(d)
    cmds = []
    if not (bag / "metadata.yaml").exists():
        cmds.append([*tdsg, "collect", *d.collect, "--out", str(bag), "--no-progress"])
    cmds.append([*tdsg, "bag", "convert", str(bag), "--out", d.path, "--env", d.env, "--no-progress"])
    return cmds


def check_overrides(cfg: BenchConfig, where: str) -> None:
    """Every method's overrides (with each dataset's) pass `--set`'s checks before any job starts."""
    from tdsg_learning.agents import agent_module
    from tdsg_learning.training import config_check, presets, schedules

    for m in cfg.methods:
        try:
            agent = agent_module(m.method)
        except ValueError as exc:
            raise ValueError(f"{where}: method {m.label}: {exc}") from None
        # Time-budgeted jobs (bench minutes, or the preset's) cannot take the options that need a
        # stage's length (schedules.check): refused here rather than when the job starts, hours later.
        minutes = m.minutes if m.minutes is not None else (cfg.minutes or presets.scale(cfg.preset).minutes)
        timed = cfg.compute is None and minutes is not None and "--no-time-budget" not in cfg.train_args
        for d in cfg.datasets:
            overrides = {**dict(m.overrides), **d.overrides_for(m.method)}
            at = f"{where}: method {m.label}, dataset {d.name}"
            values = config_check.check_overrides(agent.Config, overrides, at)
            try:
                schedules.check(agent.config_for(cfg.preset, d.env, **values), timed)
            except ValueError as exc:
                raise ValueError(f"{at}: {exc}") from None


def _main(args: argparse.Namespace) -> int:
    import dataclasses
    import shlex

    from tdsg_learning.experiments import config as bench_config
    from tdsg_learning.experiments import runner, state, tables

    if args.calibrate is not None:
        return _calibrate(args)
    if args.config is None:
        return errors.fail("tdsg bench", ValueError("give a bench config (or --calibrate FILE)"))
    try:
        cfg = bench_config.load_config(args.config)
        check_overrides(cfg, args.config)
    except (OSError, ValueError) as e:
        return errors.fail("tdsg bench", e)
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
        for line in runner.plan(cfg, dataset_commands, only=args.only):
            print(line)
        return 0
    paths = state.paths_of(cfg)
    if args.tables_only:
        out = tables.write_tables(cfg, paths, command)
        print(f"wrote {', '.join(str(p) for p in out.values())}")
        return 0
    if args.address is not None and args.backend != "ray":
        return errors.fail("tdsg bench", ValueError("--address needs --backend ray"))
    try:
        summary = runner.run(
            cfg, dataset_commands, command=command, only=args.only, backend=args.backend, address=args.address
        )
    except ImportError as e:
        return errors.fail("tdsg bench", e)
    for k, e in summary["errors"].items():
        print(f"FAILED {k}: {e.splitlines()[0]}", file=sys.stderr)
    print(f"results in {summary['root']}: {', '.join(summary['tables'].values())}")
    return 1 if summary["errors"] else 0


def _calibrate(args: argparse.Namespace) -> int:
    """`tdsg bench --calibrate FILE`: the rates file of this machine (experiments.rates)."""
    from tdsg_learning.agents import methods as known_methods
    from tdsg_learning.data import dataset as dataset_lib
    from tdsg_learning.experiments import rates

    methods = [m for m in args.methods.split(",") if m]
    bad = [m for m in methods if m not in known_methods()]
    if bad or not methods:
        known = ", ".join(known_methods())
        return errors.fail("tdsg bench", ValueError(f"--methods: unknown {bad} (known: {known})"))
    if args.dataset is None:
        return errors.fail("tdsg bench", ValueError("--calibrate needs --dataset FILE to measure on"))
    try:
        env = args.env or dataset_lib.load(args.dataset).metadata.get("env")
        if not env:
            raise ValueError(f"{args.dataset}: no env in its metadata; give --env")
        out = rates.calibrate(
            args.calibrate, methods, args.preset or "cpu", env, args.dataset,
            steps=args.steps, trials=args.trials, max_transitions=args.max_transitions,
            overrides=dict(args.overrides),
        )  # fmt: skip
    except (OSError, ValueError) as e:
        return errors.fail("tdsg bench", e)
    print(f"rates written to {out}")
    return 0
