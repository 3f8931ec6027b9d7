"""Image encoders for camera observations (issue 32 item 4), and random-crop augmentation.

Two encoders map uint8 frames [B, H, W, C] (as `Dataset.images` stores them) to feature vectors:
- `small`: three 3x3 convolutions of stride 2 (16, 32, 32 channels) and a linear layer, sized for
  CPUs (32, 64, 64 channels ran 3x slower per step on one core, docs/cameras.md);
- `impala`: the IMPALA CNN that OGBench's visual agents use: per stack a 3x3 convolution, a 3x3
  max-pool of stride 2 and two residual blocks, stacks of 16, 32, 32 channels, then a linear layer.
Both end in GELU + LayerNorm like every MLP block here (`nn.nets.MLP`), so an MLP head can read them.

`random_crop` is the augmentation of DrQ / OGBench's visual agents: pad each frame by `pad` pixels
(edge pixels repeated) and cut a random H x W window per sample, so a frame shifts by up to `pad`
pixels and a policy learns positions that do not hinge on one exact pixel.

`ImageActor` puts the pieces together for GCBC on pixels: the state frame and the goal frame stacked
on the channel axis (early fusion, as OGBench's GCBC encodes [observation, goal]), one encoder, a
Gaussian head. `image_bc_loss` is its behaviour-cloning loss. The trainer and the deployed policies
do not use these yet; benchmarks/visual_gcbc.py measures their steps per CPU-second.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from tdsg_learning.nn.nets import GaussianHead, gaussian_log_prob

KINDS = ("small", "impala")


@dataclass
class EncoderConfig:
    kind: str = "small"  # "small" (CPUs) or "impala" (OGBench's visual agents)
    out_dim: int = 256  # feature size
    crop_pad: int = 4  # random-crop augmentation in training: shift by up to this many pixels; 0: off

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ValueError(f"encoder kind {self.kind!r}: expected one of {KINDS}")
        if self.out_dim < 1 or self.crop_pad < 0:
            raise ValueError(f"encoder out_dim {self.out_dim} must be >= 1 and crop_pad {self.crop_pad} >= 0")


def to_float(images: torch.Tensor) -> torch.Tensor:
    """uint8 [B, H, W, C] -> float32 [B, C, H, W] in [0, 1] (converted per batch, never the dataset)."""
    return images.permute(0, 3, 1, 2).to(torch.float32).div_(255.0)


def random_crop(x: torch.Tensor, pad: int, generator: torch.Generator | None = None) -> torch.Tensor:
    """Each sample of x [B, C, H, W] shifted by a random offset in [-pad, pad]^2, edges repeated."""
    if pad == 0:
        return x
    b, _, h, w = x.shape
    padded = F.pad(x, (pad, pad, pad, pad), mode="replicate")
    off = torch.randint(0, 2 * pad + 1, (b, 2), generator=generator, device=x.device)
    rows = off[:, 0, None] + torch.arange(h, device=x.device)  # [B, H]
    cols = off[:, 1, None] + torch.arange(w, device=x.device)  # [B, W]
    batch = torch.arange(b, device=x.device)[:, None, None]
    out = padded.permute(0, 2, 3, 1)[batch, rows[:, :, None], cols[:, None, :]]  # [B, H, W, C]
    return out.permute(0, 3, 1, 2)


class _Residual(nn.Module):
    def __init__(self, channels: int) -> None:
        super().__init__()
        self.conv0 = nn.Conv2d(channels, channels, 3, padding=1)
        self.conv1 = nn.Conv2d(channels, channels, 3, padding=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.conv1(F.relu(self.conv0(F.relu(x))))


def _trunk(kind: str, in_channels: int) -> nn.Sequential:
    if kind == "small":
        layers: list[nn.Module] = []
        for c_in, c_out in ((in_channels, 16), (16, 32), (32, 32)):
            layers += [nn.Conv2d(c_in, c_out, 3, stride=2, padding=1), nn.GELU()]
        return nn.Sequential(*layers, nn.Flatten())
    layers = []
    c_in = in_channels
    for c_out in (16, 32, 32):
        layers += [nn.Conv2d(c_in, c_out, 3, padding=1), nn.MaxPool2d(3, stride=2, padding=1)]
        layers += [_Residual(c_out), _Residual(c_out)]
        c_in = c_out
    return nn.Sequential(*layers, nn.ReLU(), nn.Flatten())


class ImageEncoder(nn.Module):
    """float [B, C, H, W] -> [B, out_dim] (see the module docstring for the two kinds)."""

    def __init__(self, cfg: EncoderConfig, in_channels: int, height: int, width: int) -> None:
        super().__init__()
        self.cfg = cfg
        self.trunk = _trunk(cfg.kind, in_channels)
        with torch.no_grad():
            flat = self.trunk(torch.zeros(1, in_channels, height, width)).shape[1]
        self.proj = nn.Sequential(nn.Linear(flat, cfg.out_dim), nn.GELU(), nn.LayerNorm(cfg.out_dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.proj(self.trunk(x))


class ImageActor(nn.Module):
    """π(a | frame, goal frame): both frames on the channel axis, one encoder, a Gaussian head."""

    def __init__(
        self, cfg: EncoderConfig, image_shape: tuple[int, int, int], hidden: tuple[int, ...], act_dim: int
    ) -> None:
        super().__init__()
        h, w, c = image_shape
        self.cfg = cfg
        self.encoder = ImageEncoder(cfg, 2 * c, h, w)
        self.head = GaussianHead(cfg.out_dim, hidden, act_dim, state_dependent_std=False)

    def forward(
        self, frames: torch.Tensor, goals: torch.Tensor, generator: torch.Generator | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """(mean, log_std) for uint8 frames and goal frames [B, H, W, C]; cropped when training."""
        x = torch.cat([to_float(frames), to_float(goals)], 1)
        if self.training:  # one shift for the pair: the goal frame moves with its state frame
            x = random_crop(x, self.cfg.crop_pad, generator)
        return self.head(self.encoder(x))


def image_bc_loss(
    actor: ImageActor, frames: torch.Tensor, goals: torch.Tensor, actions: torch.Tensor
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """−log π(a | frame, goal frame) averaged over the batch (GCBC on pixels)."""
    mean, log_std = actor(frames, goals)
    loss = -gaussian_log_prob(actions, mean, log_std).mean()
    return loss, {"actor_loss": loss.detach(), "mse": (mean.detach() - actions).square().mean()}
