"""GC-IQL: goal-conditioned implicit Q-learning (OGBench's gciql.py; IQL, Kostrikov et al. 2022).

Critics: Q(s, a, g) (2-member ensemble, target network) and V(s, g).
V regresses on min_i Q̄_i(s, a, g) with the expectile loss; Q regresses on
r + γ·mask·V(s′, g) (r = 0 at the goal, −1 elsewhere, mask 0 at the goal).
Actor, `actor_loss`:
  "ddpgbc" (OGBench's default): −Q(s, μ(s, g), g)/mean|Q| − α·log π(a | s, g)
  "awr": exp(α·(min_i Q̄_i(s, a, g) − V(s, g))) clipped at 100, times log π(a | s, g).

Defaults (OGBench gciql.py + hyperparameters.sh for pointmaze): expectile 0.9,
actor_loss ddpgbc with α = 0.003 (pointmaze; OGBench uses 0.3 for antmaze),
γ = 0.99 (0.995 on giant mazes), τ = 0.005, value goals 0.2 current / 0.5
geometric future / 0.3 random, actor goals uniform future; stitch datasets:
actor_p_trajectory = actor_p_random = 0.5 (passed by the bench configs).

Deviations: LayerNorm in the actor MLP too (TDSG paper §7.2); preset sizes and
step counts; the AWR variant is offered because the TDSG paper's GC-IQL
baseline comes from HIQL's code, whose actors are AWR.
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
from tdsg_learning.nn.losses import awr_weights, expectile_loss
from tdsg_learning.nn.nets import MLP, GaussianHead, gaussian_log_prob

ACTOR_LOSSES = ("ddpgbc", "awr")


# The config field that holds each gradient stage's step count (calibrated budgets set it).
STEP_FIELDS = {"gciql": "steps"}
VALUE_METRIC = "v_mean"  # the logged value estimate whose end-of-run trend bench tables check

@dataclass
class Config:
    hidden: tuple[int, ...] = (512, 512, 512)  # every MLP
    batch_size: int = 1024  # transitions per step
    lr: float = 3e-4  # Adam, all networks
    steps: int = 1_000_000  # gradient steps (presets set fewer)
    discount: float = 0.99  # γ (0.995 on giant mazes; config_for applies it)
    target_tau: float = 0.005  # soft update of the Q target
    expectile: float = 0.9  # V expectile τ
    actor_loss: str = "ddpgbc"  # "ddpgbc" (OGBench default) | "awr"
    alpha: float = 0.003  # ddpgbc: BC weight α (OGBench pointmaze); awr: inverse temperature
    awr_max_weight: float = 100.0  # clip of exp(α·A) for "awr"
    const_std: bool = True  # fixed unit actor std (OGBench const_std)
    value_p_current: float = 0.2  # critic goals: the state itself
    value_p_trajectory: float = 0.5  # critic goals: Geom(1 − γ) future state
    value_p_random: float = 0.3  # critic goals: random dataset state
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
        if self.actor_loss not in ACTOR_LOSSES:
            raise ValueError(f"actor_loss must be one of {ACTOR_LOSSES}, got {self.actor_loss!r}")


def config_for(preset: str, env: str, **overrides: Any) -> Config:
    return bl.resolve(Config, "gciql", preset, env, overrides, **bl.camera_defaults(env, overrides))


def build_networks(cfg: Config, obs_dim: int, act_dim: int) -> dict[str, nn.Module]:
    if cfg.encoder != "none":  # camera frames: packed (s, a, g) / (s, g) rows (_baseline.packed_rows)
        q, actor = bl.packed_nets(cfg, obs_dim, act_dim, (None, act_dim, None), 2)
        v, _ = bl.packed_nets(cfg, obs_dim, act_dim, (None, None), None)
    else:
        q = MLP(2 * obs_dim + act_dim, cfg.hidden, 1, ensemble=2)
        actor = GaussianHead(2 * obs_dim, cfg.hidden, act_dim, False, layer_norm=cfg.actor_layer_norm)
        v = MLP(2 * obs_dim, cfg.hidden, 1)
    if cfg.const_std:
        actor.log_std.requires_grad_(False)
    return {
        "q": q,
        "q_target": bl.frozen(copy.deepcopy(q)),
        "v": v,
        "actor": actor,
    }


@torch.no_grad()
def no_grad_values(q_t: MLP, v: MLP, b: dict[str, torch.Tensor], cfg: Config) -> dict[str, torch.Tensor]:
    """The step's outputs without a gradient, one call per network with the rows stacked on the batch
    axis: min Q̄ at (s, a, vg) and, for AWR, (s, a, ag); V at (s′, vg) and, for AWR, (s, ag). The
    same values as separate calls, up to float reassociation in the products."""
    s, a, n = b["s"], b["a"], b["s"].shape[0]
    awr = cfg.actor_loss != "ddpgbc"
    q_rows = [torch.cat([s, a, b["vg"]], -1)] + ([torch.cat([s, a, b["ag"]], -1)] if awr else [])
    v_rows = [torch.cat([b["s_next"], b["vg"]], -1)] + ([torch.cat([s, b["ag"]], -1)] if awr else [])
    q_min = q_t(torch.cat(q_rows, 0)).squeeze(-1).min(0).values
    vs = v(torch.cat(v_rows, 0)).squeeze(-1)
    out = {"q_min_t": q_min[:n], "next_v": vs[:n]}
    if awr:
        out["adv"] = q_min[n:] - vs[n:]
    return out


def critic_losses(
    q: MLP, v: MLP, b: dict[str, torch.Tensor], cfg: Config, pre: dict[str, torch.Tensor]
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """IQL: V ← expectile of min Q̄; Q ← r + γ·mask·V(s′, g). `pre`: `no_grad_values`."""
    s, a, g = b["s"], b["a"], b["vg"]
    target = b["reward"] + cfg.discount * b["mask"] * pre["next_v"]
    v_s = v(torch.cat([s, g], -1)).squeeze(-1)
    loss_v = expectile_loss(pre["q_min_t"] - v_s, cfg.expectile).mean()
    qs = q(torch.cat([s, a, g], -1)).squeeze(-1)
    loss_q = (qs - target).square().mean(-1).sum()
    return loss_v + loss_q, {
        "v_loss": loss_v.detach(),
        "q_loss": loss_q.detach(),
        "v_mean": v_s.detach().mean(),
        "q_mean": qs.detach().mean(),
    }


def actor_loss(
    q: MLP, actor: GaussianHead, b: dict[str, torch.Tensor], cfg: Config, pre: dict[str, torch.Tensor]
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """AWR with `pre`'s advantage (`no_grad_values`), or DDPG+BC through a frozen Q."""
    s, a, g = b["s"], b["a"], b["ag"]
    mean, log_std = actor(torch.cat([s, g], -1))
    log_prob = gaussian_log_prob(a, mean, log_std)
    if cfg.actor_loss == "ddpgbc":
        # Gradient flows into the actor through Q (whose own parameters this loss does not train:
        # the shared optimizer step sees their gradient, so it is computed on detached copies).
        q_pi = _q_frozen(q, torch.cat([s, mean.clamp(-1.0, 1.0), g], -1)).min(0).values.squeeze(-1)
        lam = 1.0 / q_pi.detach().abs().mean().clamp(min=1e-6)
        q_term = -(lam * q_pi).mean()
        bc = -(cfg.alpha * log_prob).mean()
        loss = q_term + bc
        info = {"actor_q_loss": q_term.detach(), "actor_bc_loss": bc.detach()}
    else:
        adv = pre["adv"]
        w = awr_weights(adv, cfg.alpha, cfg.awr_max_weight)
        loss = -(w * log_prob).mean()
        info = {"adv": adv.mean()}
    return loss, {"actor_loss": loss.detach(), "mse": (mean.detach() - a).square().mean(), **info}


def _q_frozen(q: MLP, x: torch.Tensor) -> torch.Tensor:
    """Q(x) with Q's parameters treated as constants (gradient only w.r.t. x)."""
    params = {k: p.detach() for k, p in q.named_parameters()}
    return torch.func.functional_call(q, params, (x,))


def stages(cfg: Config, data: GCDataset, nets: dict[str, nn.Module]) -> list[Stage]:
    q, q_t, v, actor = nets["q"], nets["q_target"], nets["v"], nets["actor"]
    if cfg.encoder != "none":
        cnn.check_frames(cfg, data.image_shape, "gciql")
    sample = bl.value_actor_sampler(data, cfg)  # camera configs: packed frames

    def loss(b: dict[str, torch.Tensor]) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        pre = no_grad_values(q_t, v, b, cfg)  # type: ignore[arg-type]
        lc, ic = critic_losses(q, v, b, cfg, pre)  # type: ignore[arg-type]
        la, ia = actor_loss(q, actor, b, cfg, pre)  # type: ignore[arg-type]
        return lc + la, {**ic, **ia}

    update, opt = bl.updater(cfg, loss, [q, v, actor], targets=[(q_t, q)])
    return [Stage("gciql", cfg.steps, sample, update, optimizers={"adam": opt})]


class Policy(bl.FlatPolicy):
    """π(a | s, g) with the mean action; the conditioning vector is the goal."""

    method = "gciql"

    def __init__(self, run_dir: str | Path, record: dict[str, Any], device: str = "cpu") -> None:
        super().__init__(run_dir, record, device, Config, build_networks)
