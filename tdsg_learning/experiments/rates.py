"""Calibrated step budgets: equal compute as equal work, the same on every machine.

A CPU-minute buys very different numbers of gradient steps on different (or differently loaded)
machines, so a table whose jobs each get M CPU-minutes compares methods at whatever work each
machine happened to do. Instead each method's and each TDSG stage's steps per CPU-second are
measured once, on an otherwise idle core (`tdsg bench --calibrate`, median of ≥ 3 trials), and
committed as a rates file. A bench config's `compute: {minutes: M, rates: FILE}` then gives every
job the fixed step counts that M minutes buy at those rates (TDSG split over its stages by its
TIME_SHARES): the work no longer depends on the load or the machine, so a job is reproducible from
its seed and two machines produce the same table. The minutes are a unit of work, named after the
machine that measured the rates.

One-shot stages (TDSG's ψ precompute, subgoal table, anchors) are not budgeted: their cost grows
with the dataset, not with the budget; the rates file records what they took on the calibration
dataset.
"""

from __future__ import annotations

import json
import statistics
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from tdsg_learning.training import time_budget

FORMAT = "tdsg-rates-1"
MIN_TRIALS = 3


@dataclass(frozen=True)
class Rates:
    """A rates file: steps per CPU-second by method and gradient stage, and where they were measured."""

    preset: str
    steps_per_cpu_s: dict[str, dict[str, float]]  # method -> stage -> median rate
    machine: dict[str, Any] = field(default_factory=dict)  # CPU model, flags, torch, threads, load
    source: str = ""  # the file it was read from

    def rate(self, method: str, stage: str) -> float:
        try:
            return self.steps_per_cpu_s[method][stage]
        except KeyError:
            have = ", ".join(f"{m}/{s}" for m, st in self.steps_per_cpu_s.items() for s in st)
            raise ValueError(
                f"{self.source or 'rates'}: no rate for {method}/{stage} (it has: {have}); "
                f"calibrate it with tdsg bench --calibrate --methods {method}"
            ) from None


def load(path: str | Path) -> Rates:
    """Read and check a rates file; errors name the file and the field."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"rates file {path} does not exist (make one with tdsg bench --calibrate)")
    try:
        raw = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}: not JSON ({e})") from None
    if not isinstance(raw, dict) or raw.get("format") != FORMAT:
        raise ValueError(f"{path}: not a rates file (expected \"format\": \"{FORMAT}\")")
    methods = raw.get("methods")
    if not isinstance(methods, dict) or not methods:
        raise ValueError(f"{path}: 'methods' must map method -> stage -> measurement")
    rates: dict[str, dict[str, float]] = {}
    for m, stages in methods.items():
        if not isinstance(stages, dict) or not stages:
            raise ValueError(f"{path}: methods.{m}: expected stage -> measurement")
        for s, meas in stages.items():
            r = meas.get("steps_per_cpu_s") if isinstance(meas, dict) else None
            if isinstance(r, bool) or not isinstance(r, int | float) or not r > 0:
                raise ValueError(f"{path}: methods.{m}.{s}.steps_per_cpu_s must be a number > 0, got {r!r}")
            rates.setdefault(m, {})[s] = float(r)
    preset = raw.get("preset")
    if not isinstance(preset, str) or not preset:
        raise ValueError(f"{path}: 'preset' must name the preset the rates were measured with")
    return Rates(preset, rates, dict(raw.get("machine") or {}), str(path))


def gradient_stages(agent: Any, config: Any) -> list[str]:
    """The gradient stages `config` trains, in order (an agent may drop some, e.g. TDSG without VAE)."""
    names = getattr(agent, "gradient_stage_names", None)
    return list(names(config)) if names else list(agent.STEP_FIELDS)


def budget_steps(rates: Rates, method: str, minutes: float, config: Any) -> dict[str, int]:
    """{stage: steps} that `minutes` of work buy for `method` trained with `config` at `rates`."""
    from tdsg_learning.agents import agent_module

    if not minutes > 0:
        raise ValueError(f"compute.minutes must be > 0, got {minutes!r}")
    agent = agent_module(method)
    stages = gradient_stages(agent, config)
    shares = time_budget.stage_shares(agent, stages)  # the split a time budget makes too
    return {s: max(1, round(minutes * 60.0 * shares[s] * rates.rate(method, s))) for s in stages}


def step_overrides(method: str, steps: dict[str, int]) -> dict[str, int]:
    """The config fields (`--set`) that give each stage its steps."""
    from tdsg_learning.agents import agent_module

    fields = agent_module(method).STEP_FIELDS
    return {fields[s]: n for s, n in steps.items()}


def equivalent_minutes(rates: Rates, method: str, steps: dict[str, int]) -> float:
    """The CPU-minutes of the calibration machine that `steps` took: the table's unit of work."""
    return sum(n / rates.rate(method, s) for s, n in steps.items()) / 60.0


# -- bench jobs ------------------------------------------------------------------------------------------


def job_steps(cfg: Any, job: Any) -> dict[str, Any]:
    """Under `compute`: the job's steps per stage, the config fields that set them, and the minutes.

    A row's `minutes` replaces compute.minutes for that row. A step field the row or dataset also
    overrides is an error: the budget, not a hand-set count, decides the work of a compared job."""
    from tdsg_learning.agents import agent_module
    from tdsg_learning.experiments.config import job_overrides

    assert cfg.compute is not None
    rates = load(cfg.compute.rates)
    if rates.preset != cfg.preset:
        raise ValueError(
            f"{rates.source}: rates measured with preset {rates.preset!r}, the bench uses {cfg.preset!r}"
        )
    minutes = job.method.minutes if job.method.minutes is not None else cfg.compute.minutes
    method = job.method.method
    overrides = job_overrides(job)
    config = agent_module(method).config_for(cfg.preset, job.dataset.env, **overrides)
    steps = budget_steps(rates, method, minutes, config)
    fields = step_overrides(method, steps)
    clash = sorted(set(fields) & set(overrides))
    if clash:
        raise ValueError(f"{cfg.source}: {job.job_id}: {clash} set by overrides and by compute; drop one")
    return {"steps": steps, "fields": fields, "minutes": minutes,
            "equivalent_minutes": round(equivalent_minutes(rates, method, steps), 3)}  # fmt: skip


def stage_steps_of(run_dir: Path) -> dict[str, int]:
    """{gradient stage: steps} from the run's stages.json ({} when it has none)."""
    path = run_dir / "stages.json"
    if not path.exists():
        return {}
    entries = json.loads(path.read_text())
    gradient = {k: v for k, v in entries.items() if isinstance(v, dict) and v.get("kind") == "gradient"}
    return {k: int(v["steps"]) for k, v in gradient.items()}


# -- measuring ------------------------------------------------------------------------------------------


def measure(
    method: str,
    preset: str,
    env: str,
    dataset: Any,
    steps: int = 200,
    trials: int = MIN_TRIALS,
    warmup: int = 20,
    seed: int = 0,
    overrides: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """Steps per CPU-second of each gradient stage of `method` on `dataset`, in this process
    (`overrides`: config fields changed, checked as `tdsg train --set` checks them).

    The stages run in their training order (later stages need the earlier ones' networks); each
    gradient stage does `warmup` untimed updates (the compiled path compiles on the first) and then
    `trials` timed rounds of `steps` updates, each timed by this process's CPU clock, with the
    step's result synced as the trainer syncs at log time. One-shot stages are timed once."""
    import numpy as np
    import torch

    from tdsg_learning.agents import agent_module
    from tdsg_learning.data.sampling import GCDataset

    if trials < MIN_TRIALS:
        raise ValueError(f"--trials must be >= {MIN_TRIALS} (the rate is their median), got {trials}")
    if steps < 1 or warmup < 1:
        raise ValueError(f"--steps and --warmup must be >= 1, got {steps} and {warmup}")
    from tdsg_learning.agents import resolve_config
    from tdsg_learning.envs import registry

    agent = agent_module(method)
    config = resolve_config(method, preset, registry.hparams_name(env), dict(overrides or {}))
    torch.manual_seed(seed)
    obs = np.asarray(dataset.observations, dtype=np.float32)
    data = GCDataset(obs, dataset.actions, dataset.terminals, seed=seed)
    nets = agent.build_networks(config, data.obs_dim, data.act_dim)
    out: dict[str, Any] = {"stages": {}, "one_shot_cpu_s": {}}
    for stage in agent.stages(config, data, nets):
        if stage.steps == 0:
            c0 = time.process_time()
            stage.run()
            out["one_shot_cpu_s"][stage.name] = round(time.process_time() - c0, 3)
            continue
        for _ in range(warmup):
            _sync(stage.update(stage.sample()))
        rounds = []
        for _ in range(trials):
            c0 = time.process_time()
            for _ in range(steps):
                info = stage.update(stage.sample())
            _sync(info)
            rounds.append(steps / max(time.process_time() - c0, 1e-9))
        out["stages"][stage.name] = {
            "steps_per_cpu_s": round(statistics.median(rounds), 3),
            "trials": [round(r, 3) for r in rounds],
        }
    return out


def _sync(info: dict) -> None:
    if info:
        float(next(iter(info.values())))


def machine_record(threads: int) -> dict[str, Any]:
    """CPU model and the flags that change matmul speed, torch version and threads, and the load."""
    import os

    from tdsg_learning.util import hardware

    model, flags = hardware._cpuinfo()
    info = hardware.hardware()
    keep = {"avx2", "fma", "avx512f", "avx512_bf16", "amx_bf16", "amx_tile"}
    return {
        "cpu": model or info.get("cpu", ""),
        "flags": sorted(flags & keep),
        "cores": os.cpu_count(),
        "torch": info.get("torch", ""),
        "threads": threads,
        "loadavg": [round(x, 2) for x in os.getloadavg()],
    }


def calibrate(
    out: str | Path,
    methods: list[str],
    preset: str,
    env: str,
    dataset_path: str,
    steps: int = 200,
    trials: int = MIN_TRIALS,
    warmup: int = 20,
    max_transitions: int = 200_000,
    overrides: dict[str, Any] | None = None,
) -> Path:
    """Measure every method's stages (one torch thread) and write the rates file `out` atomically.

    `overrides` (config fields, e.g. {"actor_layer_norm": False}) are recorded in the file: the rates
    of a config variant, for comparing it at equal CPU time."""
    import torch

    from tdsg_learning.data import dataset as dataset_lib
    from tdsg_learning.data.dataset import Dataset
    from tdsg_learning.util import atomic

    torch.set_num_threads(1)
    data = dataset_lib.load(dataset_path)
    n = min(len(data.observations), max_transitions)
    term = data.terminals[:n].copy()
    term[-1] = 1
    sub = Dataset(data.observations[:n], data.actions[:n], term, data.metadata)
    record: dict[str, Any] = {
        "format": FORMAT,
        "preset": preset,
        "measured_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "dataset": {"path": str(dataset_path), "env": env, "obs_dim": int(sub.observations.shape[1]),
                    "transitions": n},  # fmt: skip
        "protocol": {"steps_per_trial": steps, "trials": trials, "warmup": warmup, "statistic": "median",
                     "clock": "process CPU time, 1 torch thread"},  # fmt: skip
        "methods": {},
        "one_shot_cpu_s": {},
    }
    if overrides:
        record["overrides"] = dict(overrides)
    record["machine"] = machine_record(1)
    for m in methods:
        res = measure(m, preset, env, sub, steps=steps, trials=trials, warmup=warmup, overrides=overrides)
        record["methods"][m] = res["stages"]
        if res["one_shot_cpu_s"]:
            record["one_shot_cpu_s"][m] = res["one_shot_cpu_s"]
        print(f"[calibrate] {m}: " + ", ".join(f"{s} {v['steps_per_cpu_s']:.1f} steps/CPU-s"
                                                 for s, v in res["stages"].items()), flush=True)  # fmt: skip
    record["machine"]["loadavg_after"] = machine_record(1)["loadavg"]
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    atomic.atomic_write_text(out, json.dumps(record, indent=2) + "\n")
    return out
