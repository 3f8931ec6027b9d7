"""`tdsg train`: train a method (TDSG or a baseline) on a dataset into a run directory.

Data-parallel: `torchrun --nproc-per-node N -m tdsg_ros.cli train ...` runs N ranks of this
command (detected from torchrun's environment; `--ddp` insists on it). Every rank checks the
input; the first rank that finds an error prints its one line, and all ranks exit with its code.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from typing import Any

from tdsg_learning.envs.registry import MAP_HELP
from tdsg_ros.cli import errors


def parse_override(text: str) -> tuple[str, Any]:
    if "=" not in text:
        raise argparse.ArgumentTypeError(f"--set expects KEY=VALUE, got {text!r}")
    key, raw = text.split("=", 1)
    try:
        value = json.loads(raw)
    except json.JSONDecodeError:
        value = raw  # a bare string such as direction=dataset
    return key.strip(), value


def add_set_argument(p: argparse.ArgumentParser, help: str) -> None:
    """`--set KEY=VALUE` (repeatable, JSON values) into `args.overrides` as (key, value) pairs."""
    p.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        type=parse_override,
        metavar="KEY=VALUE",
        help=help,
    )


def register(subparsers: argparse._SubParsersAction) -> None:
    # The registries, not hand-typed lists: both modules are torch-free, so --help stays fast.
    from tdsg_learning.agents import methods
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
    p.add_argument("--method", default="tdsg", choices=methods(), help="TDSG (default) or a baseline")
    p.add_argument("--device", default="cpu", help="cpu or cuda (the dataset is moved onto it)")
    p.add_argument("--seed", type=int, default=0, help="seed for initialisation and batch sampling")
    p.add_argument("--resume", action="store_true", help="continue from OUT/checkpoints/latest.pt")
    add_set_argument(p, "override a config field (JSON value), e.g. --set use_anchors=false")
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
    p.add_argument(
        "--clip-actions",
        action="store_true",
        help="clip dataset actions to the env's bounds [-1, 1] (default: refuse values far outside them)",
    )
    p.add_argument(
        "--ddp",
        action="store_true",
        help="data-parallel: this process is one rank of `torchrun --nproc-per-node N -m tdsg_ros.cli "
        "train ...` (automatic under torchrun; with --ddp, its absence is an error)",
    )
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from tdsg_learning.training import distributed

    rank = os.environ.get("RANK", "0") if distributed.launched() else "0"
    prog = "tdsg train" if rank == "0" else f"tdsg train (rank {rank})"
    try:
        return _run(args)
    except distributed.PeerFailed as e:
        return 2 if e.bad_input else 1  # the rank that failed printed the line
    except (ValueError, KeyError, OSError) as e:
        # Bad input (dataset file, config field, run directory): one clear line, no traceback.
        return errors.fail(prog, e)


def _run(args: argparse.Namespace) -> int:
    from tdsg_learning.training import distributed

    ctx = distributed.init_from_env(args.device) if (args.ddp or distributed.launched()) else None
    try:
        return _train(args, ctx)
    finally:
        distributed.close(ctx)


def _train(args: argparse.Namespace, ctx: Any) -> int:
    import torch

    from tdsg_learning import agents
    from tdsg_learning.data import dataset as dataset_lib
    from tdsg_learning.envs import registry
    from tdsg_learning.training import env_check, runlock, schedules

    def prepare() -> tuple[str, Any, Any, int]:
        """Everything checked before the run directory is touched: env, config values, dataset."""
        errors.check_min(("--threads", args.threads, 1), ("--seed", args.seed, 0))
        if args.minutes is not None and not 0 < args.minutes < float("inf"):  # before the run dir exists
            raise ValueError(f"--minutes {args.minutes}: must be a finite number > 0")
        if args.threads:
            torch.set_num_threads(args.threads)
        if ctx is None and args.device.startswith("cuda") and not torch.cuda.is_available():
            raise SystemExit("--device cuda: no CUDA device available to torch")
        env = registry.with_map(args.env, args.map)
        try:
            env_check.check_env(env)
        except ValueError as exc:
            raise ValueError(f"--env: {exc}") from None
        overrides = dict(args.overrides)
        config = agents.resolve_config(args.method, args.preset, registry.hparams_name(env), overrides)
        schedules.check(config, _minutes(args) is not None)  # lr decay / late averages: fixed steps only
        data = dataset_lib.load(args.dataset)
        env_check.check_dataset(data, env, args.dataset)
        data, clipped = env_check.check_actions(data, env, args.dataset, clip=args.clip_actions)
        return env, config, data, clipped

    # Data-parallel: every rank checks; a failure on any rank stops all of them (one line printed).
    env, config, data, clipped = ctx.agree(prepare) if ctx else prepare()

    # One writer per run directory from the map copy on (the trainer re-enters this lock).
    with runlock.hold(args.out, ctx):
        if ctx is None or ctx.is_main:  # notes once the start is sure: a refusal stays one line
            registry.print_map_notes(env)  # cells walled off, a wall ring added: the maze trained on
            if clipped:
                b = env_check.ACT_BOUND
                print(f"--clip-actions: clipped {clipped} action values of {args.dataset} to [-{b:g}, {b:g}]",
                      file=sys.stderr)  # fmt: skip
        return _record_and_train(args, ctx, env, config, data)


def _minutes(args: argparse.Namespace) -> float | None:
    """The run's time budget in minutes (--minutes, else the preset's), or None: fixed step counts."""
    from tdsg_learning.training import presets

    if args.steps_budget:
        return None
    return args.minutes if args.minutes is not None else presets.scale(args.preset).minutes


def _record_and_train(args: argparse.Namespace, ctx: Any, env: str, config: Any, data: Any) -> int:
    from pathlib import Path

    from tdsg_learning import agents
    from tdsg_learning.envs import map_runs
    from tdsg_learning.training import presets, rundir, trainer

    def record_map() -> None:
        if not args.resume and not (Path(args.out) / rundir.CONFIG).exists():
            map_runs.record_in_run(args.out, env)  # RUN/map/: the planner and evaluation use this copy

    if ctx:
        ctx.on_main(record_map)  # rank 0 owns the run directory
    else:
        record_map()
    sc = presets.scale(args.preset)
    opts = trainer.TrainOptions(
        log_every=sc.log_every, checkpoint_every=sc.checkpoint_every, progress=not args.no_progress
    )
    minutes = _minutes(args)
    budget = trainer.TimeBudget(minutes, args.clock) if minutes is not None else None
    out = trainer.train(
        args.out,
        agents.agent_module(args.method),
        config,
        data,
        env,
        args.preset,
        device=ctx.device if ctx else args.device,
        seed=args.seed,
        resume=args.resume,
        options=opts,
        dataset_path=str(args.dataset),
        budget=budget,
        dist=ctx,
    )
    if ctx is None or ctx.is_main:
        print(f"run directory: {out}")
    return 0
