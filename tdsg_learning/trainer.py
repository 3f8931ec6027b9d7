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

Every agent builds its gradient steps with `adam` and `make_update` (below): the reference path
is plain eager PyTorch (zero_grad, backward, Adam.step); the fast path (`fast=True`, the default
of the cpu/demo/paper presets) runs the same losses through torch.compile with ATen's GELU
kernels, a direct fused-Adam step and, optionally, bf16 matrix products (see make_update).
"""

from __future__ import annotations

import csv
import dataclasses
import importlib
import io
import json
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from tdsg_learning import rundir
from tdsg_learning.nets import soft_update
from tdsg_learning.sampling import GCDataset

Batch = dict[str, torch.Tensor]
Info = dict[str, torch.Tensor | float]
LossFn = Callable[[Batch], tuple[torch.Tensor, Info]]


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


# -- the gradient step shared by every agent ---------------------------------------------------------


def adam(lr: float, *modules: nn.Module, fast: bool = False) -> torch.optim.Adam:
    """Adam over the trainable parameters of `modules` (one parameter group).

    `fast` selects torch's fused Adam kernel (one pass over all parameters); the reference path
    keeps torch's default (on CPU the per-tensor loop). Both keep the same state layout
    (`step`, `exp_avg`, `exp_avg_sq`), so checkpoints look alike.
    """
    params = [p for m in modules for p in m.parameters() if p.requires_grad]
    if fast:
        return torch.optim.Adam(params, lr=lr, fused=True)
    return torch.optim.Adam(params, lr=lr)


def make_update(
    loss_fn: LossFn,
    optimizer: torch.optim.Adam,
    targets: Sequence[tuple[nn.Module, nn.Module]] = (),
    tau: float = 0.0,
    *,
    fast: bool = False,
    bf16_matmul: bool = False,
    compile_loss: bool = False,
) -> Update:
    """A stage's `update(batch)`: one Adam step on `loss_fn(batch)`'s loss, then every
    (target, online) pair in `targets` moves toward the online network by `tau` (soft update).

    `loss_fn(batch) -> (loss, info)` computes every loss of the stage in one graph (their sum is
    minimised); `info` holds 0-d tensors for logging.

    Reference path (`fast=False`): eager zero_grad → backward → optimizer.step(), exactly the
    loop every agent ran before the fast path existed; `compile_loss` wraps `loss_fn` alone in
    torch.compile (TDSG's old `compile` option).

    Fast path (`fast=True`, needs `adam(..., fast=True)`): `loss_fn` runs under torch.compile
    (inductor, static shapes; see `_inductor_setup` for the two changes made to its defaults),
    gradients come from `torch.autograd.grad` (no `.grad` bookkeeping), one fused Adam kernel
    updates every parameter and one foreach lerp every target network; nothing in the step
    reads a value back to the host. `bf16_matmul` additionally lets float32 matrix products run
    on bf16 units with float32 accumulation (torch.set_float32_matmul_precision("medium"):
    oneDNN/AMX on CPU), only inside the step: inputs are rounded to 8 significant bits, so
    losses differ from float32 by ~1e-3 relative (up to ~1e-2 where an AWR weight exp(α·A)
    with a large α amplifies value differences) and the whole gradient by ~1e-2
    (test/test_fast_path.py states the tolerances).
    The first call compiles (seconds to a minute; bench/train.py reports it).
    """
    if fast:
        return _FastUpdate(loss_fn, optimizer, targets, tau, bf16_matmul)
    return _ReferenceUpdate(loss_fn, optimizer, targets, tau, compile_loss)


class Update:
    """`update(batch) -> info`, plus `loss_and_grads(batch)` (the same loss and gradients without
    any parameter change: what test/test_fast_path.py compares between the two paths)."""

    def __init__(
        self,
        loss_fn: LossFn,
        optimizer: torch.optim.Adam,
        targets: Sequence[tuple[nn.Module, nn.Module]],
        tau: float,
    ) -> None:
        if len(optimizer.param_groups) != 1:
            raise ValueError("an update takes an optimizer with one parameter group (trainer.adam)")
        self.loss_fn = loss_fn
        self.optimizer = optimizer
        self.params: list[torch.Tensor] = list(optimizer.param_groups[0]["params"])
        self.targets = list(targets)
        self.tau = tau

    def loss_and_grads(self, batch: Batch) -> tuple[torch.Tensor, Info, tuple[torch.Tensor | None, ...]]:
        loss, info = self.loss_fn(batch)
        return loss, info, torch.autograd.grad(loss, self.params, allow_unused=True)

    def __call__(self, batch: Batch) -> Info:
        raise NotImplementedError


class _ReferenceUpdate(Update):
    def __init__(self, loss_fn, optimizer, targets, tau, compile_loss: bool) -> None:
        super().__init__(
            torch.compile(loss_fn, dynamic=False) if compile_loss else loss_fn, optimizer, targets, tau
        )

    def __call__(self, batch: Batch) -> Info:
        loss, info = self.loss_fn(batch)
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        self.optimizer.step()
        for target, online in self.targets:
            soft_update(target, online, self.tau)
        return info


class _FastUpdate(Update):
    def __init__(self, loss_fn, optimizer, targets, tau, bf16_matmul: bool) -> None:
        group = optimizer.param_groups[0]
        if not group.get("fused") or group["amsgrad"] or group["maximize"] or group["decoupled_weight_decay"]:
            raise ValueError("the fast update needs trainer.adam(..., fast=True): plain fused Adam")
        _inductor_setup()
        # Dynamo's guards stay on (skipping those on the modules saved ~6% on GC-IQL, but would let
        # another agent built in the same process reuse a graph traced for different networks).
        super().__init__(torch.compile(loss_fn, dynamic=False), optimizer, targets, tau)
        self.target_params = [p for t, _ in self.targets for p in t.parameters()]
        self.online_params = [p for _, o in self.targets for p in o.parameters()]
        self.precision = "medium" if bf16_matmul else None

    def loss_and_grads(self, batch: Batch) -> tuple[torch.Tensor, Info, tuple[torch.Tensor | None, ...]]:
        if self.precision is None:
            return super().loss_and_grads(batch)
        prev = torch.get_float32_matmul_precision()
        torch.set_float32_matmul_precision(self.precision)
        try:
            return super().loss_and_grads(batch)
        finally:
            torch.set_float32_matmul_precision(prev)

    def __call__(self, batch: Batch) -> Info:
        _, info, grads = self.loss_and_grads(batch)
        fused_adam_step(self.optimizer, self.params, grads)
        if self.target_params:
            with torch.no_grad():
                torch._foreach_lerp_(self.target_params, self.online_params, self.tau)
        return info


@torch.no_grad()
def fused_adam_step(
    optimizer: torch.optim.Adam, params: list[torch.Tensor], grads: Sequence[torch.Tensor | None]
) -> None:
    """What `optimizer.step()` does for a one-group `Adam(fused=True)` whose gradients are `grads`
    (parameters with None are skipped), without reading or writing `.grad`.

    Same state (created as torch creates it), same kernel (`torch._fused_adam_`), so the result
    equals `optimizer.step()` bit for bit (test/test_fast_path.py) and checkpoints load either way.
    """
    group = optimizer.param_groups[0]
    state = optimizer.state
    ps, gs, avgs, sqs, steps = [], [], [], [], []
    for p, g in zip(params, grads, strict=True):
        if g is None:
            continue
        s = state[p]
        if not s:
            s["step"] = torch.zeros((), dtype=torch.float32, device=p.device)
            s["exp_avg"] = torch.zeros_like(p, memory_format=torch.preserve_format)
            s["exp_avg_sq"] = torch.zeros_like(p, memory_format=torch.preserve_format)
        ps.append(p)
        gs.append(g)
        avgs.append(s["exp_avg"])
        sqs.append(s["exp_avg_sq"])
        steps.append(s["step"])
    if not ps:
        return
    beta1, beta2 = group["betas"]
    torch._foreach_add_(steps, 1)
    torch._fused_adam_(
        ps,
        gs,
        avgs,
        sqs,
        [],
        steps,
        amsgrad=False,
        lr=group["lr"],
        beta1=beta1,
        beta2=beta2,
        weight_decay=group["weight_decay"],
        eps=group["eps"],
        maximize=False,
        grad_scale=None,
        found_inf=None,
    )


_INDUCTOR_READY = False


def _inductor_setup() -> None:
    """Two process-wide changes to inductor's defaults, made once before the first fast update.

    Measured on the cpu preset (2×256 Linear-GELU-LayerNorm, batch 256, one thread):
    1. GELU runs as ATen's kernel instead of inductor's generated code: inductor inlines the erf
       into each of LayerNorm's three passes over a row (mean, variance, output), i.e. computes
       it three times, and its compiled GELU + LayerNorm ran ~2.5× slower than eager.
    2. The GELU outputs are saved for the backward pass instead of being recomputed there (the
       min-cut partitioner treats GELU as cheap to recompute; it is the costliest pointwise op).
    Neither changes what is computed, only which kernel computes it and when.
    """
    global _INDUCTOR_READY
    if _INDUCTOR_READY:
        return
    from torch._inductor import config as inductor_config
    from torch._inductor import decomposition, lowering

    aten = torch.ops.aten
    for op in (aten.gelu, aten.gelu_backward):
        decomposition.decompositions.pop(op.default, None)
        lowering.make_fallback(op, warn=False)
    decomposition.fast_random_decomps.cache_clear()  # a cached copy of the table would keep GELU
    passes = inductor_config.joint_custom_post_pass
    passes = [] if passes is None else list(passes) if isinstance(passes, list | tuple) else [passes]
    inductor_config.joint_custom_post_pass = [*passes, _save_gelu_pass()]
    _INDUCTOR_READY = True


def _save_gelu_pass() -> Any:
    """A joint-graph pass marking every GELU output MUST_SAVE (kept for the backward pass)."""
    from torch._inductor.custom_graph_pass import CustomGraphPass, get_hash_for_files
    from torch.utils.checkpoint import CheckpointPolicy

    class SaveGelu(CustomGraphPass):
        def __call__(self, graph: torch.fx.Graph) -> None:
            for node in graph.nodes:
                if node.op == "call_function" and node.target is torch.ops.aten.gelu.default:
                    node.meta["recompute"] = CheckpointPolicy.MUST_SAVE

        def uuid(self) -> bytes:  # lets inductor's caches key on this pass
            return get_hash_for_files((__file__,), "SaveGelu")

    return SaveGelu()


def agent_module(method: str):
    try:
        return importlib.import_module(f"tdsg_learning.agents.{method}")
    except ModuleNotFoundError as e:
        if e.name == f"tdsg_learning.agents.{method}":
            from tdsg_learning.agents import METHODS

            raise ValueError(f"unknown method '{method}' (known: {', '.join(METHODS)})") from None
        raise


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
    if resume:
        if not ckpt_path.exists():
            raise FileNotFoundError(f"--resume: no checkpoint at {ckpt_path}")
        stored = rundir.read_json(run_dir / rundir.CONFIG)
        for key in ("method", "seed", "obs_dim", "act_dim", "config"):
            if stored.get(key) != record[key]:
                raise ValueError(
                    f"--resume: {run_dir / rundir.CONFIG} has a different '{key}' than this call"
                )
        if stored["dataset"]["fingerprint"] != record["dataset"]["fingerprint"]:
            raise ValueError(f"--resume: dataset differs from the one in {run_dir / rundir.CONFIG}")
        ckpt = torch.load(ckpt_path, map_location=device, weights_only=True)
    else:
        if (run_dir / rundir.CONFIG).exists():
            raise FileExistsError(f"{run_dir} already holds a run (use --resume, or another --out)")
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
