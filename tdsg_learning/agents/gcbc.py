"""GCBC: goal-conditioned behavioural cloning (the flat imitation baseline of HIQL/OGBench).

The actor π(a | s, g) maximises log π(a_t | s_t, g) with g a later state of
the same trajectory (hindsight relabelling), uniform over the rest of the
trajectory, as OGBench's gcbc.py (actor_p_trajgoal = 1, actor_geom_sample =
False). OGBench uses the same goals for its stitch datasets.

Defaults follow OGBench's gcbc.py: lr 3e-4, batch 1024, 3×512 MLP,
state-independent constant std (const_std: log σ = 0, only the mean is fit;
the policy acts with the mean).

Camera observations (issue 32, docs/cameras.md): `encoder: small|impala` trains the actor on the
dataset's `images` instead of its state vectors: the state frame and the goal frame stacked on the
channel axis, an image encoder with random-crop augmentation and the Gaussian head
(`nn.cnn.ImageActor`, OGBench's visual GCBC encodes [observation, goal] the same way). `proprio`
adds the state's features after x, y beside the image (the ant's 27, as the paper's visual-antmaze).
The deployed policy then reads the camera frame and the goal's frame (`BasePolicy`'s `image=`).

Deviations: the MLP is this project's Linear-GELU-LayerNorm block for every
network (the TDSG paper §7.2 configures baselines with the same layers);
OGBench's actor MLP has no LayerNorm. Sizes and step counts come from the
preset (`cpu` trains smaller networks for fewer steps than OGBench's 1M).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import nn

from tdsg_learning.agents import _baseline as bl
from tdsg_learning.agents.base import Stage
from tdsg_learning.data.sampling import GCDataset
from tdsg_learning.nn import body_frame, cnn
from tdsg_learning.nn.nets import GaussianHead, gaussian_log_prob
from tdsg_learning.training import presets, schedules

# The config field that holds each gradient stage's step count (calibrated budgets set it).
STEP_FIELDS = {"actor": "steps"}


@dataclass
class Config:
    hidden: tuple[int, ...] = (512, 512, 512)  # actor MLP widths
    batch_size: int = 1024  # transitions per step
    lr: float = 3e-4  # Adam
    steps: int = 1_000_000  # gradient steps (OGBench's default; presets set fewer)
    discount: float = 0.99  # only used by geometric goal sampling
    const_std: bool = True  # fixed unit std: the loss fits the mean only (OGBench const_std)
    actor_p_current: float = 0.0  # goal = the state itself
    actor_p_trajectory: float = 1.0  # goal = a later state of the same trajectory
    actor_p_random: float = 0.0  # goal = a random dataset state
    actor_geom_sample: bool = False  # False: uniform over the rest of the trajectory; True: Geom(1 − γ)
    actor_layer_norm: bool = True  # LayerNorm in the actor MLPs (TDSG paper §7.2: every baseline's
    # layers alike); False: OGBench's actors, which have none (issue 29's architecture-parity switch)
    fast: bool = True  # compiled fused update (updates.make_update); False: the eager reference path
    bf16_matmul: bool = True  # fast path: float32 matmuls on bf16 units, float32 accumulation
    obs_norm: bool = False  # networks read (s − mean) / std from dataset statistics (data.normalization)
    ego_inputs: bool = False  # legged bodies: the actor reads torso-frame state and goal features
    # (nn.body_frame) instead of [s, g]; exclusive with obs_norm (the features need raw quaternions)
    # -- learner schedules (training.schedules, issue 27; each off by default) ---------------------------
    actor_ema: float = 0.0  # > 0: a Polyak average of the actor (rate 1 − actor_ema per step), deployed
    actor_ema_start: float = 0.0  # the average begins this fraction of the way through training (0: step 0)
    lr_decay_last: float = 0.0  # > 0: the lr follows a cosine to lr_min over this last fraction of steps
    lr_min: float = 0.0  # where the cosine ends
    # -- camera observations (issue 32; nn.cnn, docs/cameras.md) -------------------------------------------
    encoder: str = "none"  # none: the actor reads state vectors; small (CPUs) | impala (OGBench's visual
    # agents): it reads the dataset's camera frames through that image encoder (nn.cnn.ImageActor)
    encoder_dim: int = 256  # image features the encoder hands the MLP head
    crop_pad: int = 4  # random-crop augmentation in training: frames shift by up to this many pixels; 0: off
    proprio: bool = False  # with an encoder: the head also reads the state's features after x, y (the ant's
    # 27, envs.env.ANT_PROPRIO); False: the frame alone (the point, whose frame shows its whole state)
    image_shape: tuple[int, ...] = ()  # [H, W, C] of the frames; set by the trainer from the dataset

    def __post_init__(self) -> None:
        self.hidden = tuple(self.hidden)
        self.image_shape = tuple(self.image_shape)
        if self.ego_inputs and self.obs_norm:
            raise ValueError("ego_inputs and obs_norm exclude each other (the features are already scaled)")
        cnn.check_encoder_fields(self)


def config_for(preset: str, env: str, **overrides: Any) -> Config:
    # The ant: torso-frame inputs (the diagnosis' short-horizon GCBC: 0-7 of 40 one-cell waypoints
    # on raw inputs, 27-37 of 40 on these; docs/results/antmaze-diagnosis).
    # Camera runs: no torso-frame features (they need the quaternion; the ant keeps its proprioception).
    visual = overrides.get("encoder", "none") != "none"
    legged = presets.legged_defaults(preset, env) and not overrides.get("obs_norm") and not visual
    env_fields: dict[str, Any] = {"ego_inputs": True} if legged else {}
    if visual:
        env_fields["proprio"] = presets.family(env) == "antmaze"
        # The compiled update ran 0.84-0.90x the eager one on conv nets and compiled 12-39 s
        # (benchmarks/train.py --encoder, docs/cameras.md): camera runs default to the eager path.
        env_fields["fast"] = False
    return bl.resolve(Config, "gcbc", preset, env, overrides, **env_fields)


def actor_input(cfg: Config, s: torch.Tensor, g: torch.Tensor) -> torch.Tensor:
    """What the actor reads for state s and goal g: [s, g], or the torso-frame features."""
    return body_frame.actor_input(s, g) if cfg.ego_inputs else torch.cat([s, g], -1)


def build_networks(cfg: Config, obs_dim: int, act_dim: int) -> dict[str, nn.Module]:
    actor: GaussianHead | cnn.ImageActor
    if cfg.encoder != "none":  # camera frames: an image encoder before the Gaussian head
        actor = cnn.ImageActor(cnn.encoder_config(cfg), cnn.frame_shape(cfg), cfg.hidden, act_dim,
                               cnn.proprio_dim(cfg, obs_dim))  # fmt: skip
        log_std = actor.head.log_std
    else:
        in_dim = 2 * obs_dim
        if cfg.ego_inputs:
            body_frame.check_body(obs_dim, "gcbc ego_inputs")
            in_dim = body_frame.STATE_DIM + body_frame.GOAL_DIM
        actor = GaussianHead(in_dim, cfg.hidden, act_dim, False, layer_norm=cfg.actor_layer_norm)
        log_std = actor.log_std
    if cfg.const_std:
        log_std.requires_grad_(False)
    nets: dict[str, nn.Module] = {"actor": actor}
    schedules.add_averages(nets, ("actor",), cfg)  # "actor_ema" under actor_ema
    return nets


def actor_loss(
    actor: GaussianHead, s: torch.Tensor, a: torch.Tensor, g: torch.Tensor, cfg: Config
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """−log π(a | s, g) averaged over the batch."""
    mean, log_std = actor(actor_input(cfg, s, g))
    log_prob = gaussian_log_prob(a, mean, log_std)
    loss = -log_prob.mean()
    return loss, {"actor_loss": loss.detach(), "mse": (mean.detach() - a).square().mean()}


def image_actor_loss(
    actor: cnn.ImageActor, b: dict[str, torch.Tensor]
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """−log π(a | frame, goal frame[, proprio]) on a camera batch (`image_sample`), frames cut at its
    random-crop offsets."""
    return cnn.image_bc_loss(actor, b["frames"], b["goal_frames"], b["a"], b.get("proprio"), b["crop"])


def image_sample(cfg: Config, data: GCDataset, mix: Any) -> dict[str, torch.Tensor]:
    """A camera batch: uint8 frames of the states and of their goals (read from the dataset's memory
    map), the actions, the crop offsets and (proprio) the states' features after x, y."""
    idx = data.sample_indices(cfg.batch_size)
    goal = data.sample_goals(idx, mix, cfg.discount)
    b = {"frames": data.frames(idx), "goal_frames": data.frames(goal), "a": data.actions[idx],
         "crop": data.crop_offsets(idx.numel(), cfg.crop_pad)}  # fmt: skip
    if cfg.proprio:
        b["proprio"] = data.observations[idx, cnn.PROPRIO_FROM :]
    return b


def stages(cfg: Config, data: GCDataset, nets: dict[str, nn.Module]) -> list[Stage]:
    actor = nets["actor"]
    mix = bl.goal_mix(cfg.actor_p_current, cfg.actor_p_trajectory, cfg.actor_p_random, cfg.actor_geom_sample)
    obs, act = data.observations, data.actions
    visual = cfg.encoder != "none"
    if visual:
        cnn.check_frames(cfg, data.image_shape, "gcbc")

    def sample() -> dict[str, torch.Tensor]:
        if visual:
            return image_sample(cfg, data, mix)
        idx = data.sample_indices(cfg.batch_size)
        goal = data.sample_goals(idx, mix, cfg.discount)
        return {"s": obs[idx], "a": act[idx], "g": obs[goal]}

    def loss(b: dict[str, torch.Tensor]) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        if visual:
            return image_actor_loss(actor, b)  # type: ignore[arg-type]
        return actor_loss(actor, b["s"], b["a"], b["g"], cfg)  # type: ignore[arg-type]

    update, opt = bl.updater(cfg, loss, [actor])
    schedule = schedules.for_stage(cfg, cfg.steps, [opt], nets, ("actor",))
    return [Stage("actor", cfg.steps, sample, update, optimizers={"adam": opt}, schedule=schedule)]


class Policy(bl.FlatPolicy):
    """π(a | s, g) with the mean action; the conditioning vector is the goal observation."""

    method = "gcbc"

    def __init__(self, run_dir: str | Path, record: dict[str, Any], device: str = "cpu") -> None:
        super().__init__(run_dir, record, device, Config, build_networks)
        self.config = Config(**record["config"])

    @torch.inference_mode()
    def _act(self, obs: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        return self.actor.trunk(actor_input(self.config, obs, cond)).clamp(-1.0, 1.0)

    @torch.inference_mode()
    def _act_image(self, obs: torch.Tensor, cond: torch.Tensor, frames: torch.Tensor) -> torch.Tensor:
        """The mean action for the frame and the goal frame (cond: the goal frame, flattened)."""
        goals = cond.reshape(frames.shape).to(torch.uint8)
        proprio = cnn.proprio_of(obs, self.config.proprio)
        z = self.actor.features(frames, goals, proprio)
        return self.actor.head.trunk(z).clamp(-1.0, 1.0)
