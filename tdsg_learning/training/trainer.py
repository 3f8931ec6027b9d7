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

Time budgets (`TimeBudget`, `tdsg train --minutes M`; `tdsg_learning.training.time_budget`): instead of
the stages' step counts, the run spends M minutes of process CPU time (or wall time) in all. Each
gradient stage gets a fixed share (`TIME_SHARES` of the agent module; a single gradient stage gets
all of it) of the budget that remains when it starts, so one-shot stages and overruns are absorbed
by the later stages and the run ends within one step of M. A stage's steps are then its config's
steps at most (a cap, normally never reached; see `TIME_STEP_CAP`).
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
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import torch
from torch import nn

from tdsg_learning.data.normalization import ObsStats
from tdsg_learning.data.sampling import GCDataset
from tdsg_learning.nn import cnn
from tdsg_learning.training import checkpoint, config_check, distributed, rundir, runlock, schedules
from tdsg_learning.training.distributed import DistContext
from tdsg_learning.training.metrics import Metrics, NullMetrics, to_floats
from tdsg_learning.training.rundir import export_snapshot
from tdsg_learning.training.time_budget import BudgetClock, TimeBudget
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
    run_dir = Path(run_dir)
    method: str = agent.Policy.method
    if not isinstance(config, agent.Config):
        raise ValueError(f"{method}: config is a {type(config).__name__}, not {method}'s Config")
    config = cnn.with_image_shape(config, dataset, method)  # camera runs: the frames' [H, W, C] into config
    config_check.check_config(config, f"{method} config")  # type and range of every field, before any write
    schedules.check(config, budget is not None)  # lr decay / late averages need fixed step counts
    if dist and torch.device(device) != torch.device(dist.device):
        raise ValueError(f"device {device!r}: this rank trains on {dist.device!r} (DistContext.device)")
    obs = np.asarray(dataset.observations, dtype=np.float32)
    # An agent config with `obs_norm` on trains on (s − mean) / std (data.normalization); the
    # statistics travel in config.json, and the Policy applies them at its numpy boundary.
    stats = ObsStats.fit(obs) if getattr(config, "obs_norm", False) else None
    record = run_record(method, config, dataset, env_name, preset, seed, dataset_path, budget, stats, dist)
    defaults = checkpoint.field_defaults(config)  # what a config.json recorded before a field existed
    ckpt = dist.on_main(lambda: _open_run(run_dir, record, resume, dist, device, defaults)) if dist else (
        _open_run(run_dir, record, resume, dist, device, defaults))  # fmt: skip

    torch.manual_seed(seed)
    np.random.seed(seed)
    rank = dist.rank if dist else 0
    net_obs = stats.normalize(obs) if stats is not None else obs
    act, term = np.asarray(dataset.actions, dtype=np.float32), np.asarray(dataset.terminals)
    images = dataset.images if cnn.uses_images(config) else None  # the memory map itself, never a copy
    sampler_seed = distributed.sampler_seed(seed, rank)
    data = GCDataset(net_obs, act, term, device=device, seed=sampler_seed, images=images)
    data.obs_stats = stats
    nets = {k: v.to(device) for k, v in agent.build_networks(config, data.obs_dim, data.act_dim).items()}
    stages = agent.stages(config, data, nets)
    names = [s.name for s in stages]
    if len(set(names)) != len(names):
        raise ValueError(f"{method}: stage names must be unique, got {names}")
    run = _Run(run_dir, options or TrainOptions(), stages, nets, data,
               BudgetClock.for_stages(budget, agent, stages), dist)  # fmt: skip
    run.restore(ckpt, resume)
    # Data-parallel: every update averages its gradients over the ranks (updates.gradient_sync).
    sync_before = set_gradient_sync(dist.allreduce_mean if dist and dist.parallel else None)
    run.clock.start()
    try:
        if not run.run_stages():
            return run_dir  # stopped as if killed (TrainOptions.stop_after)
        if run.main:
            run.finish(config, device)
    finally:
        set_gradient_sync(sync_before)
        run.metrics.close()
    if dist:
        dist.barrier()  # every rank returns once the run directory is complete
    if run.main:
        print(f"trained {method} ({preset}) → {run_dir} (weights: {run_dir / rundir.WEIGHTS})",
              file=sys.stderr)  # fmt: skip
    return run_dir


def run_record(
    method: str,
    config: Any,
    dataset: Any,
    env_name: str,
    preset: str,
    seed: int,
    dataset_path: str | None,
    budget: TimeBudget | None,
    stats: ObsStats | None,
    dist: DistContext | None,
) -> dict[str, Any]:
    """The run's config.json: what was trained on what, with which config (and, on resume, what
    must match: checkpoint.RESUME_KEYS and the dataset fingerprint)."""
    obs = np.asarray(dataset.observations, dtype=np.float32)
    act = np.asarray(dataset.actions, dtype=np.float32)
    term = np.asarray(dataset.terminals)
    metadata = dict(getattr(dataset, "metadata", {}) or {})
    fields = list(metadata.get("observation_fields") or [f"obs{i}" for i in range(obs.shape[1])])
    record: dict[str, Any] = {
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
    if stats is not None:
        record["obs_stats"] = stats.to_json()
    if dist and dist.world_size > 1:
        record["distributed"] = {"world_size": dist.world_size, "backend": dist.backend}
    return record


def _open_run(run_dir: Path, record: dict[str, Any], resume: bool, dist: DistContext | None,
              device: str, defaults: dict[str, Any]) -> Any:  # fmt: skip
    """Check or create the run directory; the checkpoint to resume from, or None (rank 0's work)."""
    # A directory becomes a run with its first checkpoint: a start that crashed before it is redone.
    started = rundir.check_run_dir(run_dir, resume)
    if resume and started:
        checkpoint.check_resume(run_dir, record, defaults)
        # Data-parallel: rank 0 loads to the CPU and sends it; each rank moves it to its device.
        return rundir.load_checkpoint(run_dir / rundir.CHECKPOINTS / rundir.LATEST, "cpu" if dist else device)
    rundir.clear_unstarted(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    rundir.write_json(run_dir / rundir.CONFIG, record)
    return None


@dataclass
class _Run:
    """One call of `train` from its first stage on: the stages, their state and where they write."""

    run_dir: Path
    opts: TrainOptions
    stages: list[Any]  # agents.base.Stage
    nets: dict[str, nn.Module]
    data: GCDataset
    clock: BudgetClock
    dist: DistContext | None
    start_stage: int = 0  # where this call begins (a checkpoint's stage and step, or 0, 0)
    start_step: int = 0
    summary: dict[str, Any] = field(default_factory=dict)  # stages.json
    metrics: Metrics | NullMetrics = field(default_factory=NullMetrics)
    remaining_calls: int | None = None  # gradient steps left before stopping as if killed

    def __post_init__(self) -> None:
        self.main = self.dist is None or self.dist.rank == 0  # writes the run dir, metrics, progress
        self.world = self.dist.world_size if self.dist else 1
        self.ckpt_path = self.run_dir / rundir.CHECKPOINTS / rundir.LATEST
        self.optimizers = {f"{s.name}/{k}": o for s in self.stages for k, o in s.optimizers.items()}
        self.names = [s.name for s in self.stages]
        self.last_gradient = max((i for i, s in enumerate(self.stages) if s.steps > 0), default=-1)
        self.remaining_calls = self.opts.stop_after

    def restore(self, ckpt: Any, resume: bool) -> None:
        """Load the checkpoint (if any) and open stages.json and the metrics where it left off."""
        if ckpt is not None:
            rank = self.dist.rank if self.dist else 0
            budget_clock = self.clock if self.clock.budget else None
            self.start_stage, self.start_step = checkpoint.restore(
                ckpt, self.ckpt_path, self.nets, self.optimizers, self.data, budget_clock, self.world, rank
            )
        if self.dist:  # same seed or same checkpoint: the same weights on every rank, verified
            self.dist.check_same("initial weights", distributed.nets_fingerprint(self.nets))
        if self.main and resume and (self.run_dir / rundir.STAGES).exists():
            self.summary = rundir.read_json(self.run_dir / rundir.STAGES)
        keep = self._keep_row if ckpt is not None else None
        first = self.clock.offset(self.start_stage) + self.start_step
        if self.main:
            self.metrics = Metrics(self.run_dir, first, keep, self.opts.tensorboard)

    def _keep_row(self, row: dict) -> bool:
        """A metrics row of the interrupted run that stays (one before the resume point)."""
        i = self.names.index(row["stage"]) if row["stage"] in self.names else len(self.names)
        # One-shot stages at or after the resume point run (and log) again.
        gradient = i < len(self.stages) and self.stages[i].steps > 0
        return i < self.start_stage or (
            i == self.start_stage and gradient and int(row["step"]) <= self.start_step
        )

    def run_stages(self) -> bool:
        """Every stage from the resume point on; False when stopped early (`stop_after`)."""
        for i, stage in enumerate(self.stages):
            if stage.steps == 0:
                self.one_shot(i, stage)  # always (re-)run: resumed runs rebuild derived data (h, anchors)
            elif i >= self.start_stage and not self.gradient(i, stage):
                return False
        return True

    def one_shot(self, i: int, stage: Any) -> None:
        t0 = time.perf_counter()
        result = stage.run() or {}
        if self.dist:  # deterministic by contract: every rank must have derived the same
            derived = [self.data.h] if self.data.h is not None else []
            self.dist.check_same(f"stage {stage.name}", distributed.result_fingerprint(result, derived))
        entry = {"kind": "one-shot", "wall_s": round(time.perf_counter() - t0, 3), **result}
        if i < self.start_stage:
            return
        self.clock.spend()  # a re-run one-shot stage after a resume is paid for again: it did run
        if self.main:
            self.summary[stage.name] = entry
            scalars = {k: float(v) for k, v in result.items() if isinstance(v, int | float)}
            self.metrics.log(stage.name, 0, self.clock.offset(i), scalars)
            print(f"[{stage.name}] {json.dumps(entry)}", file=sys.stderr)
            if stage.artifacts is not None:
                stage.artifacts(self.run_dir)

    def gradient(self, i: int, stage: Any) -> bool:
        """Stage i's gradient steps from where it stands; False when stopped early (`stop_after`)."""
        clock, opts = self.clock, self.opts
        step = self.start_step if i == self.start_stage else 0
        if clock.budget and not (i == self.start_stage and self.start_step > 0):
            clock.begin_stage(stage.name, [s.name for s in self.stages[i:]])
        cap = clock.cap(stage.steps)
        if step >= cap:
            return True
        if self.remaining_calls is not None and self.remaining_calls <= 0:
            return False
        bar = progress.bar(total=cap if not clock.budget else None, initial=step, desc=stage.name,
                           unit="step", enabled=opts.progress and self.main, dynamic_ncols=True,
                           mininterval=1.0)  # fmt: skip
        t0, s0 = time.perf_counter(), step
        sched = stage.schedule  # step-indexed lr and averages: a resumed run replays them exactly
        while True:
            if sched is not None:
                sched.before(step)
            info = stage.update(stage.sample())
            step += 1
            if sched is not None:
                sched.after(step)
            bar.update(1)
            done = self._stage_done(step, cap)
            if step % opts.log_every == 0 or done:
                vals = to_floats(info)
                if self.dist:
                    vals = self.dist.mean_values(vals)  # the combined batch's means
                self.metrics.log(stage.name, step, clock.offset(i) + step, vals)
                bar.set_postfix({k: f"{v:.3g}" for k, v in list(vals.items())[:4]}, refresh=False)
            if self.remaining_calls is not None:
                self.remaining_calls -= 1
            if clock.budget:
                clock.stage_steps[i] = step
            snapshot = opts.snapshot_every and (step % opts.snapshot_every == 0 or done)
            if self.main and snapshot and i == self.last_gradient:
                export_snapshot(self.run_dir, snapshot_dir(self.run_dir, clock.offset(i) + step), self.nets)
            if done or step % opts.checkpoint_every == 0 or self.remaining_calls == 0:
                self.save_checkpoint(*((i + 1, 0) if done else (i, step)))
            if done:
                break
            if self.remaining_calls == 0:
                bar.close()
                return False
        bar.close()
        if self.main:
            self._stage_ended(stage, step, s0, time.perf_counter() - t0)
        return True

    def _stage_done(self, step: int, cap: int) -> bool:
        done = step >= cap
        if self.clock.budget and not done:
            done = self.clock.stage_over()
            if self.dist:  # rank 0's clock decides, so every rank leaves the loop at the same step
                done = self.dist.decide(done)
        return done

    def _stage_ended(self, stage: Any, step: int, s0: int, wall: float) -> None:
        self.summary[stage.name] = {
            "kind": "gradient",
            "steps": step,
            "wall_s": round(wall, 3),
            "steps_per_s": round((step - s0) / max(wall, 1e-9), 2),
            **self.clock.stage_summary(),
        }
        rundir.write_json(self.run_dir / rundir.STAGES, self.summary)
        if stage.artifacts is not None:
            stage.artifacts(self.run_dir)

    def save_checkpoint(self, stage_idx: int, step: int) -> None:
        rngs = None
        if self.dist and self.dist.parallel:  # every rank's sampler state; a check no weights drifted
            rngs = self.dist.gather_states(self.data.rng_state())
            fingerprint = distributed.nets_fingerprint(self.nets)
            self.dist.check_same(f"weights at stage {stage_idx} step {step}", fingerprint)
        if self.main:
            checkpoint.save(self.ckpt_path, stage_idx, step, self.nets, self.optimizers, self.data,
                            self.clock, rngs)  # fmt: skip

    def finish(self, config: Any, device: str) -> None:
        """stages.json's run summary and the weights file: the run is complete."""
        if self.clock.budget:
            self.summary["budget"] = {**dataclasses.asdict(self.clock.budget),
                                      "used_s": round(self.clock.spend(), 3)}  # fmt: skip
        self.summary["numerics"] = hardware.numerics(config, device)  # results vary with CPU and path
        rundir.write_json(self.run_dir / rundir.STAGES, self.summary)
        rundir.save_weights(self.run_dir / rundir.WEIGHTS, self.nets)
