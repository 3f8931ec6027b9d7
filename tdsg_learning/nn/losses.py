"""Loss pieces shared by TDSG and the baselines; each a small pure function of tensors.

Equation numbers refer to the TDSG paper (../shared/paper/tdsg-paper.txt).
"""

from __future__ import annotations

import torch


def expectile_loss(diff: torch.Tensor, tau: float, sign: torch.Tensor | None = None) -> torch.Tensor:
    """Element-wise expectile loss ℓ²_τ(x) = |τ − 1(x < 0)|·x² (Eq. 4).

    `sign` (default: `diff` itself) decides which side of the asymmetry a
    sample falls on; the HILP/TDSG code uses the target network's advantage
    there, which is offered as an option by passing it.
    """
    s = diff if sign is None else sign
    weight = torch.where(s < 0, 1.0 - tau, tau)
    return weight * diff.square()


def td_value(phi_s: torch.Tensor, phi_g: torch.Tensor) -> torch.Tensor:
    """V(s, g) = −‖ψ(s) − ψ(g)‖₂ (Eq. 3), with the square root kept away from 0 for finite gradients."""
    return -torch.sqrt(torch.clamp((phi_s - phi_g).square().sum(-1), min=1e-6))


def gaussian_kl(
    mean_q: torch.Tensor, log_std_q: torch.Tensor, mean_p: torch.Tensor, log_std_p: torch.Tensor
) -> torch.Tensor:
    """KL(q ‖ p) between diagonal Gaussians, summed over the last dimension."""
    var_q = torch.exp(2 * log_std_q)
    var_p = torch.exp(2 * log_std_p)
    return (log_std_p - log_std_q + (var_q + (mean_q - mean_p).square()) / (2 * var_p) - 0.5).sum(-1)


def kl_balance(
    mean_q: torch.Tensor,
    log_std_q: torch.Tensor,
    mean_p: torch.Tensor,
    log_std_p: torch.Tensor,
    beta: float,
    kappa: float,
) -> torch.Tensor:
    """KL balancing (Eq. 6-7, DreamerV2): β·[(1 − κ)·KL(q ‖ sg p) + κ·KL(sg q ‖ p)], per sample.

    The posterior q is pulled toward the prior with weight β(1 − κ); the prior
    is trained toward the posterior with the larger weight βκ.
    """
    kl_post = gaussian_kl(mean_q, log_std_q, mean_p.detach(), log_std_p.detach())
    kl_prior = gaussian_kl(mean_q.detach(), log_std_q.detach(), mean_p, log_std_p)
    return beta * ((1.0 - kappa) * kl_post + kappa * kl_prior)


def awr_weights(advantage: torch.Tensor, beta: float, max_weight: float = 100.0) -> torch.Tensor:
    """exp(β·A) clipped at `max_weight` (Eq. 8, 13), without gradient."""
    return torch.exp(advantage.detach() * beta).clamp(max=max_weight)


UNIT_EPS = 1e-6  # below this norm a direction is not scaled up (a zero vector stays zero)


def unit(v: torch.Tensor, eps: float = UNIT_EPS) -> torch.Tensor:
    """v / ‖v‖ along the last dimension (a zero vector stays zero)."""
    return v / torch.clamp(v.norm(dim=-1, keepdim=True), min=eps)


def intrinsic_reward(h: torch.Tensor, h_next: torch.Tensor, direction: torch.Tensor) -> torch.Tensor:
    """r = ⟨h_{t+1} − h_t, h_dir⟩ (Eq. 11); `direction` is a unit vector."""
    return ((h_next - h) * direction).sum(-1)
