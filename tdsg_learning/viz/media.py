"""Recorded rollouts as media: the `Rollout` record figures draw, frame sizes, GIF writing.

Recording them (running a policy in the env) is `tdsg_learning.evaluation.recording`'s: viz draws
and writes, and imports nothing of evaluation (test_layout: no loop between sub-packages)."""

from __future__ import annotations

import io
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from tdsg_learning.util import atomic


@dataclass
class Rollout:
    """One recorded episode: body positions, the policy's subgoal points, frames if rendered."""

    xy: np.ndarray  # [T+1, 2] body positions
    subgoal_xy: np.ndarray  # [T, 2] subgoal observation xy per step (NaN where the method has none)
    goal_xy: np.ndarray  # [2]
    success: bool  # env success signal fired
    frames: list[np.ndarray]  # RGB frames (at most MAX_FRAMES, evenly spaced), empty unless rendered
    # The sim camera's frames (what a camera env's policy sees), at the GIF's steps and the last one;
    # empty unless recorded. `camera_goal`: the camera frame of the body standing at the goal.
    camera: list[np.ndarray] = field(default_factory=list)
    camera_steps: list[int] = field(default_factory=list)
    camera_goal: np.ndarray | None = None


# Rendered frame size: MuJoCo's offscreen readback is ~60 ms per 480² frame on these CPUs, 4x less at 240².
FRAME_SIZE = 240

# Frames per GIF at most; the frame interval grows with the step limit.
MAX_FRAMES = 100


# The ant's frames show the whole maze from above (evaluation.recording's overview camera); the
# ant is a few pixels across at that distance, so its frames are larger than the point's.
ANT_FRAME_SIZE = 360


def write_gif(
    frames: Sequence[np.ndarray], path: Path, fps: int = 20, max_side: int = ANT_FRAME_SIZE
) -> None:
    """Write frames as a looping GIF, downscaled (nearest) so a 2000-step rollout stays a few MB."""
    import imageio.v2 as imageio

    if not frames:
        raise ValueError(f"no frames to write to {path}")
    h, w = frames[0].shape[:2]
    stride = max(1, math.ceil(max(h, w) / max_side))
    small = [np.ascontiguousarray(f[::stride, ::stride, :3]).astype(np.uint8) for f in frames]
    gif = io.BytesIO()
    imageio.mimsave(gif, small, format="GIF", duration=1.0 / fps, loop=0)
    atomic.atomic_write_bytes(path, gif.getvalue())


def evenly(n: int, count: int) -> list[int]:
    """`count` indices into n items, evenly spaced, the first and the last included (all if n <= count)."""
    if n <= count:
        return list(range(n))
    if count <= 1:
        return [n - 1][:count]  # one frame: the last state
    return sorted({round(k * (n - 1) / (count - 1)) for k in range(count)})


def write_frame_strip(
    frames: Sequence[np.ndarray], path: Path, goal: np.ndarray | None = None, scale: int = 2
) -> None:
    """Frames side by side as one PNG (upscaled `scale`x, nearest, so a 64x64 frame's pixels stay visible),
    the goal frame last behind a wider gap; gaps are white."""
    from PIL import Image

    if not frames:
        raise ValueError(f"no frames to write to {path}")
    h, w = frames[0].shape[:2]
    gap, goal_gap = 4, 16
    tiles = [np.asarray(f[..., :3], np.uint8) for f in frames]
    width = len(tiles) * w + (len(tiles) - 1) * gap + (goal_gap + w if goal is not None else 0)
    sheet = np.full((h, width, 3), 255, np.uint8)
    for k, tile in enumerate(tiles):
        sheet[:, k * (w + gap) : k * (w + gap) + w] = tile
    if goal is not None:
        sheet[:, width - w :] = np.asarray(goal[..., :3], np.uint8)
    sheet = sheet.repeat(scale, axis=0).repeat(scale, axis=1)
    png = io.BytesIO()
    Image.fromarray(sheet).save(png, format="PNG")
    atomic.atomic_write_bytes(path, png.getvalue())
