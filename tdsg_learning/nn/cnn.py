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
Gaussian head. `image_bc_loss` is its behaviour-cloning loss. GCBC trains it through `tdsg train`
(agents/gcbc.py, `encoder: small|impala`); benchmarks/visual_gcbc.py measures steps per CPU-second.
"""

from __future__ import annotations

import copy
import dataclasses
from dataclasses import dataclass
from typing import Any, NamedTuple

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


# An agent config with camera fields (`encoder`, `encoder_dim`, `crop_pad`, `proprio`, `image_shape`;
# agents/gcbc.py comments them) builds its encoder through these helpers.
ENCODER_CHOICES = ("none", *KINDS)  # "none": the agent reads state vectors
# Camera runs' state features beside the frame: the observation after x, y (envs.env.ANT_PROPRIO; the
# ant's height, orientation, joints and velocities), which a top-down frame does not show.
PROPRIO_FROM = 2


def proprio_of(obs: torch.Tensor, proprio: bool) -> torch.Tensor | None:
    """The state features a camera run reads beside its frames (`proprio`: the ant's joints), or None."""
    return obs[:, PROPRIO_FROM:] if proprio else None


def check_encoder_fields(cfg: Any) -> None:
    """An agent config's camera fields: a known encoder, crop_pad >= 0, image_shape [H, W, C] or empty."""
    if cfg.encoder not in ENCODER_CHOICES:
        raise ValueError(f"encoder {cfg.encoder!r}: expected one of {', '.join(ENCODER_CHOICES)}")
    if cfg.crop_pad < 0:
        raise ValueError(f"crop_pad {cfg.crop_pad}: must be >= 0")
    if cfg.image_shape and (len(cfg.image_shape) != 3 or min(cfg.image_shape) < 1):
        raise ValueError(f"image_shape {list(cfg.image_shape)}: expected [height, width, channels]")
    if cfg.encoder == "none" and cfg.proprio:
        raise ValueError("proprio: only with an image encoder (a state run reads the whole state)")
    if cfg.encoder != "none" and not getattr(cfg, "actor_layer_norm", True):
        raise ValueError("actor_layer_norm false: state-vector actors only (the image heads keep LayerNorm)")


def encoder_config(cfg: Any) -> EncoderConfig:
    return EncoderConfig(kind=cfg.encoder, out_dim=cfg.encoder_dim, crop_pad=cfg.crop_pad)


def frame_shape(cfg: Any) -> tuple[int, int, int]:
    """The config's [H, W, C]; ValueError when the trainer has not set it from a dataset's images."""
    if len(cfg.image_shape) != 3:
        raise ValueError(f"encoder {cfg.encoder}: image_shape is not set (a dataset with images sets it)")
    h, w, c = (int(v) for v in cfg.image_shape)
    return h, w, c


def proprio_dim(cfg: Any, obs_dim: int) -> int:
    """State features read beside the frame: obs_dim - PROPRIO_FROM with `proprio`, else 0."""
    if cfg.proprio and obs_dim <= PROPRIO_FROM:
        raise ValueError(f"proprio: observations have {obs_dim} columns, nothing after x, y")
    return obs_dim - PROPRIO_FROM if cfg.proprio else 0


def check_frames(cfg: Any, shape: tuple[int, ...] | None, method: str) -> None:
    """The training data's frames against the config (`GCDataset.image_shape`)."""
    if shape is None:
        how = "convert a `tdsg collect --camera` bag with config/bag_map_camera.yaml"
        raise ValueError(f"{method} encoder={cfg.encoder}: the dataset has no images ({how})")
    if tuple(shape) != tuple(cfg.image_shape):
        got = list(cfg.image_shape)
        raise ValueError(f"{method}: image_shape {got} but the dataset's frames are {list(shape)}")


def uses_images(config: Any) -> bool:
    """Does the agent config read camera frames (an image `encoder`, issue 32; nn.cnn)?"""
    return getattr(config, "encoder", "none") != "none"


def with_image_shape(config: Any, dataset: Any, method: str) -> Any:
    """A camera config with `image_shape` set from the dataset's `images` (which it must have); a
    state config unchanged. ValueError naming the field for a dataset without frames or of another size."""
    if not uses_images(config):
        return config
    images = getattr(dataset, "images", None)
    if images is None:
        how = "convert a `tdsg collect --camera` bag with config/bag_map_camera.yaml"
        raise ValueError(f"{method} encoder={config.encoder}: the dataset has no images ({how})")
    shape = tuple(int(v) for v in images.shape[1:])
    if config.image_shape and tuple(config.image_shape) != shape:
        got = list(config.image_shape)
        raise ValueError(f"{method} image_shape {got}: the dataset's frames are {list(shape)}")
    return dataclasses.replace(config, image_shape=shape)


def to_float(images: torch.Tensor) -> torch.Tensor:
    """uint8 [B, H, W, C] -> float32 [B, C, H, W] in [0, 1] (converted per batch, never the dataset)."""
    return images.permute(0, 3, 1, 2).to(torch.float32).div_(255.0)


def crop_offsets(n: int, pad: int, generator: torch.Generator | None = None,
                 device: torch.device | str = "cpu") -> torch.Tensor:
    """Random crop offsets int64 [n, 2] in [0, 2 * pad] (row, column) for `crop`."""
    return torch.randint(0, 2 * pad + 1, (n, 2), generator=generator, device=device)


def _crop_index(b: int, h: int, w: int, pad: int, offsets: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """(batch, rows, cols) index tensors of the windows at `offsets` in frames padded by `pad` with
    their edges repeated: a padded row r is the frame's row clamp(r - pad, 0, h - 1)."""
    dev = offsets.device
    rows = (offsets[:, 0, None] + torch.arange(h, device=dev) - pad).clamp(0, h - 1)  # [B, H]
    cols = (offsets[:, 1, None] + torch.arange(w, device=dev) - pad).clamp(0, w - 1)  # [B, W]
    return torch.arange(b, device=dev)[:, None, None], rows[:, :, None], cols[:, None, :]


def crop(x: torch.Tensor, pad: int, offsets: torch.Tensor) -> torch.Tensor:
    """Each sample of x [B, C, H, W] cut at `offsets` [B, 2] from its frame padded by `pad` (edges
    repeated): offset (pad, pad) is the frame itself. Indexing only, no padded copy."""
    if pad == 0:
        return x
    b, _, h, w = x.shape
    batch, rows, cols = _crop_index(b, h, w, pad, offsets)
    return x.permute(0, 2, 3, 1)[batch, rows, cols].permute(0, 3, 1, 2)  # via [B, H, W, C]


def random_crop(x: torch.Tensor, pad: int, generator: torch.Generator | None = None) -> torch.Tensor:
    """Each sample of x [B, C, H, W] shifted by a random offset in [-pad, pad]^2, edges repeated."""
    if pad == 0:
        return x
    return crop(x, pad, crop_offsets(x.shape[0], pad, generator, x.device))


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
    """π(a | frame, goal frame[, proprio]): both frames on the channel axis, one encoder, a Gaussian
    head on the features (and, for a body whose image does not show everything, the proprioceptive
    state features beside them: `proprio_dim` > 0)."""

    def __init__(
        self,
        cfg: EncoderConfig,
        image_shape: tuple[int, int, int],
        hidden: tuple[int, ...],
        act_dim: int,
        proprio_dim: int = 0,
    ) -> None:
        super().__init__()
        h, w, c = image_shape
        self.cfg = cfg
        self.proprio_dim = proprio_dim
        self.encoder = ImageEncoder(cfg, 2 * c, h, w)
        self.head = GaussianHead(cfg.out_dim + proprio_dim, hidden, act_dim, state_dependent_std=False)

    def features(
        self,
        frames: torch.Tensor,
        goals: torch.Tensor,
        proprio: torch.Tensor | None = None,
        offsets: torch.Tensor | None = None,
        generator: torch.Generator | None = None,
    ) -> torch.Tensor:
        """What the head reads: encoder features of the stacked frames [, proprio]. The frames are cut at
        `offsets` ([B, 2], `crop_offsets`) when given, else at random offsets when training; one shift
        for the pair, so the goal frame moves with its state frame."""
        x = torch.cat([to_float(frames), to_float(goals)], 1)
        if offsets is not None:
            x = crop(x, self.cfg.crop_pad, offsets)
        elif self.training:
            x = random_crop(x, self.cfg.crop_pad, generator)
        z = self.encoder(x)
        if self.proprio_dim:
            if proprio is None or proprio.shape[-1] != self.proprio_dim:
                got = None if proprio is None else list(proprio.shape)
                raise ValueError(f"ImageActor: expected proprio [B, {self.proprio_dim}], got {got}")
            z = torch.cat([z, proprio], -1)
        return z

    def forward(
        self,
        frames: torch.Tensor,
        goals: torch.Tensor,
        generator: torch.Generator | None = None,
        proprio: torch.Tensor | None = None,
        offsets: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """(mean, log_std) for uint8 frames and goal frames [B, H, W, C] (see `features`)."""
        return self.head(self.features(frames, goals, proprio, offsets, generator))


class View(NamedTuple):
    """One batch of a camera observation as the image networks read it: uint8 frames [B, H, W, C], the
    state features beside them (None: none) and the batch's crop offsets (None: no crop, deployment)."""

    frames: torch.Tensor
    proprio: torch.Tensor | None = None
    crop: torch.Tensor | None = None


class FrameEncoder(nn.Module):
    """Views -> features: one `ImageEncoder` over `n_frames` frames stacked on the channel axis (early
    fusion; all cut at the first view's crop offsets, so a pair shifts together), then the first
    view's proprio concatenated (`proprio_dim` > 0). `out_dim` = the encoder's + proprio_dim."""

    def __init__(self, cfg: EncoderConfig, shape: tuple[int, int, int], n_frames: int = 1,
                 proprio_dim: int = 0) -> None:  # fmt: skip
        super().__init__()
        h, w, c = shape
        self.cfg, self.n_frames, self.proprio_dim = cfg, n_frames, proprio_dim
        self.encoder = ImageEncoder(cfg, n_frames * c, h, w)
        self.out_dim = cfg.out_dim + proprio_dim

    def forward(self, *views: View) -> torch.Tensor:
        x = torch.cat([to_float(v.frames) for v in views], 1)
        if views[0].crop is not None:
            x = crop(x, self.cfg.crop_pad, views[0].crop)
        z = self.encoder(x)
        if self.proprio_dim:
            z = torch.cat([z, views[0].proprio], -1)
        return z


class ImageHead(nn.Module):
    """A Gaussian head on frame features (and `extra_dim` numbers beside them, e.g. a subgoal z)."""

    def __init__(self, cfg: EncoderConfig, shape: tuple[int, int, int], n_frames: int, proprio_dim: int,
                 extra_dim: int, hidden: tuple[int, ...], out_dim: int) -> None:  # fmt: skip
        super().__init__()
        self.enc = FrameEncoder(cfg, shape, n_frames, proprio_dim)
        self.head = GaussianHead(self.enc.out_dim + extra_dim, hidden, out_dim, state_dependent_std=False)

    def _input(self, views: tuple[View, ...], extra: torch.Tensor | None) -> torch.Tensor:
        z = self.enc(*views)
        return z if extra is None else torch.cat([z, extra], -1)

    def forward(self, views: tuple[View, ...], extra: torch.Tensor | None = None):
        """(mean, log_std) for the views (n_frames of them) [and extra]."""
        return self.head(self._input(views, extra))

    def trunk(self, views: tuple[View, ...], extra: torch.Tensor | None = None) -> torch.Tensor:
        """The mean alone (what a deployed policy acts with)."""
        return self.head.trunk(self._input(views, extra))


# -- packed camera observations (TDSG: every network reads the state through torch.cat) ---------------
# A packed observation is one float row per state: its (cropped) frame in [0, 1], flattened C*H*W,
# then its proprio. Row and column concatenation of such rows work as for state vectors, so a method
# whose losses concatenate states keeps its code; `PackedMLP` splits the row again.


def pack(frames: torch.Tensor, proprio: torch.Tensor | None, pad: int = 0,
         offsets: torch.Tensor | None = None) -> torch.Tensor:  # fmt: skip
    """uint8 frames [B, H, W, C] (cut at `offsets` from the frame padded by `pad`, still as uint8)
    [+ proprio] -> float [B, H*W*C (+ p)] in [0, 1], pixels in HWC order (2.4x faster to build than
    CHW: no permuted copy)."""
    b, h, w, _ = frames.shape
    if offsets is not None and pad:
        frames = frames[_crop_index(b, h, w, pad, offsets)]
    x = frames.reshape(b, -1).to(torch.float32).div_(255.0)
    return x if proprio is None else torch.cat([x, proprio.to(x.dtype)], -1)


class PackedMLP(nn.Module):
    """An MLP (`nets.MLP`, ensembles too) on a row of packed states and plain columns: `layout` lists
    the row's parts in order, None for a packed state (`pack`), n for n plain columns (actions,
    directions); default [state, extra_dim columns]. The states' frames go through one
    `ImageEncoder`, stacked on the channel axis (early fusion, as OGBench encodes [s, g]); the first
    state's proprio and the plain columns are concatenated to its features."""

    def __init__(self, cfg: EncoderConfig, shape: tuple[int, int, int], proprio_dim: int, extra_dim: int,
                 hidden: tuple[int, ...], out_dim: int, ensemble: int | None = None,
                 layout: tuple[int | None, ...] | None = None) -> None:  # fmt: skip
        super().__init__()
        from tdsg_learning.nn.nets import MLP

        h, w, c = shape
        self.shape, self.pixels, self.proprio_dim = (h, w, c), c * h * w, proprio_dim
        self.layout = tuple(layout) if layout is not None else (None, extra_dim)
        n_states = sum(part is None for part in self.layout)
        plain = sum(part for part in self.layout if part is not None)
        self.encoder = ImageEncoder(cfg, n_states * c, h, w)
        self.mlp = MLP(cfg.out_dim + proprio_dim + plain, hidden, out_dim, ensemble=ensemble)
        self.ensemble = ensemble

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, at, width = x.shape[0], 0, self.pixels + self.proprio_dim
        frames: list[torch.Tensor] = []
        rest: list[torch.Tensor] = []
        for part in self.layout:
            if part is None:  # a packed state: its frame, and (the first state's) proprio
                frames.append(x[:, at : at + self.pixels].reshape(b, *self.shape).permute(0, 3, 1, 2))
                if len(frames) == 1 and self.proprio_dim:
                    rest.append(x[:, at + self.pixels : at + width])
                at += width
            else:
                rest.append(x[:, at : at + part])
                at += part
        z = self.encoder(torch.cat(frames, 1) if len(frames) > 1 else frames[0])
        return self.mlp(torch.cat([z, *rest], -1))

    def member(self, i: int) -> PackedMLP:
        """Member i of an ensemble (its MLP weights copied, the encoder shared), as `MLP.member`."""
        net = copy.copy(self)
        net._modules = dict(self._modules)
        net._modules["mlp"] = self.mlp.member(i)
        net.ensemble = None
        return net


def image_bc_loss(
    actor: ImageActor,
    frames: torch.Tensor,
    goals: torch.Tensor,
    actions: torch.Tensor,
    proprio: torch.Tensor | None = None,
    offsets: torch.Tensor | None = None,
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """−log π(a | frame, goal frame[, proprio]) averaged over the batch (GCBC on pixels)."""
    mean, log_std = actor(frames, goals, proprio=proprio, offsets=offsets)
    loss = -gaussian_log_prob(actions, mean, log_std).mean()
    return loss, {"actor_loss": loss.detach(), "mse": (mean.detach() - actions).square().mean()}
