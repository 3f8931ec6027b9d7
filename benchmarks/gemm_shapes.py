"""fp32 GFLOP/s of the matrix-product shapes the trainer runs, and the cost of its elementwise ops.

    .venv/bin/python benchmarks/gemm_shapes.py [--hidden 256] [--batches 256 512 1024] [--reps 200]

Answers, on the machine at hand, whether an ensemble's members run faster as one batched product
(`bmm`, what nets.MLP does), as separate GEMMs, or (for a shared input) as one wider product, and
what a Linear-GELU-LayerNorm block's non-GEMM work costs next to its GEMM, and how a layer with few
outputs (value heads, φ, action means) runs in each operand layout (nets.skinny_matmul's choice,
forward and both gradients). Times are CPU seconds
of this process with one torch thread (other jobs on the cores slow the wall clock, not this);
the load average is printed beside them.
"""

from __future__ import annotations

import argparse
import os
import time
from collections.abc import Callable

import torch
import torch.nn.functional as F


def cpu_us(fn: Callable[[], object], reps: int) -> float:
    for _ in range(10):
        fn()
    c0 = time.process_time()
    for _ in range(reps):
        fn()
    return 1e6 * (time.process_time() - c0) / reps


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--hidden", type=int, default=256)
    ap.add_argument("--batches", type=int, nargs="+", default=[256, 512, 1024])
    ap.add_argument("--ensemble", type=int, default=2)
    ap.add_argument("--reps", type=int, default=200)
    args = ap.parse_args()
    torch.set_num_threads(1)
    h, e = args.hidden, args.ensemble
    print(f"torch {torch.__version__}, 1 thread, load average {os.getloadavg()}")
    print(torch.backends.cpu.get_cpu_capability(), "| hidden", h, "| ensemble", e)
    for b in args.batches:
        one_batch(b, h, e, args.reps)
    for b in args.batches:
        skinny(b, h, e, args.reps)
    print(f"\nload average after {os.getloadavg()}")
    return 0


def one_batch(b: int, h: int, e: int, reps: int) -> None:
    x, w, bias = torch.randn(b, h), torch.randn(h, h), torch.randn(h)
    xe, we = torch.randn(e, b, h), torch.randn(e, h, h)
    wide = torch.randn(h, e * h)
    one = 2 * b * h * h  # FLOPs of one [b, h] x [h, h] product
    shapes: dict[str, tuple[Callable[[], object], int]] = {
        "mm [b,h]x[h,h]": (lambda: torch.mm(x, w), one),
        "addmm (bias in the GEMM)": (lambda: torch.addmm(bias, x, w), one),
        "mm x^T g (weight gradient)": (lambda: torch.mm(x.t(), x), one),
        "mm g w^T (input gradient)": (lambda: torch.mm(x, w.t()), one),
        f"bmm E={e} (nets.MLP)": (lambda: torch.bmm(xe, we), e * one),
        f"{e} separate mm": (lambda: [torch.mm(xe[i], we[i]) for i in range(e)], e * one),
        f"wide mm [b,h]x[h,{e}h] (shared input)": (lambda: torch.mm(x, wide), e * one),
        f"bmm E={e} weight gradient": (lambda: torch.bmm(xe.transpose(1, 2), xe), e * one),
    }
    print(f"\nbatch {b}")
    for name, (fn, flops) in shapes.items():
        us = cpu_us(fn, reps)
        print(f"  {name:38s} {us:8.1f} us  {flops / us / 1e3:6.1f} GFLOP/s")
    gy = torch.randn(b, h)
    ops: dict[str, Callable[[], object]] = {
        "gelu (exact, ATen)": lambda: F.gelu(x),
        "gelu_backward (ATen)": lambda: torch.ops.aten.gelu_backward(gy, x),
        "gelu tanh approximation": lambda: F.gelu(x, approximate="tanh"),
        "layer_norm (affine)": lambda: F.layer_norm(x, (h,), bias, bias),
        "erf": lambda: torch.erf(x),
        "add (a bias as its own pass)": lambda: x + bias,
    }
    mm_us = cpu_us(lambda: torch.mm(x, w), reps)
    for name, fn in ops.items():
        us = cpu_us(fn, reps)
        print(f"  {name:38s} {us:8.1f} us  ({us / mm_us:.2f}x the [b,h]x[h,h] GEMM)")


def skinny(b: int, h: int, e: int, reps: int) -> None:
    """[b, h] x [h, n] for few outputs n: the row-major weight as stored, its transpose contiguous,
    and (wᵀ yᵀ)ᵀ; one network and an E-member ensemble; forward, weight and input gradients."""
    print(f"\nbatch {b}, few outputs (us: forward / weight gradient / input gradient)")
    for n in (1, 2, 10, 16, 32):
        print(f"  n={n:3d}: " + "; ".join(skinny_forms(b, h, e, n, reps)))


def skinny_forms(b: int, h: int, e: int, n: int, reps: int) -> list[str]:
    x, w, g = torch.randn(b, h), torch.randn(h, n), torch.randn(b, n)
    xe, we, ge = torch.randn(e, b, h), torch.randn(e, h, n), torch.randn(e, b, n)
    wc, wt, xt = w.t().contiguous().t(), we.transpose(1, 2), xe.transpose(1, 2)
    forms = {
        "y @ w (as stored)": (lambda: x @ w, lambda: x.t() @ g, lambda: g @ w.t()),
        "y @ (w^T contiguous)^T": (lambda: x @ wc, lambda: (g.t() @ x).t(), lambda: g @ wc.t()),
        f"ensemble E={e} bmm": (lambda: xe @ we, lambda: xt @ ge, lambda: ge @ wt),
        f"ensemble E={e} (w^T y^T)^T": (
            lambda: (wt @ xt).transpose(1, 2),
            lambda: (ge.transpose(1, 2) @ xe).transpose(1, 2),
            lambda: ge @ wt,
        ),
    }
    return [f"{name} {' / '.join(f'{cpu_us(f, reps):.0f}' for f in fns)}" for name, fns in forms.items()]


if __name__ == "__main__":
    raise SystemExit(main())
