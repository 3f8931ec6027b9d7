"""The gradient step every agent uses: Adam, and one update = loss → gradients → Adam → target nets.

The reference path is plain eager PyTorch (zero_grad, backward, Adam.step); the fast path
(`fast=True`, the default of the cpu/demo/paper presets) runs the same losses through
torch.compile with ATen's GELU kernels, a direct fused-Adam step and, optionally, bf16 matrix
products (see make_update).

Data-parallel runs (tdsg_learning.training.distributed) average every update's gradients over the
ranks between the backward pass and the optimizer step: the trainer installs that all-reduce with
`gradient_sync` for the duration of a run, so the agents build their updates unchanged.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from typing import Any

import torch
from torch import nn

from tdsg_learning.nn.nets import soft_update

Batch = dict[str, torch.Tensor]
Info = dict[str, torch.Tensor | float]
LossFn = Callable[[Batch], tuple[torch.Tensor, Info]]
Grads = list[torch.Tensor | None]
GradSync = Callable[[Grads], Grads]
# Called with a phase name after each phase of an update ("forward", "backward", "sync",
# "optimizer", "targets"): benchmarks/train.py --profile times the phases through it.
Mark = Callable[[str], None]


def _no_mark(_phase: str) -> None:
    pass

# The all-reduce of a data-parallel run, or None (one process: gradients are used as computed).
_GRAD_SYNC: GradSync | None = None


def set_gradient_sync(sync: GradSync | None) -> GradSync | None:
    """From now on every update passes its gradients through `sync` before the optimizer step
    (None: no sync); returns the previous one (to restore).

    Process-wide rather than per update because agents build their updates (and may wrap them,
    e.g. TDSG's actor EMA) without knowing about ranks; the trainer sets it for one run.
    """
    global _GRAD_SYNC
    before, _GRAD_SYNC = _GRAD_SYNC, sync
    return before


@contextmanager
def gradient_sync(sync: GradSync | None) -> Iterator[None]:
    """`set_gradient_sync(sync)` for the duration of a `with` block."""
    before = set_gradient_sync(sync)
    try:
        yield
    finally:
        set_gradient_sync(before)


def synced(grads: Sequence[torch.Tensor | None]) -> Grads:
    """`grads` as the optimizer step applies them: averaged over ranks when a sync is installed."""
    return _GRAD_SYNC(list(grads)) if _GRAD_SYNC is not None else list(grads)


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
    (test/learning/test_fast_path.py states the tolerances).
    The first call compiles (seconds to a minute; benchmarks/train.py reports it).
    """
    if fast:
        return _FastUpdate(loss_fn, optimizer, targets, tau, bf16_matmul)
    return _ReferenceUpdate(loss_fn, optimizer, targets, tau, compile_loss)


class Update:
    """`update(batch) -> info`, plus `loss_and_grads(batch)` (the same loss and gradients without
    any parameter change: what test/learning/test_fast_path.py compares between the two paths)."""

    def __init__(
        self,
        loss_fn: LossFn,
        optimizer: torch.optim.Adam,
        targets: Sequence[tuple[nn.Module, nn.Module]],
        tau: float,
    ) -> None:
        if len(optimizer.param_groups) != 1:
            raise ValueError("an update takes an optimizer with one parameter group (updates.adam)")
        self.loss_fn = loss_fn
        self.optimizer = optimizer
        self.params: list[torch.Tensor] = list(optimizer.param_groups[0]["params"])
        self.targets = list(targets)
        self.tau = tau

    def loss_and_grads(self, batch: Batch) -> tuple[torch.Tensor, Info, tuple[torch.Tensor | None, ...]]:
        loss, info = self.loss_fn(batch)
        return loss, info, torch.autograd.grad(loss, self.params, allow_unused=True)

    def step_grads(self, batch: Batch) -> tuple[Info, Grads]:
        """The gradients one update applies: `loss_and_grads`, then averaged over ranks (if any)."""
        _, info, grads = self.loss_and_grads(batch)
        return info, synced(grads)

    def __call__(self, batch: Batch, mark: Mark = _no_mark) -> Info:
        """One update; `mark(phase)` is called as each phase ends (a profiler's clock; the
        default does nothing). The phases are the same code as without a clock."""
        raise NotImplementedError


class _ReferenceUpdate(Update):
    def __init__(self, loss_fn, optimizer, targets, tau, compile_loss: bool) -> None:
        super().__init__(
            torch.compile(loss_fn, dynamic=False) if compile_loss else loss_fn, optimizer, targets, tau
        )

    def __call__(self, batch: Batch, mark: Mark = _no_mark) -> Info:
        loss, info = self.loss_fn(batch)
        mark("forward")
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        mark("backward")
        if _GRAD_SYNC is not None:
            for p, g in zip(self.params, _GRAD_SYNC([p.grad for p in self.params]), strict=True):
                p.grad = g
            mark("sync")
        self.optimizer.step()
        mark("optimizer")
        for target, online in self.targets:
            soft_update(target, online, self.tau)
        mark("targets")
        return info


class _FastUpdate(Update):
    def __init__(self, loss_fn, optimizer, targets, tau, bf16_matmul: bool) -> None:
        group = optimizer.param_groups[0]
        if not group.get("fused") or group["amsgrad"] or group["maximize"] or group["decoupled_weight_decay"]:
            raise ValueError("the fast update needs updates.adam(..., fast=True): plain fused Adam")
        _inductor_setup()
        # Dynamo's guards stay on (skipping those on the modules saved ~6% on GC-IQL, but would let
        # another agent built in the same process reuse a graph traced for different networks).
        super().__init__(torch.compile(loss_fn, dynamic=False), optimizer, targets, tau)
        self.target_params = [p for t, _ in self.targets for p in t.parameters()]
        self.online_params = [p for _, o in self.targets for p in o.parameters()]
        self.precision = "medium" if bf16_matmul else None

    def loss_and_grads(
        self, batch: Batch, mark: Mark = _no_mark
    ) -> tuple[torch.Tensor, Info, tuple[torch.Tensor | None, ...]]:
        if self.precision is None:
            return self._loss_and_grads(batch, mark)
        prev = torch.get_float32_matmul_precision()
        torch.set_float32_matmul_precision(self.precision)
        try:
            return self._loss_and_grads(batch, mark)
        finally:
            torch.set_float32_matmul_precision(prev)

    def _loss_and_grads(
        self, batch: Batch, mark: Mark
    ) -> tuple[torch.Tensor, Info, tuple[torch.Tensor | None, ...]]:
        loss, info = self.loss_fn(batch)
        mark("forward")
        grads = torch.autograd.grad(loss, self.params, allow_unused=True)
        mark("backward")
        return loss, info, grads

    def __call__(self, batch: Batch, mark: Mark = _no_mark) -> Info:
        _, info, grads = self.loss_and_grads(batch, mark)
        if _GRAD_SYNC is not None:
            grads = synced(grads)
            mark("sync")
        fused_adam_step(self.optimizer, self.params, grads)
        mark("optimizer")
        if self.target_params:
            with torch.no_grad():
                torch._foreach_lerp_(self.target_params, self.online_params, self.tau)
        mark("targets")
        return info


@torch.no_grad()
def fused_adam_step(
    optimizer: torch.optim.Adam, params: list[torch.Tensor], grads: Sequence[torch.Tensor | None]
) -> None:
    """What `optimizer.step()` does for a one-group `Adam(fused=True)` whose gradients are `grads`
    (parameters with None are skipped), without reading or writing `.grad`.

    Same state (created as torch creates it), same kernel (`torch._fused_adam_`), so the result
    equals `optimizer.step()` bit for bit (test/learning/test_fast_path.py) and checkpoints load either way.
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
