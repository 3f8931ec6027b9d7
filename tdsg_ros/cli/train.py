"""`tdsg train`: train a method (TDSG or a baseline) on a dataset into a run directory."""

from __future__ import annotations

import argparse
import json
from typing import Any

from tdsg_learning.envs.registry import MAP_HELP
from tdsg_ros.cli import errors


def _parse_override(text: str) -> tuple[str, Any]:
    if "=" not in text:
        raise argparse.ArgumentTypeError(f"--set expects KEY=VALUE, got {text!r}")
    key, raw = text.split("=", 1)
    try:
        value = json.loads(raw)
    except json.JSONDecodeError:
        value = raw  # a bare string such as direction=dataset
    return key.strip(), value


def register(subparsers: argparse._SubParsersAction) -> None:
    # The registries, not hand-typed lists: both modules are torch-free, so --help stays fast.
    from tdsg_learning.agents import METHODS
    from tdsg_learning.training.presets import PRESET_HELP, PRESETS

    p = subparsers.add_parser(
        "train",
        help="train TDSG or a baseline offline on a dataset",
        description=(
            "Train a goal-reaching policy offline. TDSG runs its stages in order (ψ → h → TD-aware "
            "subgoal table → subgoal VAE → anchors → high/low policies), each with a progress bar; "
            "metrics go to OUT/metrics.csv and OUT/tb, checkpoints to OUT/checkpoints. "
            "--resume continues from the last checkpoint to the same result a straight run gives."
        ),
    )
    p.add_argument(
        "--dataset", required=True, help="dataset file (.npz, OGBench .npz, D4RL .hdf5, Minari dir)"
    )
    p.add_argument("--env", required=True, help="environment name, e.g. pointmaze-medium")
    p.add_argument("--map", default=None, help=MAP_HELP)
    p.add_argument(
        "--preset",
        default="cpu",
        choices=PRESETS,
        help="compute budget: " + "; ".join(f"{k}: {v}" for k, v in PRESET_HELP.items()),
    )
    p.add_argument("--out", required=True, help="run directory to create (e.g. runs/NAME)")
    p.add_argument("--method", default="tdsg", choices=METHODS, help="TDSG (default) or a baseline")
    p.add_argument("--device", default="cpu", help="cpu or cuda (the dataset is moved onto it)")
    p.add_argument("--seed", type=int, default=0, help="seed for initialisation and batch sampling")
    p.add_argument("--resume", action="store_true", help="continue from OUT/checkpoints/latest.pt")
    p.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        type=_parse_override,
        metavar="KEY=VALUE",
        help="override a config field (JSON value), e.g. --set use_anchors=false",
    )
    p.add_argument(
        "--threads",
        type=int,
        default=None,
        help="torch CPU threads (default: torch's choice; 1 is fastest on a machine shared with other jobs)",
    )
    budget = p.add_mutually_exclusive_group()
    budget.add_argument(
        "--minutes",
        type=float,
        default=None,
        help="time budget for the whole run, every stage included (default: the preset's; cpu: 30)",
    )
    budget.add_argument(
        "--steps-budget", action="store_true", help="train the preset's step counts, not its time budget"
    )
    p.add_argument(
        "--clock",
        choices=("cpu", "wall"),
        default="cpu",
        help="what --minutes counts: this process's CPU time (default: fair on a shared machine) or wall",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    try:
        return _run(args)
    except (ValueError, KeyError, OSError) as e:
        # Bad input (dataset file, config field, run directory): one clear line, no traceback.
        return errors.fail("tdsg train", e)


def _run(args: argparse.Namespace) -> int:
    from pathlib import Path

    import torch

    from tdsg_learning.data import dataset as dataset_lib
    from tdsg_learning.training import config_check, env_check, presets, trainer

    errors.check_min(("--threads", args.threads, 1), ("--seed", args.seed, 0))
    if args.threads:
        torch.set_num_threads(args.threads)
    if args.device.startswith("cuda") and not torch.cuda.is_available():
        raise SystemExit("--device cuda: no CUDA device available to torch")
    from tdsg_learning.envs import map_runs, registry

    env = registry.with_map(args.env, args.map)
    # Everything is checked before the run directory is touched: env, config values, dataset.
    try:
        env_check.check_env(env)
    except ValueError as exc:
        raise ValueError(f"--env: {exc}") from None
    config = config_check.resolve(args.method, args.preset, registry.hparams_name(env), dict(args.overrides))
    data = dataset_lib.load(args.dataset)
    env_check.check_dataset(data, env, args.dataset)
    if not args.resume and not (Path(args.out) / "config.json").exists():
        map_runs.record_in_run(args.out, env)  # RUN/map/: the planner and evaluation use this copy
    sc = presets.scale(args.preset)
    opts = trainer.TrainOptions(
        log_every=sc.log_every, checkpoint_every=sc.checkpoint_every, progress=not args.no_progress
    )
    minutes = None if args.steps_budget else (args.minutes if args.minutes is not None else sc.minutes)
    budget = trainer.TimeBudget(minutes, args.clock) if minutes is not None else None
    out = trainer.train(
        args.out,
        args.method,
        config,
        data,
        env,
        args.preset,
        device=args.device,
        seed=args.seed,
        resume=args.resume,
        options=opts,
        dataset_path=str(args.dataset),
        budget=budget,
    )
    print(f"run directory: {out}")
    return 0
