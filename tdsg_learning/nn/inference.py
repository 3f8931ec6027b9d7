"""One-observation inference in numpy, for the deployed nodes' per-step calls.

A planner or controller answers one observation at a time. Through torch, each of a 2×256 MLP's
~10 ops costs a dispatcher round trip (9-20 µs each on this project's CPUs), so the planner's
three networks took ~1.2 ms per step. Small numpy ops cost 1-3 µs. This module also does less
work:
- LayerNorm's affine (γ, β) is folded into the next layer: (x̂γ + β)W + b = x̂(γW) + (βW + b).
- A first layer whose input is a concatenation [a, b, ...] is split into row blocks. The
  blocks of an input that stays fixed over an episode (ψ(goal)) are computed once.

Exact GELU needs erf, which numpy lacks. `erf` below is Abramowitz & Stegun 7.1.26: absolute
error ≤ 1.5e-7 in exact arithmetic, ≤ 5e-7 in float32 (torch's own float32 GELU is off by up to
3.6e-7). Against the torch forward, outputs agree to ~1e-6 (test/learning/test_inference.py
asserts 1e-5).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from tdsg_learning.nn.nets import MLP

_LN_EPS = 1e-5  # torch.nn.functional.layer_norm's default, the one MLP uses
_SQRT_HALF = np.float32(np.sqrt(0.5))
# Abramowitz & Stegun 7.1.26 (float32 constants, so no op upcasts to float64).
_P = np.float32(0.3275911)
_A = tuple(np.float32(a) for a in (1.061405429, -1.453152027, 1.421413741, -0.284496736, 0.254829592))


def erf(x: np.ndarray) -> np.ndarray:
    """erf(x), elementwise, float32 in and out (|error| ≤ 5e-7)."""
    a = np.abs(x)
    t = 1.0 / (1.0 + _P * a)
    poly = _A[0]
    for c in _A[1:]:
        poly = poly * t + c
    y = 1.0 - poly * t * np.exp(-a * a)
    return np.copysign(y, x)


def gelu(x: np.ndarray) -> np.ndarray:
    """Exact (erf) GELU, as torch.nn.functional.gelu computes by default."""
    return 0.5 * x * (1.0 + erf(x * _SQRT_HALF))


def layer_norm(x: np.ndarray) -> np.ndarray:
    """LayerNorm over the last axis without the affine part (folded into the next layer)."""
    inv_d = np.float32(1.0 / x.shape[-1])
    xc = x - np.add.reduce(x, axis=-1, keepdims=True) * inv_d
    var = np.add.reduce(xc * xc, axis=-1, keepdims=True) * inv_d
    return xc / np.sqrt(var + np.float32(_LN_EPS))


@dataclass(frozen=True)
class Layer:
    weight: np.ndarray  # [in, out], the previous LayerNorm's γ folded in
    bias: np.ndarray  # [out], the previous LayerNorm's β folded in
    activated: bool  # GELU (then LayerNorm, when `normed`) after the linear map
    normed: bool


class NumpyMLP:
    """A frozen copy of a non-ensemble `MLP` evaluated in float32 numpy.

    `split` gives the widths of the first layer's input blocks (summing to its input width):
    `first(blocks)` then takes the blocks separately, and `partial(i, x)` precomputes block i's
    contribution so a fixed input costs nothing per call.
    """

    def __init__(self, mlp: MLP, split: tuple[int, ...] | None = None) -> None:
        if mlp.ensemble is not None:
            raise ValueError("NumpyMLP takes a plain MLP (use MLP.member(i) for an ensemble member)")
        layers: list[Layer] = []
        gamma = beta = None  # the previous layer's LayerNorm affine, still to fold
        ln = 0
        with torch.no_grad():
            for i in range(mlp.n_layers):
                w = mlp.weights[i][0].detach().to("cpu", torch.float64).numpy()
                b = mlp.biases[i][0, 0].detach().to("cpu", torch.float64).numpy()
                if gamma is not None:
                    b = beta @ w + b
                    w = gamma[:, None] * w
                activated = mlp._activated(i)
                normed = activated and mlp.layer_norm
                gamma = beta = None
                if normed:
                    gamma = mlp.ln_weights[ln][0, 0].detach().to("cpu", torch.float64).numpy()
                    beta = mlp.ln_biases[ln][0, 0].detach().to("cpu", torch.float64).numpy()
                    ln += 1
                layers.append(Layer(w.astype(np.float32), b.astype(np.float32), activated, normed))
        # activate_final with LayerNorm: no layer after it to fold the affine into.
        self._final_affine = None if gamma is None else (gamma.astype(np.float32), beta.astype(np.float32))
        self.layers = layers
        self.in_dim = layers[0].weight.shape[0]
        self.out_dim = layers[-1].weight.shape[1]
        split = split or (self.in_dim,)
        if sum(split) != self.in_dim:
            raise ValueError(f"split {split} does not sum to the first layer's input width {self.in_dim}")
        edges = np.cumsum((0, *split))
        self._blocks = [layers[0].weight[a:b] for a, b in zip(edges[:-1], edges[1:], strict=True)]

    def _rest(self, y: np.ndarray) -> np.ndarray:
        """The forward pass from the first layer's pre-activation `y`."""
        for k, layer in enumerate(self.layers):
            if k > 0:
                y = y @ layer.weight + layer.bias
            if layer.activated:
                y = gelu(y)
                if layer.normed:
                    y = layer_norm(y)
        if self._final_affine is not None:
            y = y * self._final_affine[0] + self._final_affine[1]
        return y

    def __call__(self, x: np.ndarray) -> np.ndarray:
        first = self.layers[0]
        return self._rest(x @ first.weight + first.bias)

    def partial(self, i: int, x: np.ndarray) -> np.ndarray:
        """Block i's share of the first layer's pre-activation (bias included with block 0)."""
        y = x @ self._blocks[i]
        return y + self.layers[0].bias if i == 0 else y

    def first(self, blocks: list[np.ndarray]) -> np.ndarray:
        """The forward pass from precomputed `partial` shares of every block (summed here)."""
        y = blocks[0]
        for b in blocks[1:]:
            y = y + b
        return self._rest(y)
