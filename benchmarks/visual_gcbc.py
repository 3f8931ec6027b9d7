"""GCBC on camera frames (nn.cnn.ImageActor): gradient steps per CPU-second of each image encoder.

    .venv/bin/python benchmarks/visual_gcbc.py                        # 64x64, batch 256, both encoders
    .venv/bin/python benchmarks/visual_gcbc.py --dataset data/cam.npz # frames of a converted camera bag
    .venv/bin/python benchmarks/visual_gcbc.py --batch 1024 --steps 20 --threads 2

One update = a batch of uint8 state frames and goal frames (indices drawn from the dataset's
images), to float, random crop, encoder + 2x256 head (the `cpu` preset's actor), loss, backward,
Adam. Without `--dataset` the frames are random uint8 (a rate does not depend on the pixels).
torch runs on `--threads` threads (default 1: DESIGN's rates are per core); figures depend on the
machine load, printed beside them.
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np
import torch

from tdsg_learning.nn.cnn import KINDS, EncoderConfig, ImageActor, image_bc_loss


def _frames(path: str | None, size: int) -> np.ndarray:
    if path is None:
        return np.random.default_rng(0).integers(0, 256, size=(4096, size, size, 3), dtype=np.uint8)
    from tdsg_learning.data import dataset

    images = dataset.load(path).images
    if images is None:
        raise SystemExit(f"{path}: the dataset has no images (convert with config/bag_map_camera.yaml)")
    return images


def rate(kind: str, frames: torch.Tensor, batch: int, steps: int, warmup: int) -> tuple[float, float]:
    """(steps per CPU-second, steps per wall second) of `steps` updates after `warmup` ones."""
    torch.manual_seed(0)
    actor = ImageActor(EncoderConfig(kind=kind), tuple(frames.shape[1:]), (256, 256), 2)
    opt = torch.optim.Adam(actor.parameters(), lr=3e-4)
    actions = torch.rand(len(frames), 2) * 2 - 1
    n = len(frames)

    def update() -> None:
        idx, goal = torch.randint(0, n, (batch,)), torch.randint(0, n, (batch,))
        loss, _ = image_bc_loss(actor, frames[idx], frames[goal], actions[idx])
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    for _ in range(warmup):
        update()
    c0, t0 = time.process_time(), time.perf_counter()
    for _ in range(steps):
        update()
    return steps / (time.process_time() - c0), steps / (time.perf_counter() - t0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--dataset", default=None, help="a dataset .npz with images (default: random frames)")
    ap.add_argument("--size", type=int, default=64, help="frame size without --dataset")
    ap.add_argument("--batch", type=int, default=256)
    ap.add_argument("--steps", type=int, default=30)
    ap.add_argument("--warmup", type=int, default=3)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--kinds", nargs="+", default=list(KINDS), choices=KINDS)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    frames = torch.from_numpy(_frames(args.dataset, args.size))
    print(f"frames {tuple(frames.shape)} uint8, batch {args.batch}, {args.threads} thread(s), "
          f"load average {os.getloadavg()[0]:.2f}")  # fmt: skip
    for kind in args.kinds:
        per_cpu, per_wall = rate(kind, frames, args.batch, args.steps, args.warmup)
        print(f"{kind:7s} {per_cpu:7.2f} steps/CPU-s  {per_wall:7.2f} steps/s wall")


if __name__ == "__main__":
    main()
