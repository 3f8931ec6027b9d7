"""One bench job's work, run in its own process: training in segments with snapshots, evaluation.

`python -m tdsg_learning.experiments.job train-job|eval-job ...` is what the runner starts.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any


def eval_job(spec: dict[str, Any]) -> None:
    """Evaluate each item (a snapshot on a task set) with `evaluate.evaluate`, writing its JSON."""
    import functools

    from tdsg_learning.evaluation import evaluate, rollouts

    for item in spec["items"]:
        episodes = spec["suite_episodes"] if item["tasks"] == "suite" else spec[f"{item['tasks']}_pairs"]
        rep = evaluate.evaluate(
            item["target"], spec["env"], task_set=item["tasks"], episodes=episodes, workers=spec["workers"],
            seed=spec["seed"], render=item["render"], figure=item["render"], out=item["out"],
            policy_factory=functools.partial(rollouts.load_policy, item["target"], "cpu"),
        )  # fmt: skip
        print(f"{item['target']} {item['tasks']}: success {100 * rep['success']:.1f}% -> {item['out']}")


DONE = "bench_done.json"


def train_job(
    method: str,
    dataset_path: str,
    env: str,
    preset: str,
    seed: int,
    out: str | Path,
    overrides: dict[str, Any],
    snapshots: int = 3,
    snapshot_every: int = 0,
    progress: bool = True,
    minutes: float | None = None,
    clock: str = "cpu",
    time_budget: bool = True,
) -> list[tuple[int, Path]]:
    """Train with `trainer.train` (what `tdsg train` runs); the trainer saves a snapshot every
    `snapshot_every` steps of the last gradient stage, and the last `snapshots` of them are the job's.

    `minutes`: a time budget (default: the preset's, None for step presets); `time_budget=False`
    trains the config's step counts even where the preset has a time budget (calibrated budgets).
    Resumable at any point: the trainer resumes from its checkpoint; a finished job is never redone.
    Returns [(global step, snapshot dir)], oldest first.
    """

    from tdsg_learning.agents import agent_module
    from tdsg_learning.data import dataset as dataset_lib
    from tdsg_learning.training import presets, rundir, trainer

    run_dir = Path(out)
    if train_done(run_dir):
        return finished_snapshots(run_dir)
    agent = agent_module(method)
    config = agent.config_for(preset, env, **overrides)
    data = dataset_lib.load(dataset_path)
    sc = presets.scale(preset)
    minutes = sc.minutes if minutes is None else minutes
    budget = trainer.TimeBudget(minutes, clock) if minutes and time_budget else None
    opts = trainer.TrainOptions(
        log_every=sc.log_every, checkpoint_every=sc.checkpoint_every, progress=progress,
        snapshot_every=snapshot_every or sc.checkpoint_every,
    )  # fmt: skip
    # A start killed before its first checkpoint is started over by the trainer (rundir.check_run_dir).
    resume = (run_dir / rundir.CONFIG).exists()
    trainer.train(run_dir, agent, config, data, env, preset, seed=seed, resume=resume, options=opts,
                  dataset_path=str(dataset_path), budget=budget)  # fmt: skip
    found = sorted(
        (int(d.name.removeprefix("step_")), d)
        for d in (run_dir / rundir.SNAPSHOTS).glob("step_*")
        if (d / rundir.WEIGHTS).exists()
    )
    if not found:
        raise RuntimeError(f"{run_dir}: training finished without a snapshot")
    done = found[-max(1, snapshots) :]
    rundir.write_json(
        run_dir / DONE, {"snapshots": [[s, d.name] for s, d in done], "total_steps": found[-1][0]}
    )
    return done


def finished_snapshots(run_dir: Path) -> list[tuple[int, Path]]:
    """The run's snapshots, oldest first, as recorded when `train_job` finished (names under snapshots/)."""
    from tdsg_learning.training import rundir

    rec = json.loads((run_dir / DONE).read_text())
    return [(int(p), run_dir / rundir.SNAPSHOTS / Path(name).name) for p, name in rec["snapshots"]]


def train_done(run_dir: Path) -> bool:
    return (run_dir / DONE).exists()


def main(argv: list[str] | None = None) -> int:
    """`python -m tdsg_learning.experiments.job train-job ...`: the bench's training subprocess."""
    import argparse

    p = argparse.ArgumentParser(prog="python -m tdsg_learning.experiments.job")
    sub = p.add_subparsers(dest="cmd", required=True)
    t = sub.add_parser("train-job", help="train one bench job, saving snapshots")
    t.add_argument("--method", required=True)
    t.add_argument("--dataset", required=True)
    t.add_argument("--env", required=True)
    t.add_argument("--preset", required=True)
    t.add_argument("--seed", type=int, default=0)
    t.add_argument("--out", required=True)
    t.add_argument("--snapshots", type=int, default=3)
    t.add_argument("--snapshot-every", type=int, default=0)
    t.add_argument("--threads", type=int, default=1)
    t.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=JSON")
    t.add_argument("--minutes", type=float, default=None, help="time budget (default: the preset's)")
    t.add_argument("--clock", choices=("cpu", "wall"), default="cpu")
    t.add_argument("--no-time-budget", action="store_true",
                   help="train the config's step counts even if the preset has a time budget")  # fmt: skip
    t.add_argument("--no-progress", action="store_true")
    e = sub.add_parser("eval-job", help="evaluate snapshots of one bench job")
    e.add_argument("--spec", required=True, help="JSON: env, episodes per task set, workers, seed, items")
    e.add_argument("--threads", type=int, default=1)
    args = p.parse_args(argv)
    from tdsg_learning.util.process import exit_with_parent

    exit_with_parent()  # a killed bench worker takes its job's process with it (then retries it)
    import torch

    torch.set_num_threads(args.threads)
    if args.cmd == "eval-job":
        eval_job(json.loads(args.spec))
        return 0
    overrides = {}
    for item in args.overrides:
        if "=" not in item:
            p.error(f"--set expects KEY=JSON, got {item!r}")
        k, v = item.split("=", 1)
        try:
            overrides[k] = json.loads(v)
        except json.JSONDecodeError:
            overrides[k] = v
    done = train_job(args.method, args.dataset, args.env, args.preset, args.seed, args.out, overrides,
                     args.snapshots, args.snapshot_every, progress=not args.no_progress,
                     minutes=args.minutes, clock=args.clock, time_budget=not args.no_time_budget)  # fmt: skip
    print(f"trained {args.out}: snapshots at steps {[s for s, _ in done]}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
