"""Subgoal encoder/decoder (Eq. 6-7): loss value by hand, and it learns a latent that carries the subgoal."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from tdsg_learning.nn.vae import SubgoalVAE

torch.set_num_threads(1)


def test_loss_value_matches_independent_computation():
    torch.manual_seed(0)
    vae = SubgoalVAE(h_dim=4, z_dim=3, hidden=(16,))
    h_t, h_sub, h_g = torch.randn(3, 5, 4).unbind(0)
    gen = torch.Generator().manual_seed(7)
    loss, info = vae.loss(h_t, h_sub, h_g, beta=0.1, kappa=0.8, generator=gen)
    eps = torch.randn((5, 3), generator=torch.Generator().manual_seed(7)).numpy()
    with torch.no_grad():
        mq, lq = (t.numpy() for t in vae.posterior(torch.cat([h_t, h_sub, h_g], -1)))
        mp, lp = (t.numpy() for t in vae.prior(torch.cat([h_t, h_g], -1)))
        z = mq + np.exp(lq) * eps
        rec = vae.decoder(torch.cat([h_t, h_g, torch.tensor(z)], -1)).numpy()
    recon = 0.5 * np.sum((rec - h_sub.numpy()) ** 2, -1)
    sq, sp = np.exp(lq), np.exp(lp)
    kl = np.sum(np.log(sp / sq) + (sq**2 + (mq - mp) ** 2) / (2 * sp**2) - 0.5, -1)
    # KL balancing: both terms have the value of KL(q‖p); (1 − κ) + κ = 1.
    want = np.mean(recon + 0.1 * kl)
    assert float(loss.detach()) == pytest.approx(float(want), rel=1e-5)
    assert float(info["kl"]) == pytest.approx(float(np.mean(kl)), rel=1e-5)


def test_posterior_encodes_what_the_prior_cannot_know():
    # h_sub = h_t ± 2·e_0 with a coin flip independent of (h_t, h_g): only z can tell the sign.
    torch.manual_seed(0)
    gen = torch.Generator().manual_seed(0)
    vae = SubgoalVAE(h_dim=4, z_dim=2, hidden=(48, 48))
    opt = torch.optim.Adam(vae.parameters(), lr=3e-3)

    def batch(n):
        h_t = torch.randn(n, 4, generator=gen)
        h_g = torch.randn(n, 4, generator=gen)
        sign = torch.randint(0, 2, (n, 1), generator=gen) * 2.0 - 1.0
        return h_t, h_t + 2.0 * sign * torch.eye(4)[0], h_g

    for _ in range(400):
        h_t, h_sub, h_g = batch(128)
        loss, _ = vae.loss(h_t, h_sub, h_g, beta=0.1, kappa=0.8, generator=gen)
        opt.zero_grad()
        loss.backward()
        opt.step()
    h_t, h_sub, h_g = batch(2000)
    with torch.no_grad():
        mq, _ = vae.encode(h_t, h_sub, h_g)
        err_post = (vae.decode(mq, h_t, h_g) - h_sub).norm(dim=-1).mean().item()
        mp, _ = vae.prior(torch.cat([h_t, h_g], -1))
        err_prior = (vae.decode(mp, h_t, h_g) - h_sub).norm(dim=-1).mean().item()
    # Posterior reconstructions are accurate; the prior's mean cannot pick the sign (error ≈ 2).
    assert err_post < 0.5
    assert err_prior > 1.5
