"""Pieces shared by the baseline agents (GCBC, GC-IQL, GCIVL, HIQL, HILP, HILP-Plan).

Not a method itself (hence the underscore): small helpers for configs,
optimisers and the goal-conditioned reward, so each agent file holds only
its own networks and losses.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import torch
from torch import nn

from tdsg_learning.agents.base import BasePolicy, Info, LossFn
from tdsg_learning.data.sampling import GCDataset, GoalMix
from tdsg_learning.nn import cnn
from tdsg_learning.nn.nets import GaussianHead
from tdsg_learning.training import presets, rundir, schedules, updates


def resolve(
    config_cls: type, method: str, preset: str, env: str, overrides: dict[str, Any], **env_fields: Any
):
    """A baseline config: preset sizes, OGBench's per-env settings, then the user's overrides.

    Every baseline config has `hidden`, `batch_size`, `steps`, `discount` and `fast`.
    OGBench trains its giant mazes with γ = 0.995 (hyperparameters.sh), which
    is applied here for `*-giant` envs unless overridden.
    """
    sc = presets.scale(preset)
    base: dict[str, Any] = {
        "hidden": sc.hidden,
        "batch_size": sc.batch_size,
        "steps": sc.flat_steps,
        "fast": sc.fast,
    }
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


def updater(
    cfg: Any,
    loss_fn: LossFn,
    modules: Sequence[nn.Module],
    targets: Sequence[tuple[nn.Module, nn.Module]] = (),
) -> tuple[Callable[[dict[str, torch.Tensor]], Info], torch.optim.Adam]:
    """A baseline stage's update and its optimizer (Adam over `modules`), fast or reference per
    `cfg.fast` / `cfg.bf16_matmul`; targets are soft-updated with `cfg.target_tau`."""
    opt = updates.adam(cfg.lr, *modules, fast=cfg.fast)
    tau = getattr(cfg, "target_tau", 0.0)
    update = updates.make_update(loss_fn, opt, targets, tau, fast=cfg.fast, bf16_matmul=cfg.bf16_matmul)
    return update, opt


def frozen(net: nn.Module) -> nn.Module:
    """A target network: no gradients, updated only by soft_update."""
    return net.requires_grad_(False)


def gc_reward(idx: torch.Tensor, goal: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """OGBench's sparse goal-conditioned reward: r = 0 at the goal, −1 elsewhere; mask 0 at the goal."""
    success = (idx == goal).float()
    return success - 1.0, 1.0 - success


def cat_rows(*parts: Any) -> Any:
    """Batches of states stacked along the batch axis: tensors, or camera `cnn.View`s (frames, proprio
    and crop offsets alike), so one network call evaluates them all."""
    if not isinstance(parts[0], cnn.View):
        return torch.cat(parts, 0)
    proprio = None if parts[0].proprio is None else torch.cat([p.proprio for p in parts], 0)
    crop = None if parts[0].crop is None else torch.cat([p.crop for p in parts], 0)
    return cnn.View(torch.cat([p.frames for p in parts], 0), proprio, crop)


def goal_mix(p_current: float, p_trajectory: float, p_random: float, geometric: bool) -> GoalMix:
    return GoalMix(p_current, p_trajectory, p_random, geometric=geometric)


def value_actor_sampler(data: GCDataset, cfg: Any) -> Callable[[], dict[str, torch.Tensor]]:
    """Batches of the flat value-based methods (GC-IQL, GCIVL): a transition, a goal for the value
    (OGBench's value goal mix, geometric future) and one for the actor, with the sparse reward."""
    vmix = goal_mix(cfg.value_p_current, cfg.value_p_trajectory, cfg.value_p_random, True)
    amix = goal_mix(cfg.actor_p_current, cfg.actor_p_trajectory, cfg.actor_p_random, cfg.actor_geom_sample)
    act = data.actions

    def sample() -> dict[str, torch.Tensor]:
        idx = data.sample_indices(cfg.batch_size)
        vg = data.sample_goals(idx, vmix, cfg.discount)
        ag = data.sample_goals(idx, amix, cfg.discount)
        reward, mask = gc_reward(idx, vg)
        states = packed_rows(cfg, data, {"s": idx, "s_next": idx + 1, "vg": vg, "ag": ag})
        return {**states, "a": act[idx], "reward": reward, "mask": mask}

    return sample


def packed_rows(cfg: Any, data: GCDataset, rows: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """The states of a batch: observation rows, or (a config with an image `encoder`) packed frames
    (`nn.cnn.pack`, with the proprio), one random crop per sample for all of its states."""
    if getattr(cfg, "encoder", "none") == "none":
        return {k: data.observations[idx] for k, idx in rows.items()}
    n = next(iter(rows.values())).numel()
    crop, pad = data.crop_offsets(n, cfg.crop_pad), cfg.crop_pad

    def proprio(idx: torch.Tensor) -> torch.Tensor | None:
        return data.observations[idx, cnn.PROPRIO_FROM :] if cfg.proprio else None

    return {k: cnn.pack(data.frames(idx), proprio(idx), pad, crop) for k, idx in rows.items()}


def packed_nets(cfg: Any, obs_dim: int, act_dim: int, value_layout: tuple[int | None, ...],
                ensemble: int | None) -> tuple[nn.Module, GaussianHead]:  # fmt: skip
    """A flat value method's camera networks: a value on packed [s, g] rows (`value_layout`: its
    parts, e.g. GC-IQL's Q (s, a, g)) and the actor π(a | s, g), both `cnn.PackedMLP`s."""
    ecfg, shape, p = cnn.encoder_config(cfg), cnn.frame_shape(cfg), cnn.proprio_dim(cfg, obs_dim)
    value = cnn.PackedMLP(ecfg, shape, p, 0, cfg.hidden, 1, ensemble=ensemble, layout=value_layout)
    actor = GaussianHead(1, (1,), act_dim, state_dependent_std=False)
    actor.trunk = cnn.PackedMLP(ecfg, shape, p, 0, cfg.hidden, act_dim, layout=(None, None))
    return value, actor


def camera_defaults(env: str, overrides: dict[str, Any]) -> dict[str, Any]:
    """Defaults of a camera config (an image `encoder` among the overrides): the ant keeps its
    proprio; eager updates (the compiled path was slower on conv nets, docs/cameras.md)."""
    if overrides.get("encoder", "none") == "none":
        return {}
    return {"proprio": presets.family(env) == "antmaze", "fast": False}


def image_batch(
    cfg: Any, data: GCDataset, rows: dict[str, torch.Tensor], rest: dict[str, torch.Tensor]
) -> dict[str, torch.Tensor]:
    """A camera batch (a config with an image `encoder`): each state key's frames (`<key>_f`, from the
    dataset's memory map) and, with `proprio`, its features after x, y (`<key>_p`), one random crop
    per sample for all of them (`crop`), beside the vectors in `rest` (actions, rewards, ...)."""
    n = next(iter(rows.values())).numel()
    b = {**rest, "crop": data.crop_offsets(n, cfg.crop_pad)}
    for key, idx in rows.items():
        b[f"{key}_f"] = data.frames(idx)
        if cfg.proprio:
            b[f"{key}_p"] = data.observations[idx, cnn.PROPRIO_FROM :]
    return b


def views(b: dict[str, torch.Tensor], keys: Sequence[str]) -> dict[str, Any]:
    """`image_batch`'s batch as the losses read it: a `cnn.View` under each state key."""
    out: dict[str, Any] = {k: v for k, v in b.items() if k != "crop" and not k.endswith(("_f", "_p"))}
    for key in keys:
        out[key] = cnn.View(b[f"{key}_f"], b.get(f"{key}_p"), b["crop"])
    return out


class FlatPolicy(BasePolicy):
    """A goal-conditioned actor π(a | s, g) acting with its mean; the conditioning vector is the goal.

    Shared by GCBC, GC-IQL and GCIVL, whose saved `actor` network is a GaussianHead on [s, g].
    """

    def __init__(
        self,
        run_dir: str | Path,
        record: dict[str, Any],
        device: str,
        config_cls: type,
        build_networks: Callable[[Any, int, int], dict[str, nn.Module]],
    ) -> None:
        super().__init__(run_dir, record, device)
        cfg = config_cls(**record["config"])
        name = schedules.deployed_actor("actor", cfg)  # its average, for a run trained with actor_ema
        nets = {name: build_networks(cfg, self.obs_dim, self.act_dim)[name]}
        rundir.load_weights(self.run_dir / rundir.WEIGHTS, nets)
        self.actor = nets[name].to(self.device).eval()
        self.config = cfg

    @torch.inference_mode()
    def _act(self, obs: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        return self.actor.trunk(torch.cat([obs, cond], -1)).clamp(-1.0, 1.0)

    @torch.inference_mode()
    def _act_image(self, obs: torch.Tensor, cond: torch.Tensor, frames: torch.Tensor) -> torch.Tensor:
        """A camera run: the packed state and goal (cond: the goal frame, flattened) through the actor.
        The goal's proprio columns are zeros: the networks read the first state's proprio only."""
        goals = cond.reshape(frames.shape).to(torch.uint8)
        p = cnn.proprio_of(obs, getattr(self.config, "proprio", False))
        pair = [cnn.pack(frames, p), cnn.pack(goals, None if p is None else torch.zeros_like(p))]
        return self.actor.trunk(torch.cat(pair, -1)).clamp(-1.0, 1.0)
