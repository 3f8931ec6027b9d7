"""One bench job's work, run in its own process: training in segments with snapshots, evaluation.

`python -m tdsg_learning.experiments.job train-job|eval-job ...` is what the runner starts.
"""

from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np


def eval_job(spec: dict[str, Any]) -> None:
    """Evaluate each item (a snapshot on a task set) with `evaluate.evaluate`, writing its JSON."""
    import functools

    from tdsg_learning.evaluation import evaluate, rollouts

    for item in spec["items"]:
        episodes = spec["suite_episodes"] if item["tasks"] == "suite" else spec["random_pairs"]
        rep = evaluate.evaluate(
            item["target"], spec["env"], task_set=item["tasks"], episodes=episodes, workers=spec["workers"],
            seed=spec["seed"], render=item["render"], figure=item["render"], out=item["out"],
            policy_factory=functools.partial(rollouts.load_policy, item["target"], "cpu"),
        )  # fmt: skip
        print(f"{item['target']} {item['tasks']}: success {100 * rep['success']:.1f}% -> {item['out']}")

SNAPSHOTS = "snapshots"

DONE = "bench_done.json"

def snapshot_points(total: int, count: int, every: int) -> list[int]:
    """Global steps of the snapshots: the final step and `count − 1` more, `every` apart, before it."""
    if total <= 0:
        raise ValueError(f"a run with {total} gradient steps has nothing to snapshot")
    return sorted({total - k * every for k in range(max(1, count)) if total - k * every > 0})

def trained_steps(run_dir: Path, offsets: list[int]) -> int:
    """Global gradient steps a run directory holds (its resume checkpoint; the total when finished)."""
    from tdsg_learning.training import rundir

    if (run_dir / rundir.WEIGHTS).exists():
        return offsets[-1]
    ckpt = run_dir / rundir.CHECKPOINTS / rundir.LATEST
    if not ckpt.exists():
        return 0
    import torch

    c = torch.load(ckpt, map_location="cpu", weights_only=True)
    return int(offsets[int(c["stage"])] + int(c["step"]))

def _export_snapshot(run_dir: Path, snap: Path, agent: Any, config: Any, obs_dim: int, act_dim: int) -> None:
    """A loadable run directory at the current training step: config.json, artifacts, weights."""
    import shutil

    import torch

    from tdsg_learning.training import rundir

    tmp = snap.with_name(f".{snap.name}.tmp{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    for f in run_dir.iterdir():
        if f.is_file() and (f.name == rundir.CONFIG or f.suffix == ".npz"):
            shutil.copy2(f, tmp / f.name)
    final = run_dir / rundir.WEIGHTS
    if final.exists():
        shutil.copy2(final, tmp / rundir.WEIGHTS)
    else:
        ckpt = torch.load(run_dir / rundir.CHECKPOINTS / rundir.LATEST, map_location="cpu", weights_only=True)
        nets = agent.build_networks(config, obs_dim, act_dim)
        for k, net in nets.items():
            net.load_state_dict(ckpt["nets"][k])
        rundir.save_weights(tmp / rundir.WEIGHTS, nets)
    shutil.rmtree(snap, ignore_errors=True)
    os.replace(tmp, snap)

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
) -> list[tuple[int, Path]]:
    """Train with `trainer.train` (what `tdsg train` runs), pausing at each snapshot step to save a copy.

    Resumable at any point: the trainer resumes from its checkpoint, and a
    finished snapshot is never redone. Returns [(global step, snapshot dir)].
    """
    import shutil

    from tdsg_learning.data import dataset as dataset_lib
    from tdsg_learning.data.sampling import GCDataset
    from tdsg_learning.training import presets, rundir, trainer

    run_dir = Path(out)
    agent = trainer.agent_module(method)
    config = agent.config_for(preset, env, **overrides)
    data = dataset_lib.load(dataset_path)
    obs = np.asarray(data.observations, dtype=np.float32)
    act = np.asarray(data.actions, dtype=np.float32)
    # The stage list (hence the step count) is built the way the trainer builds it.
    probe = GCDataset(obs, act, np.asarray(data.terminals), device="cpu", seed=seed)
    nets = agent.build_networks(config, probe.obs_dim, probe.act_dim)
    steps = [s.steps for s in agent.stages(config, probe, nets)]
    del probe, nets
    offsets = [int(x) for x in np.cumsum([0, *steps])]
    sc = presets.scale(preset)
    every = snapshot_every or sc.checkpoint_every
    points = snapshot_points(offsets[-1], snapshots, every)
    if (run_dir / rundir.CONFIG).exists() and trained_steps(run_dir, offsets) == 0:
        # Killed before the first checkpoint: nothing to resume from; keep the remains aside.
        aside = run_dir.with_name(f"{run_dir.name}.incomplete-{int(time.time())}")
        shutil.move(str(run_dir), aside)
        print(f"{run_dir}: no checkpoint to resume from; moved to {aside}", file=sys.stderr)
    done: list[tuple[int, Path]] = []
    for p in points:
        snap = run_dir / SNAPSHOTS / f"step_{p}"
        if (snap / rundir.WEIGHTS).exists():
            done.append((p, snap))
            continue
        cur = trained_steps(run_dir, offsets)
        if cur > p:
            # Passed without a snapshot (an older run); this point cannot be recovered.
            print(f"{run_dir}: already at step {cur}, snapshot at {p} skipped", file=sys.stderr)
            continue
        if cur < p:
            opts = trainer.TrainOptions(
                log_every=sc.log_every, checkpoint_every=sc.checkpoint_every, progress=progress,
                stop_after=None if p == offsets[-1] else p - cur,
            )  # fmt: skip
            resume = (run_dir / rundir.CONFIG).exists()
            trainer.train(run_dir, method, config, data, env, preset, seed=seed, resume=resume, options=opts,
                          dataset_path=str(dataset_path))  # fmt: skip
        if trained_steps(run_dir, offsets) != p:
            raise RuntimeError(f"{run_dir}: expected to be at step {p}, at {trained_steps(run_dir, offsets)}")
        _export_snapshot(run_dir, snap, agent, config, obs.shape[1], act.shape[1])
        done.append((p, snap))
    rundir.write_json(
        run_dir / DONE, {"snapshots": [[p, d.name] for p, d in done], "total_steps": offsets[-1]}
    )
    return done

def snapshots(run_dir: Path) -> list[tuple[int, Path]]:
    """The run's snapshots, oldest first, as recorded when `train_job` finished (names under snapshots/)."""
    rec = json.loads((run_dir / DONE).read_text())
    return [(int(p), run_dir / SNAPSHOTS / Path(name).name) for p, name in rec["snapshots"]]

def train_done(run_dir: Path) -> bool:
    return (run_dir / DONE).exists()

def main(argv: list[str] | None = None) -> int:
    """`python -m tdsg_learning.experiments.job train-job ...`: the bench's training subprocess."""
    import argparse

    p = argparse.ArgumentParser(prog="python -m tdsg_learning.experiments.job")
    sub = p.add_subparsers(dest="cmd", required=True)
    t = sub.add_parser("train-job", help="train one bench job in segments, saving snapshots")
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
    t.add_argument("--no-progress", action="store_true")
    e = sub.add_parser("eval-job", help="evaluate snapshots of one bench job")
    e.add_argument(
        "--spec", required=True, help="JSON: env, suite_episodes, random_pairs, workers, seed, items"
    )
    e.add_argument("--threads", type=int, default=1)
    args = p.parse_args(argv)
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
                     args.snapshots, args.snapshot_every, progress=not args.no_progress)  # fmt: skip
    print(f"trained {args.out}: snapshots at steps {[s for s, _ in done]}")
    return 0

if __name__ == "__main__":
    sys.exit(main())
