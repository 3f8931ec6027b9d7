"""Data-parallel training over processes (torchrun): ranks, the gradient all-reduce, agreement checks.

`torchrun --nproc-per-node N -m tdsg_ros.cli train ...` starts N copies of `tdsg train`; each
calls `init_from_env` and passes the `DistContext` to `trainer.train`, which then:
- gives every rank its own batch stream (`sampler_seed(seed, rank)`; rank 0 keeps `seed`, so
  one rank is exactly the single-process run) and the same initial weights (the same
  `torch.manual_seed(seed)`, or the same checkpoint, verified with `check_same`);
- averages the gradients over ranks after every rank's local backward pass and before its
  optimizer step (`allreduce_mean`, installed with `updates.gradient_sync`), so every rank applies
  the same update and the weights stay identical (verified again at every checkpoint);
- runs one-shot stages (h, subgoal table, anchors) on every rank and checks that their results
  agree (they are deterministic by the agent contract);
- lets rank 0 own the run directory: it alone reads config.json and the checkpoint (and
  broadcasts them: other nodes need not see the directory) and writes everything;
- lets rank 0's clock decide when a time-budgeted stage stops (`decide`), so no rank waits
  forever in a collective the others have left.

Why not `torch.nn.parallel.DistributedDataParallel`: DDP wraps one module and all-reduces
gradient buckets from hooks on gradient accumulation that its `forward()` prepares. The
updates here (`tdsg_learning.training.updates`) do not fit: a stage's loss spans several
modules under one optimizer (TDSG's policies: five networks plus frozen targets), calls methods
other than `forward` (`psi.member`, `vae.encode/decode/loss`), and the fast path takes its
gradients with `torch.autograd.grad` inside torch.compile, which never accumulates into `.grad`,
so DDP's hooks would not fire. So the update all-reduces the flattened gradients once per step:
what DDP does with a single bucket, without overlapping the communication with the backward pass
(worth little here: the paper preset's largest stage is ~3.3M parameters, one 13 MB all-reduce).

What averaging means: each rank's loss is a mean over its own batch, so the averaged gradient is
the gradient of the mean loss over the N·B combined batch, for every loss that is a mean of
per-sample terms (TDSG's, HIQL's, GCBC's, GCIVL's, HILP's; test/learning/test_ddp.py checks TDSG,
HIQL and GCBC). Two losses use a batch statistic, which each rank takes over its own batch, as
DDP would (like BatchNorm without SyncBatchNorm), so their averaged gradient is close to but not
exactly the combined batch's: GC-IQL's ddpgbc actor (its default) scales its Q term by
λ = 1/mean|Q|, and TDSG's optional `low_adv_norm` divides advantages by their batch std.

Backends: NCCL for the gradients on GPUs (one GPU per rank, cuda:LOCAL_RANK), gloo on CPU; the
host-side agreement (stop decisions, errors, RNG states, fingerprints) always runs on a gloo group.
"""

from __future__ import annotations

import datetime
import hashlib
import os
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, TypeVar

import numpy as np
import torch
import torch.distributed as dist

T = TypeVar("T")
# What torchrun sets for every worker; a rank needs all of them (LOCAL_RANK defaults to RANK).
ENV_VARS = ("RANK", "WORLD_SIZE", "MASTER_ADDR", "MASTER_PORT")
# Timing keys of one-shot results: they differ between ranks by nature and are not compared.
TIMING_KEYS = ("seconds", "wall_s")


class DistError(ValueError):
    """A bad distributed setup (missing torchrun variables, device, world size): one line, exit 2."""


class PeerFailed(Exception):
    """Another rank failed and reported the error itself; this rank stops quietly with its code."""

    def __init__(self, rank: int, text: str, bad_input: bool) -> None:
        super().__init__(f"rank {rank} failed: {text}")
        self.rank = rank
        self.text = text
        self.bad_input = bad_input  # the failure was bad input (exit 2) rather than a bug (exit 1)


def launched(environ: Mapping[str, str] | None = None) -> bool:
    """Is this process a torchrun worker (every variable of ENV_VARS set)?"""
    env = os.environ if environ is None else environ
    return all(env.get(k) for k in ENV_VARS)


def sampler_seed(seed: int, rank: int) -> int:
    """The batch sampler's seed on `rank`: `seed` itself on rank 0, a derived 32-bit seed elsewhere.

    32 bits because torch's CPU generator (mt19937) keeps only the low 32 bits of a seed: seeds
    that differ above them would give every rank the same batches.
    """
    if rank == 0:
        return seed
    return int(np.random.SeedSequence([seed, rank]).generate_state(1, dtype=np.uint32)[0])


def _bad_input(exc: BaseException) -> bool:
    return isinstance(exc, ValueError | KeyError | OSError)


def _describe(exc: BaseException) -> str:
    return str(exc) or type(exc).__name__


@dataclass
class DistContext:
    """This process's place in a data-parallel run (one rank of `world_size`)."""

    rank: int  # 0 .. world_size - 1; rank 0 owns the run directory
    world_size: int  # number of processes training together
    local_rank: int  # rank on this node: picks the GPU (cuda:LOCAL_RANK)
    backend: str  # gradient all-reduce backend: "nccl" (GPUs) or "gloo" (CPU)
    device: str  # this rank's training device
    control: Any = None  # gloo group for host-side agreement; None: the default group (gloo)

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def parallel(self) -> bool:
        """More than one rank: collectives do something (one rank = the single-process path)."""
        return self.world_size > 1

    # -- gradients ----------------------------------------------------------------------------------
    def allreduce_mean(self, grads: Sequence[torch.Tensor | None]) -> list[torch.Tensor | None]:
        """Every rank's gradients averaged over ranks, in one flat all-reduce (one DDP bucket).

        None entries (parameters the loss does not reach) are None on every rank (the graph is
        the same) and stay None. Returns views of one buffer, in the order given.
        """
        out = list(grads)
        present = [g for g in out if g is not None]
        if not self.parallel or not present:
            return out
        if len({(g.dtype, g.device) for g in present}) > 1:
            raise ValueError("allreduce_mean: gradients of mixed dtypes or devices")
        flat = torch.cat([g.reshape(-1) for g in present])
        dist.all_reduce(flat)  # SUM (AVG is NCCL-only); the default group: NCCL or gloo
        flat.div_(self.world_size)
        views = iter(flat.split([g.numel() for g in present]))
        return [None if g is None else next(views).view_as(g) for g in out]

    # -- host-side agreement --------------------------------------------------------------------------
    def decide(self, flag: bool) -> bool:
        """Rank 0's `flag` on every rank (e.g. "the time budget is spent, stop after this step")."""
        if not self.parallel:
            return flag
        t = torch.tensor([1 if flag else 0], dtype=torch.int32)
        dist.broadcast(t, src=0, group=self.control)
        return bool(t.item())

    def mean_values(self, values: dict[str, float]) -> dict[str, float]:
        """Logged scalars averaged over ranks (every rank logs the same keys at the same steps)."""
        if not self.parallel or not values:
            return values
        t = torch.tensor(list(values.values()), dtype=torch.float64)
        dist.all_reduce(t, group=self.control)
        return dict(zip(values, (t / self.world_size).tolist(), strict=True))

    def gather_states(self, state: torch.Tensor) -> list[torch.Tensor]:
        """Every rank's RNG state (a uint8 CPU tensor, the same size on every rank), by rank."""
        state = state.detach().cpu().contiguous()
        if not self.parallel:
            return [state]
        out = [torch.empty_like(state) for _ in range(self.world_size)]
        dist.all_gather(out, state, group=self.control)
        return out

    def on_main(self, fn: Callable[[], T]) -> T:
        """Run `fn` on rank 0 only and give its result (or its failure) to every rank.

        The result is pickled to the others (checkpoints: CPU tensors). A failure is raised on
        rank 0 as itself and on the others as `PeerFailed`, so one line reports it.
        """
        if not self.parallel:
            return fn()
        box: list[Any] = [None]
        failure: BaseException | None = None
        if self.is_main:
            try:
                box[0] = ("ok", fn())
            except Exception as exc:  # noqa: BLE001 - every rank must learn about any failure
                failure = exc
                box[0] = ("error", _describe(exc), _bad_input(exc))
        dist.broadcast_object_list(box, src=0, group=self.control)
        if box[0][0] == "error":
            if failure is not None:
                raise failure
            raise PeerFailed(0, box[0][1], box[0][2])
        return box[0][1]

    def agree(self, fn: Callable[[], T]) -> T:
        """Run `fn` on every rank; if it fails anywhere, fail everywhere (not a hang in a collective).

        The lowest failing rank raises its own exception; every other rank raises `PeerFailed`.
        """
        if not self.parallel:
            return fn()
        failure: BaseException | None = None
        result: Any = None
        try:
            result = fn()
        except Exception as exc:  # noqa: BLE001 - every rank must learn about any failure
            failure = exc
        mine = None if failure is None else (_describe(failure), _bad_input(failure))
        reports: list[Any] = [None] * self.world_size
        dist.all_gather_object(reports, mine, group=self.control)
        first = next((r for r, rep in enumerate(reports) if rep is not None), None)
        if first is None:
            return result
        if first == self.rank and failure is not None:
            raise failure
        raise PeerFailed(first, reports[first][0], reports[first][1])

    def check_same(self, what: str, digest: str) -> None:
        """RuntimeError unless every rank has the same `digest` (a `fingerprint`) of `what`."""
        if not self.parallel:
            return
        digests: list[Any] = [None] * self.world_size
        dist.all_gather_object(digests, digest, group=self.control)
        if len(set(digests)) > 1:
            ranks = ", ".join(f"rank {r}: {d[:12]}" for r, d in enumerate(digests))
            raise RuntimeError(f"{what} differ between ranks ({ranks})")

    def barrier(self) -> None:
        if self.parallel:
            dist.barrier(group=self.control)


def fingerprint(tensors: Iterable[torch.Tensor], extra: Any = None) -> str:
    """sha256 over tensors' dtypes, shapes and bytes (and repr(extra)): equal iff bit-identical."""
    h = hashlib.sha256(repr(extra).encode())
    for t in tensors:
        t = t.detach()
        h.update(f"{t.dtype}{tuple(t.shape)}".encode())
        h.update(t.reshape(-1).contiguous().cpu().view(torch.uint8).numpy().tobytes())
    return h.hexdigest()


def nets_fingerprint(nets: Mapping[str, torch.nn.Module]) -> str:
    """Every network's parameters and buffers, by name."""
    names = [f"{n}.{k}" for n, net in nets.items() for k in net.state_dict()]
    return fingerprint((v for net in nets.values() for v in net.state_dict().values()), names)


def result_fingerprint(result: Mapping[str, Any], tensors: Iterable[torch.Tensor] = ()) -> str:
    """A one-shot stage's results (timings left out) and the tensors it derived."""
    kept = {k: v for k, v in result.items() if k not in TIMING_KEYS}
    return fingerprint(tensors, sorted(kept.items()))


def init_from_env(device: str = "cpu", timeout_s: float = 1800.0) -> DistContext:
    """Join the process group torchrun describes in the environment (ENV_VARS, LOCAL_RANK).

    `device`: "cpu" (gloo) or "cuda" (NCCL, this rank on cuda:LOCAL_RANK). DistError on a bad
    setup. `timeout_s` bounds every collective (a peer that died without torchrun noticing).
    """
    missing = [k for k in ENV_VARS if not os.environ.get(k)]
    if missing:
        raise DistError(
            f"no torchrun environment ({', '.join(missing)} unset); start with "
            "`torchrun --nproc-per-node N -m tdsg_ros.cli train ...`"
        )
    try:
        rank, world = int(os.environ["RANK"]), int(os.environ["WORLD_SIZE"])
        local = int(os.environ.get("LOCAL_RANK", rank))
    except ValueError:
        raise DistError("RANK, WORLD_SIZE and LOCAL_RANK must be integers") from None
    if not (world >= 1 and 0 <= rank < world and local >= 0):
        raise DistError(f"RANK {rank} / WORLD_SIZE {world}: need 0 <= RANK < WORLD_SIZE")
    if device.startswith("cuda"):
        if world > 1 and device != "cuda":
            raise DistError(
                f"--device {device}: under torchrun pass --device cuda (each rank: cuda:LOCAL_RANK)"
            )
        if not torch.cuda.is_available():
            raise DistError(f"--device {device}: no CUDA device available to torch")
        if device == "cuda":
            if local >= torch.cuda.device_count():
                raise DistError(
                    f"LOCAL_RANK {local}: this node has {torch.cuda.device_count()} GPU(s); "
                    "use --nproc-per-node <= the GPU count"
                )
            device = f"cuda:{local}"
        torch.cuda.set_device(torch.device(device))
        backend = "nccl"
    elif device == "cpu":
        backend = "gloo"
    else:
        raise DistError(f"--device {device}: expected cpu or cuda")
    timeout = datetime.timedelta(seconds=timeout_s)
    if not dist.is_initialized():
        dist.init_process_group(backend, init_method="env://", rank=rank, world_size=world, timeout=timeout)
    control = dist.new_group(backend="gloo", timeout=timeout) if backend == "nccl" else None
    return DistContext(rank, world, local, backend, device, control)


def close(ctx: DistContext | None) -> None:
    """Leave the process group (every rank, at the end of the command)."""
    if ctx is not None and dist.is_initialized():
        dist.destroy_process_group()
