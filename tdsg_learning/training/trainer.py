"""Stage runner shared by every agent: progress bars, metrics, atomic checkpoints, exact resume.

An agent module (tdsg_learning/agents/<method>.py) describes its training as
a list of `Stage`s (`tdsg_learning.agents.base`; docs/INTERFACES.md, "Agents and trainer"). The
caller hands `train` the module itself (`tdsg_learning.agents.agent_module(name)`): this package
never imports the agents package, which imports it (test/system/test_layout.py), so the runner reads
the agent and its stages by their attributes (`Trainable`). The runner executes the stages in
order. Gradient stages call `sample()` then `update(batch)` `steps` times; one-shot stages call
`run()` once. A checkpoint holds every network, every optimizer, the data generator and the
global torch RNG, so a resumed run replays exactly the batches and updates of a straight run.
One-shot stages are re-run on resume (they must be deterministic and must not
draw from the data generator); their inputs (trained networks) are restored
first.

Time budgets (`TimeBudget`, `tdsg train --minutes M`): instead of the stages'
step counts, the run spends M minutes of process CPU time (or wall time) in
all. Each gradient stage gets a fixed share (`TIME_SHARES` of the agent
module; a single gradient stage gets all of it) of the budget that remains
when it starts, so one-shot stages and overruns are absorbed by the later
stages and the run ends within one step of M. A stage's steps are then its
config's steps at most (a cap, normally never reached; see `TIME_STEP_CAP`).
The checkpoint keeps the time used, so a resumed run spends only the rest; it
is a valid run but not bit-identical to a straight one (how many steps fit in
a minute depends on the machine's speed at the time).

Data-parallel runs (`dist=`, torchrun): every rank runs this same loop on its own batches with
gradients averaged over ranks; rank 0 alone touches the run directory and its clock decides when
a time-budgeted stage ends (`tdsg_learning.training.distributed` says how and why).

The gradient step itself (`adam`, `make_update`, the compiled fast path) is in
`tdsg_learning.training.updates`; metrics.csv / TensorBoard in `tdsg_learning.training.metrics`.
"""

from __future__ import annotations

import dataclasses
import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import torch
from torch import nn

from tdsg_learning.data.normalization import ObsStats
from tdsg_learning.data.sampling import GCDataset
from tdsg_learning.training import checkpoint, config_check, distributed, rundir, runlock
from tdsg_learning.training.distributed import DistContext
from tdsg_learning.training.metrics import Metrics, NullMetrics, to_floats
from tdsg_learning.training.rundir import export_snapshot
from tdsg_learning.training.updates import set_gradient_sync
from tdsg_learning.util import hardware, progress


class Trainable(Protocol):
    """What the runner reads of an agent module (the whole contract: `tdsg_learning.agents.base.Agent`).

    Its stages are `agents.base.Stage`s, read by attribute: name, steps, sample, update, run,
    optimizers, artifacts. An optional `TIME_SHARES` splits a time budget (`time_shares`)."""

    Config: type
    Policy: Any  # `Policy.method`: the name config.json records

    def build_networks(self, config: Any, obs_dim: int, act_dim: int) -> dict[str, nn.Module]: ...

    def stages(self, config: Any, data: GCDataset, nets: dict[str, nn.Module]) -> list[Any]: ...


@dataclass
class TrainOptions:
    """How the runner drives the stages (not part of the agent's hyperparameters)."""

    log_every: int = 1000  # steps between metric rows (a device sync each time)
    checkpoint_every: int = 10000  # steps between checkpoints (also at every stage end)
    progress: bool = True  # progress on stderr (util.progress: bars on a TTY, lines in a log)
    tensorboard: bool = True  # also write tb/ event files
    stop_after: int | None = (
        None  # stop (as if killed) after this many gradient steps in this call; for tests
    )
    snapshot_every: int = 0  # >0: a loadable copy of the weights every N steps of the last gradient stage


CLOCKS = ("cpu", "wall")
# Under a time budget a stage's step count becomes a cap of this many times its configured steps.
TIME_STEP_CAP = 1000


@dataclass(frozen=True)
class TimeBudget:
    """Train for a fixed amount of compute instead of fixed step counts (equal-compute comparisons)."""

    minutes: float  # the whole run: every stage, one-shot stages included
    clock: str = "cpu"  # "cpu": this process's CPU time (all threads); "wall": elapsed time

    def __post_init__(self) -> None:
        if not (0 < self.minutes < float("inf")):  # inf: the first stage would never end
            raise ValueError(f"time budget: minutes must be a finite number > 0, got {self.minutes!r}")
        if self.clock not in CLOCKS:
            raise ValueError(f"time budget: clock must be one of {CLOCKS}, got {self.clock!r}")

    def now(self) -> float:
        return time.process_time() if self.clock == "cpu" else time.perf_counter()


def time_shares(agent: Any, stages: list[Any]) -> dict[str, float]:
    """Each gradient stage's share of a time budget, normalised to sum 1 (the agent's TIME_SHARES)."""
    names = [s.name for s in stages if s.steps > 0]
    shares = dict(getattr(agent, "TIME_SHARES", {}))
    if len(names) == 1 and not shares:
        return {names[0]: 1.0}
    missing = [n for n in names if n not in shares]
    if missing or any(shares[n] <= 0 for n in names):
        raise ValueError(f"{agent.__name__}.TIME_SHARES must give every gradient stage {names} a share > 0")
    total = sum(shares[n] for n in names)
    return {n: shares[n] / total for n in names}


def snapshot_dir(run_dir: Path, global_step: int) -> Path:
    return Path(run_dir) / rundir.SNAPSHOTS / f"step_{global_step}"


def config_to_json(config: Any) -> dict[str, Any]:
    return json.loads(json.dumps(dataclasses.asdict(config)))


@runlock.one_writer  # RUN/.lock for the whole call: a second writer is refused (runlock)
def train(
    run_dir: str | Path,
    agent: Trainable,
    config: Any,
    dataset: Any,
    env_name: str,
    preset: str,
    device: str = "cpu",
    seed: int = 0,
    resume: bool = False,
    options: TrainOptions | None = None,
    dataset_path: str | None = None,
    budget: TimeBudget | None = None,
    dist: DistContext | None = None,
) -> Path:
    """Train `agent` (a method module) with `config` on `dataset` (observations/actions/terminals/
    metadata) into run_dir.

    Returns the run directory. With `resume`, continues from
    run_dir/checkpoints/latest.pt; the stored config, seed, time budget and
    dataset fingerprint must match. With `budget`, stages run for time, not
    for their step counts (module docstring). With `dist` (one rank of a data-parallel run,
    `distributed.init_from_env`), every rank calls this with the same arguments.
    """
    opts = options or TrainOptions()
    run_dir = Path(run_dir)
    method: str = agent.Policy.method
    if not isinstance(config, agent.Config):
        raise ValueError(f"{method}: config is a {type(config).__name__}, not {method}'s Config")
    config_check.check_config(config, f"{method} config")  # type and range of every field, before any write
    obs = np.asarray(dataset.observations, dtype=np.float32)
    act = np.asarray(dataset.actions, dtype=np.float32)
    term = np.asarray(dataset.terminals)
    metadata = dict(getattr(dataset, "metadata", {}) or {})
    fields = list(metadata.get("observation_fields") or [f"obs{i}" for i in range(obs.shape[1])])
    record = {
        "format_version": rundir.FORMAT_VERSION,
        "method": method,
        "env": env_name,
        "preset": preset,
        "seed": seed,
        "obs_dim": int(obs.shape[1]),
        "act_dim": int(act.shape[1]),
        "observation_fields": fields,
        "dataset": {
            "path": dataset_path,
            "fingerprint": rundir.dataset_fingerprint(obs, act, term),
            "size": int(obs.shape[0]),
            "trajectories": int(np.asarray(term).astype(bool).sum()),
        },
        "config": config_to_json(config),
        "budget": dataclasses.asdict(budget) if budget else None,
    }
    # An agent config with `obs_norm` on trains on (s − mean) / std (data.normalization); the
    # statistics travel in config.json, and the Policy applies them at its numpy boundary.
    stats = ObsStats.fit(obs) if getattr(config, "obs_norm", False) else None
    if stats is not None:
        record["obs_stats"] = stats.to_json()
    world = dist.world_size if dist else 1
    rank = dist.rank if dist else 0
    main = rank == 0  # the one process that writes the run directory, metrics and progress
    if dist and torch.device(device) != torch.device(dist.device):
        raise ValueError(f"device {device!r}: this rank trains on {dist.device!r} (DistContext.device)")
    if world > 1:
        record["distributed"] = {"world_size": world, "backend": dist.backend}  # type: ignore[union-attr]
    ckpt_path = run_dir / rundir.CHECKPOINTS / rundir.LATEST

    def open_run() -> Any:
        """Check or create the run directory; the checkpoint to resume from, or None."""
        # A directory becomes a run with its first checkpoint: a start that crashed before it is redone.
        started = rundir.check_run_dir(run_dir, resume)
        if resume and started:
            checkpoint.check_resume(run_dir, record)
            # Data-parallel: rank 0 loads to the CPU and sends it; each rank moves it to its device.
            return rundir.load_checkpoint(ckpt_path, "cpu" if dist else device)
        rundir.clear_unstarted(run_dir)
        run_dir.mkdir(parents=True, exist_ok=True)
        rundir.write_json(run_dir / rundir.CONFIG, record)
        return None

    ckpt = dist.on_main(open_run) if dist else open_run()

    torch.manual_seed(seed)
    np.random.seed(seed)
    net_obs = stats.normalize(obs) if stats is not None else obs
    data = GCDataset(net_obs, act, term, device=device, seed=distributed.sampler_seed(seed, rank))
    data.obs_stats = stats
    nets = {k: v.to(device) for k, v in agent.build_networks(config, data.obs_dim, data.act_dim).items()}
    stages = agent.stages(config, data, nets)
    names = [s.name for s in stages]
    if len(set(names)) != len(names):
        raise ValueError(f"{method}: stage names must be unique, got {names}")

    start_stage, start_step = 0, 0
    shares = time_shares(agent, stages) if budget else {}
    # Under a time budget step counts are caps, and the steps a stage really got are recorded.
    caps = [s.steps * (TIME_STEP_CAP if budget else 1) for s in stages]
    # used: budget seconds spent so far; stage0: `used` when the current stage began; allot: its share.
    clock: dict[str, Any] = {"used": 0.0, "stage0": 0.0, "allot": 0.0,
                             "stage_steps": [0] * len(stages) if budget else list(caps)}  # fmt: skip
    optimizers = {f"{s.name}/{k}": o for s in stages for k, o in s.optimizers.items()}
    if ckpt is not None:
        start_stage, start_step = checkpoint.restore(
            ckpt, ckpt_path, nets, optimizers, data, clock if budget else None, world, rank
        )
    if dist:  # same seed or same checkpoint: the same weights on every rank, verified
        dist.check_same("initial weights", distributed.nets_fingerprint(nets))

    def offset(i: int) -> int:
        """Global step at the start of stage i (steps the earlier stages got)."""
        return int(sum(clock["stage_steps"][:i]))

    summary_path = run_dir / rundir.STAGES
    summary: dict[str, Any] = {}
    if main and resume and summary_path.exists():
        summary = rundir.read_json(summary_path)
    last_gradient = max((i for i, s in enumerate(stages) if s.steps > 0), default=-1)

    def keep_row(row: dict) -> bool:
        i = names.index(row["stage"]) if row["stage"] in names else len(names)
        # One-shot stages at or after the resume point run (and log) again.
        gradient = i < len(stages) and stages[i].steps > 0
        return i < start_stage or (i == start_stage and gradient and int(row["step"]) <= start_step)

    keep = keep_row if ckpt else None
    first = offset(start_stage) + start_step
    metrics = Metrics(run_dir, first, keep, opts.tensorboard) if main else NullMetrics()
    remaining_calls = opts.stop_after
    tick = budget.now() if budget else 0.0

    def spend() -> float:
        """Add the clock time since the last call to the budget used; returns the total used."""
        nonlocal tick
        if budget:
            now = budget.now()
            clock["used"] += now - tick
            tick = now
        return clock["used"]

    def save_checkpoint(stage_idx: int, step: int) -> None:
        rngs = None
        if dist and dist.parallel:  # every rank's sampler state, and a check that no weights drifted
            rngs = dist.gather_states(data.rng_state())
            dist.check_same(f"weights at stage {stage_idx} step {step}", distributed.nets_fingerprint(nets))
        if main:
            checkpoint.save(ckpt_path, stage_idx, step, nets, optimizers, data, clock, rngs)

    # Data-parallel: every update averages its gradients over the ranks (updates.gradient_sync).
    sync_before = set_gradient_sync(dist.allreduce_mean if dist and dist.parallel else None)
    try:
        for i, stage in enumerate(stages):
            if stage.steps == 0:
                # One-shot: always (re-)run, so resumed runs rebuild derived data (h, anchors).
                t0 = time.perf_counter()
                result = stage.run() or {}
                if dist:  # deterministic by contract: every rank must have derived the same
                    derived = [data.h] if data.h is not None else []
                    dist.check_same(f"stage {stage.name}", distributed.result_fingerprint(result, derived))
                entry = {"kind": "one-shot", "wall_s": round(time.perf_counter() - t0, 3), **result}
                if i >= start_stage:
                    spend()  # a re-run one-shot stage after a resume is paid for again: it did run
                if i >= start_stage and main:
                    summary[stage.name] = entry
                    scalars = {k: float(v) for k, v in result.items() if isinstance(v, int | float)}
                    metrics.log(stage.name, 0, offset(i), scalars)
                    print(f"[{stage.name}] {json.dumps(entry)}", file=sys.stderr)
                    if stage.artifacts is not None:
                        stage.artifacts(run_dir)
                continue
            if i < start_stage:
                continue
            step = start_step if i == start_stage else 0
            if budget and not (i == start_stage and start_step > 0):
                # The stage's allotment: its share of what is left for it and the stages after it.
                later = sum(shares.get(s.name, 0.0) for s in stages[i:])
                clock["stage0"] = spend()
                clock["allot"] = (budget.minutes * 60 - clock["stage0"]) * shares[stage.name] / later
            if step >= caps[i]:
                continue
            if remaining_calls is not None and remaining_calls <= 0:
                return run_dir
            bar = progress.bar(total=caps[i] if not budget else None, initial=step, desc=stage.name,
                               unit="step", enabled=opts.progress and main, dynamic_ncols=True,
                               mininterval=1.0)  # fmt: skip
            t0, s0 = time.perf_counter(), step
            while True:
                info = stage.update(stage.sample())
                step += 1
                bar.update(1)
                done = step >= caps[i]
                if budget and not done:
                    done = spend() - clock["stage0"] >= clock["allot"]
                    if dist:  # rank 0's clock decides, so every rank leaves the loop at the same step
                        done = dist.decide(done)
                if step % opts.log_every == 0 or done:
                    vals = to_floats(info)
                    if dist:
                        vals = dist.mean_values(vals)  # the combined batch's means
                    metrics.log(stage.name, step, offset(i) + step, vals)
                    bar.set_postfix({k: f"{v:.3g}" for k, v in list(vals.items())[:4]}, refresh=False)
                if remaining_calls is not None:
                    remaining_calls -= 1
                if budget:
                    clock["stage_steps"][i] = step
                snapshot = opts.snapshot_every and (step % opts.snapshot_every == 0 or done)
                if main and snapshot and i == last_gradient:
                    export_snapshot(run_dir, snapshot_dir(run_dir, offset(i) + step), nets)
                if done or step % opts.checkpoint_every == 0 or remaining_calls == 0:
                    nxt = (i + 1, 0) if done else (i, step)
                    save_checkpoint(*nxt)
                if done:
                    break
                if remaining_calls == 0:
                    bar.close()
                    return run_dir
            bar.close()
            if not main:
                continue
            wall = time.perf_counter() - t0
            summary[stage.name] = {
                "kind": "gradient",
                "steps": step,
                "wall_s": round(wall, 3),
                "steps_per_s": round((step - s0) / max(wall, 1e-9), 2),
                **(
                    {
                        "clock": budget.clock,
                        "clock_s": round(spend() - clock["stage0"], 3),
                        "allot_s": round(clock["allot"], 3),
                    }
                    if budget
                    else {}
                ),  # fmt: skip
            }
            rundir.write_json(summary_path, summary)
            if stage.artifacts is not None:
                stage.artifacts(run_dir)
        if main:
            if budget:
                summary["budget"] = {**dataclasses.asdict(budget), "used_s": round(spend(), 3)}
            summary["numerics"] = hardware.numerics(config, device)  # results vary with CPU and path
            rundir.write_json(summary_path, summary)
            rundir.save_weights(run_dir / rundir.WEIGHTS, nets)
    finally:
        set_gradient_sync(sync_before)
        metrics.close()
    if dist:
        dist.barrier()  # every rank returns once the run directory is complete
    if main:
        print(f"trained {method} ({preset}) → {run_dir} (weights: {run_dir / rundir.WEIGHTS})",
              file=sys.stderr)  # fmt: skip
    return run_dir
