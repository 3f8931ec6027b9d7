"""nn/inference: the numpy forward equals the torch MLP (folded LayerNorm, split first layer, erf)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from tdsg_learning.nn.inference import NumpyMLP, erf, gelu
from tdsg_learning.nn.nets import MLP

torch.set_num_threads(1)


def _randomised(mlp: MLP, seed: int) -> MLP:
    """Non-trivial LayerNorm affines and biases, so folding them into the next layer is tested."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in [*mlp.biases, *mlp.ln_weights, *mlp.ln_biases]:
            p.copy_(torch.randn(p.shape, generator=g))
    return mlp.eval()


def test_erf_against_math_erf():
    x = np.linspace(-6.0, 6.0, 20001).astype(np.float32)
    ref = np.array([math.erf(float(v)) for v in x])
    # 1.5e-7 in exact arithmetic, plus float32 rounding.
    assert np.abs(erf(x) - ref).max() <= 6e-7
    assert erf(x).dtype == np.float32
    ref_gelu = np.array([0.5 * float(v) * (1 + math.erf(float(v) / math.sqrt(2))) for v in x])
    torch_error = np.abs(torch.nn.functional.gelu(torch.from_numpy(x)).numpy() - ref_gelu).max()
    assert np.abs(gelu(x) - ref_gelu).max() <= max(6e-7, 2 * torch_error)  # as close as torch's own


@pytest.mark.parametrize(
    ("layer_norm", "activate_final"), [(True, False), (False, False), (True, True), (False, True)]
)
def test_forward_matches_torch(layer_norm, activate_final):
    torch.manual_seed(0)
    mlp = _randomised(MLP(10, (64, 48), 7, layer_norm=layer_norm, activate_final=activate_final), 1)
    x = np.random.default_rng(0).normal(size=(5, 10)).astype(np.float32) * 3
    with torch.inference_mode():
        ref = mlp(torch.from_numpy(x)).numpy()
    out = NumpyMLP(mlp)(x)
    assert out.dtype == np.float32 and out.shape == (5, 7)
    np.testing.assert_allclose(out, ref, atol=1e-5, rtol=1e-5)


def test_split_first_layer_equals_the_concatenated_input():
    mlp = _randomised(MLP(3 + 4 + 5, (32,), 6), 2)
    net = NumpyMLP(mlp, split=(3, 4, 5))
    rng = np.random.default_rng(1)
    a, b, c = (rng.normal(size=(2, n)).astype(np.float32) for n in (3, 4, 5))
    whole = net(np.concatenate([a, b, c], -1))
    parts = net.first([net.partial(0, a), net.partial(1, b), net.partial(2, c)])
    np.testing.assert_allclose(parts, whole, atol=1e-5)


def test_ensemble_member_and_bad_split():
    ens = _randomised(MLP(4, (16,), 3, ensemble=2), 3)
    x = np.random.default_rng(2).normal(size=(3, 4)).astype(np.float32)
    with torch.inference_mode():
        ref = ens(torch.from_numpy(x))[1].numpy()
    np.testing.assert_allclose(NumpyMLP(ens.member(1))(x), ref, atol=1e-5)
    with pytest.raises(ValueError, match="plain MLP"):
        NumpyMLP(ens)
    with pytest.raises(ValueError, match="does not sum"):
        NumpyMLP(ens.member(0), split=(2, 1))
