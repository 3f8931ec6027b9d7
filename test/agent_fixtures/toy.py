"""A toy method for test/learning/test_toy_agent.py: what adding a method takes, one file plus one
`tdsg_learning.agents.register("toy", "agent_fixtures.toy")` call.

Goal-conditioned behaviour cloning with a linear actor: a = tanh(W·[s, g] + b), trained by squared
error on the dataset's actions with hindsight goals. Uses only the public contract
(`tdsg_learning.agents.base`), the trainer's gradient step (`training.updates`) and the presets.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import nn

from tdsg_learning.agents.base import BasePolicy, Batch, Info, Stage
from tdsg_learning.data.sampling import GCDataset, GoalMix
from tdsg_learning.training import presets, rundir, updates

# Goals for the actor: the trajectory's later states, geometric in the offset (hindsight relabelling).
GOALS = GoalMix(0.0, 1.0, 0.0, geometric=True)


@dataclass
class Config:
    batch_size: int = 64  # transitions per step
    lr: float = 1e-2  # Adam
    steps: int = 200  # gradient steps of the one stage
    discount: float = 0.99  # geometric goal offsets' parameter

    def __post_init__(self) -> None:
        if self.batch_size > 4096:  # a rule of this method's own, checked before training
            raise ValueError(f"batch_size must be <= 4096 for the toy, got {self.batch_size}")


def config_for(preset: str, env: str, **overrides: Any) -> Config:
    sc = presets.scale(preset)
    bad = set(overrides) - {f.name for f in dataclasses.fields(Config)}
    if bad:
        raise ValueError(f"unknown toy config field(s): {', '.join(sorted(bad))}")
    return dataclasses.replace(Config(batch_size=sc.batch_size, steps=sc.flat_steps), **overrides)


def build_networks(cfg: Config, obs_dim: int, act_dim: int) -> dict[str, nn.Module]:
    return {"actor": nn.Linear(2 * obs_dim, act_dim)}


def act(actor: nn.Module, s: torch.Tensor, g: torch.Tensor) -> torch.Tensor:
    return torch.tanh(actor(torch.cat([s, g], -1)))


def stages(cfg: Config, data: GCDataset, nets: dict[str, nn.Module]) -> list[Stage]:
    actor = nets["actor"]

    def sample() -> Batch:
        idx = data.sample_indices(cfg.batch_size)
        goal = data.sample_goals(idx, GOALS, cfg.discount)
        return {"s": data.observations[idx], "g": data.observations[goal], "a": data.actions[idx]}

    def loss_fn(b: Batch) -> tuple[torch.Tensor, Info]:
        loss = (act(actor, b["s"], b["g"]) - b["a"]).square().mean()
        return loss, {"loss": loss.detach()}

    opt = updates.adam(cfg.lr, actor)
    return [Stage("bc", cfg.steps, sample, updates.make_update(loss_fn, opt), optimizers={"adam": opt})]


class Policy(BasePolicy):
    """The flat policy: the conditioning vector is the goal itself (BasePolicy's default `_subgoal`)."""

    method = "toy"

    def __init__(self, run_dir: str | Path, record: dict[str, Any], device: str = "cpu") -> None:
        super().__init__(run_dir, record, device)
        nets = build_networks(Config(**record["config"]), self.obs_dim, self.act_dim)
        rundir.load_weights(self.run_dir / rundir.WEIGHTS, nets)
        self.actor = nets["actor"].to(self.device).eval()

    @torch.inference_mode()
    def _act(self, obs: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        return act(self.actor, obs, cond)
