"""The resume point `checkpoints/latest.pt`: what it holds, the checks before a resume, restoring it.

A checkpoint holds every network, every optimizer, the data generator and the global torch RNG
(and, under a time budget, the time used), so a resumed run replays exactly the batches and
updates of a straight run. A data-parallel checkpoint (written by rank 0) also holds every rank's
data generator state (`data_rng_ranks`, `world_size`): each rank resumes its own batch stream.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

import torch
from torch import nn

from tdsg_learning.data.sampling import GCDataset
from tdsg_learning.training import rundir
from tdsg_learning.training.time_budget import BudgetClock

# config.json fields that must be equal for a resume (the dataset fingerprint is checked too).
RESUME_KEYS = ("method", "seed", "obs_dim", "act_dim", "config", "budget")


def world_size_of(record: dict[str, Any]) -> int:
    """How many processes trained the run a config.json describes (1 unless data-parallel)."""
    return int((record.get("distributed") or {}).get("world_size", 1))


def _check_env(run_dir: Path, trained: str, asked: str) -> None:
    """ValueError unless `asked` (this call's --env/--map) is the env the run was trained on.

    A resume used to continue on whatever env it was given (another maze, another map). A map env
    is the same when its layout is the run's (its copy in RUN/map/ answers if the original moved)."""
    from tdsg_learning.envs import map_runs, registry

    if trained == asked:
        return
    try:
        same = registry.same_env(map_runs.env_for_run(run_dir, trained), asked)
    except ValueError:  # a map that does not load: not the trained one
        same = False
    if not same:
        raise ValueError(
            f"--resume: {run_dir} was trained on {trained}, this call names {asked}; "
            "resume with the run's own --env/--map"
        )


def field_defaults(config: Any) -> dict[str, Any]:
    """Each field's dataclass default as config.json stores it (lists for tuples); fields without
    a default are left out."""
    out: dict[str, Any] = {}
    for f in dataclasses.fields(config):
        if f.default is not dataclasses.MISSING:
            out[f.name] = f.default
        elif f.default_factory is not dataclasses.MISSING:
            out[f.name] = f.default_factory()
    return json.loads(json.dumps(out))


def _same_config(stored: Any, current: dict[str, Any], defaults: dict[str, Any]) -> bool:
    """`stored` (a config.json's config) equals this call's, a field it lacks counting as equal when
    this call leaves it at its default: a run recorded before the field existed trained with the
    default, which is the behaviour the field's off value keeps (a Policy loads it the same way)."""
    if not isinstance(stored, dict) or set(stored) - set(current):
        return False
    missing = set(current) - set(stored)
    return all(stored[k] == current[k] for k in stored) and all(
        k in defaults and current[k] == defaults[k] for k in missing
    )


def check_resume(run_dir: Path, record: dict[str, Any], defaults: dict[str, Any] | None = None) -> None:
    """ValueError unless run_dir's config.json matches this call's `record` (and its process count);
    `defaults` (`field_defaults` of the config) lets a run recorded before a new field resume."""
    path = Path(run_dir) / rundir.CONFIG
    stored = rundir.read_json(path)
    _check_env(Path(run_dir), str(stored.get("env")), record["env"])
    for key in RESUME_KEYS:
        same = (_same_config(stored.get(key), record[key], defaults or {}) if key == "config"
                else stored.get(key) == record[key])  # fmt: skip
        if not same:
            raise ValueError(f"--resume: {path} has a different '{key}' than this call")
    if stored["dataset"]["fingerprint"] != record["dataset"]["fingerprint"]:
        raise ValueError(f"--resume: dataset differs from the one in {path}")
    trained, world = world_size_of(stored), world_size_of(record)
    if trained != world:
        how = f"torchrun --nproc-per-node {trained}" if trained > 1 else "one process, without torchrun"
        raise ValueError(
            f"--resume: {run_dir} was trained by {trained} process(es), this run has {world}; "
            f"resume it with the same count ({how})"
        )


def save(
    path: Path,
    stage_idx: int,
    step: int,
    nets: dict[str, nn.Module],
    optimizers: dict[str, torch.optim.Optimizer],
    data: GCDataset,
    clock: BudgetClock,
    rank_rngs: list[torch.Tensor] | None = None,
) -> None:
    """Write latest.pt atomically. `optimizers` by "<stage>/<name>"; `rank_rngs`: every rank's
    data generator state, by rank (data-parallel runs; None in a single process)."""
    extra = {"world_size": len(rank_rngs), "data_rng_ranks": rank_rngs} if rank_rngs else {}
    rundir.torch_save(
        path,
        {
            "stage": stage_idx,
            "step": step,
            # Time budgets: seconds used so far, the current stage's allotment, steps each stage got.
            "clock_used": torch.tensor(float(clock.used), dtype=torch.float64),
            "clock_allot": torch.tensor(float(clock.allot), dtype=torch.float64),
            "clock_stage0": torch.tensor(float(clock.stage0), dtype=torch.float64),
            "stage_steps": torch.tensor(clock.stage_steps, dtype=torch.int64),
            "nets": {k: v.state_dict() for k, v in nets.items()},
            "optimizers": {k: o.state_dict() for k, o in optimizers.items()},
            "data_rng": data.rng_state(),
            "torch_rng": torch.get_rng_state(),
            "cuda_rng": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else [],
            **extra,
        },
    )


def restore(
    ckpt: dict[str, Any],
    path: Path,
    nets: dict[str, nn.Module],
    optimizers: dict[str, torch.optim.Optimizer],
    data: GCDataset,
    clock: BudgetClock | None,
    world: int = 1,
    rank: int = 0,
) -> tuple[int, int]:
    """Load a checkpoint into the run's objects; returns (stage index, step) to continue from.

    `clock` (a time budget's bookkeeping) is updated when given; `world`/`rank` pick this rank's
    data generator state.
    """
    held = len(ckpt.get("data_rng_ranks", [None]))
    if held != world:
        raise ValueError(f"--resume: {path} holds {held} process(es)' sampler states, this run has {world}")
    for k, net in nets.items():
        net.load_state_dict(ckpt["nets"][k])
    for k, o in optimizers.items():
        o.load_state_dict(ckpt["optimizers"][k])
    data.set_rng_state((ckpt["data_rng_ranks"][rank] if world > 1 else ckpt["data_rng"]).cpu())
    torch.set_rng_state(ckpt["torch_rng"].cpu())
    if torch.cuda.is_available() and ckpt["cuda_rng"]:
        torch.cuda.set_rng_state_all([t.cpu() for t in ckpt["cuda_rng"]])
    if clock is not None and "clock_used" in ckpt:
        clock.used = float(ckpt["clock_used"])
        clock.allot = float(ckpt["clock_allot"])
        clock.stage0 = float(ckpt["clock_stage0"])
        clock.stage_steps = [int(x) for x in ckpt["stage_steps"].tolist()]
    return int(ckpt["stage"]), int(ckpt["step"])
