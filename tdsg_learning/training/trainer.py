"""Stage runner shared by every agent: progress bars, metrics, atomic checkpoints, exact resume.

An agent module (tdsg_learning/agents/<method>.py) describes its training as
a list of `Stage`s (see docs/INTERFACES.md, "Agents and trainer"). The runner
executes them in order. Gradient stages call `sample()` then `update(batch)`
`steps` times; one-shot stages call `run()` once. A checkpoint holds every
network, every optimizer, the data generator and the global torch RNG, so a
resumed run replays exactly the batches and updates of a straight run.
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

The gradient step itself (`adam`, `make_update`, the compiled fast path) is in
`tdsg_learning.training.updates`; metrics.csv / TensorBoard in `tdsg_learning.training.metrics`.
"""

from __future__ import annotations

import dataclasses
import json
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from tdsg_learning.agents import agent_module  # noqa: F401 - trainer.agent_module is the API
from tdsg_learning.data.sampling import GCDataset
from tdsg_learning.training import config_check, rundir
from tdsg_learning.training.metrics import Metrics, to_floats
from tdsg_learning.training.rundir import export_snapshot
from tdsg_learning.training.updates import Batch, Info, LossFn, adam, make_update  # noqa: F401 - agents' API


@dataclass
class Stage:
    """One step of an agent's training recipe."""

    name: str  # metrics prefix and progress-bar label, unique within the agent
    steps: int = 0  # gradient steps; 0 means a one-shot stage (`run`)
    sample: Callable[[], Batch] | None = None  # draws one batch on the training device
    update: Callable[[Batch], Info] | None = (
        None  # one gradient step; returns 0-d tensors (synced only when logged)
    )
    run: Callable[[], dict[str, Any]] | None = (
        None  # one-shot body; returns JSON-able results for stages.json
    )
    optimizers: dict[str, torch.optim.Optimizer] = field(default_factory=dict)  # checkpointed with the stage
    artifacts: Callable[[Path], None] | None = (
        None  # writes extra run-directory files when the stage completes
    )

    def __post_init__(self) -> None:
        if self.steps > 0 and (self.sample is None or self.update is None):
            raise ValueError(f"stage {self.name}: a gradient stage needs sample and update")
        if self.steps == 0 and self.run is None:
            raise ValueError(f"stage {self.name}: a one-shot stage needs run")


@dataclass
class TrainOptions:
    """How the runner drives the stages (not part of the agent's hyperparameters)."""

    log_every: int = 1000  # steps between metric rows (a device sync each time)
    checkpoint_every: int = 10000  # steps between checkpoints (also at every stage end)
    progress: bool = True  # tqdm bars on stderr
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
        if not (self.minutes > 0):
            raise ValueError(f"time budget: minutes must be > 0, got {self.minutes!r}")
        if self.clock not in CLOCKS:
            raise ValueError(f"time budget: clock must be one of {CLOCKS}, got {self.clock!r}")

    def now(self) -> float:
        return time.process_time() if self.clock == "cpu" else time.perf_counter()


def time_shares(agent: Any, stages: list[Stage]) -> dict[str, float]:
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


def _checkpoint(
    path: Path,
    stage_idx: int,
    step: int,
    nets: dict[str, nn.Module],
    stages: list[Stage],
    data: GCDataset,
    clock: dict[str, Any],
) -> None:
    rundir.torch_save(
        path,
        {
            "stage": stage_idx,
            "step": step,
            # Time budgets: seconds used so far, the current stage's allotment, steps each stage got.
            "clock_used": torch.tensor(float(clock["used"]), dtype=torch.float64),
            "clock_allot": torch.tensor(float(clock["allot"]), dtype=torch.float64),
            "clock_stage0": torch.tensor(float(clock["stage0"]), dtype=torch.float64),
            "stage_steps": torch.tensor(clock["stage_steps"], dtype=torch.int64),
            "nets": {k: v.state_dict() for k, v in nets.items()},
            "optimizers": {f"{s.name}/{k}": o.state_dict() for s in stages for k, o in s.optimizers.items()},
            "data_rng": data.rng_state(),
            "torch_rng": torch.get_rng_state(),
            "cuda_rng": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else [],
        },
    )


def train(
    run_dir: str | Path,
    method: str,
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
) -> Path:
    """Train `method` with `config` on `dataset` (observations/actions/terminals/metadata) into run_dir.

    Returns the run directory. With `resume`, continues from
    run_dir/checkpoints/latest.pt; the stored config, seed, time budget and
    dataset fingerprint must match. With `budget`, stages run for time, not
    for their step counts (module docstring).
    """
    opts = options or TrainOptions()
    run_dir = Path(run_dir)
    agent = agent_module(method)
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
    ckpt_path = run_dir / rundir.CHECKPOINTS / rundir.LATEST
    ckpt = None
    # A directory becomes a run with its first checkpoint: a start that crashed before it is redone.
    started = rundir.check_run_dir(run_dir, resume)
    if resume and started:
        stored = rundir.read_json(run_dir / rundir.CONFIG)
        for key in ("method", "seed", "obs_dim", "act_dim", "config", "budget"):
            if stored.get(key) != record[key]:
                raise ValueError(
                    f"--resume: {run_dir / rundir.CONFIG} has a different '{key}' than this call"
                )
        if stored["dataset"]["fingerprint"] != record["dataset"]["fingerprint"]:
            raise ValueError(f"--resume: dataset differs from the one in {run_dir / rundir.CONFIG}")
        ckpt = rundir.load_checkpoint(ckpt_path, device)
    else:
        rundir.clear_unstarted(run_dir)
        run_dir.mkdir(parents=True, exist_ok=True)
        rundir.write_json(run_dir / rundir.CONFIG, record)

    torch.manual_seed(seed)
    np.random.seed(seed)
    data = GCDataset(obs, act, term, device=device, seed=seed)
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
    if ckpt is not None:
        start_stage, start_step = int(ckpt["stage"]), int(ckpt["step"])
        for k, net in nets.items():
            net.load_state_dict(ckpt["nets"][k])
        for s in stages:
            for k, o in s.optimizers.items():
                o.load_state_dict(ckpt["optimizers"][f"{s.name}/{k}"])
        data.set_rng_state(ckpt["data_rng"].cpu())
        torch.set_rng_state(ckpt["torch_rng"].cpu())
        if torch.cuda.is_available() and ckpt["cuda_rng"]:
            torch.cuda.set_rng_state_all([t.cpu() for t in ckpt["cuda_rng"]])
        if budget and "clock_used" in ckpt:
            clock["used"] = float(ckpt["clock_used"])
            clock["allot"] = float(ckpt["clock_allot"])
            clock["stage0"] = float(ckpt["clock_stage0"])
            clock["stage_steps"] = [int(x) for x in ckpt["stage_steps"].tolist()]

    def offset(i: int) -> int:
        """Global step at the start of stage i (steps the earlier stages got)."""
        return int(sum(clock["stage_steps"][:i]))

    summary_path = run_dir / rundir.STAGES
    summary: dict[str, Any] = rundir.read_json(summary_path) if (resume and summary_path.exists()) else {}
    last_gradient = max((i for i, s in enumerate(stages) if s.steps > 0), default=-1)

    def keep_row(row: dict) -> bool:
        i = names.index(row["stage"]) if row["stage"] in names else len(names)
        # One-shot stages at or after the resume point run (and log) again.
        gradient = i < len(stages) and stages[i].steps > 0
        return i < start_stage or (i == start_stage and gradient and int(row["step"]) <= start_step)

    keep = keep_row if ckpt else None
    metrics = Metrics(run_dir, offset(start_stage) + start_step, keep, opts.tensorboard)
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

    try:
        for i, stage in enumerate(stages):
            if stage.steps == 0:
                # One-shot: always (re-)run, so resumed runs rebuild derived data (h, anchors).
                t0 = time.perf_counter()
                result = stage.run() or {}
                entry = {"kind": "one-shot", "wall_s": round(time.perf_counter() - t0, 3), **result}
                if i >= start_stage:
                    spend()  # a re-run one-shot stage after a resume is paid for again: it did run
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
            from tqdm import tqdm

            bar = tqdm(total=caps[i] if not budget else None, initial=step, desc=stage.name, unit="step",
                       disable=not opts.progress, dynamic_ncols=True, mininterval=1.0)  # fmt: skip
            t0, s0 = time.perf_counter(), step
            while True:
                info = stage.update(stage.sample())
                step += 1
                bar.update(1)
                done = step >= caps[i]
                if budget and not done:
                    done = spend() - clock["stage0"] >= clock["allot"]
                if step % opts.log_every == 0 or done:
                    vals = to_floats(info)
                    metrics.log(stage.name, step, offset(i) + step, vals)
                    bar.set_postfix({k: f"{v:.3g}" for k, v in list(vals.items())[:4]}, refresh=False)
                if remaining_calls is not None:
                    remaining_calls -= 1
                if budget:
                    clock["stage_steps"][i] = step
                if i == last_gradient and opts.snapshot_every and (step % opts.snapshot_every == 0 or done):
                    export_snapshot(run_dir, snapshot_dir(run_dir, offset(i) + step), nets)
                if done or step % opts.checkpoint_every == 0 or remaining_calls == 0:
                    nxt = (i + 1, 0) if done else (i, step)
                    _checkpoint(ckpt_path, nxt[0], nxt[1], nets, stages, data, clock)
                if done:
                    break
                if remaining_calls == 0:
                    bar.close()
                    return run_dir
            bar.close()
            wall = time.perf_counter() - t0
            summary[stage.name] = {
                "kind": "gradient",
                "steps": step,
                "wall_s": round(wall, 3),
                "steps_per_s": round((step - s0) / max(wall, 1e-9), 2),
                **({"clock": budget.clock, "clock_s": round(spend() - clock["stage0"], 3),
                    "allot_s": round(clock["allot"], 3)} if budget else {}),  # fmt: skip
            }
            rundir.write_json(summary_path, summary)
            if stage.artifacts is not None:
                stage.artifacts(run_dir)
        if budget:
            summary["budget"] = {**dataclasses.asdict(budget), "used_s": round(spend(), 3)}
        rundir.write_json(summary_path, summary)
        rundir.save_weights(run_dir / rundir.WEIGHTS, nets)
    finally:
        metrics.close()
    print(f"trained {method} ({preset}) → {run_dir} (weights: {run_dir / rundir.WEIGHTS})", file=sys.stderr)
    return run_dir
