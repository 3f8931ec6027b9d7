"""Networks: MLPs whose ensemble members run as one batched computation.

Every network in TDSG (and the baselines) is the same shape (paper §7.2):
fully connected layers with GELU and LayerNorm. An ensemble of E members
keeps its weights stacked as [E, in, out] and evaluates all members with one
`torch.baddbmm` per layer, so a 2-member value costs one kernel per layer
instead of two Python-level module calls.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

# Layers with fewer outputs than this (value heads, φ, action means) take `skinny_matmul`: MKL's
# single-thread sgemm on a row-major [in, out] weight with out < 16 runs at ~10 GFLOP/s, 3-6× slower
# than the same product with the weight's transpose contiguous (256×256 → 10: 114 → 36 µs forward;
# a 2-member ensemble → 1: 171 → 28 µs; benchmarks/gemm_shapes.py prints the table). Eager path only:
# inside the compiled update it measured slower, not faster (TDSG policies 0.94× [0.89-0.99] per
# CPU-second vs a46f55f, docs/performance/README.md), so compiled graphs keep the plain product.
SKINNY_OUT = 16


def skinny_matmul(y: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """y @ w for a weight with few outputs, in the operand layouts MKL runs fast (same products).

    One network ([B, in] @ [in, out]): the weight's transpose made contiguous, so the forward reads
    it column-major and autograd's weight gradient comes out as gradᵀ @ y (the fast shape).
    Ensemble ([E, B, in] @ [E, in, out]): (wᵀ @ yᵀ)ᵀ, whose forward and both gradients are bmms
    with a wide output; the contiguous-transpose form is slow there (batched products ignore it).
    """
    if w.dim() == 2:
        return torch.matmul(y, w.t().contiguous().t())
    return torch.matmul(w.transpose(-1, -2), y.transpose(-1, -2)).transpose(-1, -2)


class MLP(nn.Module):
    """Linear → GELU → LayerNorm blocks (the final layer is plain linear unless `activate_final`).

    `ensemble=None` gives an ordinary MLP mapping [..., in] → [..., out].
    `ensemble=E` maps [B, in] (shared input) or [E, B, in] (per-member input)
    to [E, B, out].
    """

    def __init__(
        self,
        in_dim: int,
        hidden: tuple[int, ...],
        out_dim: int,
        ensemble: int | None = None,
        layer_norm: bool = True,
        activate_final: bool = False,
    ) -> None:
        super().__init__()
        self.ensemble = ensemble
        self.layer_norm = layer_norm
        self.activate_final = activate_final
        dims = [in_dim, *hidden, out_dim]
        e = ensemble or 1
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        self.ln_weights = nn.ParameterList()
        self.ln_biases = nn.ParameterList()
        for i, (d_in, d_out) in enumerate(zip(dims[:-1], dims[1:], strict=True)):
            # Xavier-uniform weights, zero biases (the usual offline-RL initialisation).
            bound = math.sqrt(6.0 / (d_in + d_out))
            self.weights.append(nn.Parameter(torch.empty(e, d_in, d_out).uniform_(-bound, bound)))
            self.biases.append(nn.Parameter(torch.zeros(e, 1, d_out)))
            normed = layer_norm and (i < len(dims) - 2 or activate_final)
            if normed:
                self.ln_weights.append(nn.Parameter(torch.ones(e, 1, d_out)))
                self.ln_biases.append(nn.Parameter(torch.zeros(e, 1, d_out)))
        self.n_layers = len(dims) - 1

    def member(self, i: int) -> MLP:
        """A plain (non-ensemble) MLP holding a copy of member i's weights."""
        if self.ensemble is None:
            raise ValueError("member() needs an ensemble MLP")
        dims = [self.weights[0].shape[1]] + [w.shape[2] for w in self.weights]
        net = MLP(dims[0], tuple(dims[1:-1]), dims[-1], None, self.layer_norm, self.activate_final)
        with torch.no_grad():
            for src, dst in (
                (self.weights, net.weights),
                (self.biases, net.biases),
                (self.ln_weights, net.ln_weights),
                (self.ln_biases, net.ln_biases),
            ):
                for a, b in zip(src, dst, strict=True):
                    b.copy_(a[i : i + 1])
        return net.to(self.weights[0].device)

    def _activated(self, i: int) -> bool:
        return i < self.n_layers - 1 or self.activate_final

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        compiling = torch.compiler.is_compiling()
        if self.ensemble is None:
            lead = x.shape[:-1]
            y = x.reshape(-1, x.shape[-1])
            for i in range(self.n_layers):
                w = self.weights[i][0]
                if 1 < w.shape[-1] < SKINNY_OUT and not compiling:  # one output: plain is as fast
                    y = skinny_matmul(y, w) + self.biases[i][0]
                elif compiling:  # see the ensemble branch below
                    y = torch.mm(y, w) + self.biases[i][0]
                else:
                    y = torch.addmm(self.biases[i][0], y, w)
                if self._activated(i):
                    y = F.gelu(y)
                    if self.layer_norm:
                        y = F.layer_norm(y, y.shape[-1:], self.ln_weights[i][0, 0], self.ln_biases[i][0, 0])
            return y.reshape(*lead, y.shape[-1])
        e = self.ensemble
        y = x.unsqueeze(0).expand(e, *x.shape) if x.dim() == 2 else x
        if y.shape[0] != e:
            raise ValueError(f"ensemble input has {y.shape[0]} members, expected {e}")
        for i in range(self.n_layers):
            if self.weights[i].shape[-1] < SKINNY_OUT and not compiling:
                y = skinny_matmul(y, self.weights[i]) + self.biases[i]
            elif compiling:
                # Compiled (trainer's fast update): the bias is its own add, which inductor fuses
                # with its neighbours; baddbmm/addmm first copy the broadcast bias into the output
                # (~4% of a compiled GC-IQL step). Same values up to rounding.
                y = torch.matmul(y, self.weights[i]) + self.biases[i]
            else:
                y = torch.baddbmm(self.biases[i], y, self.weights[i])
            if self._activated(i):
                y = F.gelu(y)
                if self.layer_norm:
                    y = torch.addcmul(self.ln_biases[i], F.layer_norm(y, y.shape[-1:]), self.ln_weights[i])
        return y


class GaussianHead(nn.Module):
    """Diagonal Gaussian on top of an MLP trunk.

    `state_dependent_std=False` (the OGBench/HIQL actor default) learns one
    log-std vector shared by all inputs; True predicts it (VAE encoders).
    log-std is clipped to [log_std_min, log_std_max]. `layer_norm=False`: a trunk without LayerNorm
    (OGBench's actors; the agents' `actor_layer_norm` field).
    """

    def __init__(
        self,
        in_dim: int,
        hidden: tuple[int, ...],
        out_dim: int,
        state_dependent_std: bool,
        log_std_min: float = -5.0,
        log_std_max: float = 2.0,
        layer_norm: bool = True,
    ) -> None:
        super().__init__()
        self.out_dim = out_dim
        self.state_dependent_std = state_dependent_std
        self.log_std_min = log_std_min
        self.log_std_max = log_std_max
        out = 2 * out_dim if state_dependent_std else out_dim
        self.trunk = MLP(in_dim, hidden, out, layer_norm=layer_norm)
        if not state_dependent_std:
            self.log_std = nn.Parameter(torch.zeros(out_dim))

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Return (mean, log_std), both [..., out_dim]."""
        y = self.trunk(x)
        if self.state_dependent_std:
            mean, log_std = y.split(self.out_dim, dim=-1)
        else:
            mean, log_std = y, self.log_std.expand_as(y)
        return mean, log_std.clamp(self.log_std_min, self.log_std_max)


def gaussian_log_prob(x: torch.Tensor, mean: torch.Tensor, log_std: torch.Tensor) -> torch.Tensor:
    """log N(x; mean, diag(exp(log_std)²)) summed over the last dimension."""
    z = (x - mean) * torch.exp(-log_std)
    return (-0.5 * z.square() - log_std - 0.5 * math.log(2 * math.pi)).sum(-1)


@torch.no_grad()
def soft_update(target: nn.Module, online: nn.Module, tau: float) -> None:
    """target ← (1 − tau)·target + tau·online, in place, for every parameter."""
    t_params = list(target.parameters())
    o_params = list(online.parameters())
    torch._foreach_lerp_(t_params, o_params, tau)


def count_parameters(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())
