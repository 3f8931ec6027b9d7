"""TDSG's losses, one short function per equation of the paper, and the index helpers they share.

Part of the TDSG agent (`tdsg_learning.agents.tdsg`, whose `stages` draw the batches and compose
these into updates; `tdsg_policy` uses `nearest_rows` too).
"""

from __future__ import annotations

import torch
from torch import nn

from tdsg_learning.agents.base import Batch, Info
from tdsg_learning.agents.tdsg_config import Config
from tdsg_learning.data.sampling import GCDataset
from tdsg_learning.nn import body_frame
from tdsg_learning.nn.losses import awr_weights, expectile_loss, intrinsic_reward, unit
from tdsg_learning.nn.nets import MLP, GaussianHead, gaussian_log_prob
from tdsg_learning.nn.td_repr import ensemble_value_loss, psi_loss
from tdsg_learning.nn.vae import SubgoalVAE


def cap_at_goal(
    data: GCDataset, idx: torch.Tensor, goal: torch.Tensor, sub: torch.Tensor, sub_a: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """(sub, its target) with the goal in both wherever the goal is a state of idx's own trajectory
    that comes before the subgoal: the high level then learns to stop at a near goal."""
    before = (goal >= idx) & (goal <= data.ends[idx]) & (goal < sub)
    return torch.where(before, goal, sub), torch.where(before, goal, sub_a)


def nearest_rows(points: torch.Tensor, centres: torch.Tensor, chunk: int = 65536) -> torch.Tensor:
    """For each row of `points`, the index of the nearest row of `centres` (Euclidean), chunked."""
    c2 = centres.square().sum(-1)
    out = []
    for i in range(0, points.shape[0], chunk):
        p = points[i : i + chunk]
        d = c2[None, :] - 2.0 * p @ centres.T  # ‖p‖² is constant per row
        out.append(d.argmin(-1))
    return torch.cat(out)


# -- losses: each a function of the networks and a batch, returning (loss, info) ----------------------
# Batches are the dicts drawn in `stages` (keys documented there); info values are 0-d tensors.


def psi_batch_loss(psi: MLP, psi_t: MLP, b: Batch, cfg: Config) -> tuple[torch.Tensor, Info]:
    """ψ, Eq. 3-4 (td_repr.psi_loss) on a ψ batch (s, s_next, g, success)."""
    return psi_loss(
        psi,
        psi_t,
        b["s"],
        b["s_next"],
        b["g"],
        b["success"],
        cfg.discount,
        cfg.psi_expectile,
        cfg.psi_expectile_sign,
    )


def vae_batch_loss(vae: SubgoalVAE, b: Batch, cfg: Config) -> tuple[torch.Tensor, Info]:
    """Subgoal encoder/decoder, Eq. 6-7, on a VAE batch (h_t, h_sub, h_g, eps, inside)."""
    loss, info = vae.loss(b["h_t"], b["h_sub"], b["h_g"], cfg.vae_beta, cfg.vae_kappa, eps=b["eps"])
    return loss, {**info, "subgoal_in_window": b["inside"].float().mean()}


def high_value_loss(v: torch.Tensor, hv_t: MLP, b: Batch, cfg: Config) -> tuple[torch.Tensor, Info]:
    """High-level value, Eq. 10: V(h_t, h_g) (`v` [E, B], the online ensemble) regresses with the
    expectile τ_high on r + γ·mask·V̄(h_{t+1}, h_g); the reward is on environment states (the goal
    is the state itself: r = 0, mask = 0)."""
    h_g = b["h_g"]
    with torch.no_grad():
        if cfg.high_expectile_sign == "target_advantage":
            n = h_g.shape[0]
            rows = [torch.cat([b["h_next"], h_g], -1), torch.cat([b["h_t"], h_g], -1)]
            both = hv_t(torch.cat(rows, 0)).squeeze(-1)
            nv_t, v_t = both[:, :n], both[:, n:]
        else:  # V̄(h_t, h_g) is only needed by the code's sign variant
            nv_t = v_t = hv_t(torch.cat([b["h_next"], h_g], -1)).squeeze(-1)
    success = b["success"]
    loss = ensemble_value_loss(
        v,
        nv_t,
        v_t,
        success - 1.0,
        1.0 - success,
        cfg.discount,
        cfg.high_expectile,
        cfg.high_expectile_sign,
    )
    return loss, {"high_value_loss": loss.detach(), "high_v": v.detach().mean()}


def high_actor_loss(
    actor_out: tuple[torch.Tensor, torch.Tensor],
    v: torch.Tensor,
    hv: MLP,
    vae: SubgoalVAE | None,
    b: Batch,
    cfg: Config,
) -> tuple[torch.Tensor, Info]:
    """High-level actor, Eq. 8-9: AWR of π^h (`actor_out` = its (mean, log_std) at (h_t, h_g))
    toward the posterior mean z of the nearest anchor of the TD-aware subgoal (the anchor's h when
    the VAE is off), weight exp(β_high·A), A = V(h_anchor, h_g) − V(h_t, h_g) (`v`, online)."""
    h_t, h_g, h_a = b["h_t"], b["h_g"], b["h_sub_a"]
    mean, log_std = actor_out
    with torch.no_grad():
        adv = hv(torch.cat([h_a, h_g], -1)).squeeze(-1).mean(0) - v.detach().mean(0)
        w = awr_weights(adv, cfg.high_beta, cfg.awr_max_weight)
        target = vae.encode(h_t, h_a, h_g)[0] if vae is not None else h_a
    loss = -(w * gaussian_log_prob(target, mean, log_std)).mean()
    return loss, {"high_actor_loss": loss.detach(), "high_adv": adv.mean()}


@torch.no_grad()
def low_directions(
    actor_out: tuple[torch.Tensor, torch.Tensor], vae: SubgoalVAE | None, b: Batch, cfg: Config
) -> tuple[torch.Tensor, torch.Tensor]:
    """(the low-level actor's direction, the critics' direction), unit vectors in TD space.

    Actor, by the strategy of Table 4: "policy" decodes a sample (Eq. 12) or the mean (Eq. 18) of
    π^h; "dataset" points at the TD-aware subgoal (Eq. 17); "uniform" is random. Critics: toward
    a random dataset state (§7.1)."""
    h_t = b["h_t"]
    if cfg.direction == "policy":
        mean, log_std = actor_out[0].detach(), actor_out[1].detach()
        z = mean + torch.exp(log_std) * b["eps"] if cfg.direction_sample else mean
        h_hat = vae.decode(z, h_t, b["h_g"]) if vae is not None else z
        dir_actor = unit(h_hat - h_t)
    elif cfg.direction == "dataset":
        dir_actor = unit(b["h_sub"] - h_t)
    else:
        dir_actor = b["dir_uniform"]
    if cfg.ego:  # the actor is conditioned on the subgoal state itself: its advantage is along it
        dir_actor = unit(b["h_sub"] - h_t)
    if cfg.low_hindsight > 0:  # toward the state the data action leads to (its own subgoal)
        dir_actor = torch.where(b["hindsight"], unit(b["h_sub"] - h_t), dir_actor)
    return dir_actor, unit(b["h_rand"] - h_t)


@torch.no_grad()
def low_targets(
    lq_t: MLP, lv: MLP, b: Batch, dir_actor: torch.Tensor, dir_critic: torch.Tensor
) -> dict[str, torch.Tensor]:
    """Every no-gradient value the low level needs, in one call of the target Q and one of V:
    min_i Q̄_i(s, a, ·) and V at the critics' direction (Q/V targets) and at the actor's (its
    advantage), and the intrinsic reward along the critics' direction (Eq. 11)."""
    s, a = b["s"], b["a"]
    n = s.shape[0]
    q = lq_t(torch.cat([torch.cat([s, a, dir_critic], -1), torch.cat([s, a, dir_actor], -1)], 0))
    q = q.squeeze(-1).min(0).values
    v = lv(torch.cat([torch.cat([b["s_next"], dir_critic], -1), torch.cat([s, dir_actor], -1)], 0))
    v = v.squeeze(-1)
    return {
        "reward": intrinsic_reward(b["h_t"], b["h_next"], dir_critic),
        "q_critic": q[:n],
        "q_actor": q[n:],
        "v_next": v[:n],
        "v_actor": v[n:],
    }


def low_critic_loss(
    lq: MLP, lv: MLP, b: Batch, dir_critic: torch.Tensor, tg: dict[str, torch.Tensor], cfg: Config
) -> tuple[torch.Tensor, Info]:
    """Low-level critics: V(s, dir) regresses with the expectile τ_low on min_i Q̄_i(s, a, dir)
    (Eq. 15); each Q_i(s, a, dir) on r + γ·V(s′, dir) (Eq. 16). `tg` = low_targets(...)."""
    s = b["s"]
    v = lv(torch.cat([s, dir_critic], -1)).squeeze(-1)
    loss_v = expectile_loss(tg["q_critic"] - v, cfg.low_expectile).mean()
    q = lq(torch.cat([s, b["a"], dir_critic], -1)).squeeze(-1)
    loss_q = (tg["reward"] + cfg.discount * tg["v_next"] - q).square().mean(-1).sum()
    return loss_v + loss_q, {
        "low_v_loss": loss_v.detach(),
        "low_q_loss": loss_q.detach(),
        "intrinsic_reward": tg["reward"].mean(),
    }


def low_actor_loss(
    la: GaussianHead, b: Batch, dir_actor: torch.Tensor, tg: dict[str, torch.Tensor], cfg: Config
) -> tuple[torch.Tensor, Info]:
    """Low-level actor, Eq. 13-14: AWR of π^ℓ(a | s, dir) with weight
    exp(β_low·(min_i Q̄_i(s, a, dir) − V(s, dir))). `tg` = low_targets(...)."""
    a = b["a"]
    adv = tg["q_actor"] - tg["v_actor"]
    if cfg.low_adv_norm:
        adv = adv / (adv.std() + 1e-6)
    w = awr_weights(adv, cfg.low_beta, cfg.awr_max_weight)
    x = body_frame.actor_input(b["s"], b["w"]) if cfg.ego else torch.cat([b["s"], dir_actor], -1)
    mean, log_std = la(x)
    loss = -(w * gaussian_log_prob(a, mean, log_std)).mean()
    return loss, {
        "low_actor_loss": loss.detach(),
        "low_adv": adv.mean(),
        "low_actor_mse": (mean.detach() - a).square().mean(),
    }


def policies_loss(nets: dict[str, nn.Module], b: Batch, cfg: Config) -> tuple[torch.Tensor, Info]:
    """The policies stage (Alg. 3): high level (Eq. 8-10) and low level (Eq. 11, 13-16) in one graph.

    V(h_t, h_g) and π^h(h_t, h_g) are evaluated once and shared: the value by its loss and the
    actor's advantage, the actor's output by its loss and the low level's direction."""
    hv, hv_t, ha = nets["high_value"], nets["high_value_target"], nets["high_actor"]
    vae: SubgoalVAE | None = nets.get("vae") if cfg.use_subgoal_vae else None  # type: ignore[assignment]
    hg_in = torch.cat([b["h_t"], b["h_g"]], -1)
    v = hv(hg_in).squeeze(-1)
    actor_out = ha(hg_in)
    l_hv, i_hv = high_value_loss(v, hv_t, b, cfg)  # type: ignore[arg-type]
    l_ha, i_ha = high_actor_loss(actor_out, v, hv, vae, b, cfg)  # type: ignore[arg-type]
    dir_actor, dir_critic = low_directions(actor_out, vae, b, cfg)
    tg = low_targets(nets["low_q_target"], nets["low_v"], b, dir_actor, dir_critic)  # type: ignore[arg-type]
    l_lc, i_lc = low_critic_loss(nets["low_q"], nets["low_v"], b, dir_critic, tg, cfg)  # type: ignore[arg-type]
    l_la, i_la = low_actor_loss(nets["low_actor"], b, dir_actor, tg, cfg)  # type: ignore[arg-type]
    info = {**i_hv, **i_ha, **i_lc, **i_la, "subgoal_in_window": b["inside"].float().mean()}
    order = ("high_value_loss", "high_actor_loss", "low_v_loss", "low_q_loss", "low_actor_loss")
    return l_hv + l_ha + l_lc + l_la, {**{k: info[k] for k in order}, **info}
