"""Soft Actor-Critic (Haarnoja et al. 2018, with the learned temperature) for the locomotion expert.

OGBench trained its AntMaze experts with SAC; this is the same algorithm in torch, sized to run
on one CPU thread (2×256 MLPs). One file: the config, the networks, each loss as a short function
returning (loss, info), and `SAC`, which owns the optimizers and does one update per call.
Randomness: the policy noise of every update and every sampled action comes from the agent's own
`torch.Generator`, which is checkpointed, so a resumed run draws exactly what a straight one does.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from tdsg_learning.nn.nets import MLP, gaussian_log_prob
from tdsg_learning.training.updates import adam, make_update

Info = dict[str, torch.Tensor]


@dataclass
class SACConfig:
    """SAC hyperparameters (JSON-able; tuples come back from config.json as lists)."""

    hidden: tuple[int, ...] = (256, 256)  # hidden widths of the actor and of each critic
    batch_size: int = 256  # transitions per update
    actor_lr: float = 3e-4  # Adam learning rate of the policy
    critic_lr: float = 3e-4  # Adam learning rate of the twin Q networks
    alpha_lr: float = 3e-4  # Adam learning rate of log α (the entropy temperature)
    discount: float = 0.99  # γ: 100 steps (5 s, one direction segment) is its horizon
    tau: float = 0.005  # Polyak rate of the target critics
    init_alpha: float = 1.0  # initial temperature α
    target_entropy: float | None = None  # entropy the temperature steers to; None: -act_dim
    log_std_min: float = -5.0  # clip of the policy's log std (numerical safety of the tanh Gaussian)
    log_std_max: float = 2.0
    critic_layer_norm: bool = True  # LayerNorm in the critics: keeps Q from blowing up early on
    actor_layer_norm: bool = False  # the actor works as well without it, and is cheaper to run
    replay_capacity: int = 1_000_000  # transitions kept (OGBench's 1M: the whole 400k-step run)
    fast: bool = True  # losses + gradients under torch.compile (training.updates' fast path)
    bf16_matmul: bool = False  # matrix products on bf16 units (AMX) inside the update; ~1e-3 off

    def __post_init__(self) -> None:
        self.hidden = tuple(int(h) for h in self.hidden)

    def to_json(self) -> dict:
        d = asdict(self)
        d["hidden"] = list(self.hidden)
        return d


class Actor(nn.Module):
    """π(a | s): a tanh-squashed diagonal Gaussian whose mean and log std depend on the input."""

    def __init__(self, obs_dim: int, act_dim: int, cfg: SACConfig) -> None:
        super().__init__()
        self.act_dim = act_dim
        self.log_std_min, self.log_std_max = cfg.log_std_min, cfg.log_std_max
        self.trunk = MLP(obs_dim, cfg.hidden, 2 * act_dim, layer_norm=cfg.actor_layer_norm)

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        mean, log_std = self.trunk(obs).split(self.act_dim, dim=-1)
        return mean, log_std.clamp(self.log_std_min, self.log_std_max)


class Critic(nn.Module):
    """Twin Q(s, a): one 2-member ensemble MLP, [B, obs + act] -> [2, B]."""

    def __init__(self, obs_dim: int, act_dim: int, cfg: SACConfig) -> None:
        super().__init__()
        self.net = MLP(obs_dim + act_dim, cfg.hidden, 1, ensemble=2, layer_norm=cfg.critic_layer_norm)

    def forward(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return self.net(torch.cat([obs, action], dim=-1)).squeeze(-1)


def squashed_sample(
    mean: torch.Tensor, log_std: torch.Tensor, noise: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """a = tanh(mean + σ·noise) and its log density (the Gaussian's, corrected for the tanh).

    log|d tanh(u)/du| = log(1 − tanh²u) = 2·(log 2 − u − softplus(−2u)), stable for large |u|."""
    u = mean + torch.exp(log_std) * noise
    log_prob = gaussian_log_prob(u, mean, log_std)
    log_prob = log_prob - (2.0 * (math.log(2.0) - u - F.softplus(-2.0 * u))).sum(-1)
    return torch.tanh(u), log_prob


def critic_loss(
    actor: Actor,
    critic: Critic,
    target: Critic,
    batch: dict[str, torch.Tensor],
    noise_next: torch.Tensor,
    alpha: torch.Tensor,
    discount: float,
) -> tuple[torch.Tensor, Info]:
    """Σ over both critics of the mean squared soft TD error.

    y = r + γ·(1 − terminal)·(min_i Q̄_i(s', a') − α·log π(a'|s')), a' ~ π(·|s')."""
    with torch.no_grad():
        next_action, next_log_prob = squashed_sample(*actor(batch["next_obs"]), noise_next)
        next_q = target(batch["next_obs"], next_action).min(dim=0).values
        y = batch["reward"] + discount * (1.0 - batch["terminal"]) * (next_q - alpha * next_log_prob)
    q = critic(batch["obs"], batch["action"])  # [2, B]
    loss = (q - y).square().mean(dim=1).sum()
    return loss, {"critic_loss": loss.detach(), "q_mean": q.detach().mean(), "target_mean": y.mean()}


def actor_loss(
    actor: Actor, critic: Critic, batch: dict[str, torch.Tensor], noise: torch.Tensor, alpha: torch.Tensor
) -> tuple[torch.Tensor, Info]:
    """E[α·log π(a|s) − min_i Q_i(s, a)], a ~ π(·|s) reparameterised (the critic is not trained here)."""
    action, log_prob = squashed_sample(*actor(batch["obs"]), noise)
    q = critic(batch["obs"], action).min(dim=0).values
    loss = (alpha * log_prob - q).mean()
    return loss, {
        "actor_loss": loss.detach(),
        "entropy": -log_prob.detach().mean(),
        "log_prob": log_prob.detach(),
    }


def alpha_loss(
    log_alpha: torch.Tensor, log_prob: torch.Tensor, target_entropy: float
) -> tuple[torch.Tensor, Info]:
    """−log α · E[log π + H̄]: raises α while the policy's entropy is below the target H̄."""
    loss = -(log_alpha * (log_prob.detach() + target_entropy)).mean()
    return loss, {"alpha_loss": loss.detach(), "alpha": log_alpha.detach().exp()}


class SAC:
    """The agent: networks, optimizers, its random generator, `act` and `update`."""

    def __init__(
        self, cfg: SACConfig, obs_dim: int, act_dim: int, device: str = "cpu", seed: int = 0
    ) -> None:
        self.cfg = cfg
        self.device = torch.device(device)
        self.act_dim = act_dim
        self.target_entropy = float(-act_dim if cfg.target_entropy is None else cfg.target_entropy)
        torch.manual_seed(seed)  # initial weights
        self.actor = Actor(obs_dim, act_dim, cfg).to(self.device)
        self.critic = Critic(obs_dim, act_dim, cfg).to(self.device)
        self.target = Critic(obs_dim, act_dim, cfg).to(self.device)
        self.target.load_state_dict(self.critic.state_dict())
        self.target.requires_grad_(False)
        self.log_alpha = torch.tensor(math.log(cfg.init_alpha), device=self.device, requires_grad=True)
        # The project's gradient step (training.updates): fused Adam, and with `fast` the losses
        # and their gradients under torch.compile (compiled on the first update).
        self.opt_actor = adam(cfg.actor_lr, self.actor, fast=True)
        self.opt_critic = adam(cfg.critic_lr, self.critic, fast=True)
        self.opt_alpha = torch.optim.Adam([self.log_alpha], lr=cfg.alpha_lr)
        fast = {"fast": cfg.fast, "bf16_matmul": cfg.bf16_matmul}
        gamma = cfg.discount
        self._critic_step = make_update(
            lambda b: critic_loss(
                self.actor, self.critic, self.target, b, b["noise_next"], b["alpha"], gamma
            ),
            self.opt_critic,
            [(self.target, self.critic)],
            cfg.tau,
            **fast,
        )
        self._actor_step = make_update(
            lambda b: actor_loss(self.actor, self.critic, b, b["noise"], b["alpha"]), self.opt_actor, **fast
        )
        self.generator = torch.Generator(self.device).manual_seed(seed + 1)

    def _noise(self, rows: int) -> torch.Tensor:
        return torch.randn(rows, self.act_dim, generator=self.generator, device=self.device)

    @torch.no_grad()
    def act(self, obs: np.ndarray, deterministic: bool = False) -> np.ndarray:
        """Actions in [-1, 1] for features [B, obs_dim] (or one row): tanh(mean), or a sample."""
        x = torch.as_tensor(np.asarray(obs, dtype=np.float32), device=self.device)
        single = x.dim() == 1
        x = x.reshape(1, -1) if single else x
        mean, log_std = self.actor(x)
        a = torch.tanh(mean) if deterministic else squashed_sample(mean, log_std, self._noise(x.shape[0]))[0]
        out = a.cpu().numpy().astype(np.float64)
        return out[0] if single else out

    def update(self, batch_np: dict[str, np.ndarray]) -> Info:
        """One SAC step: critics (then their targets), actor (on the updated critics), then α."""
        batch = {k: torch.as_tensor(v, device=self.device) for k, v in batch_np.items()}
        b = batch["obs"].shape[0]
        batch["alpha"] = self.log_alpha.detach().exp()
        batch["noise_next"], batch["noise"] = self._noise(b), self._noise(b)
        info = dict(self._critic_step(batch))
        # The actor's step differentiates its own parameters only (the critics are inputs here).
        info_a = dict(self._actor_step(batch))
        loss_t, info_t = alpha_loss(self.log_alpha, info_a.pop("log_prob"), self.target_entropy)
        self.opt_alpha.zero_grad(set_to_none=True)
        loss_t.backward()
        self.opt_alpha.step()
        return {**info, **info_a, **info_t}

    # -- checkpoints ---------------------------------------------------------------------------
    def state_dict(self) -> dict:
        return {
            "actor": self.actor.state_dict(),
            "critic": self.critic.state_dict(),
            "target": self.target.state_dict(),
            "log_alpha": self.log_alpha.detach().clone(),
            "opt_actor": self.opt_actor.state_dict(),
            "opt_critic": self.opt_critic.state_dict(),
            "opt_alpha": self.opt_alpha.state_dict(),
            "generator": self.generator.get_state(),
        }

    def load_state_dict(self, state: dict) -> None:
        self.actor.load_state_dict(state["actor"])
        self.critic.load_state_dict(state["critic"])
        self.target.load_state_dict(state["target"])
        with torch.no_grad():
            self.log_alpha.copy_(state["log_alpha"])
        self.opt_actor.load_state_dict(state["opt_actor"])
        self.opt_critic.load_state_dict(state["opt_critic"])
        self.opt_alpha.load_state_dict(state["opt_alpha"])
        self.generator.set_state(state["generator"].cpu())

    def weights(self) -> dict[str, torch.Tensor]:
        """Every network's tensors under `<net>.<param>` (the safetensors file's keys)."""
        out = {f"actor.{k}": v for k, v in self.actor.state_dict().items()}
        out.update({f"critic.{k}": v for k, v in self.critic.state_dict().items()})
        out["log_alpha"] = self.log_alpha.detach().reshape(1)
        return {k: v.detach().cpu().contiguous() for k, v in out.items()}
