"""GCIVL: goal-conditioned implicit V-learning with an AWR actor (OGBench's gcivl.py).

Value: an action-free IQL value V(s, g) (2-member ensemble with a target
network), r = 0 at the goal and −1 elsewhere, bootstrap masked at the goal:
each member regresses with the expectile loss on r + γ·V̄_i(s′, g), the
asymmetry decided by the target ensemble's advantage
r + γ·min_j V̄_j(s′, g) − mean_j V̄_j(s, g) (as OGBench/HIQL).
Actor: AWR, weight exp(α·(V(s′, g) − V(s, g))) clipped at 100, on actor goals.

Defaults (OGBench gcivl.py + hyperparameters.sh for pointmaze): expectile 0.9,
α = 10, γ = 0.99 (0.995 on giant mazes), τ = 0.005, value goals 0.2 current /
0.5 geometric future / 0.3 random, actor goals uniform future. For stitch
datasets OGBench sets actor_p_trajectory = actor_p_random = 0.5 (the bench
configs pass these as overrides; a dataset file does not say it is "stitch").

Deviations: LayerNorm in the actor MLP too (§7.2 of the TDSG paper: same
layers for every baseline); preset sizes and step counts.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import nn

from tdsg_learning.agents import _baseline as bl
from tdsg_learning.agents.base import Stage
from tdsg_learning.data.sampling import GCDataset
from tdsg_learning.nn import cnn
from tdsg_learning.nn.losses import awr_weights
from tdsg_learning.nn.nets import MLP, GaussianHead, gaussian_log_prob
from tdsg_learning.nn.td_repr import ensemble_value_loss

# The config field that holds each gradient stage's step count (calibrated budgets set it).
STEP_FIELDS = {"gcivl": "steps"}
VALUE_METRIC = "v_mean"  # the logged value estimate whose end-of-run trend bench tables check

@dataclass
class Config:
    hidden: tuple[int, ...] = (512, 512, 512)  # every MLP
    batch_size: int = 1024  # transitions per step
    lr: float = 3e-4  # Adam, all networks
    steps: int = 1_000_000  # gradient steps (presets set fewer)
    discount: float = 0.99  # γ (OGBench: 0.995 on giant mazes; config_for applies it)
    target_tau: float = 0.005  # soft target update
    expectile: float = 0.9  # value expectile τ
    alpha: float = 10.0  # AWR inverse temperature (OGBench pointmaze: 10)
    awr_max_weight: float = 100.0  # clip of exp(α·A)
    const_std: bool = True  # fixed unit actor std (OGBench const_std)
    value_p_current: float = 0.2  # value goals: the state itself
    value_p_trajectory: float = 0.5  # value goals: Geom(1 − γ) future state
    value_p_random: float = 0.3  # value goals: random dataset state
    actor_p_current: float = 0.0  # actor goals: the state itself
    actor_p_trajectory: float = 1.0  # actor goals: later state of the trajectory (stitch: 0.5)
    actor_p_random: float = 0.0  # actor goals: random state (stitch: 0.5)
    actor_geom_sample: bool = False  # actor goals uniform over the rest of the trajectory
    actor_layer_norm: bool = True  # LayerNorm in the actor MLPs (TDSG paper §7.2: every baseline's
    # layers alike); False: OGBench's actors, which have none (issue 29's architecture-parity switch)
    fast: bool = True  # compiled fused update (updates.make_update); False: the eager reference path
    bf16_matmul: bool = True  # fast path: float32 matmuls on bf16 units, float32 accumulation
    obs_norm: bool = False  # networks read (s − mean) / std from dataset statistics (data.normalization)
    # -- camera observations (issue 32; nn.cnn, docs/cameras.md; the fields as agents/gcbc.py's) ----------
    encoder: str = "none"  # none: state vectors; small (CPUs) | impala (OGBench): the value and the actor
    # read packed [state, goal] frames stacked on the channel axis (nn.cnn.PackedMLP)
    encoder_dim: int = 256  # image features each encoder hands its MLP
    crop_pad: int = 4  # random-crop augmentation in training: frames shift by up to this many pixels; 0: off
    proprio: bool = False  # with an encoder: the state's features after x, y beside the frames' features
    image_shape: tuple[int, ...] = ()  # [H, W, C] of the frames; set by the trainer from the dataset

    def __post_init__(self) -> None:
        self.hidden = tuple(self.hidden)
        self.image_shape = tuple(self.image_shape)
        cnn.check_encoder_fields(self)


def config_for(preset: str, env: str, **overrides: Any) -> Config:
    return bl.resolve(Config, "gcivl", preset, env, overrides, **bl.camera_defaults(env, overrides))


def build_networks(cfg: Config, obs_dim: int, act_dim: int) -> dict[str, nn.Module]:
    if cfg.encoder != "none":  # camera frames: packed [s, g] rows (_baseline.packed_rows)
        value, actor = bl.packed_nets(cfg, obs_dim, act_dim, (None, None), 2)
    else:
        value = MLP(2 * obs_dim, cfg.hidden, 1, ensemble=2)
        actor = GaussianHead(2 * obs_dim, cfg.hidden, act_dim, False, layer_norm=cfg.actor_layer_norm)
    if cfg.const_std:
        actor.log_std.requires_grad_(False)
    return {"value": value, "value_target": bl.frozen(copy.deepcopy(value)), "actor": actor}


def value_loss(
    value: MLP,
    value_t: MLP,
    s: torch.Tensor,
    s_next: torch.Tensor,
    g: torch.Tensor,
    reward: torch.Tensor,
    mask: torch.Tensor,
    cfg: Config,
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    with torch.no_grad():
        nv_t = value_t(torch.cat([s_next, g], -1)).squeeze(-1)
        v_t = value_t(torch.cat([s, g], -1)).squeeze(-1)
    v = value(torch.cat([s, g], -1)).squeeze(-1)
    loss = ensemble_value_loss(v, nv_t, v_t, reward, mask, cfg.discount, cfg.expectile, "target_advantage")
    return loss, {"value_loss": loss.detach(), "v_mean": v.detach().mean(), "v_min": v.detach().min()}


def actor_loss(
    value: MLP,
    actor: GaussianHead,
    s: torch.Tensor,
    a: torch.Tensor,
    s_next: torch.Tensor,
    g: torch.Tensor,
    cfg: Config,
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    with torch.no_grad():
        adv = value(torch.cat([s_next, g], -1)).mean(0).squeeze(-1) - value(torch.cat([s, g], -1)).mean(
            0
        ).squeeze(-1)
        w = awr_weights(adv, cfg.alpha, cfg.awr_max_weight)
    mean, log_std = actor(torch.cat([s, g], -1))
    loss = -(w * gaussian_log_prob(a, mean, log_std)).mean()
    return loss, {"actor_loss": loss.detach(), "adv": adv.mean(), "mse": (mean.detach() - a).square().mean()}


def stages(cfg: Config, data: GCDataset, nets: dict[str, nn.Module]) -> list[Stage]:
    value, value_t, actor = nets["value"], nets["value_target"], nets["actor"]
    if cfg.encoder != "none":
        cnn.check_frames(cfg, data.image_shape, "gcivl")
    sample = bl.value_actor_sampler(data, cfg)  # camera configs: packed frames

    def loss(b: dict[str, torch.Tensor]) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        lv, iv = value_loss(value, value_t, b["s"], b["s_next"], b["vg"], b["reward"], b["mask"], cfg)  # type: ignore[arg-type]
        la, ia = actor_loss(value, actor, b["s"], b["a"], b["s_next"], b["ag"], cfg)  # type: ignore[arg-type]
        return lv + la, {**iv, **ia}

    update, opt = bl.updater(cfg, loss, [value, actor], targets=[(value_t, value)])
    return [Stage("gcivl", cfg.steps, sample, update, optimizers={"adam": opt})]


class Policy(bl.FlatPolicy):
    """AWR actor π(a | s, g) with the mean action; the conditioning vector is the goal."""

    method = "gcivl"

    def __init__(self, run_dir: str | Path, record: dict[str, Any], device: str = "cpu") -> None:
        super().__init__(run_dir, record, device, Config, build_networks)
