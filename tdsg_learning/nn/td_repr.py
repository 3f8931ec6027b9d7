"""Temporal distance representation ψ (Eq. 3-4) and the dataset-wide precompute of h = ψ(s).

ψ is an E-member ensemble MLP (fused, see nets.MLP) mapping a state to a
`dim`-vector; V_i(s, g) = −‖ψ_i(s) − ψ_i(g)‖. Every member is fit with the
expectile loss of Eq. 4 against its own target-network member. h = ψ_0(s)
(member 0) is the TD state used by every later stage and by the policy.
"""

from __future__ import annotations

import torch

from tdsg_learning.nn.losses import expectile_loss, td_value
from tdsg_learning.nn.nets import MLP

# The sides of the expectile asymmetry `ensemble_value_loss` knows (agents check their config fields
# against these before training).
EXPECTILE_SIGNS = ("td_error", "target_advantage")


def build_psi(obs_dim: int, hidden: tuple[int, ...], dim: int, ensemble: int) -> MLP:
    return MLP(obs_dim, hidden, dim, ensemble=ensemble)


def ensemble_value_loss(
    v: torch.Tensor,
    next_v_target: torch.Tensor,
    v_target: torch.Tensor,
    reward: torch.Tensor,
    mask: torch.Tensor,
    discount: float,
    expectile: float,
    sign: str,
) -> torch.Tensor:
    """Action-free expectile value regression for an ensemble (Eq. 4 and Eq. 10).

    v, next_v_target, v_target: [E, B]. Member i regresses on
    r + γ·mask·V̄_i(s′, g). `sign` picks the side of the expectile asymmetry:
    "td_error" uses each member's own error x (the paper, ℓ²_τ(x)); "target_advantage"
    uses r + γ·mask·min_j V̄_j(s′, g) − mean_j V̄_j(s, g) (the HILP/TDSG code).
    Returns the sum over members of the batch-mean loss.
    """
    q = reward + discount * mask * next_v_target
    diff = q - v
    if sign == "td_error":
        s = None
    elif sign == "target_advantage":
        adv = reward + discount * mask * next_v_target.min(0).values - v_target.mean(0)
        s = adv.expand_as(diff)
    else:
        raise ValueError(f"expectile sign must be one of {EXPECTILE_SIGNS}, got {sign!r}")
    return expectile_loss(diff, expectile, s).mean(-1).sum()


def psi_loss(
    psi: MLP,
    psi_target: MLP,
    s: torch.Tensor,
    s_next: torch.Tensor,
    g: torch.Tensor,
    success: torch.Tensor,
    discount: float,
    expectile: float,
    sign: str,
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """Eq. 4 on a batch: r = −1{s ≠ g}, the bootstrap masked at success (s = g)."""
    b = s.shape[0]
    reward = success - 1.0
    mask = 1.0 - success
    with torch.no_grad():
        # One fused call for every target value; V̄(s, g) only feeds the code's sign variant.
        rows = [s_next, g, s] if sign == "target_advantage" else [s_next, g]
        phi_t = psi_target(torch.cat(rows, 0))  # [E, 2B or 3B, D]
        next_v_t = td_value(phi_t[:, :b], phi_t[:, b : 2 * b])
        v_t = td_value(phi_t[:, 2 * b :], phi_t[:, b : 2 * b]) if sign == "target_advantage" else next_v_t
    phi = psi(torch.cat([s, g], 0))
    v = td_value(phi[:, :b], phi[:, b:])
    loss = ensemble_value_loss(v, next_v_t, v_t, reward, mask, discount, expectile, sign)
    return loss, {"loss": loss.detach(), "v_mean": v.detach().mean(), "v_min": v.detach().min()}


@torch.inference_mode()
def precompute(psi: MLP, observations: torch.Tensor, member: int = 0, chunk: int = 65536) -> torch.Tensor:
    """h = ψ_member(s) for every row of `observations`, in chunks (bounded memory)."""
    net = psi.member(member) if psi.ensemble is not None else psi
    out = [net(observations[i : i + chunk]) for i in range(0, observations.shape[0], chunk)]
    return torch.cat(out, 0).clone()
