"""Step-indexed learner schedules of a gradient stage (issue 27 item 3), each off by default.

- Cosine learning-rate decay (`lr_decay_last`, `lr_min`): over the last `lr_decay_last` of each
  gradient stage's steps the learning rate follows a half cosine from the config's `lr` down
  toward `lr_min`; before that window it is `lr`.
- Late-started actor averages (`actor_ema`, `actor_ema_start`): Polyak averages of the actors
  (networks "<actor>_ema", rate 1 − actor_ema per step) that start `actor_ema_start` of the way
  through the agent's last gradient stage. At that step the average is set to the actor's weights
  (an average over the early, still moving weights is what the option avoids); with
  `actor_ema_start` = 0 it starts at the stage's first step, which is TDSG's `actor_ema` as it was.
  The method's Policy deploys the averages.

Both are functions of the stage's step counter and the config alone: the trainer calls `before(t)`
ahead of update number t (0-based) and `after(n)` once n updates are done, a resumed run calls them
with the same numbers, and the averages are networks (checkpointed with the others). So a resumed
run equals a straight run and a calibrated step budget stays bit-reproducible. Under a time budget
(`tdsg train --minutes`) a stage's length is not known when it starts, so the options that need it
(`lr_decay_last`, `actor_ema_start`) are refused there (`check`).

An agent opts in by declaring the four config fields (`FIELDS`) and building its stages'
schedules with `for_stage`; an agent without them trains as it always did.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import torch
from torch import nn

from tdsg_learning.nn.nets import soft_update

# The config fields this module reads (an agent declares all four, each commented in its Config).
FIELDS = ("lr_decay_last", "lr_min", "actor_ema", "actor_ema_start")


def ema_name(actor: str) -> str:
    """The network name of `actor`'s average in nets and weights.safetensors."""
    return f"{actor}_ema"


def _window(steps: int, fraction: float) -> int:
    """The number of a stage's last steps that `fraction` of `steps` covers (at least one)."""
    return min(steps, max(1, round(fraction * steps)))


def cosine_lr(step: int, steps: int, lr: float, lr_min: float, last: float) -> float:
    """The learning rate of update number `step` (0-based) of a `steps`-step stage.

    `lr` until the last `last` of the stage; then lr_min + (lr − lr_min)·(1 + cos(π·p))/2 with p
    going from 0 at the window's first update to (n − 1)/n at the stage's last (n = window length),
    so every update of the window still moves the weights when lr_min is 0."""
    if last <= 0.0:
        return lr
    n = _window(steps, last)
    k = step - (steps - n)
    if k < 0:
        return lr
    return lr_min + 0.5 * (lr - lr_min) * (1.0 + math.cos(math.pi * min(k, n - 1) / n))


def ema_start_step(steps: int, start: float) -> int:
    """After how many updates of a `steps`-step stage the actor averages begin (0: from the first;
    at most steps − 1, so the last update is always averaged in)."""
    return min(steps - 1, round(start * steps)) if start > 0.0 else 0


def add_averages(nets: dict[str, nn.Module], actors: Sequence[str], config: Any) -> None:
    """With `actor_ema` on, add a frozen copy "<actor>_ema" of each actor to `nets` (in place)."""
    if getattr(config, "actor_ema", 0.0) <= 0.0:
        return
    for name in actors:
        nets[ema_name(name)] = copy.deepcopy(nets[name]).requires_grad_(False)


def deployed_actor(actor: str, config: Any) -> str:
    """The network a Policy runs for `actor`: its average when the run trained one."""
    return ema_name(actor) if getattr(config, "actor_ema", 0.0) > 0.0 else actor


@dataclass
class StageSchedule:
    """One gradient stage's learning-rate decay and actor averages (module docstring)."""

    steps: int  # the stage's configured step count (fixed: see `check`)
    optimizers: Sequence[torch.optim.Optimizer]  # whose learning rate the decay sets
    lr: float  # the learning rate before the decay window (the config's lr)
    lr_min: float = 0.0  # where the cosine ends (approached at the stage's last update)
    lr_decay_last: float = 0.0  # fraction of the stage's last steps that decay; 0: constant lr
    averages: Sequence[tuple[nn.Module, nn.Module]] = ()  # (average, online actor) pairs; () : none
    ema: float = 0.0  # Polyak rate: average ← ema·average + (1 − ema)·actor each step
    ema_start: float = 0.0  # fraction of the stage after which averaging begins

    def before(self, step: int) -> None:
        """Set the learning rate of update number `step` (0-based)."""
        if self.lr_decay_last <= 0.0:
            return
        lr = cosine_lr(step, self.steps, self.lr, self.lr_min, self.lr_decay_last)
        for opt in self.optimizers:
            for group in opt.param_groups:
                group["lr"] = lr

    @torch.no_grad()
    def after(self, done: int) -> None:
        """Update the actor averages now that `done` updates of the stage are made."""
        if not self.averages:
            return
        start = ema_start_step(self.steps, self.ema_start)
        for avg, online in self.averages:
            if done == start:  # the average begins at the actor's current weights
                for a, o in zip(avg.parameters(), online.parameters(), strict=True):
                    a.copy_(o)
            elif done > start:
                soft_update(avg, online, 1.0 - self.ema)


def for_stage(
    config: Any,
    steps: int,
    optimizers: Sequence[torch.optim.Optimizer],
    nets: dict[str, nn.Module] | None = None,
    actors: Sequence[str] = (),
) -> StageSchedule | None:
    """The schedule of a `steps`-step stage: the lr decay of `config`, and, when `actors` are named
    (the agent's last gradient stage), their averages in `nets`. None when nothing is on."""
    decay = float(getattr(config, "lr_decay_last", 0.0))
    ema = float(getattr(config, "actor_ema", 0.0))
    pairs = [(nets[ema_name(a)], nets[a]) for a in actors] if (ema > 0.0 and nets is not None) else []
    if decay <= 0.0 and not pairs:
        return None
    return StageSchedule(
        steps=steps,
        optimizers=list(optimizers),
        lr=float(config.lr),
        lr_min=float(getattr(config, "lr_min", 0.0)),
        lr_decay_last=decay,
        averages=pairs,
        ema=ema,
        ema_start=float(getattr(config, "actor_ema_start", 0.0)),
    )


def check(config: Any, time_budget: bool) -> None:
    """ValueError naming the field when the schedule options do not fit together or with a time
    budget (`time_budget`: the run trains for minutes, not step counts)."""
    decay = getattr(config, "lr_decay_last", 0.0)
    start = getattr(config, "actor_ema_start", 0.0)
    if getattr(config, "lr_min", 0.0) > config.lr:
        raise ValueError(f"lr_min {config.lr_min:g}: must be <= lr ({config.lr:g})")
    if start > 0.0 and getattr(config, "actor_ema", 0.0) <= 0.0:
        raise ValueError(f"actor_ema_start {start:g}: needs actor_ema > 0 (the averaging rate)")
    for name, value in (("lr_decay_last", decay), ("actor_ema_start", start)):
        if time_budget and value > 0.0:
            raise ValueError(
                f"{name} {value:g}: needs fixed step counts, not a time budget (a stage's length is "
                "unknown when it starts): train with `tdsg train --steps-budget` or a bench 'compute:' budget"
            )
