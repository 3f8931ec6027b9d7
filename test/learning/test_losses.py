"""Loss pieces and networks against independently computed values (Python, NumPy, torch.distributions)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from tdsg_learning.nn import losses
from tdsg_learning.nn.nets import MLP, GaussianHead, gaussian_log_prob, soft_update
from tdsg_learning.nn.td_repr import ensemble_value_loss

torch.set_num_threads(1)


def test_expectile_loss_matches_definition():
    x = [-2.0, -0.5, 0.0, 0.3, 1.7]
    for tau in (0.5, 0.7, 0.9):
        got = losses.expectile_loss(torch.tensor(x), tau).tolist()
        # ℓ²_τ(x) = |τ − 1(x < 0)| x², written out by hand.
        want = [(abs(tau - (1.0 if v < 0 else 0.0))) * v * v for v in x]
        assert got == pytest.approx(want, rel=1e-6)


def test_expectile_loss_sign_override_uses_other_tensor():
    diff = torch.tensor([1.0, -1.0, 2.0])
    sign = torch.tensor([-1.0, 1.0, -0.1])
    got = losses.expectile_loss(diff, 0.9, sign).tolist()
    assert got == pytest.approx([0.1 * 1.0, 0.9 * 1.0, 0.1 * 4.0])


def test_expectile_minimiser_is_the_expectile():
    # The τ-expectile m of samples y solves Σ |τ − 1(y < m)| (y − m) = 0; gradient descent on the
    # loss must land there.
    rng = np.random.default_rng(0)
    y = rng.normal(size=2000)
    tau = 0.9
    m = torch.zeros((), requires_grad=True)
    opt = torch.optim.SGD([m], lr=0.5)
    yt = torch.tensor(y, dtype=torch.float32)
    for _ in range(500):
        opt.zero_grad()
        losses.expectile_loss(yt - m, tau).mean().backward()
        opt.step()
    # Solve the first-order condition by bisection (independent of torch).
    lo, hi = -5.0, 5.0
    for _ in range(80):
        mid = 0.5 * (lo + hi)
        w = np.where(y < mid, 1 - tau, tau)
        if np.sum(w * (y - mid)) > 0:
            lo = mid
        else:
            hi = mid
    assert float(m.detach()) == pytest.approx(0.5 * (lo + hi), abs=1e-3)


def _kl_numpy(mq, sq, mp, sp):
    # KL(N(mq, sq²) ‖ N(mp, sp²)) per dimension, summed; textbook formula.
    return float(np.sum(np.log(sp / sq) + (sq**2 + (mq - mp) ** 2) / (2 * sp**2) - 0.5))


def test_gaussian_kl_closed_form_and_monte_carlo():
    rng = np.random.default_rng(1)
    mq, mp = rng.normal(size=3), rng.normal(size=3)
    lq, lp = rng.normal(scale=0.3, size=3), rng.normal(scale=0.3, size=3)
    got = float(losses.gaussian_kl(*(torch.tensor(v) for v in (mq, lq, mp, lp))))
    assert got == pytest.approx(_kl_numpy(mq, np.exp(lq), mp, np.exp(lp)), rel=1e-9)
    # Monte Carlo E_q[log q − log p].
    z = mq + np.exp(lq) * rng.normal(size=(400_000, 3))

    def logpdf(z, m, s):
        return np.sum(-0.5 * ((z - m) / s) ** 2 - np.log(s) - 0.5 * np.log(2 * np.pi), -1)

    mc = np.mean(logpdf(z, mq, np.exp(lq)) - logpdf(z, mp, np.exp(lp)))
    assert got == pytest.approx(mc, abs=0.02)


def test_kl_balance_value_and_gradient_split():
    beta, kappa = 0.1, 0.8
    rng = np.random.default_rng(2)
    vals = [torch.tensor(rng.normal(size=(4, 10)), requires_grad=True) for _ in range(4)]
    mq, lq, mp, lp = vals
    out = losses.kl_balance(mq, lq, mp, lp, beta, kappa)
    # Value: β·KL (the two terms are the same number, weighted (1 − κ) and κ).
    want = [
        beta
        * _kl_numpy(
            *(v.detach().numpy()[i] for v in (mq,)),
            np.exp(lq.detach().numpy()[i]),
            mp.detach().numpy()[i],
            np.exp(lp.detach().numpy()[i]),
        )
        for i in range(4)
    ]
    assert out.detach().numpy() == pytest.approx(np.array(want), rel=1e-9)
    # Gradients: posterior gets β(1 − κ)·∂KL, prior gets βκ·∂KL.
    out.sum().backward()
    ref = [v.detach().clone().requires_grad_(True) for v in vals]
    losses.gaussian_kl(*ref).sum().backward()
    for v, r in zip(vals[:2], ref[:2], strict=True):
        assert torch.allclose(v.grad, beta * (1 - kappa) * r.grad)
    for v, r in zip(vals[2:], ref[2:], strict=True):
        assert torch.allclose(v.grad, beta * kappa * r.grad)


def test_intrinsic_reward_is_inner_product():
    rng = np.random.default_rng(3)
    h, h2, sub = rng.normal(size=(3, 5, 32))
    d = (sub - h) / np.linalg.norm(sub - h, axis=-1, keepdims=True)
    got = losses.intrinsic_reward(torch.tensor(h), torch.tensor(h2), losses.unit(torch.tensor(sub - h)))
    want = [sum((h2[i, j] - h[i, j]) * d[i, j] for j in range(32)) for i in range(5)]
    assert got.numpy() == pytest.approx(np.array(want), rel=1e-9)


def test_awr_weights_and_td_value():
    adv = torch.tensor([-1.0, 0.0, 0.5, 2.0])
    assert losses.awr_weights(adv, 3.0, 100.0).tolist() == pytest.approx(
        [math.exp(-3.0), 1.0, math.exp(1.5), 100.0]
    )
    a, b = torch.tensor([[0.0, 3.0]]), torch.tensor([[4.0, 0.0]])
    assert float(losses.td_value(a, b)) == pytest.approx(-5.0)


def test_ensemble_value_loss_by_hand():
    v = torch.tensor([[-1.0, -2.0], [-1.5, -0.5]])  # [E=2, B=2]
    nvt = torch.tensor([[-1.0, -1.0], [-3.0, 0.0]])
    vt = torch.tensor([[-2.0, -2.0], [-2.0, -2.0]])
    r = torch.tensor([-1.0, 0.0])
    mask = torch.tensor([1.0, 0.0])
    got = float(ensemble_value_loss(v, nvt, vt, r, mask, 0.9, 0.8, "td_error"))
    total = 0.0
    for e in range(2):
        per = []
        for i in range(2):
            x = float(r[i] + 0.9 * mask[i] * nvt[e, i] - v[e, i])
            per.append((0.8 if x >= 0 else 0.2) * x * x)
        total += sum(per) / 2
    assert got == pytest.approx(total)


def test_ensemble_mlp_equals_its_members_and_plain_mlp_math():
    torch.manual_seed(0)
    net = MLP(5, (16, 8), 3, ensemble=3)
    x = torch.randn(7, 5)
    out = net(x)
    assert out.shape == (3, 7, 3)
    for i in range(3):
        assert torch.allclose(net.member(i)(x), out[i], atol=1e-6)
    # Member 0 by hand: Linear → GELU → LayerNorm, twice, then Linear.
    y = x
    for k in range(2):
        y = y @ net.weights[k][0] + net.biases[k][0]
        y = torch.nn.functional.gelu(y)
        mu, var = y.mean(-1, keepdim=True), y.var(-1, unbiased=False, keepdim=True)
        y = (y - mu) / torch.sqrt(var + 1e-5) * net.ln_weights[k][0] + net.ln_biases[k][0]
    y = y @ net.weights[2][0] + net.biases[2][0]
    assert torch.allclose(y, out[0], atol=1e-5)
    # Per-member inputs [E, B, in].
    xs = torch.randn(3, 4, 5)
    out2 = net(xs)
    for i in range(3):
        assert torch.allclose(net.member(i)(xs[i]), out2[i], atol=1e-6)


def test_gaussian_log_prob_and_head():
    torch.manual_seed(0)
    m, ls, x = torch.randn(6, 4), torch.randn(6, 4) * 0.3, torch.randn(6, 4)
    want = torch.distributions.Normal(m, ls.exp()).log_prob(x).sum(-1)
    assert torch.allclose(gaussian_log_prob(x, m, ls), want, atol=1e-5)
    head = GaussianHead(3, (8,), 2, state_dependent_std=True, log_std_min=-1.0, log_std_max=0.5)
    with torch.no_grad():
        head.trunk.biases[-1][0, 0, 2:] = 10.0  # push the log-std output far above the clip
    _, log_std = head(torch.randn(5, 3))
    assert torch.all(log_std == 0.5)


def test_soft_update():
    a, b = MLP(2, (3,), 1), MLP(2, (3,), 1)
    before = [p.clone() for p in a.parameters()]
    soft_update(a, b, 0.25)
    for p0, pa, pb in zip(before, a.parameters(), b.parameters(), strict=True):
        assert torch.allclose(pa, 0.75 * p0 + 0.25 * pb)


@pytest.mark.parametrize("compiled", [False, True])
def test_skinny_layers_equal_the_plain_product_and_its_gradients(compiled):
    """nets.skinny_matmul (layers with few outputs, in MKL's fast operand layouts; issue 29) computes
    y @ w and both gradients as the plain product does, eager and compiled, one network and ensemble."""
    from tdsg_learning.nn.nets import skinny_matmul

    torch.manual_seed(0)
    fn = torch.compile(skinny_matmul, dynamic=False) if compiled else skinny_matmul
    for y_shape, w_shape in (((64, 32), (32, 10)), ((2, 64, 32), (2, 32, 1)), ((2, 64, 32), (2, 32, 3))):
        y = torch.randn(*y_shape, requires_grad=True)
        w = torch.randn(*w_shape, requires_grad=True)
        g = torch.randn(*y_shape[:-1], w_shape[-1])
        want = torch.matmul(y, w)
        want_grads = torch.autograd.grad(want, (y, w), g)
        got = fn(y, w)
        torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-5)
        for a, b in zip(torch.autograd.grad(got, (y, w), g), want_grads, strict=True):
            torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-5)


def test_actor_layer_norm_switch_drops_only_the_actor_layernorm():
    """GaussianHead(layer_norm=False): a trunk without LayerNorm parameters (OGBench's actors)."""
    with_ln = GaussianHead(4, (8, 8), 2, state_dependent_std=False)
    without = GaussianHead(4, (8, 8), 2, state_dependent_std=False, layer_norm=False)
    assert len(with_ln.trunk.ln_weights) == 2 and len(without.trunk.ln_weights) == 0
    from tdsg_learning.agents import gcbc

    assert gcbc.config_for("tiny", "pointmaze-umaze").actor_layer_norm  # the default is unchanged
    nets = gcbc.build_networks(gcbc.config_for("tiny", "pointmaze-umaze", actor_layer_norm=False), 4, 2)
    assert len(nets["actor"].trunk.ln_weights) == 0
    with pytest.raises(ValueError, match="actor_layer_norm"):
        gcbc.config_for("tiny", "visual-pointmaze-umaze", encoder="small", actor_layer_norm=False)
