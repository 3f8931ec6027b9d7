"""HIQL's losses on one batch (agents/hiql.py holds the method: networks, sampling, stages, policy).

The step's no-gradient network outputs come first, from `no_grad_values`: one call per network
(the value target; the online φ and value) with every row they are needed for stacked on the batch
axis, instead of seven separate calls; each loss then reads its rows. Same losses as evaluating
each term on its own, up to float reassociation in the matrix products (test_fast_path).
"""

from __future__ import annotations

from typing import Any

import torch
from torch import nn

from tdsg_learning.agents import _baseline as bl
from tdsg_learning.nn import body_frame, cnn
from tdsg_learning.nn.losses import awr_weights
from tdsg_learning.nn.nets import GaussianHead, gaussian_log_prob
from tdsg_learning.nn.td_repr import ensemble_value_loss

# `cfg` is agents/hiql.Config and `value` its Value / ImageValue (not imported here: hiql imports
# this module, and the package layout has no import cycles).
Config = Any


def high_forward(high: nn.Module, s: Any, g: Any) -> tuple[torch.Tensor, torch.Tensor]:
    """π^h(· | s, g): on [s, g] vectors, or on camera views."""
    return high((s, g)) if isinstance(s, cnn.View) else high(torch.cat([s, g], -1))


def low_forward(low: nn.Module, s: Any, cond: torch.Tensor, cfg: Config) -> tuple[torch.Tensor, torch.Tensor]:
    """π^ℓ(· | s, cond): on `low_input`, or on the state's camera view beside cond."""
    return low((s,), cond) if isinstance(s, cnn.View) else low(low_input(s, cond, cfg))


XY = 2  # the ego subgoal: a world-frame xy offset


def subgoal_dim(cfg: Config) -> int:
    return XY if cfg.ego_low_level else cfg.rep_dim


def low_input(s: torch.Tensor, cond: torch.Tensor, cfg: Config) -> torch.Tensor:
    """The low actor's input: [s, φ(s, w)], or (ego) torso-frame features of s and of s's xy + offset."""
    if not cfg.ego_low_level:
        return torch.cat([s, cond], -1)
    return body_frame.actor_input(s, torch.cat([s[:, :XY] + cond, s[:, XY:]], -1))


@torch.no_grad()
def no_grad_values(value: nn.Module, value_t: nn.Module, b: dict[str, Any], cfg: Config) -> dict[str, Any]:
    """Every network output a step reads without a gradient, one call per network with the rows of
    all its uses stacked: the target value at (s′, vg) and (s, vg); the online φ at (s′, w), (s, w),
    (t, hg), (s, hg) and (s, t) (the high target), and V from the first four φs. The low actor's
    condition φ(s, w) is the (s, w) row of that call (unless `low_actor_rep_grad` trains φ through
    it). The same values as calling each separately, up to float reassociation in the products."""
    s, sn, w, g, t = b["s"], b["s_next"], b["w"], b["hg"], b["ht"]
    n = b["a"].shape[0]
    vt = value_t(bl.cat_rows(sn, s), bl.cat_rows(b["vg"], b["vg"]))  # [2, 2n]
    ego = cfg.ego_low_level
    rows_s, rows_g = [sn, s, t, s], [w, w, g, g]
    if not ego:
        rows_s, rows_g = [*rows_s, s], [*rows_g, t]
    rep = value.rep(bl.cat_rows(*rows_s), bl.cat_rows(*rows_g))
    v = value.from_rep(bl.cat_rows(*rows_s[:4]), rep[: 4 * n]).mean(0)  # ensemble mean, [4n]
    out = {"nv_t": vt[:, :n], "v_t": vt[:, n:], "low_adv": v[:n] - v[n : 2 * n]}
    out["high_adv"] = v[2 * n : 3 * n] - v[3 * n :]
    if ego:
        out["high_target"] = t[:, :XY] - s[:, :XY]
    else:
        out["high_target"], out["low_cond"] = rep[4 * n :], rep[n : 2 * n]
    return out


def value_loss(value: nn.Module, b: dict[str, torch.Tensor], cfg: Config, pre: dict[str, torch.Tensor]):
    """`pre`: `no_grad_values` (the target values)."""
    v = value(b["s"], b["vg"])
    loss = ensemble_value_loss(
        v, pre["nv_t"], pre["v_t"], b["reward"], b["mask"], cfg.discount, cfg.expectile, "target_advantage"
    )
    return loss, {"value_loss": loss.detach(), "v_mean": v.detach().mean(), "v_min": v.detach().min()}


def low_actor_loss(value: nn.Module, low: GaussianHead, b: dict[str, torch.Tensor], cfg: Config,
                   pre: dict[str, torch.Tensor]):  # fmt: skip
    """`pre`: `no_grad_values` (the advantage and, without φ gradients, the condition φ(s, w))."""
    s, w = b["s"], b["w"]
    adv = pre["low_adv"]
    weight = awr_weights(adv, cfg.low_alpha, cfg.awr_max_weight)
    if cfg.ego_low_level:
        cond = w[:, :XY] - s[:, :XY]
    elif cfg.low_actor_rep_grad:
        cond = value.rep(s, w)
    else:
        cond = pre["low_cond"]
    mean, log_std = low_forward(low, s, cond, cfg)
    loss = -(weight * gaussian_log_prob(b["a"], mean, log_std)).mean()
    return loss, {
        "low_actor_loss": loss.detach(),
        "low_adv": adv.mean(),
        "mse": (mean.detach() - b["a"]).square().mean(),
    }


def high_actor_loss(value: nn.Module, high: GaussianHead, b: dict[str, torch.Tensor], cfg: Config,
                    pre: dict[str, torch.Tensor]):  # fmt: skip
    """`pre`: `no_grad_values` (the advantage and the regression target)."""
    s, g = b["s"], b["hg"]
    adv, target = pre["high_adv"], pre["high_target"]
    weight = awr_weights(adv, cfg.high_alpha, cfg.awr_max_weight)
    mean, log_std = high_forward(high, s, g)
    loss = -(weight * gaussian_log_prob(target, mean, log_std)).mean()
    return loss, {
        "high_actor_loss": loss.detach(),
        "high_adv": adv.mean(),
        "high_mse": (mean.detach() - target).square().mean(),
    }
