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
"""

from __future__ import annotations

import csv
import dataclasses
import importlib
import io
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

from tdsg_learning.data.sampling import GCDataset
from tdsg_learning.training import config_check, rundir

Batch = dict[str, torch.Tensor]
Info = dict[str, torch.Tensor | float]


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


def agent_module(method: str):
    from tdsg_learning.agents import METHODS

    if method not in METHODS:  # e.g. "_baseline": a module of helpers, not a method
        raise ValueError(f"unknown method '{method}' (known: {', '.join(METHODS)})")
    return importlib.import_module(f"tdsg_learning.agents.{method}")


def config_to_json(config: Any) -> dict[str, Any]:
    return json.loads(json.dumps(dataclasses.asdict(config)))


class _Metrics:
    """metrics.csv (long format) + TensorBoard, truncated to the checkpoint on resume."""

    FIELDS = ["stage", "step", "global_step", "name", "value", "wall_s"]

    def __init__(self, run_dir: Path, global_step: int, keep: Callable[[dict], bool] | None, tb: bool):
        self.path = run_dir / rundir.METRICS
        if keep is not None and self.path.exists():
            with open(self.path, newline="") as f:
                rows = [r for r in csv.DictReader(f) if keep(r)]
            buf = io.StringIO()
            w = csv.DictWriter(buf, self.FIELDS)
            w.writeheader()
            w.writerows(rows)
            rundir.atomic_write_bytes(self.path, buf.getvalue().encode())
        elif keep is None or not self.path.exists():
            rundir.atomic_write_bytes(self.path, (",".join(self.FIELDS) + "\n").encode())
        self.file = open(self.path, "a", newline="")  # noqa: SIM115 - closed in close()
        self.writer = csv.writer(self.file)
        self.tb = None
        if tb:
            from torch.utils.tensorboard import SummaryWriter

            self.tb = SummaryWriter(str(run_dir / rundir.TB), purge_step=global_step if keep else None)
        self.t0 = time.perf_counter()

    def log(self, stage: str, step: int, global_step: int, values: dict[str, float]) -> None:
        wall = round(time.perf_counter() - self.t0, 3)
        for k, v in values.items():
            self.writer.writerow([stage, step, global_step, k, f"{v:.6g}", wall])
            if self.tb is not None:
                self.tb.add_scalar(f"{stage}/{k}", v, global_step)
        self.file.flush()

    def close(self) -> None:
        self.file.close()
        if self.tb is not None:
            self.tb.close()


def _to_floats(info: Info) -> dict[str, float]:
    keys = list(info)
    vals = [v if isinstance(v, torch.Tensor) else torch.tensor(float(v)) for v in info.values()]
    if not vals:
        return {}
    flat = torch.stack([v.detach().float().reshape(()) for v in vals]).cpu().tolist()
    return dict(zip(keys, flat, strict=True))


def _checkpoint(
    path: Path, stage_idx: int, step: int, nets: dict[str, nn.Module], stages: list[Stage], data: GCDataset
) -> None:
    rundir.torch_save(
        path,
        {
            "stage": stage_idx,
            "step": step,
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
) -> Path:
    """Train `method` with `config` on `dataset` (observations/actions/terminals/metadata) into run_dir.

    Returns the run directory. With `resume`, continues from
    run_dir/checkpoints/latest.pt; the stored config, seed and dataset
    fingerprint must match.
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
    }
    ckpt_path = run_dir / rundir.CHECKPOINTS / rundir.LATEST
    ckpt = None
    # A directory becomes a run with its first checkpoint: a start that crashed before it is redone.
    started = rundir.check_run_dir(run_dir, resume)
    if resume and started:
        stored = rundir.read_json(run_dir / rundir.CONFIG)
        for key in ("method", "seed", "obs_dim", "act_dim", "config"):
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

    offsets = np.cumsum([0] + [s.steps for s in stages])
    summary_path = run_dir / rundir.STAGES
    summary: dict[str, Any] = rundir.read_json(summary_path) if (resume and summary_path.exists()) else {}

    def keep_row(row: dict) -> bool:
        i = names.index(row["stage"]) if row["stage"] in names else len(names)
        # One-shot stages at or after the resume point run (and log) again.
        gradient = i < len(stages) and stages[i].steps > 0
        return i < start_stage or (i == start_stage and gradient and int(row["step"]) <= start_step)

    metrics = _Metrics(
        run_dir, int(offsets[start_stage] + start_step), keep_row if ckpt else None, opts.tensorboard
    )
    budget = opts.stop_after
    try:
        for i, stage in enumerate(stages):
            if stage.steps == 0:
                # One-shot: always (re-)run, so resumed runs rebuild derived data (h, anchors).
                t0 = time.perf_counter()
                result = stage.run() or {}
                entry = {"kind": "one-shot", "wall_s": round(time.perf_counter() - t0, 3), **result}
                if i >= start_stage:
                    summary[stage.name] = entry
                    metrics.log(
                        stage.name,
                        0,
                        int(offsets[i]),
                        {k: float(v) for k, v in result.items() if isinstance(v, int | float)},
                    )
                    print(f"[{stage.name}] {json.dumps(entry)}", file=sys.stderr)
                    if stage.artifacts is not None:
                        stage.artifacts(run_dir)
                continue
            if i < start_stage:
                continue
            step = start_step if i == start_stage else 0
            if step >= stage.steps:
                continue
            if budget is not None and budget <= 0:
                return run_dir
            from tqdm import tqdm

            bar = tqdm(
                total=stage.steps,
                initial=step,
                desc=stage.name,
                unit="step",
                disable=not opts.progress,
                dynamic_ncols=True,
                mininterval=1.0,
            )
            t0, s0 = time.perf_counter(), step
            while step < stage.steps:
                info = stage.update(stage.sample())
                step += 1
                bar.update(1)
                if step % opts.log_every == 0 or step == stage.steps:
                    vals = _to_floats(info)
                    metrics.log(stage.name, step, int(offsets[i] + step), vals)
                    bar.set_postfix({k: f"{v:.3g}" for k, v in list(vals.items())[:4]}, refresh=False)
                done = step == stage.steps
                if budget is not None:
                    budget -= 1
                if done or step % opts.checkpoint_every == 0 or budget == 0:
                    nxt = (i + 1, 0) if done else (i, step)
                    _checkpoint(ckpt_path, nxt[0], nxt[1], nets, stages, data)
                if budget == 0 and not done:
                    bar.close()
                    return run_dir
            bar.close()
            wall = time.perf_counter() - t0
            summary[stage.name] = {
                "kind": "gradient",
                "steps": stage.steps,
                "wall_s": round(wall, 3),
                "steps_per_s": round((stage.steps - s0) / max(wall, 1e-9), 2),
            }
            rundir.write_json(summary_path, summary)
            if stage.artifacts is not None:
                stage.artifacts(run_dir)
        rundir.write_json(summary_path, summary)
        rundir.save_weights(run_dir / rundir.WEIGHTS, nets)
    finally:
        metrics.close()
    print(f"trained {method} ({preset}) → {run_dir} (weights: {run_dir / rundir.WEIGHTS})", file=sys.stderr)
    return run_dir
