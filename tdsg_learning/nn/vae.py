"""Subgoal encoder/decoder in TD space (§4.2, Eq. 6-7).

posterior q(z | h_t, h_sub, h_g), prior p(z | h_t, h_g): diagonal Gaussians
with predicted log-std clipped to [−5, 2]; decoder p(h_sub | z, h_t, h_g): a
unit-variance Gaussian, so −log p is ½‖ĥ_sub − h_sub‖² up to a constant.
Loss = reconstruction + KL balancing (β, κ) between posterior and prior.
"""

from __future__ import annotations

import torch
from torch import nn

from tdsg_learning.nn.losses import kl_balance
from tdsg_learning.nn.nets import MLP, GaussianHead


class SubgoalVAE(nn.Module):
    def __init__(self, h_dim: int, z_dim: int, hidden: tuple[int, ...]) -> None:
        super().__init__()
        self.h_dim = h_dim
        self.z_dim = z_dim
        self.posterior = GaussianHead(3 * h_dim, hidden, z_dim, state_dependent_std=True)
        self.prior = GaussianHead(2 * h_dim, hidden, z_dim, state_dependent_std=True)
        self.decoder = MLP(2 * h_dim + z_dim, hidden, h_dim)

    def encode(
        self, h_t: torch.Tensor, h_sub: torch.Tensor, h_g: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Posterior (mean, log_std) of z."""
        return self.posterior(torch.cat([h_t, h_sub, h_g], -1))

    def decode(self, z: torch.Tensor, h_t: torch.Tensor, h_g: torch.Tensor) -> torch.Tensor:
        """Decoded subgoal ĥ_sub (the decoder's mean)."""
        return self.decoder(torch.cat([h_t, h_g, z], -1))

    def loss(
        self,
        h_t: torch.Tensor,
        h_sub: torch.Tensor,
        h_g: torch.Tensor,
        beta: float,
        kappa: float,
        generator: torch.Generator | None = None,
        eps: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """Eq. 6-7 on a batch; `eps` [B, z_dim] is the reparameterisation noise (drawn from
        `generator` when not given: a compiled update gets it from the batch instead)."""
        mean_q, log_std_q = self.encode(h_t, h_sub, h_g)
        mean_p, log_std_p = self.prior(torch.cat([h_t, h_g], -1))
        if eps is None:
            eps = torch.randn(mean_q.shape, generator=generator, device=mean_q.device)
        z = mean_q + torch.exp(log_std_q) * eps  # reparameterised sample from q
        recon = 0.5 * (self.decode(z, h_t, h_g) - h_sub).square().sum(-1)
        kl = kl_balance(mean_q, log_std_q, mean_p, log_std_p, beta, kappa)
        loss = (recon + kl).mean()
        with torch.no_grad():
            rmse = torch.sqrt(2 * recon.mean() / self.h_dim)
        return loss, {
            "loss": loss.detach(),
            "recon": recon.detach().mean(),
            "kl": kl.detach().mean() / max(beta, 1e-12),
            "recon_rmse": rmse,
        }
