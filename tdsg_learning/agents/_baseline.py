"""Pieces shared by the baseline agents (GCBC, GC-IQL, GCIVL, HIQL, HILP, HILP-Plan).

Not a method itself (hence the underscore): small helpers for configs,
optimisers and the goal-conditioned reward, so each agent file holds only
its own networks and losses.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import torch
from torch import nn

from tdsg_learning import presets
from tdsg_learning.sampling import GoalMix


def resolve(
    config_cls: type, method: str, preset: str, env: str, overrides: dict[str, Any], **env_fields: Any
):
    """A baseline config: preset sizes, OGBench's per-env settings, then the user's overrides.

    Every baseline config has `hidden`, `batch_size`, `steps` and `discount`.
    OGBench trains its giant mazes with γ = 0.995 (hyperparameters.sh), which
    is applied here for `*-giant` envs unless overridden.
    """
    sc = presets.scale(preset)
    base: dict[str, Any] = {"hidden": sc.hidden, "batch_size": sc.batch_size, "steps": sc.flat_steps}
    if env.endswith("-giant"):
        base["discount"] = 0.995
    base.update(env_fields)
    names = {f.name for f in dataclasses.fields(config_cls)}
    bad = set(overrides) - names
    if bad:
        raise ValueError(
            f"unknown {method} config field(s): {', '.join(sorted(bad))} (known: {', '.join(sorted(names))})"
        )
    fields = {k: v for k, v in base.items() if k in names}
    fields.update(overrides)
    return dataclasses.replace(config_cls(), **fields)


def adam(lr: float, *modules: nn.Module) -> torch.optim.Adam:
    params = [p for m in modules for p in m.parameters() if p.requires_grad]
    return torch.optim.Adam(params, lr=lr)


def step(opt: torch.optim.Optimizer, loss: torch.Tensor) -> None:
    opt.zero_grad(set_to_none=True)
    loss.backward()
    opt.step()


def frozen(net: nn.Module) -> nn.Module:
    """A target network: no gradients, updated only by soft_update."""
    return net.requires_grad_(False)


def gc_reward(idx: torch.Tensor, goal: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """OGBench's sparse goal-conditioned reward: r = 0 at the goal, −1 elsewhere; mask 0 at the goal."""
    success = (idx == goal).float()
    return success - 1.0, 1.0 - success


def goal_mix(p_current: float, p_trajectory: float, p_random: float, geometric: bool) -> GoalMix:
    return GoalMix(p_current, p_trajectory, p_random, geometric=geometric)
